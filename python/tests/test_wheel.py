"""The wheel `maturin build` made (scripts/setup.sh --python: target/wheels) installs into a
fresh venv and imports there. numpy comes from the test's own environment (a .pth file), so
that this runs offline; the wheel itself is installed with pip, dependencies unchecked."""
import glob
import os
import subprocess
import sys

import pytest

from conftest import REPO


def test_wheel_installs_and_imports_in_a_fresh_venv(tmp_path):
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
