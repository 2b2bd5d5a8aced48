"""The Newton system of a small problem, assembled and factorised.

On a few hundred vertices (a local solve, :mod:`torch_flatten.local_solve`) a CG
iteration costs about as much as on a whole 6,000-tet mesh: 20 tensor operations and a
preconditioner solve whose cost is their dispatch, not their arithmetic.  A Newton step
there took 15-20 of them.  Assembling the Hessian (per-tet 12x12 blocks,
:func:`~torch_flatten.symmetric_dirichlet.sd_hessian_blocks`) and factorising it costs
about two of them, and gives the exact solution of the system.

Exactness also allows a better system.  Clamping each tet's twist eigenvalues at 0 keeps
every per-tet block positive semi-definite, but the sum of the exact blocks is often
positive definite although some of them are not.  :class:`NewtonSystem` tries that sum
first (Newton's own step, which follows the negative curvature of a turning tet that the
clamped model hides) and falls back to the clamped one only where the sum is indefinite.
"""
from __future__ import annotations

from typing import Optional

import numpy as np
import scipy.sparse as sp
import torch

from .precondition import ldl_kernels, ldl_of, ldl_order, symmetric_ldl, symmetric_splu
from .symmetric_dirichlet import sd_hessian_blocks

__all__ = ["NewtonSystem", "factor_if_positive_definite", "hessian_blocks"]

# Diagonal shift relative to the mean diagonal: x/y translations of a mesh without a
# fixed vertex are free, as in the preconditioner.
_SHIFT = 1e-9


def factor_if_positive_definite(m: sp.spmatrix):
    """A factor of a symmetric ``m`` when it is positive definite, else None.

    With the extension, :func:`~torch_flatten.precondition.symmetric_ldl`: ``L D L^T``
    without pivoting, which exists with ``D > 0`` exactly when ``m`` is positive definite
    (Sylvester's law of inertia).  Without it,
    :func:`~torch_flatten.precondition.symmetric_splu`, as the LU preconditioner's
    factor: without row exchanges that factorisation is ``L D L^T`` of ``m`` under one
    symmetric permutation, ``D`` the diagonal of ``U``, and the same test applies.

    Parameters
    ----------
    m : (M, M) symmetric sparse matrix, M >= 1.

    Returns
    -------
    An object whose ``solve(b)`` gives ``m^{-1} b`` (:class:`~torch_flatten.precondition.
    SparseLDL` or ``scipy.sparse.linalg.SuperLU``), or None (indefinite, singular, or a
    row exchange).
    """
    if ldl_kernels() is not None:
        return symmetric_ldl(m)
    try:
        lu = symmetric_splu(m)
    except RuntimeError:                      # exactly singular
        return None
    if not np.array_equal(lu.perm_r, lu.perm_c):
        return None
    d = lu.U.diagonal()
    return lu if bool(np.all(np.isfinite(d)) and np.all(d > 0)) else None


def hessian_blocks(u, rv, lam_sym, lam_anti) -> torch.Tensor:
    """:func:`~torch_flatten.symmetric_dirichlet.sd_hessian_blocks` of frames made by
    :func:`~torch_flatten.ops.sd_hessian_frames`: the compiled kernel on the CPU where the
    extension is built (``csrc/sd_hessian_blocks``, each block exactly symmetric), else
    the reference.  On a local solve's 382-tet region the reference's dozen tensor
    operations cost about 1.4 ms, more than the factorisation; the kernel 0.4 ms.

    Parameters
    ----------
    u, rv, lam_sym, lam_anti : (K, 3, 3) frames, one dtype and device.

    Returns
    -------
    (K, 12, 12) blocks of their dtype.
    """
    from . import _ext
    k = _ext.kernel("sd_hessian_blocks", u.device)
    if k is not None:
        return k(u, rv, lam_sym, lam_anti)
    return sd_hessian_blocks(u, rv, lam_sym, lam_anti)


#: Key ranges up to which :func:`_unique_keys` marks a table instead of sorting (a local
#: problem of 600 unknowns has 360,000 keys; np.unique took 5-17 ms there).
_MARK_KEYS = 1 << 22


def _unique_keys(key: np.ndarray, bound: int):
    """``np.unique(key, return_inverse=True)`` for int64 keys in ``[0, bound)``: by a
    table of ``bound`` marks where it is at most :data:`_MARK_KEYS` (the same sorted
    values and inverse, in time linear in ``bound`` and ``len(key)``), else by sorting."""
    if bound > _MARK_KEYS:
        return np.unique(key, return_inverse=True)
    mark = np.zeros(bound, dtype=bool)
    mark[key] = True
    uniq = np.flatnonzero(mark)
    rank = np.zeros(bound, dtype=np.int64)
    rank[uniq] = np.arange(len(uniq))
    return uniq, rank[key]


