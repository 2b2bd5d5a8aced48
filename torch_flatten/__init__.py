"""torch_flatten: flip-free volumetric flattening of the placenta onto a two-plane template.

See README.md.  Main entry points: :func:`flatten_mesh`, :func:`flatten_batch`,
:func:`relax`, :class:`FlipFreeGD`, :mod:`torch_flatten.ops`, :func:`backend`.
"""
from . import ops
from ._ext import backend
from .mesh import MeshError, TetMesh

__all__ = ["ops", "backend", "TetMesh", "MeshError"]
__version__ = "0.1.0"
from .flatten import FlattenResult, RelaxResult, flatten_batch, flatten_mesh, relax
from .optim import FlipFreeGD

__all__ += ["FlattenResult", "RelaxResult", "flatten_batch", "flatten_mesh", "relax",
            "FlipFreeGD"]
