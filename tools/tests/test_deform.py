"""bev-encoder.md §9 sampling kernel on hand-computed cases."""
import torch

from reference.deform import deform_sample, deform_sample_grid_sample


def _value():
    # H = 2 rows, W = 3 columns, 1 head, 1 channel; V[y, x] = 10*y + x + 1
    v = torch.tensor([[1.0, 2.0, 3.0], [11.0, 12.0, 13.0]], dtype=torch.float64)
    return v.reshape(6, 1, 1)


def _sample(lx, ly):
    loc = torch.tensor([[[[lx, ly]]]], dtype=torch.float64)
    attn = torch.ones(1, 1, 1, dtype=torch.float64)
    return deform_sample(_value(), 2, 3, loc, attn).item()


def test_pixel_centres_are_exact():
    # pixel (x, y) centre is at ((x + 0.5)/W, (y + 0.5)/H)
    assert _sample(0.5 / 3, 0.25) == 1.0
    assert _sample(2.5 / 3, 0.75) == 13.0
    assert abs(_sample(1.5 / 3, 0.75) - 12.0) < 1e-12


def test_bilinear_between_centres():
    # halfway between (0,0) and (1,1) centres: mean of 1, 2, 11, 12
    assert abs(_sample(1.0 / 3, 0.5) - 6.5) < 1e-12
    # px = 0.25, py = 0: 0.75*1 + 0.25*2
    assert abs(_sample(0.75 / 3, 0.25) - 1.25) < 1e-12


def test_borders_use_zero_padding():
    # lx = 0 -> px = -0.5: half of V[0,0] and half zero
    assert abs(_sample(0.0, 0.25) - 0.5) < 1e-12
    # ly = 1 -> py = 1.5 (H = 2): half of row 1
    assert abs(_sample(2.5 / 3, 1.0) - 6.5) < 1e-12
    # top-left corner (0, 0): px = py = -0.5 -> quarter of V[0,0]
    assert abs(_sample(0.0, 0.0) - 0.25) < 1e-12
    # right edge lx = 1 -> px = 2.5: half of V[0,2]
    assert abs(_sample(1.0, 0.25) - 1.5) < 1e-12


def test_outside_is_zero_including_huge_coordinates():
    assert _sample(-1.0 / 3 + 0.5 / 3 - 1e-9, 0.25) == 0.0    # px just below -1
    assert abs(_sample(-0.5 / 3, 0.25)) < 1e-12                  # px = -1 (up to rounding): nothing
    assert abs(_sample(3.5 / 3, 0.25)) < 1e-12                   # px = 3 = W: nothing
    assert _sample(0.5, 1.5) == 0.0                              # py = 2.5 > H
    assert _sample(1e7, 0.5) == 0.0
    assert _sample(-1e7, -3e6) == 0.0


def test_attention_weights_and_heads():
    # 2 heads x 2 channels, 2 points; head h reads channels 2h..2h+1
    H, W = 2, 2
    val = torch.arange(H * W * 4, dtype=torch.float64).reshape(H * W, 2, 2)
    loc = torch.tensor([[[[0.25, 0.25], [0.75, 0.75]], [[0.75, 0.25], [-5.0, 0.5]]]], dtype=torch.float64)
    attn = torch.tensor([[[0.3, 0.7], [0.6, 0.4]]], dtype=torch.float64)
    out = deform_sample(val, H, W, loc, attn)
    # head 0: 0.3*V[0,0] + 0.7*V[1,1]; head 1: 0.6*V[0,1] + 0 (outside)
    want = torch.cat([0.3 * val[0, 0] + 0.7 * val[3, 0], 0.6 * val[1, 1]])
    assert torch.allclose(out[0], want, atol=1e-12)


def test_matches_grid_sample_formulation():
    g = torch.Generator().manual_seed(0)
    H, W, M, D, Q, P = 12, 20, 8, 32, 50, 8
    val = torch.randn(H * W, M, D, generator=g, dtype=torch.float64)
    loc = torch.rand(Q, M, P, 2, generator=g, dtype=torch.float64) * 1.4 - 0.2
    attn = torch.softmax(torch.randn(Q, M, P, generator=g, dtype=torch.float64), -1)
    a = deform_sample(val, H, W, loc, attn)
    b = deform_sample_grid_sample(val, H, W, loc, attn)
    assert torch.allclose(a, b, atol=1e-12)
