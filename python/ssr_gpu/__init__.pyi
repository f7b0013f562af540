"""Type stubs of ssr_gpu (the native part is ssr_gpu._native)."""
from os import PathLike
from typing import Any, Dict, Iterator, List, Literal, Mapping, Optional, Sequence, Tuple, TypedDict, Union

import numpy as np
import numpy.typing as npt
from typing_extensions import Unpack

__version__: str
IMG_SHAPE: List[int]
DUMP_NAMES: List[str]
OUTPUT_NAMES: List[str]

StrPath = Union[str, "PathLike[str]"]
CommandLike = Union[Literal["right", "left", "straight"], int, npt.ArrayLike]

class Error(Exception): ...
class InputError(Error, ValueError): ...
class WeightsError(Error): ...
class DeviceError(Error, RuntimeError): ...
class NonFiniteOutputError(Error, ArithmeticError): ...
class FileError(Error, OSError): ...
class SessionBusyError(Error, RuntimeError): ...

class FrameDict(TypedDict, total=False):
    img: npt.NDArray[np.float32]          # [6, 3, 384, 640]
    lidar2img: npt.NDArray[np.float64]    # [6, 4, 4]
    can_bus: npt.NDArray[np.float64]      # [18]
    command: npt.NDArray[np.float32]      # [3] one-hot [right, left, straight]
    scene_token: Optional[str]
    token: str

class EngineOptions(TypedDict, total=False):
    """The keyword options of Engine() and Engine.synthetic(), as the CLI's flags."""
    precision: Literal["f32", "f16"]
    adapter: Optional[str]
    backend: Optional[str]
    adapter_class: Optional[Literal["gpu", "cpu"]]
    conv_algo: Optional[str]
    autotune: Optional[Literal["off", "cached", "force"]]
    cache: Union[None, bool, StrPath]
    future_bev: bool
    dumps: Sequence[str]

class Engine:
    """The model on one GPU adapter (device, kernels, weights); shareable between threads."""
    def __init__(self, weights: StrPath, **options: Unpack[EngineOptions]) -> None: ...
    @staticmethod
    def synthetic(seed: int = 7, **options: Unpack[EngineOptions]) -> "Engine": ...
    def info(self) -> Dict[str, Any]: ...
    def memory(self) -> Dict[str, Optional[int]]: ...
    def session(self, outputs: Sequence[str] = (), profile: bool = True) -> "Session": ...

class Session:
    """One temporal stream of frames; one frame at a time (SessionBusyError otherwise)."""
    def run(
        self,
        img: npt.ArrayLike,
        lidar2img: npt.ArrayLike,
        can_bus: npt.ArrayLike,
        command: CommandLike,
        scene_token: Optional[str] = None,
        token: Optional[str] = None,
    ) -> "Outputs": ...
    def reset(self) -> None: ...
    @property
    def has_history(self) -> bool: ...
    @property
    def scene_token(self) -> Optional[str]: ...
    @property
    def outputs(self) -> List[str]: ...

class Outputs:
    """What one frame produced; float32 arrays."""
    trajectory: npt.NDArray[np.float32]        # [6, 2]
    trajectories: npt.NDArray[np.float32]      # [3, 6, 2]
    command: str
    command_index: int
    history: bool
    timing: Dict[str, float]
    wall_ms: float
    engine_ms: float
    bev: Optional[npt.NDArray[np.float32]]              # [10000, 256]
    scene_tokens: Optional[npt.NDArray[np.float32]]     # [16, 256]
    token_attention: Optional[npt.NDArray[np.float32]]  # [16, 10000]
    ego_fut_preds: Optional[npt.NDArray[np.float32]]    # [3, 6, 2]
    future_bev: Optional[npt.NDArray[np.float32]]       # [10000, 256]
    dumps: Dict[str, npt.NDArray[np.float32]]
    token: Optional[str]
    scene_token: Optional[str]

class SceneReader:
    def __iter__(self) -> Iterator[FrameDict]: ...
    def __next__(self) -> FrameDict: ...
    def __len__(self) -> int: ...
    @property
    def tokens(self) -> List[str]: ...

class RouteLookahead(TypedDict):
    command: Literal["right", "left", "straight"]
    lateral_m: float
    forward_m: float
    lookahead_m: float
    target_xy: Tuple[float, float]

def read_scene(scene_dir: StrPath) -> SceneReader: ...
def read_frame_bundle(path: StrPath) -> FrameDict: ...
def synthetic_frame(name: str = "frame1", seed: int = 7) -> FrameDict: ...
def write_synthetic_weights(path: StrPath, seed: int = 7) -> None: ...
def write_synthetic_frame(path: StrPath, name: str = "frame1", seed: int = 7) -> None: ...
def evaluate(
    predictions: Mapping[str, Union[npt.ArrayLike, Outputs]],
    scene_dirs: Union[StrPath, Sequence[StrPath]],
) -> Dict[str, Any]: ...
def command_from_route(route_xy: npt.ArrayLike, can_bus: npt.ArrayLike) -> Literal["right", "left", "straight"]: ...
def route_lookahead(route_xy: npt.ArrayLike, can_bus: npt.ArrayLike) -> RouteLookahead: ...
def read_route(path: StrPath) -> npt.NDArray[np.float64]: ...
