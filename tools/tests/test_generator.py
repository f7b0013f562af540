"""Generator contract (tests/README.md): RNG constants, weight and image formulas."""
import math

import numpy as np

from reference import generator as G


def test_rng_reference_values():
    # the same numbers are asserted by the Rust twin (src/synthetic.rs unit tests)
    assert G.mix_int(0) == 0
    assert G.mix_int(1) == 0x5692161D100B05E5
    assert G.mix_int(G.GOLDEN) == 0xE220A8397B1DCDAF
    assert G.fnv1a64("") == 0xCBF29CE484222325
    assert G.fnv1a64("a") == 0xAF63DC4C8601EC8C
    assert G.fnv1a64("img_backbone.conv1.weight") == 0x6C47ED100674100B
    assert G.key_base(7, "img_backbone.conv1.weight") == 0x4DB868C17A04FB48
    assert G.rng_bits(7, "img_backbone.conv1.weight", 3).tolist() == [
        7082521380471133783, 9798912900973944299, 5701865768674415990]


def test_vectorised_mix_equals_scalar():
    z = G.rng_bits(3, "x", 1000)
    base = G.key_base(3, "x")
    for i in (0, 1, 17, 999):
        assert int(z[i]) == G.mix_int(base + (i + 1) * G.GOLDEN)


def test_uniform_is_exact_24_bit():
    u = G.rng_uniform(1, "k", 100000)
    assert u.min() >= 0.0 and u.max() < 1.0
    assert np.all(u * 2 ** 24 == np.floor(u * 2 ** 24))
    assert 0.49 < u.mean() < 0.51


def test_weight_formula_base_and_constant():
    e = {"shape": [2, 2], "dtype": "F32", "lo": -0.5, "hi": 1.5, "base": [10.0, 20.0, 30.0, 40.0]}
    v = G.generate_weight("w", e, 9)
    u = G.rng_uniform(9, "w", 4)
    want = np.array([np.float32(b + (-0.5 + 2.0 * ui)) for b, ui in zip(e["base"], u)]).reshape(2, 2)
    assert v.dtype == np.float32 and np.array_equal(v, want)
    c = G.generate_weight("c", {"shape": [3], "dtype": "F32", "lo": 0.25, "hi": 0.25}, 9)
    assert np.all(c == 0.25)
    i = G.generate_weight("n", {"shape": [], "dtype": "I64", "lo": 0, "hi": 0}, 9)
    assert i.dtype == np.int64 and i.shape == ()


def test_image_formula_by_hand():
    img = {"key": "t.img", "grid": [6, 3, 4, 5], "lo": -2.0, "hi": 2.5}
    out = G.generate_frame_image(img, 3)
    assert out.shape == (6, 3, 384, 640) and out.dtype == np.float32
    assert np.all(out[:, :, 360:, :] == 0)
    g = (-2.0 + 4.5 * G.rng_uniform(3, "t.img", 6 * 3 * 4 * 5)).reshape(6, 3, 4, 5)
    for (c, ch, y, x) in [(0, 0, 0, 0), (5, 2, 359, 639), (2, 1, 100, 321), (3, 0, 240, 480)]:
        sy = (y * 3) / 359.0
        y0 = min(math.floor(sy), 2)
        fy = sy - y0
        sx = (x * 4) / 639.0
        x0 = min(math.floor(sx), 3)
        fx = sx - x0
        G_ = g[c, ch]
        v = (1 - fy) * ((1 - fx) * G_[y0, x0] + fx * G_[y0, x0 + 1]) + fy * ((1 - fx) * G_[y0 + 1, x0] + fx * G_[y0 + 1, x0 + 1])
        assert out[c, ch, y, x] == np.float32(v)
    # corners hit the grid exactly
    assert out[1, 1, 0, 0] == np.float32(g[1, 1, 0, 0])
    assert out[1, 1, 359, 639] == np.float32(g[1, 1, 3, 4])


def test_recipe_rules_are_non_degenerate():
    from reference import case
    entries = G.weight_recipe(case.model_key_shapes())
    assert len(entries) == 583
    for e in entries:
        if e["dtype"] == "I64":
            continue
        if e["lo"] == e["hi"]:
            assert e["name"].endswith("code_weights"), e["name"]
        assert abs(e["lo"]) < 5 and abs(e["hi"]) < 5
    tsa = next(e for e in entries if e["name"].endswith("layers.0.attentions.0.sampling_offsets.bias"))
    assert len(tsa["base"]) == 128
    # head 0 points along +x: (1, 0), (2, 0), ... ; head 2 along +y
    assert tsa["base"][0:4] == [1.0, 0.0, 2.0, 0.0]
    assert abs(tsa["base"][2 * 16 + 1] - 1.0) < 1e-12
