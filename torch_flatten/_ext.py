"""Loading the optional compiled kernels (``torch_flatten._C``).

Importing ``torch_flatten._C`` registers the fused CPU (and, when built with CUDA, CUDA)
kernels under the ``torch_flatten::*_kernel`` names.  Without it, or with
``TORCH_FLATTEN_NO_EXT=1``, every op runs its pure-torch reference.
"""
from __future__ import annotations

import logging
import os

import torch

log = logging.getLogger("torch_flatten")

_loaded = None


def extension_loaded() -> bool:
    """True when the compiled kernels are registered (and not disabled)."""
    global _loaded
    if _loaded is None:
        _loaded = False
        if os.environ.get("TORCH_FLATTEN_NO_EXT", "") not in ("", "0"):
            log.info("torch_flatten: compiled kernels disabled by TORCH_FLATTEN_NO_EXT; "
                     "using the pure-torch path")
        else:
            try:
                from . import _C  # noqa: F401  (registers the kernels)
                _loaded = True
            except ImportError as exc:
                log.info("torch_flatten: compiled kernels not built (%s); using the "
                         "pure-torch path", exc)
    return _loaded


def has_kernel(device: torch.device) -> bool:
    """Whether a fused kernel exists for tensors on ``device``."""
    if not extension_loaded():
        return False
    if device.type == "cpu":
        return True
    if device.type == "cuda":
        return bool(hasattr(torch.ops.torch_flatten_C, "cuda_built")
                    and torch.ops.torch_flatten_C.cuda_built())
    return False


def backend(device="cpu") -> str:
    """Which kernels run for ``device``: ``"cuda"``, ``"cpp"`` or ``"torch"``."""
    device = torch.device(device)
    if not has_kernel(device):
        return "torch"
    return "cuda" if device.type == "cuda" else "cpp"
