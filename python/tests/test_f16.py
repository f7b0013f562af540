"""The f16 engine against `ssr-gpu infer --precision f16 --tensors`, bit for bit (one frame)."""
import pytest

import ssr_gpu
from conftest import bundle_digests, cli, output_digests, write_bundle

# 2 full f16 frames and two f16 engine builds: in `bash scripts/test.sh --full` (issue 27).
pytestmark = pytest.mark.full


@pytest.fixture(scope="module")
def engine():
    try:
        return ssr_gpu.Engine.synthetic(seed=7, precision="f16")
    except ssr_gpu.DeviceError as e:
        pytest.fail(f"no f16 engine on this adapter: {e}")


def test_f16_bit_identical_to_infer_tensors(engine, tmp_path):
    frame = ssr_gpu.synthetic_frame("frame1")
    ssr_gpu.write_synthetic_weights(tmp_path / "w.safetensors")
    write_bundle(tmp_path / "frame1.safetensors", frame)
    cli("infer", "--precision", "f16", "--weights", tmp_path / "w.safetensors", "--tensors",
        tmp_path / "frame1.safetensors", "--out", tmp_path / "out")
    want = bundle_digests(tmp_path / "out" / "frame1.out.safetensors")
    out = engine.session(outputs=["bev", "scene_tokens", "token_attention"]).run(**frame)
    assert engine.info()["precision"] == "f16"
    assert output_digests(out) == want
