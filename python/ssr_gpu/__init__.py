"""ssr_gpu: the ssr-gpu engine (the SSR end-to-end driving model in WGSL on wgpu) from Python.

    import ssr_gpu
    eng = ssr_gpu.Engine("weights/ssr.safetensors")      # or ssr_gpu.Engine.synthetic(seed=7)
    s = eng.session()
    for frame in ssr_gpu.read_scene("assets/demo_scene"):
        out = s.run(**frame)
        print(out.command, out.trajectory[-1])

Arrays go in and come out as numpy arrays; see help(ssr_gpu.Session.run). Errors are
subclasses of ssr_gpu.Error (InputError is also a ValueError).
"""
from ._errors import (DeviceError, Error, FileError, InputError, NonFiniteOutputError,  # noqa: F401
                      SessionBusyError, WeightsError)
from ._native import (DUMP_NAMES, IMG_SHAPE, OUTPUT_NAMES, Engine, Outputs, SceneReader,  # noqa: F401
                      Session, __version__, command_from_route, evaluate, read_frame_bundle, read_route,
                      read_scene, route_lookahead, synthetic_frame, write_synthetic_frame,
                      write_synthetic_weights)

__all__ = [
    "Engine", "Session", "Outputs", "SceneReader", "read_scene", "read_frame_bundle", "synthetic_frame",
    "write_synthetic_weights", "write_synthetic_frame", "evaluate", "command_from_route", "route_lookahead", "read_route",
    "IMG_SHAPE", "DUMP_NAMES", "OUTPUT_NAMES", "Error", "InputError", "WeightsError", "DeviceError",
    "NonFiniteOutputError", "FileError", "SessionBusyError", "__version__",
]
