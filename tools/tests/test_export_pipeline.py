"""`ssr-gpu export` against the original test pipeline, implemented here with OpenCV and numpy.

The original builds the model input of a nuScenes frame with (bev-encoder.md §1.1, ssr-head.md §5.3):

    cv2.imread(path, IMREAD_UNCHANGED)                         mmcv.imread 'unchanged' (BGR uint8)
    astype(float32); cv2.cvtColor BGR->RGB; cv2.subtract(mean);  mmcv imnormalize, in place on float32
      cv2.multiply(1/std)                                        (mean, 1/std as float64)
    cv2.resize(.., (int(W*0.4), int(H*0.4)), INTER_LINEAR)       RandomScaleImageMultiViewImage
    pad bottom/right with 0 to a multiple of 32                  PadMultiViewImage(size_divisor=32)
    HWC -> CHW, stack the 6 cameras
    lidar2cam = [[inv(R), -inv(R) t], [0 0 0 1]]; lidar2img = diag(s_x, s_y, 1, 1) K4 lidar2cam

Here it is run on nuScenes-like 1600x900 JPEGs written by OpenCV (quality 85-95, 4:2:0, one
progressive, one 4:4:4, as a user's photos would be) with random calibration, and compared with the
bundles `ssr-gpu export` writes: the image decoding, the pre-processing and the calibration maths
together. Bounds (issue 15): 1e-6 relative on img, 1e-9 on lidar2img; with OpenCV's IPP path
switched off the images agree bit for bit.

Needs the release binary (`cargo build --release`; `SSR_GPU_BIN` overrides the path) and OpenCV
(tools/requirements.txt). Export needs no GPU.
"""
import json
import os
import subprocess

import cv2
import numpy as np
import pytest
from safetensors.numpy import load_file

from conftest import REPO

CAMS = ["CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT"]
MEAN = np.array([123.675, 116.28, 103.53], dtype=np.float32)   # as the transform stores them
STD = np.array([58.395, 57.12, 57.375], dtype=np.float32)


def ssr_gpu_bin():
    p = os.environ.get("SSR_GPU_BIN") or os.path.join(REPO, "target", "release", "ssr-gpu")
    if not os.path.isfile(p):
        pytest.fail(f"{p} not found: run `cargo build --release` first (scripts/test.sh does), or set SSR_GPU_BIN")
    return p


