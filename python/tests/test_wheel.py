"""The wheel `maturin build` made (scripts/setup.sh --python: target/wheels) installs into a
fresh venv, imports there, and README's Python lines give `ssr-gpu infer`'s trajectories bit for
bit (frame 1 of shared run `seed7-f32`, tests/shared_runs.json: one full frame here). numpy
comes from the test's own environment (a .pth file), so that this runs offline; the wheel itself
is installed with pip, dependencies unchecked."""
import glob
import os
import subprocess
import sys

import pytest

import numpy as np

import ssr_gpu
from conftest import REPO, load_bundle, shared_infer

# README's lines ("From Python"), on the synthetic seed-7 frame 1 instead of a scene directory.
README_LINES = """
import ssr_gpu, sys
eng = ssr_gpu.Engine.synthetic(seed=7)
s = eng.session(outputs=["bev", "token_attention"])
frame = ssr_gpu.synthetic_frame("frame1", seed=7)
out = s.run(**frame)
print(out.command, out.trajectory[-1], out.timing)
print("TRAJ", out.trajectory.tobytes().hex(), out.trajectories.tobytes().hex())
"""


def test_wheel_installs_and_imports_in_a_fresh_venv_and_matches_infer(tmp_path):
    wheels = sorted(glob.glob(os.path.join(REPO, "target", "wheels", "ssr_gpu-*-abi3-*.whl")), key=os.path.getmtime)
    if not wheels:
        pytest.fail("no ssr_gpu abi3 wheel in target/wheels: run `bash scripts/setup.sh --python`")
    wheel = wheels[-1]
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=300)
    py = str(venv / "bin" / "python")
    r = subprocess.run([py, "-m", "pip", "install", "-q", "--no-index", "--no-deps", wheel],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    import numpy
    site = subprocess.run([py, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                          capture_output=True, text=True, check=True).stdout.strip()
    with open(os.path.join(site, "numpy-from-tests.pth"), "w") as fh:
        fh.write(os.path.dirname(os.path.dirname(numpy.__file__)) + "\n")
    code = ("import ssr_gpu, os; assert ssr_gpu.__file__.startswith(os.environ['VENV']), ssr_gpu.__file__; "
            "print(ssr_gpu.__version__, ssr_gpu.command_from_route([[0, 0], [100, 0]], [0] * 13 + [10] + [0] * 4)); "
            "import ssr_gpu._native as n; print(n.__file__)")
    r = subprocess.run([py, "-c", code], capture_output=True, text=True, timeout=300,
                       env={**os.environ, "VENV": str(venv)}, cwd=str(tmp_path))
    assert r.returncode == 0, r.stderr
    assert "straight" in r.stdout and ".abi3.so" in r.stdout, r.stdout
    print(f"\n{os.path.basename(wheel)}: {os.path.getsize(wheel) / 2**20:.1f} MiB")

    r = subprocess.run([py, "-c", README_LINES], capture_output=True, text=True, timeout=1800, cwd=str(tmp_path))
    assert r.returncode == 0, r.stderr
    line = [x for x in r.stdout.splitlines() if x.startswith("TRAJ ")]
    assert len(line) == 1, r.stdout
    traj, trajs = (np.frombuffer(bytes.fromhex(h), np.float32) for h in line[0].split()[1:])
    frames = tmp_path / "frames"
    frames.mkdir()
    for n in ("frame1", "frame2"):
        ssr_gpu.write_synthetic_frame(frames / f"{n}.safetensors", n, seed=7)
    ssr_gpu.write_synthetic_weights(frames / "w.safetensors", seed=7)
    want = load_bundle(os.path.join(shared_infer("seed7-f32", frames / "w.safetensors", frames), "frame1.out.safetensors"))
    assert traj.tobytes() == want["trajectory"].tobytes(), (traj, want["trajectory"])
    assert trajs.tobytes() == want["trajectories"].tobytes()
