"""The exceptions of ssr_gpu. The native module raises these; every message is the one the
`ssr-gpu` command line prints after "error: "."""


class Error(Exception):
    """Base class of every ssr_gpu error (also raised for an internal error, e.g. a Rust panic)."""


class InputError(Error, ValueError):
    """A bad input or argument: wrong shape, NaN/Inf, a command that is not one-hot, an unknown
    option or output name, a bad scene directory or route."""


class WeightsError(Error):
    """The weights file is missing, unreadable, corrupt, or does not match the model."""


class DeviceError(Error, RuntimeError):
    """No usable GPU adapter, a missing feature (e.g. SHADER_F16 for f16), a lost device, GPU
    out of memory, a shader that fails to compile."""


class NonFiniteOutputError(Error, ArithmeticError):
    """The model produced NaN or infinite values; the frame was rejected and the session's
    history dropped."""


class FileError(Error, OSError):
    """A file could not be read or written (the message names it)."""


class SessionBusyError(Error, RuntimeError):
    """A session was used from a second thread while it was running a frame; use one session
    per thread (Engine.session())."""
