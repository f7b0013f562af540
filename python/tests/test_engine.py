"""ssr_gpu.Engine / Session on the synthetic seed-7 case (f32), against `ssr-gpu infer --tensors`
on the same weights and frame bundles, bit for bit; plus the error paths, threads and memory.

One engine for the module; the full frames are few and each serves several claims: frames 1 and
2 in one session (the two-frame scene, history, the --dump intermediates, per-stage timing, host
and GPU memory), frame 2 on a thread beside a fresh session's frame 1 (two sessions at once, each
bit-identical to its single-threaded run, the GIL released, the busy session refused), then
frame 1 again under a new scene token with strided float64 inputs (the reset and the input
conversion)."""
import gc
import os
import threading
import time

import numpy as np
import pytest

import ssr_gpu
from conftest import bundle_digests, output_digests, shared_infer, write_bundle

DUMPS = ["q0", "can_bus_mlp"]
OUTPUTS = ["bev", "scene_tokens", "token_attention", "ego_fut_preds", *DUMPS]


@pytest.fixture(scope="module")
def case(tmp_path_factory):
    d = tmp_path_factory.mktemp("case")
    ssr_gpu.write_synthetic_weights(d / "weights.safetensors", seed=7)
    frames = {n: ssr_gpu.synthetic_frame(n, seed=7) for n in ("frame1", "frame2")}
    for n in frames:
        ssr_gpu.write_synthetic_frame(d / f"{n}.safetensors", n, seed=7)   # as the Rust tests write it
    return d, frames


@pytest.fixture(scope="module")
def engine():
    return ssr_gpu.Engine.synthetic(seed=7, dumps=DUMPS)


@pytest.fixture(scope="module")
def cli_f32(case):
    """`ssr-gpu infer --tensors frame1 frame2 --dump ...` on the same weights, one session: shared
    run `seed7-f32` (tests/shared_runs.json), which tests/end_to_end.rs compares with the goldens
    in the same suite run."""
    d, _ = case
    out = shared_infer("seed7-f32", d / "weights.safetensors", d)
    got = {}
    for n in ("frame1", "frame2"):
        b = bundle_digests(os.path.join(out, f"{n}.out.safetensors"), dumps=DUMPS + ["ego_fut_preds"])
        b["ego_fut_preds"] = b.pop("dump:ego_fut_preds")
        got[n] = b
    return got


def memory(engine):
    gc.collect()
    return engine.memory()


def _threaded_runs(engine, s, frames):
    """Two sessions of one engine on two threads at once: frame 2 in session `s` (which ran frame 1:
    the history path) and frame 1 in a fresh session; the main thread finds `s` busy while its frame
    runs, and a counter thread ticks meanwhile (the GIL is released during a run). Returns one
    result per thread (digests, flags, ticks) and the busy check's."""
    calls = [(s, frames["frame2"]), (engine.session(outputs=OUTPUTS), frames["frame1"])]
    results, errors = [None, None], []
    ticks = [0]
    stop = threading.Event()

    def counter():
        while not stop.is_set():
            ticks[0] += 1
            time.sleep(0.001)

    def worker(i):
        try:
            session, f = calls[i]
            t0 = ticks[0]
            out = session.run(**f)
            results[i] = dict(digests=output_digests(out), history=out.history, command=out.command,
                              ticks=ticks[0] - t0)
        except Exception as e:  # noqa: BLE001
            errors.append(e)

    c = threading.Thread(target=counter)
    c.start()
    workers = [threading.Thread(target=worker, args=(i,)) for i in range(2)]
    for w in workers:
        w.start()
    time.sleep(1.0)
    busy = dict(alive_before=workers[0].is_alive(), error=None)
    try:
        s.run(**frames["frame1"])
    except ssr_gpu.SessionBusyError as e:
        busy["error"] = str(e)
    busy["alive_after"] = workers[0].is_alive()
    for w in workers:
        w.join()
    stop.set()
    c.join()
    assert not errors, errors
    return results, busy


