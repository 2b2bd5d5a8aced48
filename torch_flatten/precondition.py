"""Preconditioners for the rest-Laplacian metric ``P = c L + T + eps I`` of the solver.

The Laplacian-preconditioned directions of :mod:`torch_flatten.optim` apply ``P^{-1}`` to
(N, 3) fields: once per L-BFGS / preconditioned step and once per CG iteration of a Newton
step.  Two implementations follow the :class:`Preconditioner` protocol:

- :class:`LUPreconditioner`: the exact inverse, a sparse factor (``L D L^T`` under nested
  dissection with the extension, :class:`SparseLDL`; SuperLU without it).  Cheapest for
  small meshes; its fill grows superlinearly with the mesh (26 M non-zeros at 59k vertices).
- :class:`AMGPreconditioner`: one symmetric V-cycle of smoothed-aggregation algebraic
  multigrid (``pyamg``) on the scalar matrix, applied to x, y and z.  Linear set-up and
  application cost; an approximation of ``P^{-1}`` that is symmetric positive definite, so
  CG stays valid.

:func:`make_preconditioner` picks one by name, ``"auto"`` by the number of vertices
(:data:`AMG_MIN_VERTS`, :data:`NEWTON_AMG_MIN_VERTS` for projected Newton;
``docs/solver.md`` has the crossover measurements).
"""
from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from scipy.sparse.csgraph import connected_components

from .errors import ArgumentError

__all__ = ["Preconditioner", "LUPreconditioner", "AMGPreconditioner", "PRECONDITIONERS",
           "AMG_MIN_VERTS", "NEWTON_AMG_MIN_VERTS", "check_preconditioner", "choose_preconditioner",
           "make_preconditioner", "symmetric_splu", "symmetric_ldl", "ldl_kernels", "ldl_order",
           "ldl_of", "SparseLDL", "dense_rows", "symmetric_vcycle"]

#: ``"auto"`` uses algebraic multigrid from this many rows (vertices) of ``P`` on, for
#: the first-order directions (L-BFGS, ``"preconditioned"``), which apply it once a step.
AMG_MIN_VERTS = 50_000

#: The same threshold for projected Newton, whose CG stopping rule allows for a V-cycle
#: (:data:`torch_flatten.optim.MODEL_STOP`): from here on AMG is the cheaper whole solve.
NEWTON_AMG_MIN_VERTS = 4_000

PRECONDITIONERS = ("auto", "lu", "amg")


@runtime_checkable
class Preconditioner(Protocol):
    """An approximation of ``P^{-1}``, symmetric positive definite, set up from ``P``.

    ``name`` labels it (``"lu"``, ``"amg"``); ``exact`` says whether ``solve`` is
    ``P^{-1}`` itself rather than an approximation; ``solve(b)`` maps an (N, 3) float64
    array to the (N, 3) float64 array ``P^{-1} b`` (or its approximation), one column per
    coordinate.  The same ``b`` gives the same result, bitwise.
    """

    name: str
    exact: bool

    def solve(self, b: np.ndarray) -> np.ndarray: ...


def symmetric_splu(m: sp.spmatrix):
    """SuperLU of a symmetric ``m`` in symmetric mode: a minimum-degree ordering of
    ``m + m^T`` (less fill than the default column ordering) and the diagonal taken as
    pivot, so that without a zero pivot it is ``L D L^T`` under one symmetric
    permutation.  Raises RuntimeError where ``m`` is exactly singular."""
    return spla.splu(sp.csc_matrix(m), permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                     options=dict(SymmetricMode=True))


#: Parts of at most this many vertices end the nested dissection of :func:`symmetric_ldl`
#: (8 to 64 measured on the pipeline's meshes: 8 gave the least fill, 1.07x SuperLU's
#: minimum degree).
ND_LEAF = 8


def dense_rows(m: sp.csr_matrix) -> np.ndarray:
    """Rows with many more non-zeros than the others (over 16 times the median, and over
    64): the fitted-``h`` row of the template term, which couples to every fetal and
    maternal vertex.  Orderings and coarsenings set them apart."""
    return _dense_rows(m.indptr)


