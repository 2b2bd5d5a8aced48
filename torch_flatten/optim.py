"""FlipFreeGD: gradient descent whose every step is bounded by the flip-free cubic bound.

Each iteration: gradient -> descent direction ``p`` (plain, Laplacian-preconditioned or
L-BFGS in the Laplacian metric) -> per-tet bound ``t_k`` (the smallest positive root of
``det(X_k B + t P_k B)``, :func:`torch_flatten.ops.flip_free_step`) -> per-mesh step
``t = min(t0, fraction * min_k t_k)`` -> Armijo backtracking.  The energy is ``inf`` on
inverted tets, so a step that flips a tet is never accepted.

Meshes of a batch (see :class:`~torch_flatten.energy.FlattenEnergy`) have their own step,
line search, direction memory and convergence.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Optional, Protocol, runtime_checkable

import numpy as np
import scipy.sparse as sp
import torch

from . import ops, precondition
from .energy import WeightedLaplacian, per_mesh_sum
from .errors import ArgumentError
from .local_solve import LocalSolver
from .newton_system import NewtonSystem, hessian_blocks
from .precondition import (AMGPreconditioner, LUPreconditioner, check_preconditioner,
                           make_preconditioner)
from .threads import one_blas_thread

__all__ = ["FlipFreeGD", "Direction", "DirectionContext", "GradientDirection", "LaplacianDirection", "LBFGSDirection",
           "NewtonDirection", "energy_closure",
           "make_direction", "DIRECTIONS", "FORCING", "MODEL_STOP"]


# ---- the direction contract --------------------------------------------------------------
@dataclass
class DirectionContext:
    """What :class:`FlipFreeGD` hands a direction in ``setup``.

    Attributes
    ----------
    vert_mesh : (N,) int64 mesh index of each vertex.
    n_meshes : number of meshes B.
    laplacian : (N, N) rest Laplacian (scipy); set when ``direction.needs_laplacian``,
        except for a direction with ``lazy_laplacian`` given an energy and no Laplacian:
        then None until :meth:`rest_laplacian` builds it.
    vert_weight : (N,) float64 numpy template weights (zeros without a template term).
    template_hessian : (N, N) Hessian of the template term in z (scipy), or None (then
        ``2 diag(vert_weight)``).
    energy : the :class:`~torch_flatten.energy.FlattenEnergy`; set when
        ``direction.needs_energy``.
    fixed : (F,) int64 numpy indices of vertices that do not move, or None.
    preconditioner : how the Laplacian directions apply ``P^{-1}``: ``"auto"``, ``"lu"``
        or ``"amg"`` (:func:`torch_flatten.precondition.make_preconditioner`).
    tol : the gradient norm at which the solver stops (0: no such rule); an inexact
        direction need not be solved much below it.
    """

    vert_mesh: torch.Tensor
    n_meshes: int
    laplacian: Optional[sp.spmatrix] = None
    vert_weight: Optional[np.ndarray] = None
    template_hessian: Optional[sp.spmatrix] = None
    energy: Optional[object] = None
    fixed: Optional[np.ndarray] = None
    preconditioner: str = "auto"
    tol: float = 0.0

    def rest_laplacian(self) -> sp.spmatrix:
        """(N, N) ``laplacian``, built from ``energy`` on the first call where it was left
        None (a direct Newton solve never needs it)."""
        if self.laplacian is None:
            if self.energy is None:
                raise ArgumentError("laplacian", "the direction needs the rest laplacian")
            self.laplacian = self.energy.laplacian()
        return self.laplacian


@runtime_checkable
class Direction(Protocol):
    """A descent direction for :class:`FlipFreeGD`.

    ``name`` labels it; ``unit_step`` says whether the first trial step is 1 (a
    Newton-like scale) rather than the flip-free bound; ``needs_laplacian`` /
    ``needs_energy`` say which :class:`DirectionContext` fields ``setup`` reads.
    ``__call__(x, g)`` returns the (N, 3) direction at positions ``x`` with gradient
    ``g``; ``update(s, y, accepted)`` sees every step ``s``, gradient change ``y`` and the
    (B,) bool meshes that accepted it; ``reset(meshes)`` forgets the memory of (B,) bool
    meshes.  ``timings`` (seconds by phase) is read by the profile, when present.
    ``expand_step`` (optional, default False) lets the line search double an accepted
    unit step while the energy keeps falling (:meth:`FlipFreeGD._expand`).
    ``lazy_laplacian`` (optional, default False) says that ``setup`` reads the Laplacian
    through :meth:`DirectionContext.rest_laplacian`, so an energy's is built only if used.
    """

    name: str
    unit_step: bool
    needs_laplacian: bool
    needs_energy: bool

    def setup(self, ctx: DirectionContext) -> None: ...

    def __call__(self, x: torch.Tensor, g: torch.Tensor) -> torch.Tensor: ...

    def update(self, s: torch.Tensor, y: torch.Tensor, accepted: torch.Tensor) -> None: ...

    def reset(self, meshes: torch.Tensor) -> None: ...


# ---- directions --------------------------------------------------------------------------
class GradientDirection:
    """The paper's direction: the negative gradient, scaled to unit norm per mesh.

    The first trial step is ``fraction`` of the flip-free bound, halved until the energy
    decreases (as in the authors' code).
    """

    name = "gd"
    unit_step = False
    needs_laplacian = False
    needs_energy = False

    def setup(self, ctx: DirectionContext):
        self.ctx = ctx

    def __call__(self, x, g):
        n = torch.sqrt(per_mesh_sum(g * g, self.ctx.vert_mesh, self.ctx.n_meshes))
        return -g / torch.clamp(n, min=1e-300)[self.ctx.vert_mesh, None]

    def update(self, s, y, accepted):
        pass

    def reset(self, meshes):
        pass


class LaplacianDirection:
    """Gradient preconditioned by the rest-pose Dirichlet Laplacian (a Sobolev gradient).

    ``P = c L + T`` with ``L = sum_k lambda V_k G_k G_k^T`` and ``T`` the template term's
    Hessian in z (``2 diag(A)`` for a fixed ``h``); ``c = 8`` is the symmetric Dirichlet
    Hessian at the identity for stretches, so the natural first trial step is 1.  One
    factorisation serves all three coordinates (``T`` is small next to ``c L`` and only
    keeps z regular): it halves the set-up and the solves against a separate x/y factor,
    for a few more CG iterations (``docs/solver.md``).  ``P^{-1}`` is applied by the
    preconditioner that ``ctx.preconditioner`` names (:mod:`torch_flatten.precondition`:
    an exact sparse LU factor, or one algebraic-multigrid V-cycle for large meshes);
    fixed vertices get identity rows.

    Parameters
    ----------
    scale : the factor ``c``.
    """

    name = "preconditioned"
    unit_step = True
    needs_laplacian = True
    lazy_laplacian = True
    needs_energy = False

    def __init__(self, scale: float = 8.0):
        self.scale = scale

    def setup(self, ctx: DirectionContext):
        self.ctx = ctx
        self.timings = {}
        t0 = time.perf_counter()
        n = ctx.vert_mesh.shape[0]
        self._tpl, self._eps = _template_hessian(ctx, n), None
        self._largest = (n if ctx.n_meshes == 1 else
                         int(torch.bincount(ctx.vert_mesh.cpu(), minlength=ctx.n_meshes).max()))
        self._precond = None
        if not self._defer_factorisation(ctx):
            self._factorise()
        self._tick("factorisation", t0)

    def _defer_factorisation(self, ctx) -> bool:
        """Whether ``setup`` leaves the factorisation to the first ``P^{-1}``."""
        return False

    def _factorise(self):
        lap = self.ctx.rest_laplacian() * self.scale
        self._precond = make_preconditioner(self.ctx.preconditioner, self._metric(lap),
                                            self._amg_min_verts(), size=self._largest)

    @property
    def preconditioner(self):
        """``P`` (:mod:`torch_flatten.precondition`), factorised on first use."""
        if self._precond is None:
            t0 = time.perf_counter()
            self._factorise()
            self._tick("factorisation", t0)
        return self._precond

    @preconditioner.setter
    def preconditioner(self, value):
        self._precond = value

    def _metric(self, lap):
        """``P = lap + T + eps I`` (identity rows at fixed vertices), CSR."""
        n = lap.shape[0]
        if self._eps is None:                 # x/y translations are free: keep P regular
            self._eps = 1e-9 * float((self.ctx.rest_laplacian().diagonal() * self.scale).mean())
        m = (lap + self._tpl + sp.diags(np.full(n, self._eps))).tocsr()
        if self.ctx.fixed is not None:
            m = _identity_rows(m, self.ctx.fixed)
        return m

    def _amg_min_verts(self):
        """Where ``"auto"`` switches from LU to AMG for this direction."""
        return precondition.AMG_MIN_VERTS

    def _tick(self, phase, t0):
        self.timings[phase] = self.timings.get(phase, 0.0) + time.perf_counter() - t0

    def apply_inverse(self, g):
        """``P^{-1} g`` for (N, 3) ``g`` (solved on the CPU, returned on g's device; an
        approximation of it with ``"amg"``)."""
        t0 = time.perf_counter()
        a = g.detach().cpu().double().numpy()
        out = torch.from_numpy(self.preconditioner.solve(a)).to(device=g.device, dtype=g.dtype)
        self._tick("preconditioner", t0)
        return out

    def __call__(self, x, g):
        return -self.apply_inverse(g)

    def _dot(self, a, b):
        """(B,) per-mesh inner products of (N, 3) fields, in float64.

        torch's own product and sum, not ``torch.dot``: BLAS (MKL) threads its dot from a
        few thousand entries, and with two threads on a busy machine its workers' spinning
        cost 0.47 s of CPU in a 0.2 s relax of 8k tets (one thread: 3 ms).
        """
        if self.ctx.n_meshes == 1 and a.dtype == torch.float64 and b.dtype == torch.float64:
            return (a.reshape(-1) * b.reshape(-1)).sum().reshape(1)
        return _mesh_sum((a * b).double(), self.ctx.vert_mesh, self.ctx.n_meshes)

    def _per_vertex(self, c):
        """(B,) per-mesh values broadcast against (N, 3) fields."""
        return _per_vertex(c, self.ctx.vert_mesh, self.ctx.n_meshes)

    def update(self, s, y, accepted):
        pass

    def reset(self, meshes):
        pass


class LBFGSDirection(LaplacianDirection):
    """L-BFGS with the Laplacian metric ``P^{-1}`` as initial inverse Hessian.

    The fixed Laplacian does not see rotations; the curvature pairs ``(s, y)`` learn them.
    The initial inverse Hessian is scaled as in Nocedal and Wright (7.20), in the metric:
    ``H0 = gamma P^{-1}`` with ``gamma = s.y / y.P^{-1}y`` of the newest pair (1 before
    the first), which makes the direction independent of ``scale`` after the first step
    and saves 10-30 % of the iterations against a fixed ``H0 = P^{-1}``.  ``P^{-1}y``
    costs no extra solve: the solve is applied to ``g`` (not to the two-loop's ``q``) and
    ``P^{-1}y_k = P^{-1}g_{k+1} - P^{-1}g_k`` is kept with its pair.  Inner products are
    taken per mesh, so the meshes of a batch stay independent; a single mesh takes plain
    reductions instead of the per-mesh scatter (``_dot``), a fixed cost per product that
    matters on small meshes.

    Parameters
    ----------
    memory : number of curvature pairs kept.
    scale : as in :class:`LaplacianDirection` (the first step's metric).
    """

    name = "lbfgs"

    def __init__(self, memory: int = 8, scale: float = 8.0):
        super().__init__(scale)
        self.memory = memory

    def setup(self, ctx):
        super().setup(ctx)
        self.pairs = []                       # list of (s, y, P^{-1} y, rho (B,))
        self.gamma = None                     # (B,) scale of H0, None before the first pair
        self._pending = None                  # (s, y, accepted) until P^{-1} g_new is known
        self._pg = None                       # P^{-1} g of the last call

    def __call__(self, x, g):
        pg = self.apply_inverse(g)
        if self._pending is not None and self._pg is not None:
            self._store(*self._pending, pg - self._pg)
        self._pending, self._pg = None, pg
        # Two-loop recursion; r tracks P^{-1} q alongside q.
        q, r = g.clone(), pg.clone()
        alphas = []
        for s, y, z, rho in reversed(self.pairs):
            a = self._per_vertex(rho * self._dot(s, q)).to(g.dtype)
            alphas.append(a)
            q.addcmul_(a, y, value=-1)
            r.addcmul_(a, z, value=-1)
        if self.gamma is not None:
            r.mul_(self._per_vertex(self.gamma).to(g.dtype))
        for (s, y, z, rho), a in zip(self.pairs, reversed(alphas)):
            b = self._per_vertex(rho * self._dot(y, r)).to(g.dtype)
            r.addcmul_(a - b, s)
        return r.neg_()

    def update(self, s, y, accepted):
        # The pair is stored at the next call, which solves for P^{-1} g_new.
        self._pending = (s, y, accepted)

    def _store(self, s, y, accepted, z):
        sy = self._dot(s, y)
        ok = accepted & (sy > 1e-12 * torch.sqrt(self._dot(s, s) * self._dot(y, y)))
        if not bool(ok.any()):
            return
        yz = self._dot(y, z)
        ok = ok & (yz > 0)
        if not bool(ok.any()):
            return
        one = torch.ones_like(sy)
        rho = torch.where(ok, 1.0 / torch.where(ok, sy, one), torch.zeros_like(sy))
        gamma = torch.where(ok, sy / torch.where(ok, yz, one), one)
        if self.gamma is not None:
            gamma = torch.where(ok, gamma, self.gamma)
        self.gamma = gamma
        if not bool(ok.all()):
            keep = ok[self.ctx.vert_mesh, None]
            s, y, z = (torch.where(keep, f, 0.0) for f in (s, y, z))
        self.pairs.append((s, y, z, rho))
        if len(self.pairs) > self.memory:
            self.pairs.pop(0)

    def reset(self, meshes):
        """Forget the curvature pairs (and the H0 scale) of ``meshes`` (B,) bool."""
        keep = ~meshes
        kv = keep[self.ctx.vert_mesh, None]
        self.pairs = [(torch.where(kv, s, 0.0), torch.where(kv, y, 0.0), torch.where(kv, z, 0.0),
                       rho * keep) for s, y, z, rho in self.pairs]
        if self.gamma is not None:
            self.gamma = torch.where(keep, self.gamma, torch.ones_like(self.gamma))
        if self._pending is not None:
            s, y, acc = self._pending
            self._pending = (s, y, acc & keep)


#: The default CG forcing constant of :class:`NewtonDirection`, by whether the
#: preconditioner is exact (LU) or not (one AMG V-cycle): 0, the residual test off.
#: CG stops by :data:`MODEL_STOP` instead, which sees the smooth modes that a V-cycle
#: leaves and the 2-norm residual does not (``docs/solver.md``, "Stopping CG").
FORCING = {True: 0.0, False: 0.0}

#: The default model-decrease constant of :class:`NewtonDirection` (Nash and Sofer's
#: truncation test), by whether the preconditioner is exact (LU) or not (AMG).
MODEL_STOP = {True: 0.05, False: 0.02}


class NewtonDirection(LaplacianDirection):
    """Projected Newton: the analytic per-tet eigensystem of the symmetric Dirichlet
    energy, clamped to PSD, solved inexactly by conjugate gradients preconditioned with
    the rest Laplacian (its factorisation reused every iteration).

    The eigensystem (:func:`~torch_flatten.ops.sd_hessian_frames`)
    is computed once per iteration; the Hessian is applied matrix-free (gather, 3x3
    algebra, scatter), so the solve runs on the tensors' device; only the preconditioner
    is a CPU sparse solve.

    Parameters
    ----------
    cg_max : CG iterations per Newton step.
    model_stop : CG stops at iteration ``i`` once ``i (Q_i - Q_{i-1}) / Q_i <=
        model_stop``, where ``Q_i = g.p_i + p_i.H p_i / 2`` is the quadratic model at the
        i-th iterate (Nash and Sofer's truncation test: the last iteration gained less
        than ``model_stop`` times the average one).  ``Q`` comes from CG's own
        recurrence (``Q_i - Q_{i-1} = -alpha_i r.z / 2``), so the test costs nothing.
        It measures the step in the Hessian's own norm, so it sees the smooth,
        large-scale modes that one V-cycle leaves and the 2-norm residual does not.
        Default (None): :data:`MODEL_STOP` of the preconditioner, 0.05 for an exact one
        and 0.02 for an approximate one; 0 turns the test off.
    forcing : ... or at relative residual ``min(0.5, forcing * sqrt(|g| / |g_0|))``.
        Default (None): :data:`FORCING`, 0 (off) for both preconditioners.
    tol_share : ... or once the residual is below ``tol_share * tol`` (``ctx.tol``, the
        solver's gradient tolerance): the next gradient is about the residual, and a
        residual far under the tolerance buys nothing.
    reweight_after : None (default) or an integer: once a step's CG takes this many
        iterations (0: from the first step), every later step preconditions with the
        Hessian-weighted Laplacian instead of the rest one: the stiffness of each tet
        weighted by the mean of its six symmetric-mode eigenvalues (scaling and flips,
        ``lam_sym``), rebuilt from the step's eigensystem (LU refactorised; AMG through
        :meth:`~torch_flatten.precondition.AMGPreconditioner.reweighted`, the rest
        hierarchy's transfers kept).  On strongly bent shapes with AMG it saves CG
        iterations and time (``docs/solver.md``, the end of "Stopping CG"); it is not the
        default yet.
    direct_dofs : 0 (default) or a number of unknowns: on the CPU, where every mesh has
        at most this many free coordinates, each Newton system is assembled and
        factorised (:mod:`torch_flatten.newton_system`) instead of solved by CG: with the
        exact Hessian (twists not clamped) where its sum over the tets is positive
        definite, else the projected one.  ``direct_steps`` then lists, per step, which
        system each mesh used (``"exact"``, ``"projected"``, ``"none"`` without free
        vertices); ``cg_iterations`` reads 0 for those steps.  Local solves use it
        (:class:`~torch_flatten.local_solve.LocalSolver`): on a few hundred vertices a
        CG iteration costs its dispatch, and a factorisation about two of them.
    model_dtype : ``torch.float64`` (default) or ``torch.float32``: the precision of the
        Hessian model, the eigensystem and the CG's products with it, where it is below
        the positions' (float32 in a float64 solve): half the memory traffic of the
        frames and the products, the costliest parts of a Newton iteration on a large
        mesh.  The CG vectors, the template term, the gradient, the line search and the
        flip-free bound stay in the solve's dtype, so the model's rounding changes the
        steps, not the objective, its minimum or the injectivity.  Frames that are not
        finite in float32 (a tet too thin for it) are computed in float64 instead.  The
        direct solve (``direct_dofs``) keeps the solve's dtype.  Not the default: on the
        CPU it saved 3-25 % on most benchmark shapes but cost 18 % on the 250k tube
        (``docs/solver.md``, "Where the remaining time goes"); on a GPU with slow
        float64 it may pay more (not measured).
    """

    name = "newton"
    needs_energy = True
    expand_step = True

    def __init__(self, cg_max: int = 60, forcing: Optional[float] = None, scale: float = 8.0,
                 tol_share: float = 0.3, reweight_after: Optional[int] = None,
                 model_stop: Optional[float] = None, direct_dofs: int = 0,
                 model_dtype: torch.dtype = torch.float64):
        super().__init__(scale)
        self.cg_max, self.forcing_arg, self.tol_share = cg_max, forcing, tol_share
        self.forcing = forcing
        for key, v in (("forcing", forcing), ("model_stop", model_stop)):
            if v is not None:
                _nonnegative(key, v)
        self.model_stop_arg = self.model_stop = model_stop
        if reweight_after is not None and (isinstance(reweight_after, bool) or not isinstance(
                reweight_after, (int, np.integer)) or reweight_after < 0):
            raise ArgumentError("reweight_after", f"must be None or an integer >= 0, got "
                                                  f"{reweight_after!r}")
        self.reweight_after = reweight_after
        if isinstance(direct_dofs, bool) or not isinstance(direct_dofs, (int, np.integer)) \
                or direct_dofs < 0:
            raise ArgumentError("direct_dofs", f"must be an integer >= 0, got {direct_dofs!r}")
        self.direct_dofs = int(direct_dofs)
        self._systems = None
        if model_dtype not in (torch.float32, torch.float64):
            raise ArgumentError("model_dtype", f"must be torch.float32 or torch.float64, got "
                                               f"{model_dtype!r}")
        self.model_dtype = model_dtype

    def _amg_min_verts(self):
        return precondition.NEWTON_AMG_MIN_VERTS

    def _defer_factorisation(self, ctx) -> bool:
        # The direct solve needs no preconditioner; CG builds it if the solve ever falls back.
        return self._systems is not None

    def _newton_systems(self, ctx):
        """One :class:`~torch_flatten.newton_system.NewtonSystem` per mesh when every
        mesh has at most ``direct_dofs`` free coordinates on the CPU, else None."""
        e = ctx.energy
        if self.direct_dofs <= 0 or e.tets.device.type != "cpu":
            return None
        free = np.ones(e.n_verts, dtype=bool)
        if ctx.fixed is not None:
            free[np.asarray(ctx.fixed)] = False
        vm = ctx.vert_mesh.cpu().numpy()
        if 3 * np.bincount(vm[free], minlength=ctx.n_meshes).max(initial=0) > self.direct_dofs:
            return None
        tm = e.tet_mesh.cpu()
        tpl = sp.coo_matrix(_template_hessian(ctx, e.n_verts))
        systems = []
        for b in range(ctx.n_meshes):
            tets_b = torch.nonzero(tm == b).reshape(-1)
            systems.append((tets_b, NewtonSystem(e.tets[tets_b], e.n_verts, free & (vm == b),
                                                 tpl)))
        return systems

    def setup(self, ctx: DirectionContext):
        t0 = time.perf_counter()
        self._systems = self._newton_systems(ctx)
        pattern_s = time.perf_counter() - t0
        super().setup(ctx)
        self.timings["factorisation"] += pattern_s      # the direct solve's set-up
        exact = (precondition.choose_preconditioner(ctx.preconditioner, self._largest,
                                                    self._amg_min_verts()) == "lu")
        self.forcing = self.forcing_arg if self.forcing_arg is not None else FORCING[exact]
        self.model_stop = (self.model_stop_arg if self.model_stop_arg is not None
                           else MODEL_STOP[exact])
        e = ctx.energy
        self.tets, self.rest_inv, self.tet_weight = e.tets, e.rest_inv, e.tet_weight
        # rest_inv and the weights in the model's dtype, where it is below the energy's.
        md = self.model_dtype
        self._model_inputs = ((e.rest_inv.to(md), e.tet_weight.to(md))
                              if md.itemsize < e.rest_inv.dtype.itemsize else None)
        self.template_hv = e.template_hessian_operator()
        self._hv = ops.hessian_vector_unchecked(e.tets.device)
        self.fixed_t = None if ctx.fixed is None else torch.as_tensor(ctx.fixed, device=e.tets.device)
        self.g0 = None
        self.cg_iterations = []
        self.reweighting = False
        self.direct_steps = []
        self._rest_preconditioner, self._weighted = None, None
        self._pcg_operands = None

    def _reweight(self, eig):
        """Precondition with the Hessian-weighted Laplacian of ``eig`` (see
        ``reweight_after``)."""
        t0 = time.perf_counter()
        ls = eig[2]
        i = torch.arange(3, device=ls.device)
        kappa = (ls[:, i, i].sum(1) + ls[:, [0, 0, 1], [1, 2, 2]].sum(1)) / 6.0
        if self._weighted is None:
            e = self.ctx.energy
            self._weighted = WeightedLaplacian(e.rest_inv, e.tets, e.n_verts)
        m = self._metric(self._weighted(kappa))
        if self._rest_preconditioner is None:
            self._rest_preconditioner = self.preconditioner
        rest = self._rest_preconditioner
        self.preconditioner = (rest.reweighted(m) if isinstance(rest, AMGPreconditioner)
                               else LUPreconditioner(m))
        self._tick("factorisation", t0)

    def _eigensystem(self, x):
        """The projected frames at ``x``, in ``model_dtype`` where that is below ``x``'s
        (the frames of a tet too thin for it, non-finite there, are computed in ``x``'s
        dtype instead)."""
        if self._model_inputs is None:
            return ops.sd_hessian_frames(x, self.tets, self.rest_inv, self.tet_weight)
        frames = ops.sd_hessian_frames(x.to(self.model_dtype), self.tets, *self._model_inputs)
        if not bool(torch.isfinite(frames[2]).all()):
            return ops.sd_hessian_frames(x, self.tets, self.rest_inv, self.tet_weight)
        return frames

    def hessian_vector(self, v, eig):
        """Projected Hessian of the whole objective times ``v`` (N, 3): the tets' part in
        the frames' dtype (``v`` cast to it and the product back, where the frames are
        in a lower ``model_dtype``), the template term in ``v``'s."""
        t0 = time.perf_counter()
        if (v.shape != (self.ctx.vert_mesh.shape[0], 3)
                or v.dtype.itemsize < eig[0].dtype.itemsize):
            raise ValueError(f"hessian_vector: v must be (N, 3) of the frames' dtype "
                             f"{eig[0].dtype} or wider, got {tuple(v.shape)} {v.dtype}")
        # Checked frames (the op made them) and a checked v: the backend without the op,
        # whose own checks and dispatch cost as much as the product on a small mesh.
        dt = eig[0].dtype                     # .to() is the tensor itself where equal
        hv = self._hv(v.to(dt).contiguous(), self.tets, *eig).to(v.dtype) + self.template_hv(v)
        if self.fixed_t is not None:
            hv[self.fixed_t] = v[self.fixed_t]
        self._tick("hessian_vector", t0)
        return hv

    def _direct(self, x, g):
        """The Newton step by factorisation (``direct_dofs``), per mesh: with the exact
        Hessian where it is positive definite, else the projected one; None if some mesh
        had neither (then the step is CG's)."""
        t0 = time.perf_counter()
        u, rv, ls, la = ops.sd_hessian_frames(x, self.tets, self.rest_inv, self.tet_weight,
                                              clamp=False)
        self._tick("eigensystem", t0)
        t0 = time.perf_counter()
        blocks = hessian_blocks(u, rv, ls, la)
        p = torch.zeros(x.shape[0] * 3, dtype=torch.float64)
        gf = g.detach().cpu().double().reshape(-1).numpy()
        kinds = []
        for tets_b, system in self._systems:
            if system.size == 0:
                kinds.append("none")
                continue
            blocks_b = blocks[tets_b]
            lu, kind = system.factor(blocks_b), "exact"
            if lu is None:                    # projected: the tets with a negative twist
                neg = torch.nonzero((la[tets_b] < 0).flatten(1).any(1)).reshape(-1)
                k = tets_b[neg]                # their twists clamped at 0, as clamp=True
                blocks_b[neg] = hessian_blocks(u[k], rv[k], ls[k], torch.clamp(la[k], min=0.0))
                lu, kind = system.factor(blocks_b), "projected"
            if lu is None:
                self._tick("direct", t0)
                return None
            p[system.free_dofs] = torch.from_numpy(lu.solve(-gf[system.free_dofs]))
            kinds.append(kind)
        self.direct_steps.append(kinds)
        self._tick("direct", t0)
        return p.reshape(-1, 3).to(device=g.device, dtype=g.dtype)

    def __call__(self, x, g):
        vm = self.ctx.vert_mesh
        if self._systems is not None:
            p = self._direct(x.detach(), g)
            if p is not None:
                self.cg_iterations.append(0)
                return p
        t0 = time.perf_counter()
        eig = self._eigensystem(x.detach())
        self._tick("eigensystem", t0)
        if self.reweighting:
            self._reweight(eig)
        gn = torch.sqrt(self._dot(g, g))
        if self.g0 is None:
            self.g0 = torch.clamp(gn, min=1e-300)
        eta = torch.clamp(self.forcing * torch.sqrt(gn / self.g0), max=0.5)
        if self.tol_share > 0 and self.ctx.tol > 0:
            eta = torch.maximum(eta, self.tol_share * self.ctx.tol / torch.clamp(gn, min=1e-300))
        # PCG on H p = -g, per mesh (its own alpha, beta and stopping).
        compiled = self._compiled_cg_args(g, eig)
        if compiled is not None:
            p, its = self._cg_compiled(compiled, g, eig, gn, eta)
        elif self.ctx.n_meshes == 1 and g.device.type == "cpu":
            p, its = self._cg_one(g, eig, eta, gn)
        else:
            p, its = self._cg_batched(g, eig, eta, gn)
        self.cg_iterations.append(its)
        if self.reweight_after is not None and its >= self.reweight_after:
            self.reweighting = True
        # A mesh whose CG made no progress falls back to the preconditioned gradient.
        none = self._dot(p, p) == 0
        if bool(none.any()):
            p = torch.where(none[vm, None], -self.apply_inverse(g), p)
        return p

    def _cg_batched(self, g, eig, eta, gn):
        """PCG of every mesh at once, each with its own alpha, beta and stopping: the
        step ``p`` (N, 3) and the iterations run."""
        vm = self.ctx.vert_mesh
        p = torch.zeros_like(g)
        r = -g.clone()
        z = self.apply_inverse(r)
        d = z.clone()
        rz = self._dot(r, z)
        q = torch.zeros_like(rz)
        active = gn > 0
        its = 0
        for its in range(1, self.cg_max + 1):
            hd = self.hessian_vector(d, eig)
            dhd = self._dot(d, hd)
            ok = active & (dhd > 0)
            alpha = torch.where(ok, rz / torch.where(ok, dhd, torch.ones_like(dhd)), torch.zeros_like(rz))
            a = self._per_vertex(alpha).to(p.dtype)
            p.addcmul_(d, a)
            r.addcmul_(hd, a, value=-1.0)
            active = ok & (torch.sqrt(self._dot(r, r)) > eta * gn)
            if self.model_stop > 0:
                dq = -0.5 * alpha * rz
                q = q + dq
                active = active & ~self._model_stalled(its, dq, q)
            if not bool(active.any()):
                break
            z = self.apply_inverse(r)
            rz_new = self._dot(r, z)
            beta = torch.where(active, rz_new / torch.where(rz != 0, rz, torch.ones_like(rz)), torch.zeros_like(rz))
            if self.ctx.n_meshes == 1:        # active: z is this iteration's own tensor
                d = z.addcmul_(d, beta.to(z.dtype))
            else:
                d = torch.where(active[vm, None], z + beta.to(z.dtype)[vm, None] * d, d)
            rz = torch.where(active, rz_new, rz)
        return p, its

    def _compiled_cg_args(self, g, eig):
        """``(kernel, operands, preconditioner)`` for the compiled CG (:meth:`_cg_compiled`):
        ``operands`` the template term in CSR, the fixed vertices and ``vert_mesh``,
        ``preconditioner`` the LU factor's tensors (``newton_pcg``) or the multigrid's
        (``newton_pcg_amg``); or None where it does not apply (no extension, CUDA, a
        float32 model or solve, a preconditioner without compiled arguments)."""
        if g.device.type != "cpu" or g.dtype != torch.float64 or eig[0].dtype != torch.float64:
            return None
        factor = getattr(self.preconditioner, "factor_tensors", None)
        if factor is not None:
            kernel = _newton_pcg_kernel("lu")
        else:
            factor = getattr(self.preconditioner, "cycle_tensors", None)
            kernel = None if factor is None else _newton_pcg_kernel("amg")
        if kernel is None:
            return None
        if self._pcg_operands is None:
            fixed = (torch.zeros(0, dtype=torch.int64) if self.fixed_t is None
                     else self.fixed_t.to(torch.int64).contiguous())
            tpl = sp.csr_matrix(self._tpl)
            self._pcg_operands = (*(torch.from_numpy(np.ascontiguousarray(a)) for a in
                                    (tpl.indptr, tpl.indices, tpl.data.astype(np.float64))),
                                  fixed, self.ctx.vert_mesh.to(torch.int64).contiguous())
        return kernel, self._pcg_operands, factor

    def _cg_compiled(self, args, g, eig, gn, eta):
        """:meth:`_cg_batched`'s loop (:meth:`_cg_one`'s for one mesh) as one call of
        ``newton_pcg`` or ``newton_pcg_amg`` (``args`` from :meth:`_compiled_cg_args`): the
        same operations, its sums in another order, so the same step to rounding."""
        t0 = time.perf_counter()
        kernel, operands, factor = args
        p, its = kernel(g.contiguous(), self.tets, *eig, *operands, gn.contiguous(),
                        eta.contiguous(), *factor, int(self.cg_max), float(self.model_stop))
        self._tick("compiled_cg", t0)
        return p, int(its)

    def _model_stalled(self, its, dq, q):
        """Nash and Sofer's test, per mesh: ``its dq / q <= model_stop`` for the model
        ``q < 0`` after ``its`` iterations and its last change ``dq``, multiplied by
        ``q`` (which flips it) so that no division is needed."""
        return (q < 0) & (its * dq >= self.model_stop * q)

    def _cg_one(self, g, eig, eta, gn):
        """:meth:`_cg_batched` for one mesh on the CPU: the same arithmetic on the same
        tensors (so the same step, bitwise), with the tests as Python numbers instead of
        masks: about 20 tensor operations an iteration instead of 35, which on a 123-vertex
        problem took the loop's own cost from 0.42 to 0.28 ms an iteration."""
        p = torch.zeros_like(g)
        if not float(gn) > 0:
            return p, 1
        r = -g.clone()
        z = self.apply_inverse(r)
        d = z.clone()
        rz = self._dot(r, z)
        q = torch.zeros_like(rz)
        stop = float(eta * gn)
        its = 0
        for its in range(1, self.cg_max + 1):
            hd = self.hessian_vector(d, eig)
            dhd = self._dot(d, hd)
            if not float(dhd) > 0:
                break
            alpha = rz / dhd
            a = alpha.to(p.dtype)
            p.addcmul_(d, a)
            r.addcmul_(hd, a, value=-1.0)
            if not float(torch.sqrt(self._dot(r, r))) > stop:
                break
            if self.model_stop > 0:
                dq = -0.5 * alpha * rz
                q = q + dq
                if bool(self._model_stalled(its, dq, q)):
                    break
            z = self.apply_inverse(r)
            rz_new = self._dot(r, z)
            beta = rz_new / rz if float(rz) != 0 else rz_new
            d = z.addcmul_(d, beta.to(z.dtype))
            rz = rz_new
        return p, its


def _newton_pcg_kernel(preconditioner: str = "lu"):
    """The extension's compiled Newton CG (CPU) for the ``"lu"`` preconditioner
    (``newton_pcg``) or the ``"amg"`` one (``newton_pcg_amg``), or None without it."""
    from . import _ext
    name = {"lu": "newton_pcg", "amg": "newton_pcg_amg"}[preconditioner]
    return _ext.kernel(name, torch.device("cpu"))


DIRECTIONS = {"gd": GradientDirection, "preconditioned": LaplacianDirection,
              "lbfgs": LBFGSDirection, "newton": NewtonDirection}


def energy_closure(energy, x: torch.Tensor):
    """The closure :meth:`FlipFreeGD.step` takes for a
    :class:`~torch_flatten.energy.FlattenEnergy` at the parameter ``x``: with grad
    enabled, the fused energy and gradient in one pass (the gradient written to
    ``x.grad``, no autograd graph); under ``no_grad``, the energy alone
    (:meth:`~torch_flatten.energy.FlattenEnergy.value`)."""
    def closure():
        if torch.is_grad_enabled():
            e, x.grad = energy.energy_and_grad(x.detach())
            return e
        return energy.value(x)
    return closure


def make_direction(method):
    """A direction object from a name in :data:`DIRECTIONS` (or pass one through)."""
    if not isinstance(method, str):
        return method
    try:
        return DIRECTIONS[method]()
    except KeyError:
        raise ArgumentError("method", f"unknown method {method!r}; choose one of "
                                      f"{sorted(DIRECTIONS)}") from None


def _template_hessian(ctx: DirectionContext, n: int) -> sp.spmatrix:
    """The (n, n) Hessian of the template term in z: ``ctx.template_hessian``, or
    ``2 diag(vert_weight)`` where the context has none."""
    if ctx.template_hessian is not None:
        return ctx.template_hessian
    return sp.diags(2.0 * (np.zeros(n) if ctx.vert_weight is None else ctx.vert_weight))


def _mesh_sum(values: torch.Tensor, index: torch.Tensor, n: int) -> torch.Tensor:
    """:func:`~torch_flatten.energy.per_mesh_sum`, as one plain reduction for one mesh
    (the scatter costs more than the sum on small meshes)."""
    return values.sum().reshape(1) if n == 1 else per_mesh_sum(values, index, n)


def _per_vertex(c: torch.Tensor, vert_mesh: torch.Tensor, n: int) -> torch.Tensor:
    """(B,) per-mesh values broadcast against (N, 3) fields (as they are for one mesh)."""
    return c if n == 1 else c[vert_mesh, None]


def _identity_rows(m: sp.csr_matrix, fixed: np.ndarray) -> sp.csr_matrix:
    """Replace rows and columns of ``fixed`` vertices by the identity."""
    keep = np.ones(m.shape[0])
    keep[fixed] = 0.0
    d = sp.diags(keep)
    return (d @ m @ d + sp.diags(1.0 - keep)).tocsr()


# ---- the optimizer -----------------------------------------------------------------------

def _real(name, v) -> float:
    """``v`` as a float, or :class:`ArgumentError` naming ``name``."""
    if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)):
        raise ArgumentError(name, f"must be a real number, got {v!r}")
    return float(v)


def _nonnegative(name, v) -> float:
    """``v`` as a finite float >= 0, or :class:`ArgumentError` naming ``name``."""
    x = _real(name, v)
    if not (math.isfinite(x) and x >= 0):
        raise ArgumentError(name, f"must be a finite number >= 0, got {v!r}")
    return x


def _check_options(*, fraction, armijo, backtrack, max_backtracks, tol, rtol, n_meshes):
    """:class:`ArgumentError` naming the first :class:`FlipFreeGD` option out of range."""
    def integer(name, v, lo):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < lo:
            raise ArgumentError(name, f"must be an integer >= {lo}, got {v!r}")

    f = _real("fraction", fraction)
    if not 0 < f <= 1:
        raise ArgumentError("fraction", f"must lie in (0, 1] (share of the flip-free bound), "
                                        f"got {fraction!r}")
    for name, v in (("armijo", armijo), ("backtrack", backtrack)):
        if not 0 < _real(name, v) < 1:
            raise ArgumentError(name, f"must lie in (0, 1), got {v!r}")
    integer("max_backtracks", max_backtracks, 1)
    integer("n_meshes", n_meshes, 1)
    for name, v in (("tol", tol), ("rtol", rtol)):
        _nonnegative(name, v)



class FlipFreeGD(torch.optim.Optimizer):
    """Flip-free gradient descent over one (N, 3) tensor of vertex positions.

    Parameters
    ----------
    params : iterable holding exactly one (N, 3) tensor (``requires_grad=True``).
    tets : (K, 4) int64, positively oriented at the start.
    direction : a name (``"gd"``, ``"preconditioned"``, ``"lbfgs"``, ``"newton"``) or an
        object following the :class:`Direction` protocol.
    vert_mesh, tet_mesh : (N,), (K,) mesh index per vertex / tet (default: one mesh).
    n_meshes : number of meshes in the batch.
    laplacian, vert_weight : rest Laplacian (scipy, N x N) and template weights (N,),
        needed by the preconditioned directions (``needs_laplacian``).
    energy : the :class:`~torch_flatten.energy.FlattenEnergy` being minimised; needed by
        ``"newton"`` (``needs_energy``: its Hessian), supplies ``laplacian`` and
        ``vert_weight`` when they are not given.
    fraction : share of the flip-free bound used as the largest trial step (0.9), in (0, 1].
    armijo : sufficient-decrease constant, in (0, 1).
    backtrack : step shrink factor per failed trial, in (0, 1).
    max_backtracks : trials per iteration before a mesh counts as stalled (>= 1).
    tol : stop a mesh when its gradient norm falls below ``tol`` (0: never; >= 0).
    rtol : stop when the relative energy decrease of an iteration is below ``rtol`` (>= 0).

    A bad option raises :class:`~torch_flatten.errors.ArgumentError` naming it.
    target_energy : stop when the energy is at or below it (scalar or (B,)).
    fixed : (F,) indices of vertices that do not move.
    preconditioner : how the Laplacian directions (``"preconditioned"``, ``"lbfgs"``,
        ``"newton"``) apply ``P^{-1}``: ``"lu"`` (exact sparse LU), ``"amg"`` (one
        algebraic-multigrid V-cycle) or ``"auto"`` (AMG from
        :data:`~torch_flatten.precondition.NEWTON_AMG_MIN_VERTS` vertices on for Newton,
        :data:`~torch_flatten.precondition.AMG_MIN_VERTS` for the others, else LU).
    local_solve : None (default: on where it applies), True or False.  Where the residual of
        a crawling Newton solve gathers on a few vertices, solve their neighbourhood on its
        own first (:class:`~torch_flatten.local_solve.LocalSolver`, the counts in
        ``self.local``).  It applies to ``"newton"`` on an energy with ``restrict`` (a
        :class:`~torch_flatten.energy.FlattenEnergy`) with ``tol > 0``; True elsewhere
        raises :class:`~torch_flatten.errors.ArgumentError`.

    ``step(closure)``: ``closure()`` returns the (B,) energies (or a scalar for B = 1) of the
    current positions and, when ``torch.is_grad_enabled()``, calls ``backward`` on their
    sum.  Returns the (B,) energies after the step.  ``self.active``, ``self.converged``,
    ``self.stalled`` and ``self.stop_reason`` track each mesh; ``self.history`` holds one
    record per iteration; ``self.timings`` the seconds spent per phase (``"energy_grad"``,
    ``"direction"``, ``"bound"``, ``"line_search"``, ``"local_solve"``, ``"step"`` the whole
    of ``step``), the direction's own in ``self.direction.timings`` (CPU wall clock:
    asynchronous devices shift time between phases).
    """

    # Optimizer.add_param_group is wrapped so that dynamo never traces it, and the wrapper
    # imports torch._dynamo (seconds of CPU) on its first call; __init__ calls it once.
    # The plain function does the same work without that import.
    add_param_group = getattr(torch.optim.Optimizer.add_param_group, "__wrapped__",
                              torch.optim.Optimizer.add_param_group)

    # Doublings of an accepted unit step at most (x16), for directions with expand_step.
    MAX_EXPANSIONS = 4
    # ... tried only where the unit step lowered the energy by at least this share of
    # -slope (``_expand``: a quadratic through E(0), E'(0) and E(1) has E(2) < E(1)
    # from 2/3).
    EXPAND_MIN_DECREASE = 0.6

    def __init__(self, params, tets, direction="preconditioned", *, vert_mesh=None,
                 tet_mesh=None, n_meshes=1, laplacian=None, vert_weight=None, energy=None,
                 fraction=0.9,
                 armijo=1e-4, backtrack=0.5, max_backtracks=60, tol=0.0, rtol=0.0,
                 target_energy=None, fixed=None, preconditioner="auto", local_solve=None):
        check_preconditioner(preconditioner)
        _check_options(fraction=fraction, armijo=armijo, backtrack=backtrack,
                       max_backtracks=max_backtracks, tol=tol, rtol=rtol, n_meshes=n_meshes)
        super().__init__(params, dict(fraction=fraction))
        ps = [p for g in self.param_groups for p in g["params"]]
        if len(ps) != 1 or ps[0].dim() != 2 or ps[0].shape[1] != 3:
            raise ValueError("FlipFreeGD optimises exactly one (N, 3) tensor of positions")
        self.x = ps[0]
        dev = self.x.device
        self.tets = tets.to(dev)
        n = self.x.shape[0]
        self.vert_mesh = (torch.zeros(n, dtype=torch.int64, device=dev) if vert_mesh is None
                          else vert_mesh.to(dev))
        self.tet_mesh = (torch.zeros(len(tets), dtype=torch.int64, device=dev) if tet_mesh is None
                         else tet_mesh.to(dev))
        self.n_meshes = int(n_meshes)
        self.fraction, self.armijo, self.backtrack = fraction, armijo, backtrack
        self.max_backtracks, self.tol, self.rtol = max_backtracks, tol, rtol
        self.target_energy = target_energy
        self.fixed = None if fixed is None else torch.as_tensor(fixed, dtype=torch.int64, device=dev)
        self.direction = make_direction(direction)
        dirn = self.direction
        needs_lap = bool(getattr(dirn, "needs_laplacian", False))
        needs_energy = bool(getattr(dirn, "needs_energy", False))
        if needs_energy and energy is None:
            raise ArgumentError("energy", f"direction {dirn.name!r} needs the energy (its Hessian)")
        tpl = None
        if needs_lap:
            if energy is not None:
                if laplacian is None and not getattr(dirn, "lazy_laplacian", False):
                    laplacian = energy.laplacian()
                vert_weight = energy.vert_weight if vert_weight is None else vert_weight
                tpl = energy.template_hessian()
            elif laplacian is None:
                raise ArgumentError("laplacian", f"direction {dirn.name!r} needs the rest laplacian")
        ctx = DirectionContext(
            vert_mesh=self.vert_mesh, n_meshes=self.n_meshes,
            laplacian=laplacian if needs_lap else None,
            vert_weight=(np.zeros(n) if vert_weight is None
                         else np.asarray(torch.as_tensor(vert_weight).cpu().double())),
            template_hessian=tpl, energy=energy,
            fixed=None if fixed is None else np.asarray(fixed), preconditioner=preconditioner,
            tol=float(tol))
        with one_blas_thread():               # the preconditioner's set-up
            self.direction.setup(ctx)
        if local_solve is not None and not isinstance(local_solve, bool):
            raise ArgumentError("local_solve", f"must be None, True or False, got {local_solve!r}")
        can_local = LocalSolver.applies(energy, self.direction) and tol > 0
        if local_solve and not can_local:
            raise ArgumentError("local_solve", "needs the newton direction, an energy with "
                                               "restrict() (FlattenEnergy) and tol > 0")
        self.local = (LocalSolver(energy, float(tol), fixed=self.fixed,
                                  preconditioner=preconditioner)
                      if can_local and local_solve is not False else None)
        b = self.n_meshes
        self.converged = torch.zeros(b, dtype=torch.bool, device=dev)
        self.stalled = torch.zeros(b, dtype=torch.bool, device=dev)
        self.iterations = torch.zeros(b, dtype=torch.int64, device=dev)
        self.stop_reason = [""] * b
        self.history = []
        self.grad_norm = torch.full((b,), math.inf, dtype=torch.float64, device=dev)
        self._prev = None                     # (x, g) of the last accepted step
        self.timings = {}

    @property
    def active(self) -> torch.Tensor:
        return ~(self.converged | self.stalled)

    def _evaluate(self, closure, grad: bool):
        with torch.set_grad_enabled(grad):
            if grad and self.x.grad is not None:
                self.x.grad = None
            e = closure()
        e = e.detach().reshape(-1).to(torch.float64)
        if e.numel() != self.n_meshes:
            raise ValueError(f"closure returned {e.numel()} energies for {self.n_meshes} meshes")
        return e

    def _stop(self, mask, reason):
        for i in torch.nonzero(mask & self.active).flatten().tolist():
            self.stop_reason[i] = reason
        return mask

    def _spread(self, c):
        return _per_vertex(c, self.vert_mesh, self.n_meshes)

    def _tick(self, phase, t0):
        now = time.perf_counter()
        self.timings[phase] = self.timings.get(phase, 0.0) + now - t0
        return now

    @torch.no_grad()
    def step(self, closure):
        t_step = t0 = time.perf_counter()
        try:
            with one_blas_thread():
                return self._step(closure, t0)
        finally:
            self._tick("step", t_step)

    def _expand(self, closure, x0, p, t, accepted, energy, new_energy, slope, bound):
        """Double the accepted unit steps while the energy keeps falling.

        In a region where the projected Hessian overestimates the curvature (clamped
        negative modes), Newton's unit step is accepted but short, and the solve crawls
        for tens of iterations; trying 2t, 4t, ... (each within the flip-free bound and
        passing Armijo, so injectivity and descent hold as for the first trial) costs one
        energy evaluation a try.  Where 2t does not lower the energy, t stands.

        Only where the unit step lowered the energy by at least ``EXPAND_MIN_DECREASE``
        times ``-slope``: along ``p`` a quadratic through the energy and slope at 0 and
        the energy at 1 is lower at 2 than at 1 exactly when that decrease is above 2/3
        of ``-slope``.  Newton's own step on an accurate model lowers it by about 1/2,
        and its doubling fails (the last iterations of every solve); only the crawl
        above reads more.

        Returns ``(t, new_energy, moved)``; ``moved`` says whether ``x`` was written.
        """
        x = self.x
        grow = accepted & (t >= 1) & (energy - new_energy >= self.EXPAND_MIN_DECREASE * t * -slope)
        moved = False
        for _ in range(self.MAX_EXPANSIONS):
            t2 = t * 2.0
            grow = grow & (t2 <= self.fraction * bound)
            if not bool(grow.any()):
                break
            x.copy_(x0 + self._spread(torch.where(grow, t2, t).to(x.dtype)) * p)
            moved = True
            e = self._evaluate(closure, grad=False)
            grow = grow & torch.isfinite(e) & (e < new_energy) & (e <= energy + self.armijo * t2 * slope)
            t = torch.where(grow, t2, t)
            new_energy = torch.where(grow, e, new_energy)
        return t, new_energy, moved

    def _gradient(self):
        """The gradient the closure left in ``x.grad`` (zero at fixed vertices) and its
        (B,) per-mesh norms, which become ``self.grad_norm``."""
        g = self.x.grad.detach().clone()
        if self.fixed is not None:
            g[self.fixed] = 0
        self.grad_norm = torch.sqrt(_mesh_sum(g.double() ** 2, self.vert_mesh, self.n_meshes))
        return g, self.grad_norm

    def _stopping_rules(self, energy, gnorm):
        """Stop the meshes that meet ``tol`` or ``target_energy`` at the current point."""
        if self.tol > 0:
            self.converged |= self._stop(gnorm < self.tol, "grad_norm")
        if self.target_energy is not None:
            tgt = torch.as_tensor(self.target_energy, dtype=torch.float64, device=self.x.device)
            self.converged |= self._stop(energy <= tgt, "target_energy")

    def _step(self, closure, t0):
        x, vm, b = self.x, self.vert_mesh, self.n_meshes
        energy = self._evaluate(closure, grad=True)
        t0 = self._tick("energy_grad", t0)
        if x.grad is None:
            raise RuntimeError("closure did not call backward() on the energy")
        g, gnorm = self._gradient()
        if self._prev is not None:
            x_prev, g_prev, acc = self._prev
            self.direction.update(x.detach() - x_prev, g - g_prev, acc)
        self._stopping_rules(energy, gnorm)
        active = self.active
        if self.local is not None and bool(active.any()):
            t_local = time.perf_counter()
            if self.local(self, x, g, gnorm, energy, active):     # x moved: start from there
                energy = self._evaluate(closure, grad=True)
                g, gnorm = self._gradient()
                self._stopping_rules(energy, gnorm)
                active = self.active
            self._tick("local_solve", t_local)
        record = {"energy": energy.cpu(), "grad_norm": gnorm.cpu(),
                  "step": torch.zeros(b, dtype=torch.float64), "max_step": torch.zeros(b, dtype=torch.float64),
                  "trials": 0}
        if not bool(active.any()):
            self.history.append(record)
            return energy
        t0 = time.perf_counter()
        p = self.direction(x, g)
        t0 = self._tick("direction", t0)
        if self.fixed is not None:
            p[self.fixed] = 0
        slope = _mesh_sum((g * p).double(), vm, b)
        bad = active & ~(slope < 0)
        if bool(bad.any()):                   # not a descent direction: fall back to -g
            self.direction.reset(bad)
            p = torch.where(bad[vm, None], -g, p)
            slope = torch.where(bad, -gnorm ** 2, slope)
        if not bool(active.all()):
            p = torch.where(active[vm, None], p, torch.zeros_like(p))
        if b == 1:
            bound = ops.flip_free_step_min(x.detach(), p, self.tets).reshape(1)
        else:
            bound_k = ops.flip_free_step(x.detach(), p, self.tets)
            bound = torch.full((b,), math.inf, dtype=torch.float64, device=x.device)
            bound = bound.scatter_reduce(0, self.tet_mesh, bound_k, reduce="amin")
        t0 = self._tick("bound", t0)
        first = torch.ones(b, dtype=torch.float64, device=x.device)
        if not self.direction.unit_step:
            first = torch.full_like(first, math.inf)
        t = torch.minimum(first, self.fraction * bound)
        t = torch.where(torch.isfinite(t), t, torch.ones_like(t))
        x0 = x.detach().clone()
        done = ~active
        accepted = torch.zeros(b, dtype=torch.bool, device=x.device)
        new_energy = energy.clone()
        trials = 0
        settled = False                       # x holds x0 + t p of the final t
        for trials in range(1, self.max_backtracks + 1):
            tt = torch.where(accepted | ~done, t, torch.zeros_like(t))
            x.copy_(x0 + self._spread(tt.to(x.dtype)) * p)
            e = self._evaluate(closure, grad=False)
            ok = ~done & torch.isfinite(e) & (e <= energy + self.armijo * t * slope)
            accepted |= ok
            done |= ok
            new_energy = torch.where(ok, e, new_energy)
            if bool(done.all()):
                settled = True
                break
            t = torch.where(done, t, t * self.backtrack)
        failed = active & ~accepted
        t = torch.where(accepted, t, torch.zeros_like(t))
        if getattr(self.direction, "expand_step", False) and bool(accepted.any()):
            t, new_energy, moved = self._expand(closure, x0, p, t, accepted, energy,
                                                new_energy, slope, bound)
            settled = settled and not moved
        if not settled:
            x.copy_(x0 + self._spread(t.to(x.dtype)) * p)
        self._tick("line_search", t0)
        if bool(failed.any()):
            self.direction.reset(failed)
            if self.tol > 0 or self.rtol > 0 or self.target_energy is not None:
                self.stalled |= self._stop(failed, "stalled")
        if self.rtol > 0:
            rel = (energy - new_energy) / torch.clamp(energy.abs(), min=1e-300)
            self.converged |= self._stop(accepted & (rel < self.rtol), "rtol")
        self.iterations += active.to(torch.int64)
        self._prev = (x0, g, accepted)
        record.update(step=t.cpu(), max_step=bound.cpu(), trials=trials)
        self.history.append(record)
        return new_energy
