import os
import sys

import numpy as np
import pytest
import torch

TOOLS = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
REPO = os.path.dirname(TOOLS)
sys.path.insert(0, TOOLS)

torch.set_num_threads(min(2, os.cpu_count() or 1))


# The specification, part of the repository (docs/spec/bev-encoder.md, ssr-head.md, io.md).
SPEC_DIR = os.path.join(REPO, "docs", "spec")


def require_spec():
    """The spec directory, for the tests that check the code against it. These checks never
    skip: a missing spec file is a failure."""
    missing = [f for f in ("bev-encoder.md", "ssr-head.md", "io.md")
               if not os.path.isfile(os.path.join(SPEC_DIR, f))]
    if missing:
        pytest.fail(f"specification files missing from {SPEC_DIR}: {', '.join(missing)} "
                    "(they are part of the repository: restore docs/spec/)")
    return SPEC_DIR


SMALL_BEV = (10, 10)
SMALL_IMG = (64, 96)   # padded H, W of the small test images -> 2 x 3 feature map


def small_lidar2img():
    """The synthetic rig rescaled to the small image (640x384 -> 96x64 pixels)."""
    from reference.generator import build_lidar2img
    S = np.diag([SMALL_IMG[1] / 640.0, SMALL_IMG[0] / 384.0, 1.0, 1.0])
    return np.einsum("ij,cjk->cik", S, build_lidar2img())


@pytest.fixture(scope="session")
def small_model():
    """SSR with a 10 x 10 BEV and generator weights (same rules as the full-size case), float64."""
    from reference import case, generator as G
    from reference.model import SSR
    shapes = case.model_key_shapes(*SMALL_BEV)
    entries = G.weight_recipe(shapes)
    sd = {e["name"]: torch.from_numpy(G.generate_weight(e["name"], e, 11)) for e in entries}
    m = SSR(*SMALL_BEV)
    m.load_state_dict(sd, strict=True)
    return m.double().eval()


@pytest.fixture(scope="session")
def small_frames():
    """Three small frames: scene a, scene a (moved), scene b."""
    from reference.generator import frame_recipes, rng_uniform
    frs = frame_recipes(3)
    out = []
    for i, f in enumerate(frs):
        u = rng_uniform(5, f"small{i}", 6 * 3 * SMALL_IMG[0] * SMALL_IMG[1])
        img = (-2.0 + 4.5 * u).reshape(6, 3, *SMALL_IMG).astype(np.float32)
        out.append(dict(img=img, lidar2img=small_lidar2img(), can_bus=np.array(f["can_bus"]),
                        command=np.array(f["command"], dtype=np.float32), scene_token=f["scene_token"]))
    return out
