"""The flattening objective, batched over meshes by concatenation.

For mesh ``b`` of a batch, with normalised boundary areas ``A_m`` and tet volumes ``V_k``
(each summing to 1 over the mesh):

    phi_b(X) = sum_m A_m T(x_m) + lambda_b sum_k V_k D(J_k(X))

Meshes are concatenated (vertex and tet indices offset), so one op call evaluates a whole
cohort; ``vert_mesh``/``tet_mesh`` say which mesh each vertex/tet belongs to and the
per-mesh energies are scatter-summed.  The energy is separable across meshes, so each mesh
keeps its own line search and convergence in :class:`~torch_flatten.optim.FlipFreeGD`.

The half height ``h`` of a mesh can be a variable too (the authors' later code fits it
jointly): it is then the z coordinate of one extra row of ``x`` appended to that mesh's
vertices (used by no tet), and the template targets are ``+-x[h_row, 2]``.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np
import scipy.sparse as sp
import torch

from . import ops
from .mat3 import inv3_parts, stack3
from .mesh import tet_corners

__all__ = ["FlattenEnergy", "per_mesh_sum", "rest_laplacian", "WeightedLaplacian"]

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
    h_row : (N,) int64 row of ``x`` whose z is this vertex's (fitted) ``h``, -1 where the
        target is fixed; None when no mesh fits ``h``.
    side_sign : (N,) +1 fetal, -1 maternal, 0 elsewhere (with ``h_row``).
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
    h_row: Optional[torch.Tensor] = None
    side_sign: Optional[torch.Tensor] = None

    @classmethod
    def concatenate(cls, parts, device=None, dtype=torch.float64):
        """Build a batch from a list of dicts with numpy ``rest`` (N,3), ``tets`` (K,4),
        ``tet_weight`` (K,), ``target`` (N,), ``vert_weight`` (N,) and optionally
        ``fit_h`` (with ``h0``, the start, and ``side_sign`` (N,)): then one row
        ``(0, 0, h0)`` is appended to that mesh's vertices and ``h`` is solved for."""
        parts = [_with_h_row(p) for p in parts]
        sizes = [len(p["rest"]) for p in parts]
        offs = np.cumsum([0] + sizes)
        cat = lambda key: np.concatenate([p[key] for p in parts])  # noqa: E731
        tets = np.concatenate([p["tets"] + o for p, o in zip(parts, offs)])
        rest = cat("rest")
        corners = tet_corners(rest, tets)                   # (3, 4, K)
        rest_inv, _ = inv3_parts(corners[:, 1:] - corners[:, :1])
        del corners
        rest_inv = stack3(rest_inv)
        t = lambda a, dt=dtype: torch.as_tensor(np.ascontiguousarray(a), dtype=dt, device=device)  # noqa: E731
        fit = any(p.get("fit_h") for p in parts)
        h_row = (np.concatenate([np.where(p["h_row"] >= 0, p["h_row"] + o, -1)
                                 for p, o in zip(parts, offs)]) if fit else None)
        return cls(rest=t(rest), tets=t(tets, torch.int64), rest_inv=t(rest_inv),
                   tet_weight=t(cat("tet_weight")), target=t(cat("target")),
                   vert_weight=t(cat("vert_weight")),
                   vert_mesh=t(np.repeat(np.arange(len(parts)), sizes), torch.int64),
                   tet_mesh=t(np.repeat(np.arange(len(parts)), [len(p["tets"]) for p in parts]),
                              torch.int64),
                   n_meshes=len(parts),
                   h_row=t(h_row, torch.int64) if fit else None,
                   side_sign=t(cat("side_sign")) if fit else None)

    def targets(self, x: torch.Tensor) -> torch.Tensor:
        """(N,) template heights: fixed, or ``+-h`` read from the ``h`` rows of ``x``."""
        if self.h_row is None:
            return self.target
        hz = x[:, 2][self.h_row.clamp(min=0)]
        return torch.where(self.h_row >= 0, self.side_sign * hz, self.target)

    def template_hessian_vector(self, v: torch.Tensor) -> torch.Tensor:
        """(N, 3) Hessian of the template term times ``v`` (only z is non-zero)."""
        return self.template_hessian_operator()(v)

    def template_hessian_operator(self):
        """``v -> template_hessian_vector(v)`` for the current fields, with the fitted
        rows found once (a Newton CG applies it every iteration; the boolean masks cost
        2/3 of it at 59k vertices).  The same operations on the same values, so the same
        result bitwise."""
        w2 = 2.0 * self.vert_weight
        if self.h_row is None:
            def apply(v):
                out = torch.zeros_like(v)
                out[:, 2] += w2 * v[:, 2]
                return out
            return apply
        idx = torch.nonzero(self.h_row >= 0).reshape(-1)
        rows, sign = self.h_row[idx], self.side_sign[idx]
        ws = (self.vert_weight * self.side_sign)[idx]

        def apply(v):
            out = torch.zeros_like(v)
            z = v[:, 2]
            r = z.clone()
            r[idx] = z[idx] - sign * z[rows]
            out[:, 2].index_add_(0, rows, -2.0 * (ws * r[idx]))
            out[:, 2] += w2 * r
            return out
        return apply

    def template_hessian(self) -> sp.csr_matrix:
        """(N, N) Hessian of the template term in z (scipy)."""
        n = self.n_verts
        w = self.vert_weight.detach().cpu().double().numpy()
        h = sp.diags(2.0 * w).tocsr()
        if self.h_row is not None:
            hr = self.h_row.cpu().numpy()
            s = self.side_sign.cpu().double().numpy()
            i = np.flatnonzero(hr >= 0)
            c = -2.0 * w[i] * s[i]
            h = h + sp.coo_matrix((np.concatenate([c, c, 2.0 * w[i] * s[i] ** 2]),
                                   (np.concatenate([i, hr[i], hr[i]]),
                                    np.concatenate([hr[i], i, hr[i]]))), shape=(n, n)).tocsr()
        return h

    def restrict(self, x: torch.Tensor, tet_mask: torch.Tensor):
        """The objective over the tets of ``tet_mask`` alone, ``h`` held at its value in
        ``x``.

        While only vertices whose tets are all in ``tet_mask`` move, the whole energy
        changes by exactly what the restricted one does: the other tets and template
        terms stay constant (local solves, :mod:`torch_flatten.local_solve`).

        Parameters
        ----------
        x : (N, 3) current positions (the fitted ``h`` rows give the fixed targets).
        tet_mask : (K,) bool, at least one tet.

        Returns
        -------
        sub : FlattenEnergy over the vertices of those tets, numbered in increasing order,
            with the meshes they belong to renumbered 0.. in increasing order and no
            fitted ``h`` (``target`` fixed).
        verts : (R,) int64 indices of ``sub``'s vertices in this energy.
        """
        tets = self.tets[tet_mask]
        verts = torch.unique(tets.reshape(-1))
        remap = torch.full((self.n_verts,), -1, dtype=torch.int64, device=tets.device)
        remap[verts] = torch.arange(len(verts), device=tets.device)
        tet_mesh = self.tet_mesh[tet_mask]
        meshes, tet_mesh = torch.unique(tet_mesh, return_inverse=True)
        mesh_remap = torch.full((self.n_meshes,), -1, dtype=torch.int64, device=tets.device)
        mesh_remap[meshes] = torch.arange(len(meshes), device=tets.device)
        sub = FlattenEnergy(rest=self.rest[verts], tets=remap[tets],
                            rest_inv=self.rest_inv[tet_mask], tet_weight=self.tet_weight[tet_mask],
                            target=self.targets(x.detach())[verts].to(self.target.dtype),
                            vert_weight=self.vert_weight[verts],
                            vert_mesh=mesh_remap[self.vert_mesh[verts]], tet_mesh=tet_mesh,
                            n_meshes=len(meshes))
        return sub, verts

    @property
    def n_verts(self) -> int:
        return self.rest.shape[0]

    def distortion(self, x: torch.Tensor) -> torch.Tensor:
        """(B,) float64 weighted symmetric Dirichlet term ``lambda_b sum V_k D_k``."""
        d = ops.sd_density(x, self.tets, self.rest_inv)
        return per_mesh_sum((self.tet_weight * d).double(), self.tet_mesh, self.n_meshes)

    def template(self, x: torch.Tensor) -> torch.Tensor:
        """(B,) float64 template term ``sum_m A_m T(x_m)``."""
        t = ops.template_density(x, self.targets(x), self.vert_weight)
        return per_mesh_sum(t.double(), self.vert_mesh, self.n_meshes)

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        """(B,) float64 total energy per mesh (``inf`` where a tet is inverted);
        differentiable.  Summed in float64 whatever the dtype of ``x``, so that a float32
        solve's line search sees decreases down to the rounding of the per-tet terms."""
        return self.distortion(x) + self.template(x)

    def value(self, x: torch.Tensor) -> torch.Tensor:
        """(B,) float64 energies without autograd: the solver's line-search path.

        One float64 mesh runs the fused kernel (:func:`torch_flatten.ops.sd_energy_fused`,
        the weighted sum in one pass over the tets, no per-tet densities) and the template
        term as :meth:`energy_and_grad` does, so a trial at the current point reads the
        energy that :meth:`energy_and_grad` gave there, bitwise; a batch or a lower dtype
        takes ``self(x)``.  ``inf`` where a tet of nonzero weight is inverted.
        """
        x = x.detach()
        if self.n_meshes != 1 or x.dtype != torch.float64:
            return self(x)
        e_sd = ops.sd_energy_fused(x, self.tets, self.rest_inv, self.tet_weight)
        return e_sd.reshape(1).double() + self._template_term(x)[1]

    def _template_term(self, x: torch.Tensor):
        """``r = z - target`` (N,) and the (B,) float64 template energy
        ``sum_m w_m r_m^2``: the one sum that :meth:`energy_and_grad` and :meth:`value`
        add to the tets' (so their energies agree bitwise)."""
        r = x[:, 2] - self.targets(x)
        return r, per_mesh_sum((self.vert_weight * r * r).double(), self.vert_mesh,
                               self.n_meshes)

    def energy_and_grad(self, x: torch.Tensor):
        """(B,) float64 energies and their (N, 3) gradient w.r.t. ``x``, without autograd.

        The solver's energy path: one batch runs the fused kernel
        (:func:`torch_flatten.ops.sd_energy_and_grad`, energy and gradient in one pass
        over the tets); a batch of several meshes needs per-mesh sums, so it runs
        :func:`~torch_flatten.ops.sd_density` and
        :func:`~torch_flatten.ops.sd_density_backward`.  The template term is a few
        vector ops.  Equal to ``self(x)`` and its autograd gradient to rounding, except on
        inverted tets of zero weight (none in a prepared energy), which count 0 here.
        Below float64 the energy is ``self(x)`` exactly (one more pass over the tets).
        """
        x = x.detach()
        if self.n_meshes == 1:
            e_sd, g = ops.sd_energy_and_grad(x, self.tets, self.rest_inv, self.tet_weight)
            e_sd = e_sd.reshape(1).double()
        else:
            d = ops.sd_density(x, self.tets, self.rest_inv)
            e_sd = per_mesh_sum((self.tet_weight * d).double(), self.tet_mesh, self.n_meshes)
            g = ops.sd_density_backward(self.tet_weight, x, self.tets, self.rest_inv)
        r, e_tpl = self._template_term(x)
        e = e_sd + e_tpl
        gz = 2.0 * self.vert_weight * r
        g[:, 2] += gz
        if self.h_row is not None:            # target = side_sign * h: d/dh = -side_sign * gz
            fitted = self.h_row >= 0
            g[:, 2].index_add_(0, self.h_row[fitted], -(self.side_sign * gz)[fitted])
        if x.dtype != torch.float64:
            # The line search compares this energy with its trials, self(x): in float32
            # both must be the one float64 sum of the same terms (the fused kernel
            # rounds its sum to float32: up to 2.4e-7 off at E = 6).
            e = self(x)
        return e, g

    def laplacian(self) -> sp.csr_matrix:
        """(N, N) rest-pose Dirichlet Laplacian ``sum_k w_k G_k G_k^T`` (scipy)."""
        return rest_laplacian(self.rest_inv, self.tets, self.tet_weight, self.n_verts)