def _dense_rows(indptr: np.ndarray) -> np.ndarray:
    """:func:`dense_rows` of the CSR pattern ``indptr``."""
    row_nnz = np.diff(indptr)
    return np.flatnonzero(row_nnz > max(64, 16 * int(np.median(row_nnz)) if len(row_nnz)
                                        else 64))


class SparseLDL:
    """``Q A Q^T = L D L^T`` of a symmetric positive definite sparse ``A``: a nested
    dissection ordering ``Q`` (``csrc/ldl_factor``, ``nd_order``; the dense rows last), an
    up-looking factorisation without pivoting (``ldl_factor``), and the solve by
    ``lu_solve`` (``U = D L^T``).  Built by :func:`symmetric_ldl`.

    Attributes
    ----------
    n : rows.
    nnz : non-zeros of the factor as ``lu_solve`` holds it (L and U, diagonals included).
    factor : the arguments of ``lu_solve`` (L, U in CSR, D, the permutations).
    """

    def __init__(self, factor, kernel):
        self.factor, self._kernel = factor, kernel
        self.n = int(factor[6].shape[0])
        self.nnz = int(2 * (factor[1].shape[0] + self.n))

    def solve(self, b: np.ndarray) -> np.ndarray:
        """``A^{-1} b`` for (n,) or (n, q) float64 ``b`` (the shape of ``b``)."""
        b = np.asarray(b, dtype=np.float64)
        if b.ndim == 1:
            return self.solve(b[:, None])[:, 0]
        return _factor_solve(self._kernel, self.factor, b)


def ldl_kernels():
    """``(nd_order, ldl_factor, lu_solve)`` of the extension (CPU), or None without it:
    whether :func:`symmetric_ldl` can factorise at all."""
    return _cpu_kernels("nd_order", "ldl_factor", "lu_solve")


def symmetric_ldl(m: sp.spmatrix) -> "SparseLDL | None":
    """:class:`SparseLDL` of a symmetric ``m`` with the extension, or None: without it,
    or where a pivot is not positive (``m`` not positive definite, by Sylvester's law of
    inertia: the factorisation does not pivot, so ``D > 0`` exactly when ``m`` is
    positive definite; up to rounding where it is nearly singular)."""
    if ldl_kernels() is None:
        return None
    m = sp.csr_matrix(m)
    if m.shape[0] == 0:
        return None
    indptr, indices = _tensor(m.indptr), _tensor(m.indices)
    return ldl_of(indptr, indices, _tensor(m.data.astype(np.float64)),
                  ldl_order(indptr, indices))


def ldl_order(indptr, indices):
    """The elimination order of :func:`symmetric_ldl` for a CSR pattern (CPU tensors,
    int32 or int64): nested dissection (``nd_order``, parts of :data:`ND_LEAF`), the
    dense rows (:func:`dense_rows`) last; (n,) int64.  Needs the extension."""
    nd = ldl_kernels()[0]
    return nd(indptr, indices, _tensor(_dense_rows(indptr.numpy()).astype(np.int64)), ND_LEAF)


def ldl_of(indptr, indices, data, order) -> "SparseLDL | None":
    """:class:`SparseLDL` of the symmetric CSR matrix (``indptr``, ``indices``, float64
    ``data``, CPU tensors) under ``order``, or None where a pivot is not positive (see
    :func:`symmetric_ldl`).  Needs the extension."""
    _, ldl, solve = ldl_kernels()
    *factor, info = ldl(indptr, indices, data, order)
    return SparseLDL(tuple(factor), solve) if int(info) < 0 else None