@pytest.fixture(scope="module")
def runs(engine, case):
    """Frame 1 in a session; frame 2 in it on a thread beside a fresh session's frame 1
    (_threaded_runs); then frame 1 again in the first session under a new scene token with strided
    float64 inputs (the reset and the input conversion). Four full frames for the claims below.
    Digests, flags and memory after each run of the first session (outputs dropped, so memory is
    the engine's; the fresh session dropped before the second sample)."""
    _, frames = case
    s = engine.session(outputs=OUTPUTS)
    out = s.run(**frames["frame1"])
    res = [dict(digests=output_digests(out), history=out.history, command=out.command,
                timing=dict(out.timing), wall_ms=out.wall_ms, traj=out.trajectory.copy())]
    del out
    res[-1]["memory"] = memory(engine)
    threaded, busy = _threaded_runs(engine, s, frames)
    res.append({**threaded[0], "memory": memory(engine)})
    f = frames["frame1"]
    img = np.asfortranarray(f["img"].astype(np.float64))          # another dtype, not C-contiguous
    l2i = np.asfortranarray(f["lidar2img"])                         # float64, strided
    cb = np.repeat(f["can_bus"], 2)[::2]                            # float64, stride 16 bytes
    assert not img.flags.c_contiguous and not l2i.flags.c_contiguous and not cb.flags.c_contiguous
    out = s.run(img, l2i, cb, command=2, scene_token="another-scene")
    res.append(dict(digests=output_digests(out), history=out.history, command=out.command,
                    scene_token=s.scene_token))
    del out
    res[-1]["memory"] = memory(engine)
    return dict(runs=res, fresh=threaded[1], busy=busy)


def test_f32_outputs_and_dumps_bit_identical_to_infer_tensors(runs, cli_f32):
    for r, name in zip(runs["runs"][:2], ("frame1", "frame2")):
        assert r["digests"].keys() == cli_f32[name].keys()
        diff = [k for k in r["digests"] if r["digests"][k] != cli_f32[name][k]]
        assert not diff, f"{name}: {diff} differ from `ssr-gpu infer --tensors`"


def test_two_frame_scene_uses_history(runs):
    assert [r["history"] for r in runs["runs"]] == [False, True, False]
    assert runs["runs"][0]["command"] == "straight"


def test_new_scene_token_resets_and_strided_float64_input_equals_contiguous_float32(runs):
    r = runs["runs"]
    assert r[2]["scene_token"] == "another-scene"
    assert r[2]["history"] is False and r[2]["command"] == "straight"
    assert r[2]["digests"] == r[0]["digests"]


def test_timing_per_stage(runs, engine):
    r = runs["runs"][0]
    t = r["timing"]
    if not engine.info()["features"]["timestamps"]:
        assert t == {}
        return
    # the stage names of `ssr-gpu bench`'s table: "backbone.stem", …, "fpn", "encoder.layer0.tsa", …
    tops = {k.split(".")[0] for k in t}
    assert {"backbone", "fpn", "encoder", "head"} <= tops, t
    assert all(v >= 0 for v in t.values())
    assert sum(t.values()) <= r["wall_ms"] * 1.05


def test_memory_flat_over_repeated_runs(runs):
    """After run 2 both plans exist (no history, history); run 3 must not grow the GPU
    allocations, nor the host RSS beyond the soak command's default tolerance (64 MiB)."""
    m = [r["memory"] for r in runs["runs"]]
    print("memory after runs 1-3:", m)
    host = [x["host_rss_bytes"] for x in m]
    assert host[2] - host[1] < 64 << 20, host
    gpu = [x["gpu_allocated_bytes"] for x in m]
    if gpu[1] is not None:
        assert gpu[2] - gpu[1] <= 1 << 20, gpu