def photo(w, h, rng):
    """Smooth shading, hard-edged saturated blocks and noise: what makes JPEG decoders disagree."""
    y, x = np.mgrid[0:h, 0:w].astype(np.float64)
    img = np.stack([180 * x / w + 40 * np.sin(y / 37.0), 100 + 80 * np.cos(x / 53.0 + y / 91.0),
                    255 * (y / h) ** 1.3], axis=-1)
    for _ in range(20):
        cx, cy = rng.uniform(0, w), rng.uniform(0, h)
        rx, ry = rng.uniform(10, 200), rng.uniform(10, 120)
        img[(np.abs(x - cx) < rx) & (np.abs(y - cy) < ry)] = rng.uniform(0, 255, 3)
    img += rng.normal(0, 5, img.shape)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def random_rotation(rng):
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def reference_image(path):
    """The original's steps 1, 3, 5, 6, 7 of bev-encoder.md §1.1, with OpenCV and numpy."""
    img = cv2.imread(path, cv2.IMREAD_UNCHANGED)                 # BGR uint8
    assert img is not None and img.ndim == 3, path
    img = img.copy().astype(np.float32)
    mean = np.float64(MEAN.reshape(1, -1))
    stdinv = 1 / np.float64(STD.reshape(1, -1))
    cv2.cvtColor(img, cv2.COLOR_BGR2RGB, img)
    cv2.subtract(img, mean, img)
    cv2.multiply(img, stdinv, img)
    h, w = img.shape[:2]
    out = cv2.resize(img, (int(w * 0.4), int(h * 0.4)), interpolation=cv2.INTER_LINEAR)
    ph, pw = -(-out.shape[0] // 32) * 32, -(-out.shape[1] // 32) * 32
    padded = np.zeros((ph, pw, 3), np.float32)
    padded[:out.shape[0], :out.shape[1]] = out
    return padded.transpose(2, 0, 1)


def reference_lidar2img(K, R, t, sx, sy):
    """ssr-head.md §5.3 in float64 numpy: lidar2cam from inv(R), then S · K4 · lidar2cam."""
    r_inv = np.linalg.inv(R)
    lidar2cam = np.eye(4)
    lidar2cam[:3, :3] = r_inv
    lidar2cam[:3, 3] = -r_inv @ t
    k4 = np.eye(4)
    k4[:3, :3] = K
    return np.diag([sx, sy, 1.0, 1.0]) @ k4 @ lidar2cam


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    rng = np.random.default_rng(15)
    d = tmp_path_factory.mktemp("jpeg_scene")
    # (quality, sampling, progressive) per camera: what users' images look like
    enc = [(90, cv2.IMWRITE_JPEG_SAMPLING_FACTOR_420, 0), (85, cv2.IMWRITE_JPEG_SAMPLING_FACTOR_420, 0),
           (95, cv2.IMWRITE_JPEG_SAMPLING_FACTOR_420, 1), (92, cv2.IMWRITE_JPEG_SAMPLING_FACTOR_444, 0),
           (88, cv2.IMWRITE_JPEG_SAMPLING_FACTOR_420, 0), (90, cv2.IMWRITE_JPEG_SAMPLING_FACTOR_420, 0)]
    frames, calib = [], []
    for f in range(2):
        cams = []
        for c, name in enumerate(CAMS):
            q, s, prog = enc[c]
            rel = f"samples/{name}/frame{f}.jpg"
            os.makedirs(d / "samples" / name, exist_ok=True)
            ok = cv2.imwrite(str(d / rel), photo(1600, 900, rng),
                             [cv2.IMWRITE_JPEG_QUALITY, q, cv2.IMWRITE_JPEG_SAMPLING_FACTOR, s,
                              cv2.IMWRITE_JPEG_PROGRESSIVE, prog])
            assert ok
            K = np.array([[rng.uniform(1200, 1300), 0, rng.uniform(780, 820)],
                          [0, rng.uniform(1200, 1300), rng.uniform(430, 470)], [0, 0, 1.0]])
            R, t = random_rotation(rng), rng.uniform(-2, 2, 3)
            cams.append({"name": name, "image": rel, "intrinsic": K.tolist(),
                         "sensor2lidar_rotation": R.tolist(), "sensor2lidar_translation": t.tolist()})
            calib.append((K, R, t))
        w = float(np.cos(0.3 + 0.1 * f))
        can_bus = [600.0 + 2 * f, 1600.0, 0.0, w, w, w, w] + [0.1] * 9 + [0.6, 34.4]
        frames.append({"token": f"tok{f}", "scene_token": "scene-x", "timestamp_us": 1_000_000 * f,
                       "command": "straight", "can_bus": can_bus, "cameras": cams})
    with open(d / "scene.json", "w") as fh:
        json.dump({"version": 1, "frames": frames}, fh)
    out = d / "bundles"
    r = subprocess.run([ssr_gpu_bin(), "export", "--quiet", "--scene", str(d), "--out", str(out)],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert "warning" not in r.stderr, r.stderr
    return d, frames, calib, sorted(os.listdir(out)), out


def test_export_matches_the_opencv_numpy_pipeline(scene):
    d, frames, calib, files, out = scene
    assert files == ["0000_tok0.safetensors", "0001_tok1.safetensors"]
    worst_img, worst_l2i = 0.0, 0.0
    for f, name in enumerate(files):
        b = load_file(str(out / name))
        assert b["img"].dtype == np.float32 and b["img"].shape == (6, 3, 384, 640)
        assert b["lidar2img"].dtype == np.float64 and b["lidar2img"].shape == (6, 4, 4)
        assert np.all(np.isfinite(b["img"]))
        for c in range(6):
            ref = reference_image(str(d / frames[f]["cameras"][c]["image"]))
            got = b["img"][c]
            rel = np.linalg.norm((got - ref).astype(np.float64)) / np.linalg.norm(ref.astype(np.float64))
            rel_max = np.max(np.abs(got - ref)) / np.max(np.abs(ref))
            worst_img = max(worst_img, rel, rel_max)
            assert rel < 1e-6 and rel_max < 1e-6, f"frame {f} {CAMS[c]}: img rel {rel:.3e}, max {rel_max:.3e}"
            K, R, t = calib[f * 6 + c]
            want = reference_lidar2img(K, R, t, 0.4, 0.4)
            l2i_rel = np.linalg.norm(b["lidar2img"][c] - want) / np.linalg.norm(want)
            worst_l2i = max(worst_l2i, l2i_rel)
            assert l2i_rel < 1e-9, f"frame {f} {CAMS[c]}: lidar2img rel {l2i_rel:.3e}"
        np.testing.assert_array_equal(b["command"], np.array([0, 0, 1], np.float32))
        np.testing.assert_array_equal(b["can_bus"], np.array(frames[f]["can_bus"], np.float64))
    print(f"export vs OpenCV+numpy: img worst rel {worst_img:.2e}, lidar2img worst rel {worst_l2i:.2e}")


def test_export_is_bit_identical_to_opencv_without_ipp(scene):
    """OpenCV's own resize (its C/SIMD code, `cv2.ipp.setUseIPP(False)`) and ssr-gpu agree to the
    bit. The pip wheels route float INTER_LINEAR through Intel IPP by default, which rounds
    differently (≤ ~2e-7 relative, and IPP picks its code by CPU), hence the 1e-6 bound above."""
    d, frames, _, files, out = scene
    was = cv2.ipp.useIPP()
    cv2.ipp.setUseIPP(False)
    try:
        for f, name in enumerate(files):
            b = load_file(str(out / name))
            for c in range(6):
                ref = reference_image(str(d / frames[f]["cameras"][c]["image"]))
                n_diff = int(np.sum(b["img"][c].view(np.uint32) != ref.view(np.uint32)))
                assert n_diff == 0, f"frame {f} {CAMS[c]}: {n_diff} values differ from OpenCV without IPP"
    finally:
        cv2.ipp.setUseIPP(was)


def test_the_check_sees_a_one_level_decoding_difference(scene):
    """The bound is tight enough to catch what a different JPEG decoder does (±1 grey level on a
    fraction of the pixels): shift 10 % of one camera's pixels by one level and it must fail."""
    d, frames, _, files, out = scene
    path = str(d / frames[0]["cameras"][0]["image"])
    ref = reference_image(path)
    raw = cv2.imread(path, cv2.IMREAD_UNCHANGED).astype(np.int16)
    rng = np.random.default_rng(1)
    mask = rng.random(raw.shape) < 0.1
    raw[mask] = np.clip(raw[mask] + rng.choice([-1, 1], mask.sum()), 0, 255)
    tmp = str(d / "perturbed.png")
    cv2.imwrite(tmp, raw.astype(np.uint8))                       # lossless
    perturbed = reference_image(tmp)
    rel = np.linalg.norm((perturbed - ref).astype(np.float64)) / np.linalg.norm(ref.astype(np.float64))
    assert rel > 1e-4, f"a ±1-level change on 10 % of the pixels moves img by only {rel:.2e}"