class LUPreconditioner:
    """Exact ``P^{-1}`` by a sparse factorisation.

    With the extension, ``L D L^T`` under a nested dissection ordering
    (:func:`symmetric_ldl`, ``csrc/ldl_factor``), solved by ``lu_solve``
    (``csrc/lu_solve``: the three columns in one pass over the factor, about twice as fast
    as SuperLU's solve); at 6,300 tets the ordering and factorisation take about half of
    SuperLU's time with the conversion of its factor.  Without the extension (or should
    ``P`` not factorise so), SuperLU in symmetric mode (:func:`symmetric_splu`): a
    minimum-degree ordering of ``P + P^T``, the diagonal taken as pivot.  The two agree to
    rounding.

    Parameters
    ----------
    m : (N, N) symmetric positive definite sparse matrix.

    Attributes
    ----------
    nnz : non-zeros of the factor (L and U, diagonals included).
    """

    name = "lu"
    exact = True

    def __init__(self, m: sp.spmatrix):
        self.n = m.shape[0]
        self._kernel = _lu_solve_kernel() if self.n > 0 else None
        ldl = None if self._kernel is None else symmetric_ldl(m)
        if ldl is not None:
            self.nnz, self._factor = ldl.nnz, ldl.factor
            return
        lu = symmetric_splu(m)
        self.nnz = int(lu.L.nnz + lu.U.nnz)
        if self._kernel is None:
            self._lu = lu
        else:                                 # the factor in CSR for the compiled solve
            self._factor = _lu_factor_tensors(lu)

    @property
    def factor_tensors(self):
        """The factor as the arguments of the compiled ``lu_solve`` (L and U in CSR, U's
        diagonal, the two permutations), or None without the extension."""
        return None if self._kernel is None else self._factor

    def solve(self, b: np.ndarray) -> np.ndarray:
        """(N, 3) ``P^{-1} b`` of (N, 3) float64 ``b``."""
        b = np.asarray(b, dtype=np.float64)
        if self._kernel is None:
            return self._lu.solve(b)
        return _factor_solve(self._kernel, self._factor, b)