def test_two_threads_two_sessions_bit_identical_gil_released_busy_session_refused(runs):
    busy = runs["busy"]
    assert busy["alive_before"], "the frame finished within 1 s: cannot check a busy session"
    assert busy["error"] is not None and "another thread" in busy["error"], busy
    assert busy["alive_after"], "the busy check ran after the frame had finished"
    # thread A's frame 2 is checked against `infer` above; thread B's fresh frame 1 against run 1
    fresh = runs["fresh"]
    assert fresh["history"] is False and fresh["digests"] == runs["runs"][0]["digests"]
    for r in (runs["runs"][1], fresh):
        # ~1 tick per ms while the GIL is free; a run that held it would leave the counter still
        assert r["ticks"] > 500, f"the counter thread advanced only {r['ticks']} ticks during a run of seconds"


# --------------------------------------------------------------------------------------------
# errors: no frame runs (the checks come before any GPU work)

@pytest.fixture(scope="module")
def frame1(case):
    return case[1]["frame1"]


def test_wrong_shapes(engine, frame1):
    s = engine.session()
    for key, bad, want in [
        ("img", np.zeros((6, 3, 384, 641), np.float32), "img has shape [6, 3, 384, 641], expected [6, 3, 384, 640]"),
        ("img", np.zeros((3, 6, 384, 640), np.float32), "img has shape [3, 6, 384, 640]"),
        ("lidar2img", np.zeros((6, 4, 3)), "lidar2img has shape [6, 4, 3], expected [6, 4, 4]"),
        ("can_bus", np.zeros(17), "can_bus has shape [17], expected [18]"),
        ("command", np.zeros(4, np.float32), "command has shape [4], expected [3]"),
    ]:
        with pytest.raises(ssr_gpu.InputError, match=r"^invalid input: " + want.replace("[", r"\[")):
            s.run(**{**frame1, key: bad})
    with pytest.raises(ssr_gpu.InputError, match="cannot be read as a float32 array"):
        s.run(**{**frame1, "img": "not an image"})


def bundle_error(tmp_path, frame, name):
    """The message the command line's frame-bundle reader gives for this frame, without the
    'frame bundle PATH: ' prefix (read_frame_bundle is the reader `infer --tensors` uses)."""
    p = tmp_path / f"{name}.safetensors"
    write_bundle(p, frame)
    with pytest.raises(ssr_gpu.InputError) as e:
        ssr_gpu.read_frame_bundle(p)
    return str(e.value).replace(f"frame bundle {p}: ", "")


def test_non_finite_values_give_the_cli_message(engine, frame1, tmp_path):
    s = engine.session()
    img = frame1["img"].copy()
    img.reshape(-1)[123457] = np.nan
    l2i = frame1["lidar2img"].copy()
    l2i[2, 1, 3] = np.inf
    cb = frame1["can_bus"].copy()
    cb[13] = -np.inf
    for key, bad, want in [("img", img, "img[123457] is NaN"), ("lidar2img", l2i, "lidar2img of camera 2, element 7 is inf"),
                           ("can_bus", cb, "can_bus[13] is -inf")]:
        f = {**frame1, key: bad}
        with pytest.raises(ssr_gpu.InputError) as e:
            s.run(**f)
        assert isinstance(e.value, ValueError) and isinstance(e.value, ssr_gpu.Error)
        assert want in str(e.value)
        assert str(e.value) == bundle_error(tmp_path, f, key)
    # float64 beyond float32's range becomes inf in the conversion and is refused the same way
    big = frame1["img"].astype(np.float64)
    big[0, 0, 0, 1] = 1e300
    with pytest.raises(ssr_gpu.InputError, match=r"img\[1\] is inf"):
        s.run(**{**frame1, "img": big})
    assert not s.has_history and s.scene_token is None  # nothing ran, nothing changed


