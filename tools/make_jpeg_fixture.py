#!/usr/bin/env python3
"""Write the JPEG decoding fixture: JPEGs encoded by OpenCV, and what `cv2.imread` returns for them.

    .venv/bin/python tools/make_jpeg_fixture.py [--out tests/fixtures/jpeg]

The original SSR reads its camera images with `mmcv.imread(path, 'unchanged')`, which is
`cv2.imread(path, cv2.IMREAD_UNCHANGED)`: OpenCV's libjpeg-turbo decode. ssr-gpu must get the same
pixels bit for bit (tests/jpeg_decode.rs). This script makes the reference with the real OpenCV:

* photo-like content (smooth shading, edges, texture and saturated colour, so that the IDCT
  rounding and the chroma upsampling both matter), deterministic from a seed;
* encoded by `cv2.imwrite` with 4:2:0, 4:2:2, 4:4:4, 4:4:0 and 4:1:1 sampling, baseline and
  progressive, restart intervals, optimised Huffman tables, grey, and sizes 1600×900 (nuScenes),
  1001×577, 333×217, 17×9, 2×2 and 1×1;
* decoded back with `cv2.imread(path, cv2.IMREAD_UNCHANGED)` (for grey files also
  `cv2.IMREAD_COLOR`, the three-channel grey ssr-gpu produces).

`expected.json` records, per image, the shape, an FNV-1a-64 checksum of the decoded BGR bytes in
row-major order, and three exact rows (first, middle, last; base64 of the BGR bytes), plus the
OpenCV, libjpeg-turbo and numpy versions. Two files are not OpenCV's: a CMYK (Adobe) JPEG written
by Pillow and a truncated JPEG, which ssr-gpu must refuse with an error naming the file.
"""
from __future__ import annotations

import argparse
import base64
import json
import os
import re
import sys

import numpy as np

FNV_OFFSET = 0xcbf29ce484222325
FNV_PRIME = 0x100000001b3


def fnv1a64(data: bytes) -> int:
    """FNV-1a 64 (offset 0xcbf29ce484222325, prime 0x100000001b3), as tests/jpeg_decode.rs computes it."""
    h = FNV_OFFSET
    mask = (1 << 64) - 1
    for b in data:
        h = ((h ^ b) * FNV_PRIME) & mask
    return h