def _with_h_row(part):
    """Append the ``(0, 0, h0)`` row of a mesh that fits its ``h``."""
    n = len(part["rest"])
    if not part.get("fit_h"):
        return {**part, "h_row": np.full(n, -1), "side_sign": np.zeros(n)}
    sign = np.asarray(part["side_sign"], np.float64)
    return {**part, "rest": np.vstack([part["rest"], [[0.0, 0.0, part["h0"]]]]),
            "target": np.append(part["target"], 0.0),
            "vert_weight": np.append(part["vert_weight"], 0.0),
            "side_sign": np.append(sign, 0.0),
            "h_row": np.append(np.where(sign != 0, n, -1), -1)}


def _gradient_rows(rest_inv):
    """Rows of ``G_k``: ``g_i`` = row i-1 of ``(Z_k B)^{-1}`` for i = 1..3 and
    ``g_0 = -(g_1 + g_2 + g_3)``, each a (3, K) float64 array of contiguous components."""
    r = rest_inv.detach().cpu().double().numpy()
    c = r.reshape(-1, 9).T.copy()
    g = [None, c[0:3], c[3:6], c[6:9]]
    g[0] = -(g[1] + g[2] + g[3])
    return g


def rest_laplacian(rest_inv, tets, weights, n_verts) -> sp.csr_matrix:
    """Stiffness matrix ``sum_k w_k G_k G_k^T`` with ``G_k = B (Z_k B)^{-1}`` (4 x 3).

    ``x^T L x = sum_k w_k ||J_k||_F^2`` for one coordinate: the quadratic part of the
    Dirichlet energy, the Hessian of the symmetric Dirichlet energy (up to a factor) at the
    rest pose for stretches.

    Parameters
    ----------
    rest_inv : (K, 3, 3) tensor ``(Z_k B)^{-1}``; tets : (K, 4) int64 tensor;
    weights : (K,) tensor ``w_k``; n_verts : N.

    Returns
    -------
    (N, N) CSR matrix, exactly symmetric, with sorted indices; an entry for every tet edge
    (exact zeros included) and a diagonal entry for every vertex of a tet.
    """
    w = weights.detach().cpu().double().numpy()
    t = tets.detach().cpu().numpy()
    g = _gradient_rows(rest_inv)

    def entry(a, b):                                        # (K,) w_k g_a . g_b
        return (g[a][0] * g[b][0] + g[a][1] * g[b][1] + g[a][2] * g[b][2]) * w

    diag = sum(np.bincount(t[:, a], entry(a, a), minlength=n_verts) for a in range(4))
    used = np.zeros(n_verts, bool)
    used[t.ravel()] = True
    idx = np.flatnonzero(used)
    # Each tet edge once, in the upper triangle; the lower one is its transpose.
    pairs = ((0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3))
    vals = np.concatenate([entry(a, b) for a, b in pairs])
    i = np.concatenate([t[:, a] for a, _ in pairs])
    j = np.concatenate([t[:, b] for _, b in pairs])
    lo, hi = np.minimum(i, j), np.maximum(i, j)
    del i, j
    upper = sp.coo_matrix((vals, (lo, hi)), shape=(n_verts, n_verts)).tocsr().tocoo()
    # One COO of distinct entries (the upper sums, their mirror, the diagonal): scipy's
    # sparse sum would drop an edge whose sum is exactly zero, and WeightedLaplacian maps
    # every tet edge to its entry of this pattern.
    out = sp.coo_matrix((np.concatenate([upper.data, upper.data, diag[idx]]),
                         (np.concatenate([upper.row, upper.col, idx]),
                          np.concatenate([upper.col, upper.row, idx]))),
                        shape=(n_verts, n_verts)).tocsr()
    out.sort_indices()
    return out


