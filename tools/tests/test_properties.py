"""Hand-checkable properties of the reference (small 10 x 10 BEV, 64 x 96 images, float64)."""
import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from conftest import SMALL_BEV, SMALL_IMG
from reference.encoder import compute_shift, point_sampling, TemporalSelfAttention, ref_2d_points
from reference.deform import deform_sample_grid_sample
from reference.head import gelu_exact, group_norm1, MultiheadAttention
from reference.model import SSRRunner


@pytest.fixture(scope="module")
def run3(small_model, small_frames):
    r = SSRRunner(small_model)
    return [r.step(f["img"], f["lidar2img"], f["can_bus"], f["command"], f["scene_token"], record=True)
            for f in small_frames]


def test_outputs_shapes_and_finite(run3):
    N = SMALL_BEV[0] * SMALL_BEV[1]
    o = run3[0]
    assert o["img_feats"].shape == (6, 256, SMALL_IMG[0] // 32, SMALL_IMG[1] // 32)
    for k in ("bev_layer0", "bev_layer1", "bev", "future_bev"):
        assert o[k].shape == (N, 256)
    assert o["scene_tokens"].shape == (16, 256) and o["scene_tokens_decoded"].shape == (16, 256)
    assert o["token_attention"].shape == (16, N)
    assert o["ego_fut_preds"].shape == (3, 6, 2) and o["trajectory"].shape == (6, 2)
    for k in ("bev", "scene_tokens_decoded", "trajectories", "future_bev"):
        assert torch.isfinite(o[k]).all()
        assert o[k].std() > 1e-3


def test_token_attention_rows_sum_to_one(run3):
    for o in run3:
        A = o["token_attention"]
        assert torch.all(A >= 0)
        assert torch.allclose(A.sum(-1), torch.ones(16, dtype=A.dtype), atol=1e-12)


def test_tokenlearner_uses_view_not_transpose(small_model, run3):
    """L[s, p] = M_flat[s*N + p] (ssr-head.md §2.5 step 3): recompute from the GN/MLP by hand."""
    tl = small_model.pts_bbox_head.tokenlearner
    o = run3[0]
    g = o["navi_gate"]
    X = torch.cat([o["bev"] * g, o["bev_pos"]], -1)
    mu, var = X.mean(), X.var(unbiased=False)
    Xn = (X - mu) / torch.sqrt(var + 1e-6) * tl.layer_norm.weight + tl.layer_norm.bias
    Mo = tl.mlp.fc2(gelu_exact(tl.mlp.fc1(Xn)))                     # [N, 16]
    N = X.shape[0]
    L_view = torch.stack([Mo.reshape(-1)[s * N:(s + 1) * N] for s in range(16)])
    assert torch.allclose(o["token_attention"], torch.softmax(L_view, -1), atol=1e-13)
    assert not torch.allclose(o["token_attention"], torch.softmax(Mo.t(), -1), atol=1e-6)
    T = o["token_attention"] @ X                                     # pools X, not Xn
    assert torch.allclose(o["scene_tokens"], T[:, :256], atol=1e-12)


def test_trajectories_are_cumsums(run3):
    for o in run3:
        p = o["ego_fut_preds"]
        manual = torch.stack([p[:, : t + 1].sum(1) for t in range(6)], 1)
        assert torch.allclose(o["trajectories"], manual, atol=1e-12)
        assert torch.equal(o["trajectory"], o["trajectories"][o["k_cmd"]])


def test_command_index_is_first_nonzero(small_frames, run3):
    assert run3[0]["k_cmd"] == 2 and run3[2]["k_cmd"] == 1


def test_tsa_without_history_uses_current_queries_twice():
    g = torch.Generator().manual_seed(1)
    tsa = TemporalSelfAttention().double()
    with torch.no_grad():
        for p in tsa.parameters():
            p.copy_(torch.randn(p.shape, generator=g, dtype=torch.float64) * 0.05)
    H = W = 10
    x = torch.randn(H * W, 256, generator=g, dtype=torch.float64)
    pos = torch.randn(H * W, 256, generator=g, dtype=torch.float64)
    ref = torch.from_numpy(ref_2d_points(H, W) + np.float32([0.01, -0.02]))
    slots = torch.stack([ref, ref])
    with torch.no_grad():
        a = tsa(x, pos, None, slots, H, W)
        b = tsa(x, pos, torch.stack([x, x]), slots, H, W)
        other = tsa(x, pos, torch.stack([x * 0.5, x]), slots, H, W)
    assert torch.equal(a, b)
    # "differs" checks must not pass on NaN (allclose is False for NaN): finiteness first
    assert torch.isfinite(a).all() and torch.isfinite(other).all()
    assert not torch.allclose(a, other)


def test_encoder_no_history_value_is_layer_input(small_model, small_frames):
    """Without history every layer's TSA sees (x_l, x_l) (value None); with history it sees
    (B_{t-1}, Q0) in all three layers; both ref_2d slots carry the shift (in-place quirk)."""
    seen = []
    layers = small_model.pts_bbox_head.transformer.encoder.layers
    hooks = [layers[l].attentions[0].register_forward_pre_hook(
        lambda mod, args, l=l: seen.append((l, args[0].clone(), None if args[2] is None else args[2].clone(),
                                            args[3].clone())))
        for l in range(3)]
    try:
        r = SSRRunner(small_model)
        f1, f2 = small_frames[0], small_frames[1]
        o1 = r.step(f1["img"], f1["lidar2img"], f1["can_bus"], f1["command"], f1["scene_token"], future_bev=False)
        o2 = r.step(f2["img"], f2["lidar2img"], f2["can_bus"], f2["command"], f2["scene_token"], future_bev=False)
    finally:
        for h in hooks:
            h.remove()
    no_hist, hist = seen[:3], seen[3:]
    assert [s[2] for s in no_hist] == [None, None, None]
    assert torch.equal(no_hist[0][1], o1["q0"])
    assert torch.equal(no_hist[1][1], o1["bev_layer0"]) and torch.equal(no_hist[2][1], o1["bev_layer1"])
    assert len(hist) == 3
    for l, x, v, ref in hist:
        assert torch.equal(v[0], o1["bev"]) and torch.equal(v[1], o2["q0"])
        assert torch.equal(ref[0], ref[1])
        shifted = torch.from_numpy(ref_2d_points(*SMALL_BEV)) + o2["shift"][None, :]
        assert torch.equal(ref[0], shifted)
    assert o2["shift"].abs().max() > 1e-3


def test_state_machine_deltas(small_frames, run3):
    c1, c2 = small_frames[0]["can_bus"], small_frames[1]["can_bus"]
    m1, m2, m3 = (o["can_bus_modified"] for o in run3)
    assert not run3[0]["had_history"] and run3[1]["had_history"] and not run3[2]["had_history"]
    assert np.all(m1[[0, 1, 2, 17]] == 0) and np.array_equal(m1[3:17], c1[3:17])
    assert np.array_equal(m2[0:3], c2[0:3] - c1[0:3]) and m2[17] == c2[17] - c1[17]
    assert np.array_equal(m2[3:17], c2[3:17])
    assert np.all(m3[[0, 1, 2, 17]] == 0)


def test_yaw_delta_not_wrapped(small_model, small_frames):
    f = small_frames[0]
    calls = []
    orig = small_model.forward_frame
    small_model.forward_frame = lambda *a, **k: (calls.append(np.array(a[2])), orig(*a, **k))[1]
    try:
        r = SSRRunner(small_model)
        cb1 = f["can_bus"].copy(); cb1[17] = 359.0
        cb2 = f["can_bus"].copy(); cb2[17] = 1.0
        r.step(f["img"], f["lidar2img"], cb1, f["command"], "s", future_bev=False)
        r.step(f["img"], f["lidar2img"], cb2, f["command"], "s", future_bev=False)
    finally:
        del small_model.forward_frame
    assert calls[1][17] == -358.0


def test_scene_change_resets_state(small_model, small_frames, run3):
    f3 = small_frames[2]
    fresh = SSRRunner(small_model).step(f3["img"], f3["lidar2img"], f3["can_bus"], f3["command"], f3["scene_token"], record=True)
    for k in ("bev", "trajectories", "future_bev", "scene_tokens_decoded"):
        assert torch.equal(fresh[k], run3[2][k]), k
    f2 = small_frames[1]
    fresh2 = SSRRunner(small_model).step(f2["img"], f2["lidar2img"], f2["can_bus"], f2["command"], f2["scene_token"])
    assert torch.isfinite(fresh2["bev"]).all() and torch.isfinite(run3[1]["bev"]).all()
    assert not torch.allclose(fresh2["bev"], run3[1]["bev"]), "history must change frame 2"


def test_shift_formula_by_hand():
    cb = np.zeros(18)
    cb[0], cb[1] = 0.0, 3.0          # moving along global +y
    cb[16] = math.pi / 2             # heading +y: theta = 90 - 90 = 0
    s = compute_shift(cb, 100, 100)
    assert s.dtype == np.float32
    assert abs(s[0]) < 1e-9 and abs(s[1] - np.float32(3.0 / 0.6 / 100)) < 1e-8
    cb[16] = math.pi                 # heading 180: theta = 90 -> all lateral
    s = compute_shift(cb, 100, 100)
    assert abs(s[0] - np.float32(3.0 / 0.3 / 100)) < 1e-7 and abs(s[1]) < 1e-7
    assert np.array_equal(compute_shift(np.zeros(18), 100, 100), np.zeros(2, np.float32))


def test_point_sampling_normalisation_and_mask():
    # camera looking along lidar +y with a pinhole f = 100, centre (320, 192); no S scaling
    L = np.zeros((1, 4, 4))
    L[0, 0] = [100.0, 320.0, 0.0, 0.0]     # u*d = 100 x + 320 y
    L[0, 1] = [0.0, 192.0, -100.0, 0.0]    # v*d = -100 z + 192 y
    L[0, 2] = [0.0, 1.0, 0.0, 0.0]         # d = y
    L[0, 3] = [0.0, 0.0, 0.0, 1.0]
    ref, mask = point_sampling(L, 384, 640, 100, 100)
    assert ref.dtype == torch.float32 and ref.shape == (1, 10000, 4, 2)
    # query (i, j): X = 0.3 j - 14.85, Y = 0.6 i - 29.7; anchor 3: Z = 1.5
    i, j = 80, 50
    X, Y, Z = 0.3 * j - 14.85, 0.6 * i - 29.7, 1.5
    u, v = (100 * X + 320 * Y) / Y, (-100 * Z + 192 * Y) / Y
    assert abs(ref[0, i * 100 + j, 3, 0].item() - u / 640) < 1e-5
    assert abs(ref[0, i * 100 + j, 3, 1].item() - v / 384) < 1e-5        # padded height 384
    # behind the camera (Y < 0): masked, coordinates divided by eps (huge) but kept
    q = 10 * 100 + 50
    assert not mask[0, q].any() and ref[0, q].abs().max() > 1e5
    assert mask[0, i * 100 + j].all()


def test_sca_matches_naive_per_query_loop(small_model, run3):
    """SCA vs an independent per-(camera, query) loop: any-anchor hit, all 4 anchors used with
    p mod 4, count clamp, divide before output_proj, residual."""
    sca = small_model.pts_bbox_head.transformer.encoder.layers[0].attentions[1]
    o = run3[0]
    y = o["layer0_y"]
    feats = o["camera_tokens"]
    ref_cam, mask = o["reference_points_cam"], o["bev_mask"]
    hf, wf = o["img_feats"].shape[2:]
    da = sca.deformable_attention
    N = y.shape[0]
    slots = torch.zeros_like(y)
    count = torch.zeros(N, dtype=y.dtype)
    for c in range(6):
        v = da.value_proj(feats[c]).view(hf * wf, 8, 32)
        for q in range(N):
            if not bool(mask[c, q].any()):
                continue
            count[q] += 1
            off = da.sampling_offsets(y[q]).view(8, 8, 2)
            aw = torch.softmax(da.attention_weights(y[q]).view(8, 8), -1)
            loc = torch.empty(8, 8, 2, dtype=y.dtype)
            for p in range(8):
                d = p % 4
                loc[:, p, 0] = ref_cam[c, q, d, 0].double() + off[:, p, 0] / wf
                loc[:, p, 1] = ref_cam[c, q, d, 1].double() + off[:, p, 1] / hf
            slots[q] += deform_sample_grid_sample(v, hf, wf, loc[None], aw[None])[0]
    slots = slots / count.clamp(min=1)[:, None]
    want = sca.output_proj(slots) + y
    with torch.no_grad():
        assert torch.allclose(o["layer0_b"], want, atol=1e-10)


def test_exact_gelu_and_groupnorm():
    x = torch.linspace(-6, 6, 1001, dtype=torch.float64)
    assert torch.allclose(gelu_exact(x), F.gelu(x), atol=1e-15)
    assert not torch.allclose(gelu_exact(x), F.gelu(x, approximate="tanh"), atol=1e-5)
    gn = torch.nn.GroupNorm(1, 8, eps=1e-6).double()
    with torch.no_grad():
        gn.weight.uniform_(0.5, 1.5)
        gn.bias.uniform_(-0.5, 0.5)
        X = torch.randn(8, 50, dtype=torch.float64) * 3 + 1
        assert torch.allclose(group_norm1(X, gn), gn(X[None])[0], atol=1e-12)


def test_mha_matches_torch_with_pos_on_q_and_k_only():
    g = torch.Generator().manual_seed(2)
    m = MultiheadAttention(256, 8).double()
    with torch.no_grad():
        for p in m.parameters():
            p.copy_(torch.randn(p.shape, generator=g, dtype=torch.float64) * 0.05)
        q, k = torch.randn(18, 256, dtype=torch.float64), torch.randn(16, 256, dtype=torch.float64)
        qp, kp = torch.randn(18, 256, dtype=torch.float64), torch.randn(16, 256, dtype=torch.float64)
        got = m(q, k, k, query_pos=qp, key_pos=kp)
        ref, _ = m.attn(q + qp, k + kp, k, need_weights=False)
    assert torch.allclose(got, q + ref, atol=1e-12)