class AMGPreconditioner:
    """One V-cycle of smoothed-aggregation multigrid (``pyamg``) per application.

    The hierarchy is built once on the scalar matrix (standard aggregation, symmetric
    strength, Jacobi-smoothed prolongation with Gershgorin weights, near-null space the
    constants; no random start, so the set-up is deterministic).  A V-cycle starts from
    zero, pre-smooths with ``sweeps`` forward Gauss-Seidel sweeps, post-smooths with as
    many backward ones (the adjoint, so the cycle is a symmetric operator) and solves the
    coarsest level exactly (dense).  The three columns
    share the restriction, prolongation and residual products.

    Rows with many more non-zeros than the others (the fitted-``h`` row of the template
    term couples to every fetal and maternal vertex) would make the coarse levels dense.
    They are split off: with ``P = [[A, C], [C^T, D]]`` and ``M`` the V-cycle for ``A``,
    ``solve`` applies the exact inverse of ``[[M^{-1}, C], [C^T, D]]`` through its Schur
    complement ``D - C^T M C``, which is again symmetric positive definite.

    Parameters
    ----------
    m : (N, N) symmetric positive definite sparse matrix.
    sweeps : Gauss-Seidel sweeps before and after the coarse correction, per level.
    max_coarse : the coarsest level has at most about this many rows.
    options : further keyword arguments of ``pyamg.smoothed_aggregation_solver``
        (``strength``, ``smooth``, ...), overriding the defaults above.

    Raises
    ------
    ArgumentError
        ``sweeps`` or ``max_coarse`` not an integer >= 1.
    """

    name = "amg"
    exact = False

    def __init__(self, m: sp.spmatrix, *, sweeps: int = 1, max_coarse: int = 64, **options):
        import pyamg                        # set-up only: a small import, kept lazy
        for key, v in (("sweeps", sweeps), ("max_coarse", max_coarse)):
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
                raise ArgumentError(key, f"must be an integer >= 1, got {v!r}")
        m = _sorted_csr(m)
        self.n = m.shape[0]
        self.sweeps = int(sweeps)
        self.dense = dense_rows(m)
        a = self._split(m)
        # Gershgorin ("local") weights for the prolongation smoother: the default global
        # weight comes from a spectral-radius estimate started from a random vector.
        sa = dict(symmetry="hermitian", max_coarse=int(max_coarse), coarse_solver="pinv",
                  smooth=("jacobi", {"omega": 4.0 / 3.0, "weighting": "local"}),
                  presmoother=("gauss_seidel", {"sweep": "forward"}),
                  postsmoother=("gauss_seidel", {"sweep": "backward"}))
        sa.update(options)
        # Some pyamg options (evolution strength, diagonal weights) estimate a spectral
        # radius from np.random's global generator: seed it for the set-up, then restore it.
        state = np.random.get_state()
        np.random.seed(0)
        try:
            if options:
                ml = pyamg.smoothed_aggregation_solver(a, **sa)
                self.levels = [(lv.A.tocsr(), _csr_or_none(getattr(lv, "P", None)),
                                _csr_or_none(getattr(lv, "R", None))) for lv in ml.levels]
            else:
                self.levels = _sa_levels(a, sa)
        finally:
            np.random.set_state(state)
        self._level_tensors, self._cycle = None, None
        self._coarse = _coarse_inverse(self.levels[-1][0].toarray())
        self.operator_complexity = (sum(lv[0].nnz for lv in self.levels)
                                    / max(self.levels[0][0].nnz, 1))
        self._schur(a)

    def _split(self, m):
        """``A``, ``m`` with the rows and columns of :attr:`dense` replaced by its
        diagonal there; keeps the coupling ``C`` and the dense block ``D``."""
        dense = self.dense
        if not dense.size:
            return m
        keep = np.ones(self.n)
        keep[dense] = 0.0
        kd = sp.diags(keep)
        a = (kd @ m @ kd + sp.diags(m.diagonal() * (1.0 - keep))).tocsr()
        self._c = (kd @ m[:, dense]).tocsr()          # (N, k), zero on the dense rows
        self._d = m[dense][:, dense].toarray()        # (k, k)
        return a

    def _schur(self, a):
        """The Schur complement ``D - C^T M C`` of the dense rows, factorised."""
        if not self.dense.size:
            return
        self._w = self._low_rank_columns(a)
        s = self._d - self._c.T @ self._w
        try:
            self._s_chol = np.linalg.cholesky(0.5 * (s + s.T))
        except np.linalg.LinAlgError:
            # A V-cycle too rough for the coupling: drop it (block-diagonal, still SPD).
            self._c = sp.csr_matrix(self._c.shape)
            self._w = np.zeros_like(self._w)
            self._s_chol = np.linalg.cholesky(self._d)
        self._ct = self._c.T.tocsr()               # C^T once: a transpose per solve costs
        self._ct.sort_indices()                    # more than its product

    @property
    def cycle_tensors(self):
        """:meth:`solve` as the arguments of the compiled Newton CG's ``newton_pcg_amg``
        (``csrc/newton_pcg/newton_pcg.h``): the levels above the coarsest, nine CSR tensors
        a level (A, P, R), the coarsest level's inverse, the dense rows, ``C^T`` in CSR,
        ``M C``, the Schur complement's Cholesky factor and the sweeps; or None without the
        extension or where a level is not a CSR the kernels take.  Made on first use and
        kept (a hierarchy does not change)."""
        if _vcycle_kernels() is None:
            return None
        if self._cycle is None:
            self._cycle = self._cycle_arguments() or False
        return self._cycle or None

    def _cycle_arguments(self):
        import torch
        levels = self._kernel_levels()
        k = len(self.dense)
        ct = self._ct if k else sp.csr_matrix(                 # no dense rows: C^T of none
            (np.zeros(0), np.zeros(0, np.int32), np.zeros(1, np.int32)), shape=(0, self.n))
        if levels is False or not _csr_ok(ct):
            return None

        def dense(a):
            return _tensor(np.ascontiguousarray(a, dtype=np.float64))
        return ([t for level in levels for m in level for t in m], dense(self._coarse),
                torch.from_numpy(np.asarray(self.dense, dtype=np.int64)), *_csr_tensors(ct),
                dense(self._w if k else np.zeros((self.n, 0))),
                dense(self._s_chol if k else np.zeros((0, 0))), self.sweeps)

    def _kernel_levels(self):
        """The levels above the coarsest as the kernels' tensors (:func:`_level_tensors`),
        made once; False where a level is not a CSR they take."""
        if self._level_tensors is None:
            tensors = _level_tensors(self.levels[:-1])
            self._level_tensors = False if tensors is None else tensors
        return self._level_tensors

    def reweighted(self, m: sp.spmatrix) -> "AMGPreconditioner":
        """The same V-cycle for a new matrix ``m`` of the same size and sparsity: this
        hierarchy's aggregates, prolongations and restrictions kept, only the levels'
        Galerkin products ``R A P``, the coarsest inverse and the dense-row split redone
        (a fraction of a new set-up; the Newton direction's Hessian-weighted metric).

        Parameters
        ----------
        m : (N, N) symmetric positive definite sparse matrix.
        """
        new = AMGPreconditioner.__new__(AMGPreconditioner)
        new.n, new.sweeps, new.dense = self.n, self.sweeps, self.dense
        new.operator_complexity = self.operator_complexity
        m = _sorted_csr(m)
        if m.shape != (self.n, self.n):
            raise ArgumentError("m", f"must be ({self.n}, {self.n}), got {m.shape}")
        a = new._split(m)
        fine = a
        levels = []
        for _, p, r in self.levels[:-1]:
            a.sort_indices()
            levels.append((a, p, r))
            a = (r @ a @ p).tocsr()
        a.sort_indices()
        levels.append((a, None, None))
        new.levels, new._level_tensors, new._cycle = levels, None, None
        new._coarse = _coarse_inverse(a.toarray())
        new._schur(fine)
        return new

    def _low_rank_columns(self, a):
        """(N, k) ``M C``.  ``M`` acts on the connected components of ``A`` separately,
        so dense columns whose supports lie in disjoint components share one V-cycle."""
        _, comp = connected_components(a, directed=False)
        c = self._c.tocsc()
        w = np.zeros((self.n, c.shape[1]))
        groups = []                                        # [(columns, components used)]
        for j in range(c.shape[1]):
            comps = set(comp[c.indices[c.indptr[j]:c.indptr[j + 1]]].tolist())
            for cols, used in groups:
                if not (comps & used):
                    cols.append(j)
                    used |= comps
                    break
            else:
                groups.append(([j], comps))
        for cols, _ in groups:
            mc = self._vcycle(np.asarray(c[:, cols].sum(axis=1)))[:, 0]
            for j in cols:
                rows = np.isin(comp, comp[c.indices[c.indptr[j]:c.indptr[j + 1]]])
                w[rows, j] = mc[rows]
        return w

    def _vcycle(self, b: np.ndarray) -> np.ndarray:
        """One V-cycle from zero for (n, q) ``b``; returns (n, q) float64.  The compiled
        path takes the levels' arrays as tensors made once (the same cycle as
        :func:`symmetric_vcycle`'s, without converting them at every application)."""
        kernels = _vcycle_kernels()
        if kernels is not None and 0 < np.shape(b)[1] <= 16 and self._kernel_levels() is not False:
            return _vcycle_compiled(kernels, self._level_tensors,
                                    lambda r: self._coarse @ r, b, self.sweeps)
        return symmetric_vcycle(self.levels[:-1], lambda r: self._coarse @ r, b, self.sweeps)

    def solve(self, b: np.ndarray) -> np.ndarray:
        """(N, 3) approximation of ``P^{-1} b`` for (N, 3) float64 ``b``."""
        b = np.asarray(b, dtype=np.float64)
        if b.ndim == 1:
            return self.solve(b[:, None])[:, 0]
        if not self.dense.size:
            return self._vcycle(b)
        bi = b.copy()
        bi[self.dense] = 0.0
        u = self._vcycle(bi)
        rhs = b[self.dense] - self._ct @ u
        y = np.linalg.solve(self._s_chol.T, np.linalg.solve(self._s_chol, rhs))
        if y.shape[0] == 1:
            # One dense row (a fitted h): w y is an outer product, the numbers of the
            # matrix product, taken column by column into u (the cycle's own array).
            w = self._w[:, 0]
            for j in range(u.shape[1]):
                u[:, j] -= w * y[0, j]
        else:
            u = u - self._w @ y
        u[self.dense] = y
        return u


