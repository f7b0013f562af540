"""The f16 engine against `ssr-gpu infer --precision f16 --tensors`, bit for bit (frame 1 of shared
run `seed7-f16`, tests/shared_runs.json, which tests/end_to_end.rs checks against the goldens)."""
import os

import pytest

import ssr_gpu
from conftest import bundle_digests, output_digests, shared_infer


@pytest.fixture(scope="module")
def engine():
    try:
        return ssr_gpu.Engine.synthetic(seed=7, precision="f16")
    except ssr_gpu.DeviceError as e:
        pytest.fail(f"no f16 engine on this adapter: {e}")


def test_f16_bit_identical_to_infer_tensors(engine, tmp_path):
    frames = {n: ssr_gpu.synthetic_frame(n, seed=7) for n in ("frame1", "frame2")}
    for n in frames:
        ssr_gpu.write_synthetic_frame(tmp_path / f"{n}.safetensors", n, seed=7)
    ssr_gpu.write_synthetic_weights(tmp_path / "w.safetensors", seed=7)
    out_dir = shared_infer("seed7-f16", tmp_path / "w.safetensors", tmp_path)
    want = bundle_digests(os.path.join(out_dir, "frame1.out.safetensors"))
    out = engine.session(outputs=["bev", "scene_tokens", "token_attention"]).run(**frames["frame1"])
    assert engine.info()["precision"] == "f16"
    assert output_digests(out) == want
