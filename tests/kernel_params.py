"""Shared parametrisation of the compiled-kernel tests (device x dtype, tolerances)."""
import pytest
import torch

from torch_flatten import _ext

requires_extension = pytest.mark.skipif(
    not _ext.extension_loaded(), reason="torch_flatten._C not built (or TORCH_FLATTEN_NO_EXT)")

C = torch.ops.torch_flatten_C if _ext.extension_loaded() else None
CUDA = (torch.cuda.is_available() and _ext.extension_loaded()
        and bool(torch.ops.torch_flatten_C.cuda_built()))
DEVICES = ["cpu", pytest.param("cuda", marks=pytest.mark.skipif(
    not CUDA, reason="needs a CUDA device and torch_flatten._C built WITH_CUDA"))]
DTYPES = [torch.float64, torch.float32]
RTOL = {torch.float64: 1e-12, torch.float32: 1e-5}