def _sa_levels(a: sp.csr_matrix, sa: dict, max_levels: int = 10):
    """pyamg's ``smoothed_aggregation_solver(a, **sa)`` hierarchy (its default strength,
    aggregation, candidates and ``max_levels``) as ``[(A, P, R), ...]`` in CSR, the same
    matrices to the bit, built one coarse level per call.

    In one call, each coarse level's Galerkin product is a BSR matrix that scipy does not
    mark canonical, and the Jacobi smoother's ``abs`` of it then runs scipy's BSR
    ``sum_duplicates``, a Python loop over its entries (scipy 1.17): 37 % of the set-up at
    289k tets.  Here a coarse level's strength and aggregates are found from the product
    as it comes, as the one call finds them, and pyamg smooths the prolongation of a
    canonical copy (the matrix the loop would have made: sorted, nothing to sum).
    """
    import pyamg
    from pyamg.aggregation.aggregate import standard_aggregation
    from pyamg.strength import symmetric_strength_of_connection
    opts = dict(sa, max_levels=2)
    max_coarse = sa["max_coarse"]
    levels, fine, cand = [], a, None
    while True:
        if levels:
            product = fine
            fine = product.tocsr()
            fine.sum_duplicates()
            fine.sort_indices()
            if fine.shape[0] <= max_coarse or len(levels) + 1 >= max_levels:
                break
            strength = symmetric_strength_of_connection(product)
            agg, _ = standard_aggregation(strength)
            fine = fine.tobsr(blocksize=(1, 1))
            ml = pyamg.smoothed_aggregation_solver(
                fine, B=cand, improve_candidates=None,
                strength=("predefined", {"C": strength}),
                aggregate=("predefined", {"AggOp": agg}), **opts)
        else:
            ml = pyamg.smoothed_aggregation_solver(fine, **opts)
        if len(ml.levels) == 1:
            break
        top, below = ml.levels
        levels.append((top.A.tocsr(), _csr_or_none(top.P), _csr_or_none(top.R)))
        fine, cand = below.A, below.B
    levels.append((fine.tocsr(), None, None))
    return levels


