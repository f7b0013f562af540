#!/usr/bin/env python3
"""Write a deterministic synthetic test case (tests/README.md, "Generator contract").

    python tools/make_case.py --seed 7 --out /tmp/case7 [--frames 2] [--recipe-only]

DIR/recipe.json, DIR/weights.safetensors (all 583 keys, full size), DIR/frame{1..N}.safetensors
(io.md §2 bundles). --recipe-only writes just recipe.json (with checksums).
"""
import argparse
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from reference import case  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seed", type=int, required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--frames", type=int, default=2, choices=[1, 2, 3])
    ap.add_argument("--recipe-only", action="store_true")
    a = ap.parse_args(argv)
    if a.seed < 0 or a.seed >= 1 << 64:
        ap.error("seed must be a u64")
    os.makedirs(a.out, exist_ok=True)
    t = time.time()
    recipe = case.build_recipe(a.seed, a.frames, with_checks=True)
    case.write_recipe(recipe, os.path.join(a.out, "recipe.json"))
    if not a.recipe_only:
        case.write_weights(recipe, os.path.join(a.out, "weights.safetensors"))
        for f in recipe["frames"]:
            case.write_frame(recipe, f, os.path.join(a.out, f"{f['name']}.safetensors"))
    print(f"wrote {a.out} ({len(recipe['weights'])} keys, {len(recipe['frames'])} frames) in {time.time() - t:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
