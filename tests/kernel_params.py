"""Shared parametrisation of the compiled-kernel tests (device x dtype, tolerances)."""
import pytest
import torch

from torch_flatten import _ext

requires_extension = pytest.mark.skipif(
    not _ext.extension_loaded(), reason="torch_flatten._C not built (or TORCH_FLATTEN_NO_EXT)")

C = torch.ops.torch_flatten_C if _ext.extension_loaded() else None
CUDA = torch.cuda.is_available() and _ext.has_kernel(torch.device("cuda"))
DEVICES = ["cpu", pytest.param("cuda", marks=pytest.mark.skipif(
    not CUDA, reason="needs a CUDA device and torch_flatten._C built WITH_CUDA"))]
DTYPES = [torch.float64, torch.float32]
RTOL = {torch.float64: 1e-12, torch.float32: 1e-5}

# The two implementations behind every custom op, on each device: the pure-torch
# reference ("torch", forced by hiding the kernels) and the compiled kernel.
BACKENDS = [
    pytest.param(("cpu", "torch"), id="cpu-torch"),
    pytest.param(("cpu", "cpp"), id="cpu-cpp", marks=requires_extension),
    pytest.param(("cuda", "torch"), id="cuda-torch", marks=pytest.mark.skipif(
        not torch.cuda.is_available(), reason="needs a CUDA device")),
    pytest.param(("cuda", "cuda"), id="cuda-cuda", marks=pytest.mark.skipif(
        not CUDA, reason="needs a CUDA device and torch_flatten._C built WITH_CUDA")),
]


def use_backend(backend, monkeypatch):
    """Route the custom ops of ``torch_flatten.ops`` to ``backend`` = (device, impl) and
    return the device; fails if the requested kernel is not the one that would run."""
    from torch_flatten import ops
    device, impl = backend
    if impl == "torch":
        monkeypatch.setattr(ops, "_kernel", lambda name, dev: None)
    else:
        assert ops._kernel("sd_density", torch.device(device)) is not None
    return torch.device(device)