def symmetric_vcycle(levels, coarse_solve, b: np.ndarray, sweeps: int = 1) -> np.ndarray:
    """One V-cycle from zero for (n, q) ``b``: ``sweeps`` forward Gauss-Seidel sweeps on
    the way down, ``coarse_solve`` on the coarsest level, as many backward sweeps on the
    way up (the adjoint, so the cycle is a symmetric operator).

    With the compiled kernels (``csrc/amg_vcycle``) each level is two calls that treat
    the q columns in one pass over the matrices; without them, pyamg's Gauss-Seidel per
    column and scipy's products.  The two agree to rounding (the same operations in the
    same order; ``tests/test_precondition.py``).

    Parameters
    ----------
    levels : ``[(A, P, R), ...]`` from the finest level down, all but the coarsest: CSR
        ``A`` with sorted indices, prolongation ``P`` to the level and restriction ``R``
        from it (CSR for the compiled path; other sparse formats take the Python one).
    coarse_solve : maps the (n_c, q) coarsest right-hand side to its solution.
    b : (n, q) float64.

    Returns
    -------
    (n, q) C-contiguous float64.
    """
    kernels = _vcycle_kernels()
    if kernels is not None and 0 < np.shape(b)[1] <= 16:
        tensors = _level_tensors(levels)
        if tensors is not None:
            return _vcycle_compiled(kernels, tensors, coarse_solve, b, sweeps)
    return _vcycle_python(levels, coarse_solve, b, sweeps)


def _cpu_kernels(*names):
    """The extension's CPU kernels ``names``, or None unless all of them are there."""
    import torch

    from . import _ext
    kernels = tuple(_ext.kernel(name, torch.device("cpu")) for name in names)
    return None if any(k is None for k in kernels) else kernels


def _lu_solve_kernel():
    """The extension's ``lu_solve`` (CPU), or None without it."""
    k = _cpu_kernels("lu_solve")
    return None if k is None else k[0]


def _lu_factor_tensors(lu):
    """SuperLU's ``Pr A Pc = L U`` as the arguments of ``lu_solve``: the strictly lower
    part of L and the strictly upper part of U in CSR (int32 indices where they fit:
    half the index traffic), U's diagonal, and ``perm_r``, ``perm_c`` (int64)."""
    import torch
    n = lu.shape[0]
    index = np.int32 if lu.L.nnz + lu.U.nnz < 2 ** 31 - 1 else np.int64
    lp, li, lx, _ = _strict_csr(lu.L, n)          # L's unit diagonal is implied
    up, ui, ux, diag = _strict_csr(lu.U, n)
    arrays = (lp.astype(index), li.astype(index), lx, up.astype(index), ui.astype(index), ux,
              diag, np.asarray(lu.perm_r, dtype=np.int64), np.asarray(lu.perm_c, dtype=np.int64))
    return tuple(torch.from_numpy(np.ascontiguousarray(a)) for a in arrays)


