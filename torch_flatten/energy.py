"""The flattening objective, batched over meshes by concatenation.

For mesh ``b`` of a batch, with normalised boundary areas ``A_m`` and tet volumes ``V_k``
(each summing to 1 over the mesh):

    phi_b(X) = sum_m A_m T(x_m) + lambda_b sum_k V_k D(J_k(X))

Meshes are concatenated (vertex and tet indices offset), so one op call evaluates a whole
cohort; ``vert_mesh``/``tet_mesh`` say which mesh each vertex/tet belongs to and the
per-mesh energies are scatter-summed.  The energy is separable across meshes, so each mesh
keeps its own line search and convergence in :class:`~torch_flatten.optim.FlipFreeGD`.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import torch

from . import ops

__all__ = ["FlattenEnergy", "per_mesh_sum", "rest_laplacian"]

# B maps the 4 corner positions of a tet to its 3 edge vectors: E = X_k B.
_B = np.array([[-1.0, -1.0, -1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])


def per_mesh_sum(values: torch.Tensor, index: torch.Tensor, n: int) -> torch.Tensor:
    """(n,) sums of ``values`` (R, ...) grouped by ``index`` (R,)."""
    v = values.reshape(values.shape[0], -1).sum(1) if values.dim() > 1 else values
    return torch.zeros(n, dtype=v.dtype, device=v.device).index_add_(0, index, v)


@dataclass
class FlattenEnergy:
    """Batched objective ``phi_b`` (template term + weighted symmetric Dirichlet).

    Attributes
    ----------
    rest : (N, 3) rest positions (solver units).
    tets : (K, 4) int64 global vertex indices.
    rest_inv : (K, 3, 3) ``(Z_k B)^{-1}``.
    tet_weight : (K,) ``lambda_b * V_k``.
    target, vert_weight : (N,) template heights and weights ``A_m`` (0 off the sides).
    vert_mesh, tet_mesh : (N,), (K,) int64 mesh index of each vertex / tet.
    n_meshes : number of meshes B.
    """

    rest: torch.Tensor
    tets: torch.Tensor
    rest_inv: torch.Tensor
    tet_weight: torch.Tensor
    target: torch.Tensor
    vert_weight: torch.Tensor
    vert_mesh: torch.Tensor
    tet_mesh: torch.Tensor
    n_meshes: int

    @classmethod
    def concatenate(cls, parts, device=None, dtype=torch.float64):
        """Build a batch from a list of dicts with numpy ``rest`` (N,3), ``tets`` (K,4),
        ``tet_weight`` (K,), ``target`` (N,), ``vert_weight`` (N,)."""
        offs = np.cumsum([0] + [len(p["rest"]) for p in parts])
        cat = lambda key: np.concatenate([p[key] for p in parts])  # noqa: E731
        tets = np.concatenate([p["tets"] + o for p, o in zip(parts, offs)])
        rest = cat("rest")
        e = (rest[tets[:, 1:]] - rest[tets[:, :1]]).transpose(0, 2, 1)
        t = lambda a, dt=dtype: torch.as_tensor(np.ascontiguousarray(a), dtype=dt, device=device)  # noqa: E731
        return cls(rest=t(rest), tets=t(tets, torch.int64), rest_inv=t(np.linalg.inv(e)),
                   tet_weight=t(cat("tet_weight")), target=t(cat("target")),
                   vert_weight=t(cat("vert_weight")),
                   vert_mesh=t(np.repeat(np.arange(len(parts)), [len(p["rest"]) for p in parts]),
                               torch.int64),
                   tet_mesh=t(np.repeat(np.arange(len(parts)), [len(p["tets"]) for p in parts]),
                              torch.int64),
                   n_meshes=len(parts))

    @property
    def n_verts(self) -> int:
        return self.rest.shape[0]

    def distortion(self, x: torch.Tensor) -> torch.Tensor:
        """(B,) weighted symmetric Dirichlet term ``lambda_b sum V_k D_k``."""
        d = ops.sd_density(x, self.tets, self.rest_inv)
        return per_mesh_sum(self.tet_weight * d, self.tet_mesh, self.n_meshes)

    def template(self, x: torch.Tensor) -> torch.Tensor:
        """(B,) template term ``sum_m A_m T(x_m)``."""
        t = ops.template_density(x, self.target, self.vert_weight)
        return per_mesh_sum(t, self.vert_mesh, self.n_meshes)

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        """(B,) total energy per mesh (``inf`` where a tet is inverted)."""
        return self.distortion(x) + self.template(x)

    def laplacian(self) -> sp.csr_matrix:
        """(N, N) rest-pose Dirichlet Laplacian ``sum_k w_k G_k G_k^T`` (scipy)."""
        return rest_laplacian(self.rest_inv, self.tets, self.tet_weight, self.n_verts)


def rest_laplacian(rest_inv, tets, weights, n_verts) -> sp.csr_matrix:
    """Stiffness matrix ``sum_k w_k G_k G_k^T`` with ``G_k = B (Z_k B)^{-1}`` (4 x 3).

    ``x^T L x = sum_k w_k ||J_k||_F^2`` for one coordinate: the quadratic part of the
    Dirichlet energy, the Hessian of the symmetric Dirichlet energy (up to a factor) at the
    rest pose for stretches.
    """
    r = rest_inv.detach().cpu().double().numpy()
    g = np.einsum("ij,kjl->kil", _B, r)                     # (K, 4, 3)
    w = weights.detach().cpu().double().numpy()
    local = np.einsum("kil,kjl->kij", g, g) * w[:, None, None]
    t = tets.detach().cpu().numpy()
    rows = np.repeat(t, 4, axis=1).ravel()
    cols = np.tile(t, (1, 4)).ravel()
    return sp.coo_matrix((local.ravel(), (rows, cols)), shape=(n_verts, n_verts)).tocsr()
