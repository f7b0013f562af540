"""PyTorch reference of SSR inference, written from the specification in docs/spec (see tools/README.md)."""
from .model import SSR, SSRHead, SSRRunner, setup_device, load_safetensors_weights  # noqa: F401