def photo_like(w: int, h: int, seed: int) -> np.ndarray:
    """A BGR uint8 image with what photos have: gradients, hard edges, fine texture, colour."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:h, 0:w].astype(np.float64)
    u, v = x / max(w - 1, 1), y / max(h - 1, 1)
    img = np.empty((h, w, 3), np.float64)
    img[..., 0] = 200 * u + 30 * np.sin(13 * v + 2 * u)             # blue ramp
    img[..., 1] = 120 + 90 * np.cos(7 * u * v + 3 * v)              # green waves
    img[..., 2] = 255 * (v ** 1.5)                                   # red ramp down
    # hard-edged shapes (sky/road/car-like blocks) in saturated colours
    for _ in range(12):
        cx, cy = rng.uniform(0, w), rng.uniform(0, h)
        rx, ry = rng.uniform(0.03, 0.25) * w + 1, rng.uniform(0.03, 0.25) * h + 1
        inside = (np.abs(x - cx) < rx) & (np.abs(y - cy) < ry)
        img[inside] = rng.uniform(0, 255, 3)
    # circles with anti-aliasing-free edges: chroma edges are where upsampling rules show
    for _ in range(6):
        cx, cy, r = rng.uniform(0, w), rng.uniform(0, h), rng.uniform(0.02, 0.2) * min(w, h) + 1
        img[(x - cx) ** 2 + (y - cy) ** 2 < r * r] = rng.uniform(0, 255, 3)
    img += rng.normal(0, 4, img.shape)                               # sensor noise / texture
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def cases():
    import cv2
    q = cv2.IMWRITE_JPEG_QUALITY
    s = cv2.IMWRITE_JPEG_SAMPLING_FACTOR
    prog = cv2.IMWRITE_JPEG_PROGRESSIVE
    rst = cv2.IMWRITE_JPEG_RST_INTERVAL
    opt = cv2.IMWRITE_JPEG_OPTIMIZE
    s420, s422, s444 = (cv2.IMWRITE_JPEG_SAMPLING_FACTOR_420, cv2.IMWRITE_JPEG_SAMPLING_FACTOR_422,
                        cv2.IMWRITE_JPEG_SAMPLING_FACTOR_444)
    s440, s411 = cv2.IMWRITE_JPEG_SAMPLING_FACTOR_440, cv2.IMWRITE_JPEG_SAMPLING_FACTOR_411
    # name, (w, h), grey, imwrite params
    return [
        ("nuscenes_1600x900_q90_420", (1600, 900), False, [q, 90, s, s420]),
        ("nuscenes_1600x900_q85_420_progressive", (1600, 900), False, [q, 85, s, s420, prog, 1]),
        ("odd_1001x577_q95_420", (1001, 577), False, [q, 95, s, s420]),
        ("odd_1001x577_q90_422", (1001, 577), False, [q, 90, s, s422]),
        ("odd_1001x577_q90_444", (1001, 577), False, [q, 90, s, s444]),
        ("odd_333x217_q90_440", (333, 217), False, [q, 90, s, s440]),
        ("odd_333x217_q90_411", (333, 217), False, [q, 90, s, s411]),
        ("odd_333x217_q80_420_progressive_optimized", (333, 217), False, [q, 80, s, s420, prog, 1, opt, 1]),
        ("odd_333x217_q90_422_restart7", (333, 217), False, [q, 90, s, s422, rst, 7]),
        ("odd_333x217_q90_420_restart1_progressive", (333, 217), False, [q, 90, s, s420, rst, 1, prog, 1]),
        ("grey_333x217_q90", (333, 217), True, [q, 90]),
        ("grey_17x9_q75_progressive", (17, 9), True, [q, 75, prog, 1]),
        ("tiny_17x9_q100_420", (17, 9), False, [q, 100, s, s420]),
        ("tiny_2x2_q90_420", (2, 2), False, [q, 90, s, s420]),
        ("tiny_1x1_q90_420", (1, 1), False, [q, 90, s, s420]),
        ("tiny_1x1_q90_444", (1, 1), False, [q, 90, s, s444]),
    ]


def record(arr: np.ndarray) -> dict:
    arr = np.ascontiguousarray(arr)
    h = arr.shape[0]
    rows = sorted({0, h // 2, h - 1})
    return {
        "shape": list(arr.shape),
        "fnv1a64": f"{fnv1a64(arr.tobytes()):016x}",
        "rows": {str(r): base64.b64encode(arr[r].tobytes()).decode() for r in rows},
    }


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "..", "tests", "fixtures", "jpeg"))
    a = ap.parse_args(argv)
    import cv2
    from PIL import Image

    os.makedirs(a.out, exist_ok=True)
    build = cv2.getBuildInformation()
    m = re.search(r"JPEG:\s*(.*)", build)
    meta = {
        "opencv": cv2.__version__,
        "opencv_jpeg": m.group(1).strip() if m else "unknown",
        "numpy": np.__version__,
        "python": sys.version.split()[0],
        "decode": "cv2.imread(path, cv2.IMREAD_UNCHANGED) (BGR); grey files also cv2.IMREAD_COLOR",
        "checksum": "FNV-1a 64 of the decoded bytes, row-major HWC (BGR for colour)",
    }
    images = []
    for i, (name, (w, h), grey, params) in enumerate(cases()):
        bgr = photo_like(w, h, seed=1000 + i)
        src = cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY) if grey else bgr
        path = os.path.join(a.out, name + ".jpg")
        if not cv2.imwrite(path, src, params):
            raise SystemExit(f"cv2.imwrite failed for {name}")
        entry = {"file": name + ".jpg", "encoder": "cv2.imwrite", "params": params,
                 "unchanged": record(cv2.imread(path, cv2.IMREAD_UNCHANGED))}
        if grey:
            entry["color"] = record(cv2.imread(path, cv2.IMREAD_COLOR))
        images.append(entry)
        print(f"{name}: {os.path.getsize(path)} bytes", file=sys.stderr)
    # Refused by ssr-gpu: a four-channel Adobe JPEG (Pillow writes CMYK with an Adobe marker) and a
    # truncated file.
    refused = []
    cmyk = Image.fromarray(photo_like(64, 48, seed=77)[..., ::-1].copy()).convert("CMYK")
    cmyk.save(os.path.join(a.out, "refused_cmyk_adobe.jpg"), quality=90)
    refused.append({"file": "refused_cmyk_adobe.jpg", "encoder": "Pillow (CMYK)", "error": "CMYK"})
    with open(os.path.join(a.out, "odd_333x217_q90_411.jpg"), "rb") as f:
        data = f.read()
    with open(os.path.join(a.out, "refused_truncated.jpg"), "wb") as f:
        f.write(data[: len(data) // 2])
    refused.append({"file": "refused_truncated.jpg", "encoder": "first half of odd_333x217_q90_411.jpg",
                    "error": "corrupt or truncated"})
    with open(os.path.join(a.out, "expected.json"), "w") as f:
        json.dump({"meta": meta, "images": images, "refused": refused}, f, indent=1)
        f.write("\n")
    total = sum(os.path.getsize(os.path.join(a.out, n)) for n in os.listdir(a.out))
    print(f"wrote {len(images)} + {len(refused)} files, {total} bytes in all, to {a.out}", file=sys.stderr)


if __name__ == "__main__":
    main()