def _strict_csr(m, n):
    """``(indptr, indices, data, diagonal)``: the CSR arrays of ``m`` (n x n) without its
    diagonal, column indices sorted, and the diagonal (one transpose and masks, about
    half the time of ``sp.tril`` / ``sp.triu``)."""
    m = sp.csr_matrix(m)
    if not m.has_sorted_indices:
        m.sort_indices()
    counts = np.diff(m.indptr)
    rows = np.repeat(np.arange(n, dtype=m.indices.dtype), counts)
    on = m.indices == rows
    diag = np.zeros(n)
    diag[m.indices[on]] = m.data[on]
    indptr = np.zeros(n + 1, dtype=np.int64)
    np.cumsum(counts - np.bincount(rows[on], minlength=n), out=indptr[1:])
    off = ~on
    return (indptr, np.ascontiguousarray(m.indices[off]),
            np.ascontiguousarray(m.data[off], dtype=np.float64), diag)


def _factor_solve(kernel, factor, b: np.ndarray) -> np.ndarray:
    """``lu_solve`` of the float64 ``b`` with ``factor`` (its arguments), in scipy for the
    shapes the kernel does not take (not (n, q), or q over 16)."""
    if b.ndim != 2 or b.shape[1] > 16:
        return _lu_reference_solve(factor, b)
    return kernel(*factor, _tensor(np.ascontiguousarray(b))).numpy()


def _lu_reference_solve(factor, b):
    """``lu_solve`` in scipy: the same substitutions, for shapes the kernel does not take."""
    lp, li, lx, up, ui, ux, d, pr, pc = (t.numpy() for t in factor)
    n = d.shape[0]
    lower = sp.csr_matrix((lx, li, lp), shape=(n, n)) + sp.identity(n, format="csr")
    upper = sp.csr_matrix((ux, ui, up), shape=(n, n)) + sp.diags(d, format="csr")
    w = np.empty_like(b)
    w[pr] = b
    w = spla.spsolve_triangular(lower, w, lower=True, unit_diagonal=True)
    w = spla.spsolve_triangular(upper, w, lower=False)
    return w[pc]


def _vcycle_kernels():
    """``(amg_smooth_down, amg_smooth_up)`` of the extension, or None without it."""
    return _cpu_kernels("amg_smooth_down", "amg_smooth_up")


def _csr_ok(m) -> bool:
    return (sp.issparse(m) and m.format == "csr" and m.data.dtype == np.float64
            and m.indptr.dtype in (np.int32, np.int64) and m.indices.dtype == m.indptr.dtype)


def _tensor(a: np.ndarray):
    """``a`` as a tensor sharing its memory, or a copy of it when it is read-only
    (``torch.from_numpy`` warns on those)."""
    import torch
    return torch.from_numpy(a if a.flags.writeable else a.copy())


def _csr_tensors(m):
    """The CSR arrays of ``m`` as tensors (:func:`_tensor`)."""
    return tuple(_tensor(a) for a in (m.indptr, m.indices, m.data))


def _level_tensors(levels):
    """``[(A, P, R), ...]`` with each matrix as its three CSR tensors
    (:func:`_csr_tensors`), or None where some matrix is not a CSR the kernels take."""
    if not all(_csr_ok(m) for level in levels for m in level):
        return None
    return [tuple(_csr_tensors(m) for m in level) for level in levels]


def _vcycle_compiled(kernels, levels, coarse_solve, b, sweeps):
    """The V-cycle of :func:`symmetric_vcycle` with the compiled kernels; ``levels`` as
    :func:`_level_tensors` gives them."""
    import torch
    down, up = kernels
    rhs = [_tensor(np.ascontiguousarray(b, dtype=np.float64))]
    xs = []
    for a, _, r in levels:
        x, rc = down(*a, *r, rhs[-1], int(sweeps))
        xs.append(x)
        rhs.append(rc)
    e = torch.from_numpy(np.ascontiguousarray(coarse_solve(rhs[-1].numpy()), dtype=np.float64))
    for (a, p, _), x, bb in zip(reversed(levels), reversed(xs), reversed(rhs[:-1])):
        e = up(*a, *p, x, e, bb, int(sweeps))
    return e.numpy()