class NewtonSystem:
    """The Hessian of a symmetric Dirichlet plus template objective over the free
    coordinates of one mesh, as a sparse matrix with its pattern found once.

    Parameters
    ----------
    tets : (K, 4) int64, the mesh's tets (vertex indices in ``0..N-1``).
    n_verts : N.
    free : (N,) bool numpy, the vertices that move (their three coordinates are the
        unknowns).
    template_hessian : (N, N) scipy Hessian of the template term in z, or None.

    Attributes
    ----------
    size : number of unknowns, ``3 * free.sum()``.
    free_dofs : (size,) int64 numpy, the unknowns as indices into a flattened (N, 3)
        field.
    """

    def __init__(self, tets: torch.Tensor, n_verts: int, free: np.ndarray,
                 template_hessian: Optional[sp.spmatrix] = None):
        t = tets.detach().cpu().numpy().astype(np.int64)
        free = np.asarray(free, dtype=bool)
        self.free_dofs = (np.flatnonzero(free)[:, None] * 3 + np.arange(3)).reshape(-1)
        self.size = n = len(self.free_dofs)
        where = np.full(3 * n_verts, -1, dtype=np.int64)
        where[self.free_dofs] = np.arange(n)
        # A block's entries couple two free vertices in 3 x 3: found per vertex pair (16 a
        # tet), then spread to the pair's nine unknowns.
        nf = int(free.sum())
        vert = np.full(n_verts, -1, dtype=np.int64)
        vert[free] = np.arange(nf)
        ft = vert[t]
        vi, vj = np.repeat(ft, 4, axis=1).reshape(-1), np.tile(ft, (1, 4)).reshape(-1)
        pair = np.flatnonzero((vi >= 0) & (vj >= 0))            # k * 16 + 4 v + w
        puniq, pinv = _unique_keys(vi[pair] * nf + vj[pair], nf * nf)
        three = np.arange(3)
        shape = (len(puniq), 3, 3)                                 # 9 per distinct pair
        rows = np.broadcast_to((3 * (puniq // max(nf, 1)))[:, None, None]
                               + three[None, :, None], shape).reshape(-1)
        cols = np.broadcast_to((3 * (puniq % max(nf, 1)))[:, None, None]
                               + three[None, None, :], shape).reshape(-1)
        k, vw = pair // 16, pair % 16
        corner = 36 * (vw // 4) + 3 * (vw % 4)                     # (3v) * 12 + 3w
        self._keep = ((144 * k + corner)[:, None, None] + 12 * three[None, :, None]
                      + three[None, None, :]).reshape(-1)
        if template_hessian is not None:
            tpl = sp.coo_matrix(template_hessian)
            tr, tc = where[3 * tpl.row + 2], where[3 * tpl.col + 2]
            ok = (tr >= 0) & (tc >= 0)
            tr, tc, tv = tr[ok], tc[ok], tpl.data[ok]
        else:
            tr = tc = np.zeros(0, dtype=np.int64)
            tv = np.zeros(0)
        # Keys in row-major order: np.unique sorts them into a CSR pattern (indices
        # increasing in each row), the form the factorisation reads.  The whole diagonal
        # is in it for the shift (a fitted h's x and y are in no tet).
        diag = np.arange(n, dtype=np.int64) * (n + 1)
        key = np.concatenate([rows * n + cols, tr * n + tc, diag])
        uniq, inv = _unique_keys(key, n * n)
        self._pos = inv[:len(rows)].reshape(-1, 9)[pinv].reshape(-1)
        self._nnz = len(uniq)
        self._indices = (uniq % max(n, 1)).astype(np.int32)
        self._indptr = np.concatenate([[0], np.cumsum(np.bincount(uniq // max(n, 1),
                                                                  minlength=n))]).astype(np.int32)
        self._diag = inv[len(rows) + len(tr):]
        self._template = np.bincount(inv[len(rows):len(rows) + len(tr)], weights=tv,
                                     minlength=self._nnz)
        self._order = None                     # the factorisation's ordering, found once

    def values(self, blocks: torch.Tensor) -> np.ndarray:
        """(nnz,) float64 entries, in the pattern's CSR order, of the matrix of
        :meth:`matrix`."""
        vals = blocks.detach().cpu().double().numpy().reshape(-1)[self._keep]
        data = self._template + np.bincount(self._pos, weights=vals, minlength=self._nnz)
        if self.size:
            d = data[self._diag]
            data[self._diag] = d + _SHIFT * float(d.mean())
        return data

    def matrix(self, blocks: torch.Tensor) -> sp.csr_matrix:
        """The (size, size) matrix of per-tet ``blocks`` (K, 12, 12) of this mesh's tets
        (:func:`~torch_flatten.symmetric_dirichlet.sd_hessian_blocks`), plus the
        template term and a diagonal shift of ``1e-9`` times the mean diagonal."""
        return sp.csr_matrix((self.values(blocks), self._indices, self._indptr),
                             shape=(self.size, self.size))

    def factor(self, blocks: torch.Tensor):
        """:func:`factor_if_positive_definite` of :meth:`matrix`: a factor whose
        ``solve(b)`` gives the step, or None where the matrix is not positive definite.

        With the extension the matrix is never built: its entries go to ``ldl_factor``
        in this pattern, under a nested dissection ordering found at the first call
        (the pattern is the same at every step), the factorisation and ordering of
        :func:`~torch_flatten.precondition.symmetric_ldl`.
        """
        if ldl_kernels() is None or self.size == 0:
            return factor_if_positive_definite(self.matrix(blocks))
        indptr, indices = torch.from_numpy(self._indptr), torch.from_numpy(self._indices)
        if self._order is None:
            self._order = ldl_order(indptr, indices)
        return ldl_of(indptr, indices, torch.from_numpy(self.values(blocks)), self._order)
