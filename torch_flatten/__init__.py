"""torch_flatten: flip-free volumetric flattening of the placenta onto a two-plane template.

See README.md.  Main entry points: :func:`flatten_mesh`, :func:`flatten_batch`,
:func:`relax`, :class:`FlipFreeGD`, :mod:`torch_flatten.ops`, :func:`backend`;
files to files: :func:`flatten_subject`, :func:`map_to_original` (imported lazily: they
pull in nibabel, meshio and matplotlib).
"""
from . import ops
from ._ext import backend
from .flatten import FlattenResult, RelaxResult, flatten_batch, flatten_mesh, relax
from .errors import ArgumentError, InputError, MeshError, OutputDirError
from .mesh import TetMesh
from .optim import FlipFreeGD

__all__ = ["ops", "backend", "TetMesh", "MeshError", "FlattenResult", "RelaxResult",
           "flatten_batch", "flatten_mesh", "relax", "FlipFreeGD", "flatten_subject",
           "map_to_original", "FlatMap", "InputError", "ArgumentError", "OutputDirError"]
__version__ = "0.1.0"

_LAZY = {"flatten_subject": "pipeline", "map_to_original": "resample", "FlatMap": "resample"}


def __getattr__(name):
    if name in _LAZY:
        import importlib
        return getattr(importlib.import_module(f".{_LAZY[name]}", __name__), name)
    raise AttributeError(f"module 'torch_flatten' has no attribute {name!r}")