def _vcycle_python(levels, coarse_solve, b, sweeps):
    from pyamg import amg_core
    rhs = [np.asfortranarray(b, dtype=np.float64)]
    xs = []
    for a, _, r in levels:
        x = np.zeros_like(rhs[-1], order="F")
        bb = rhs[-1]
        n = a.shape[0]
        for j in range(bb.shape[1]):
            xj, bj = x[:, j], bb[:, j]
            for _ in range(sweeps):
                amg_core.gauss_seidel(a.indptr, a.indices, a.data, xj, bj, 0, n, 1)
        xs.append(x)
        rhs.append(np.asfortranarray(r @ (bb - a @ x)))
    e = coarse_solve(rhs[-1])
    for (a, p, _), x, bb in zip(reversed(levels), reversed(xs), reversed(rhs[:-1])):
        x += p @ e
        n = a.shape[0]
        for j in range(bb.shape[1]):
            xj, bj = x[:, j], bb[:, j]
            for _ in range(sweeps):
                amg_core.gauss_seidel(a.indptr, a.indices, a.data, xj, bj, n - 1, -1, -1)
        e = x
    return np.ascontiguousarray(e)


def _sorted_csr(m) -> sp.csr_matrix:
    """``m`` as float64 CSR with summed duplicates and sorted indices (the compiled
    V-cycle's format and pyamg's Gauss-Seidel order)."""
    m = sp.csr_matrix(m, dtype=np.float64)
    m.sum_duplicates()
    m.sort_indices()
    return m


def _csr_or_none(m):
    """pyamg's prolongation and restriction (BSR) as CSR, or None at the coarsest level."""
    return None if m is None else _sorted_csr(m)


def _coarse_inverse(a: np.ndarray) -> np.ndarray:
    """Dense inverse of the coarsest matrix: through Cholesky when it is positive
    definite, else the pseudo-inverse (a positive semi-definite one)."""
    from scipy.linalg import cho_factor, cho_solve
    try:
        return cho_solve(cho_factor(a, lower=True), np.eye(len(a)))
    except np.linalg.LinAlgError:
        return np.linalg.pinv(a, hermitian=True)


def check_preconditioner(kind, name: str = "preconditioner") -> str:
    """``kind`` if it is one of :data:`PRECONDITIONERS`, else :class:`ArgumentError`."""
    if not isinstance(kind, str) or kind not in PRECONDITIONERS:
        raise ArgumentError(name, f"must be one of {list(PRECONDITIONERS)}, got {kind!r}")
    return kind


def choose_preconditioner(kind: str, n_rows: int, amg_min_verts: int | None = None) -> str:
    """``"lu"`` or ``"amg"``: ``kind`` itself, or for ``"auto"`` AMG from
    ``amg_min_verts`` rows on (default :data:`AMG_MIN_VERTS`; below it the LU factor is
    cheaper overall)."""
    kind = check_preconditioner(kind)
    if kind == "auto":
        limit = AMG_MIN_VERTS if amg_min_verts is None else amg_min_verts
        return "amg" if n_rows >= limit else "lu"
    return kind


def make_preconditioner(kind: str, m: sp.spmatrix, amg_min_verts: int | None = None,
                        size: int | None = None) -> Preconditioner:
    """The preconditioner ``kind`` (``"auto"``, ``"lu"``, ``"amg"``) set up from ``m``.

    ``amg_min_verts``: as :func:`choose_preconditioner`; ``size``: the rows ``"auto"``
    decides by (default all of ``m``; for a batch, its largest mesh: the matrix is block
    diagonal, and the LU's fill and the V-cycle's quality are those of its blocks).
    """
    n = m.shape[0] if size is None else int(size)
    return {"lu": LUPreconditioner, "amg": AMGPreconditioner}[
        choose_preconditioner(kind, n, amg_min_verts)](m)
