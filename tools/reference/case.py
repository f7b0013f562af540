"""Synthetic test case: recipe (JSON) -> weights.safetensors + frame bundles (io.md §1, §2)."""
from __future__ import annotations

import json
import os

import numpy as np
import torch

from . import generator as G

RECIPE_VERSION = 1


def model_key_shapes(bev_h=100, bev_w=100):
    from .model import SSR
    m = SSR(bev_h, bev_w)
    return [(k, list(v.shape)) for k, v in m.state_dict().items()]


def build_recipe(seed: int, n_frames: int = 2, with_checks: bool = True) -> dict:
    weights = G.weight_recipe(model_key_shapes())
    frames = G.frame_recipes(n_frames)
    if with_checks:
        G.add_weight_checks(weights, seed)
        G.add_frame_checks(frames, seed)
    return {
        "version": RECIPE_VERSION,
        "generator": "ssr-synth-v1 (tests/README.md, Generator contract)",
        "seed": int(seed),
        "weights": weights,
        "frames": frames,
    }


def write_recipe(recipe: dict, path: str):
    with open(path, "w") as f:
        json.dump(recipe, f, indent=1)
        f.write("\n")


def load_recipe(path: str) -> dict:
    with open(path) as f:
        return json.load(f)


def generate_state_dict(recipe: dict) -> dict:
    """All keys as numpy arrays (float32, int64 for num_batches_tracked)."""
    seed = recipe["seed"]
    return {e["name"]: G.generate_weight(e["name"], e, seed) for e in recipe["weights"]}


def write_weights(recipe: dict, path: str):
    from safetensors.numpy import save_file
    sd = generate_state_dict(recipe)
    # one metadata key only: safetensors keeps metadata in a hash map, so with several keys the
    # byte layout would vary from run to run
    save_file(sd, path, metadata={"synthetic": f"{recipe['generator']}; seed {recipe['seed']}"})


def frame_arrays(recipe: dict, frame: dict) -> dict:
    return {
        "img": G.generate_frame_image(frame["img"], recipe["seed"]),
        "lidar2img": np.asarray(frame["lidar2img"], dtype=np.float64),
        "can_bus": np.asarray(frame["can_bus"], dtype=np.float64),
        "command": np.asarray(frame["command"], dtype=np.float32),
    }


def write_frame(recipe: dict, frame: dict, path: str):
    from safetensors.numpy import save_file
    # io.md §2: metadata scene_token (the only metadata key: keeps the file byte-deterministic)
    save_file(frame_arrays(recipe, frame), path, metadata={"scene_token": frame["scene_token"]})


def state_dict_torch(recipe: dict) -> dict:
    return {k: torch.from_numpy(v) for k, v in generate_state_dict(recipe).items()}