class WeightedLaplacian:
    """:func:`rest_laplacian` for weights that change (the projected Newton's
    Hessian-weighted metric, rebuilt every step): the sparsity pattern and the per-tet
    entries ``g_a . g_b`` are found once, then each call is one ``bincount``.

    Parameters
    ----------
    rest_inv : (K, 3, 3) tensor ``(Z_k B)^{-1}``; tets : (K, 4) int64 tensor; n_verts : N.

    Calling it with (K,) weights gives the (N, N) CSR matrix of :func:`rest_laplacian` with
    those weights: the same pattern, the same values to rounding (the sums run in another
    order).
    """

    def __init__(self, rest_inv, tets, n_verts: int):
        t = tets.detach().cpu().numpy()
        k = len(t)
        pattern = rest_laplacian(rest_inv, tets, torch.ones(k, dtype=torch.float64), n_verts)
        self.indptr, self.indices, self.n = pattern.indptr, pattern.indices, int(n_verts)
        g = _gradient_rows(rest_inv)
        rows = np.repeat(np.arange(self.n, dtype=np.int64), np.diff(self.indptr))
        keys = rows * self.n + self.indices               # increasing: CSR, sorted indices
        self._entries = np.empty((k, 16))
        pos = np.empty((k, 16), np.int64)
        for a in range(4):
            for b in range(4):
                self._entries[:, 4 * a + b] = g[a][0] * g[b][0] + g[a][1] * g[b][1] + g[a][2] * g[b][2]
                pos[:, 4 * a + b] = np.searchsorted(keys, t[:, a] * self.n + t[:, b])
        self._pos = pos.ravel()
        self._entries = self._entries.ravel()

    def __call__(self, weights) -> sp.csr_matrix:
        w = torch.as_tensor(weights).detach().cpu().double().numpy()
        data = np.bincount(self._pos, self._entries * np.repeat(w, 16),
                           minlength=len(self.indices))
        return sp.csr_matrix((data, self.indices.copy(), self.indptr.copy()),
                             shape=(self.n, self.n))