def test_bad_commands(engine, frame1, tmp_path):
    s = engine.session()
    for bad, want in [("up", "command 'up' is not one of"), (3, "command index 3 is out of range"),
                      (-1, "command index -1"), (np.array([1, 1, 0], np.float32), "is not one-hot"),
                      (np.array([0, 0, 0.5]), "is not one-hot"),
                      ([0, 1, np.nan], r"command\[2\] is NaN \(must be finite\)")]:
        with pytest.raises(ssr_gpu.InputError, match=want):
            s.run(**{**frame1, "command": bad})
    f = {**frame1, "command": np.array([1, 1, 0], np.float32)}
    with pytest.raises(ssr_gpu.InputError) as e:
        s.run(**f)
    assert str(e.value) == bundle_error(tmp_path, f, "command")


def test_weights_errors(tmp_path):
    with pytest.raises(ssr_gpu.WeightsError, match="cannot read weights file .*missing.safetensors"):
        ssr_gpu.Engine(tmp_path / "missing.safetensors")
    bad = tmp_path / "corrupt.safetensors"
    bad.write_bytes(b"\x10\x00\x00\x00\x00\x00\x00\x00{not json at all" + bytes(64))
    with pytest.raises(ssr_gpu.WeightsError, match="corrupt.safetensors"):
        ssr_gpu.Engine(bad)
    trunc = tmp_path / "truncated.safetensors"
    ssr_gpu.write_synthetic_weights(trunc)
    with open(trunc, "r+b") as fh:
        fh.truncate(os.path.getsize(trunc) // 2)
    with pytest.raises(ssr_gpu.WeightsError, match="truncated"):
        ssr_gpu.Engine(trunc)


def test_bad_options_and_outputs(engine):
    with pytest.raises(ssr_gpu.InputError, match="unknown output 'nope'"):
        engine.session(outputs=["nope"])
    with pytest.raises(ssr_gpu.InputError, match=r"build the engine with dumps=\[\"img_feats\""):
        engine.session(outputs=["img_feats"])
    with pytest.raises(ssr_gpu.InputError, match="future_bev=True"):
        engine.session(outputs=["future_bev"])
    with pytest.raises(ssr_gpu.InputError):
        ssr_gpu.Engine.synthetic(precision="f8")
    with pytest.raises(ssr_gpu.InputError, match="unknown dump 'bogus'"):
        ssr_gpu.Engine.synthetic(dumps=["bogus"])
    with pytest.raises(ssr_gpu.InputError, match="unknown engine option 'precison'; the options are precision, "):
        ssr_gpu.Engine.synthetic(precison="f16")
    with pytest.raises(ssr_gpu.InputError, match="unknown engine option 'seed'"):
        ssr_gpu.Engine("weights.safetensors", seed=7)


def test_info(engine):
    i = engine.info()
    assert {"adapter", "backend", "class", "features"} <= set(i)
    assert i["class"] in ("gpu", "cpu") and i["precision"] == "f32" and i["dumps"] == DUMPS
    assert {"shader_f16", "timestamps"} <= set(i["features"])
    want = os.environ.get("SSR_GPU_REQUIRE_BACKEND")
    if want:
        assert i["backend"].lower() == want.lower()


def test_docstrings():
    for obj in (ssr_gpu.Engine, ssr_gpu.Engine.synthetic, ssr_gpu.Engine.session, ssr_gpu.Engine.info,
                ssr_gpu.Session, ssr_gpu.Session.run, ssr_gpu.Outputs, ssr_gpu.read_scene, ssr_gpu.evaluate,
                ssr_gpu.command_from_route, ssr_gpu.route_lookahead, ssr_gpu.read_route):
        assert obj.__doc__ and len(obj.__doc__) > 40, obj
    doc = ssr_gpu.Session.run.__doc__
    for word in ("float32 [6, 3, 384, 640]", "float64 [6, 4, 4]", "float64 [18]", "one-hot", "Returns Outputs",
                 "InputError", "ascontiguousarray"):
        assert word in doc, word
    stubs = os.path.join(os.path.dirname(ssr_gpu.__file__), "__init__.pyi")
    assert os.path.exists(stubs) and os.path.exists(os.path.join(os.path.dirname(stubs), "py.typed"))
