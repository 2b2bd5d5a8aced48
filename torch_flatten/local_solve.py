"""Local Newton solves where the residual of a Newton solve has gathered on a few vertices.

On a mesh with a thin defect, such as a 2-voxel spur that the template folds over into
its plane, projected Newton converges everywhere but there within a few iterations, and
then crawls for 5-20 more: the defect's tets turn by up to 120 degrees, which the
quadratic model follows only in short steps, and every one of those steps costs a whole
mesh's eigensystem and CG.  Nonlinear elimination (Cai and Keyes, SIAM J. Sci. Comput.
2002; Lanzkron, Rose and Wilkes 1996) solves such a region on its own first: Newton on
the tets around the vertices that hold most of the gradient, with every other vertex
fixed, and then the whole mesh again.  The local problem is the whole objective
restricted to those tets (the rest of it is constant while only the region's vertices
move), so every local step lowers the whole energy and keeps every tet positively
oriented, as the whole solve's steps do.

:class:`LocalSolver` decides per mesh, at the start of each
:class:`~torch_flatten.optim.FlipFreeGD` iteration, whether to run one (its docstring
gives the rule).  On meshes whose gradient falls fast or stays spread out it never runs,
and the solve is bitwise that of a solver without it.  Measured in ``docs/solver.md``,
"Local solves".
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Optional

import torch

if TYPE_CHECKING:
    from .energy import FlattenEnergy


#: Free coordinates up to which a local problem factorises its Newton systems instead of
#: running CG (``docs/solver.md``, "Local solves": 600 and 1,500 measured even, 0 slower).
DIRECT_DOFS = 600


def concentrated_vertices(g2: torch.Tensor, share: float) -> torch.Tensor:
    """The fewest entries of ``g2`` whose sum reaches ``share`` of the whole.

    Parameters
    ----------
    g2 : (R,) non-negative values (squared gradient norms per vertex).
    share : in (0, 1].

    Returns
    -------
    (M,) int64 indices into ``g2``, largest values first (ties in index order), M >= 1
    when R >= 1.
    """
    if g2.numel() == 0:
        return torch.zeros(0, dtype=torch.int64, device=g2.device)
    order = torch.argsort(g2, descending=True, stable=True)
    csum = torch.cumsum(g2[order].double(), 0)
    m = int((csum < share * csum[-1]).sum()) + 1
    return order[:min(m, g2.numel())]


def grow_region(tets: torch.Tensor, seeds: torch.Tensor, rings: int):
    """The vertices within ``rings`` tet-neighbourhoods of ``seeds``, and their tets.

    Parameters
    ----------
    tets : (K, 4) int64.
    seeds : (N,) bool.
    rings : number of times a tet touching the set adds its other vertices (>= 0).

    Returns
    -------
    free : (N,) bool, the grown set (the vertices a local solve may move).
    touch : (K,) bool, every tet with a vertex in ``free`` (the local problem's tets).
    """
    free = seeds.clone()
    for _ in range(rings):
        hit = free[tets].any(1)
        free[tets[hit].reshape(-1)] = True
    return free, free[tets].any(1)


@dataclass
class LocalSolver:
    """Runs local Newton solves inside a :class:`~torch_flatten.optim.FlipFreeGD` solve.

    A mesh gets one at the start of an iteration when all of these hold:

    - it has done ``min_iterations`` whole iterations, and ``gap`` since its last local
      solve;
    - its gradient norm fell by less than a factor ``slow`` over the last iteration
      (Newton is crawling, not converging), or its region (below) holds at most
      ``small_region`` of its tets (a local solve then costs a small part of a whole
      iteration, so it pays before the crawl too; a mesh refused for a larger region is
      tried again ``gap`` iterations later);
    - the last iteration lowered its energy by at most ``crawl`` times what the solve has
      lowered it so far (the crawl, not the first steps);
    - the vertices holding ``share`` of its squared gradient are at most ``max_fraction``
      of its vertices (the crawl is local).

    The region is those vertices grown by ``rings`` tet-neighbourhoods (minus fixed
    vertices); the local problem is :meth:`~torch_flatten.energy.FlattenEnergy.restrict`
    to the tets touching it, with ``h`` held at its current value.  It runs projected
    Newton (the default options, the same preconditioner choice) to gradient norm
    ``tol_share * tol`` or ``max_iter`` iterations.  A problem of at most ``direct_dofs``
    free coordinates (default None: :data:`DIRECT_DOFS`, read at each solve) on the CPU
    solves each Newton system by factorisation instead of CG, with the exact Hessian
    where it is positive definite (:class:`~torch_flatten.optim.NewtonDirection`'s
    ``direct_dofs``).  All meshes that qualify at one iteration share one local solve
    (each a mesh of it, converging on its own).

    Attributes
    ----------
    iterations : (B,) int64, local Newton iterations run per mesh so far.
    solves : (B,) int64, local solves run per mesh so far.
    seconds : wall-clock seconds spent in local solves.
    """

    energy: "FlattenEnergy"
    tol: float
    fixed: Optional[torch.Tensor] = None
    preconditioner: str = "auto"
    share: float = 0.9
    max_fraction: float = 0.1
    rings: int = 2
    slow: float = 0.5
    small_region: float = 0.05
    min_iterations: int = 3
    gap: int = 2
    crawl: float = 0.02
    tol_share: float = 0.3
    max_iter: int = 50
    direct_dofs: Optional[int] = None

    def __post_init__(self):
        e = self.energy
        b, dev = e.n_meshes, e.tets.device
        self.iterations = torch.zeros(b, dtype=torch.int64)
        self.solves = torch.zeros(b, dtype=torch.int64)
        self.seconds = 0.0
        self._last = torch.full((b,), -(10 ** 9), dtype=torch.int64)
        self._refused = torch.full((b,), -(10 ** 9), dtype=torch.int64)
        self._mesh_tets = torch.bincount(e.tet_mesh, minlength=b).cpu()
        # Rows outside every tet (a fitted h) never seed a region.
        self._in_tet = torch.zeros(e.n_verts, dtype=torch.bool, device=dev)
        self._in_tet[e.tets.reshape(-1)] = True
        if self.fixed is not None:
            self._in_tet[self.fixed] = False

    @classmethod
    def applies(cls, energy, direction) -> bool:
        """Whether a solve of ``energy`` along ``direction`` can use local solves: projected
        Newton on an energy that can be restricted to a set of tets."""
        return (getattr(direction, "name", None) == "newton"
                and callable(getattr(energy, "restrict", None)))

    def _candidates(self, opt, energy, gnorm, active):
        """(B,) bool twice: the meshes that pass the iteration, gap and crawl tests and
        the slowness test, and those that pass all but the slowness test (candidates for
        a small region only)."""
        if not opt.history:
            none = torch.zeros_like(active).cpu()
            return none, none
        prev_g = opt.history[-1]["grad_norm"]
        its = opt.iterations.cpu()
        e = energy.detach().cpu()
        drop = opt.history[-1]["energy"] - e
        total = opt.history[0]["energy"] - e
        base = (active.cpu() & (its >= self.min_iterations)
                & (its - self._last >= self.gap) & (drop <= self.crawl * total))
        slow = gnorm.cpu() > self.slow * prev_g
        early = (base & ~slow & (its - self._refused >= self.gap)
                 if self.small_region > 0 else torch.zeros_like(base))
        return base & slow, early

    def _small_enough(self, chosen, early, free, touch, its):
        """``chosen`` without the meshes there only for a small region (``early``) whose
        region holds more than ``small_region`` of their tets; those are taken out of
        ``free`` and ``touch`` in place and not tried again for ``gap`` iterations."""
        e = self.energy
        only_early = [b for b in chosen if bool(early[b])]
        if not only_early:
            return chosen
        tm = e.tet_mesh
        region = torch.bincount(tm[touch], minlength=e.n_meshes).cpu()
        drop = [b for b in only_early
                if int(region[b]) > self.small_region * int(self._mesh_tets[b])]
        if drop:
            _drop_meshes(free, touch, e.vert_mesh, tm, drop)
            self._refused[torch.as_tensor(drop, dtype=torch.int64)] = its[drop]
        return [b for b in chosen if b not in drop]

    def __call__(self, opt, x: torch.Tensor, g: torch.Tensor, gnorm: torch.Tensor,
                 energy: torch.Tensor, active: torch.Tensor) -> bool:
        """Run a local solve for the meshes that qualify; move ``x`` in place.

        Called by ``FlipFreeGD._step`` after the stopping tests, with the iteration's
        start ``x`` (N, 3), gradient ``g`` (N, 3), (B,) norms and energies and the (B,)
        bool active meshes.  Returns whether ``x`` moved (then the caller evaluates
        again).
        """
        crawling, early = self._candidates(opt, energy, gnorm, active)
        cand = crawling | early
        if not bool(cand.any()):
            return False
        e = self.energy
        vm = e.vert_mesh
        g2 = (g.detach().double() ** 2).sum(1) * self._in_tet
        seeds = torch.zeros(e.n_verts, dtype=torch.bool, device=x.device)
        chosen = []
        for b in torch.nonzero(cand).reshape(-1).tolist():
            idx = torch.nonzero(vm == b).reshape(-1)
            top = concentrated_vertices(g2[idx], self.share)
            if top.numel() <= self.max_fraction * int(self._in_tet[idx].sum()):
                seeds[idx[top]] = True
                chosen.append(b)
        if not chosen:
            return False
        t0 = time.perf_counter()
        free, touch = grow_region(e.tets, seeds, self.rings)
        chosen = self._small_enough(chosen, early, free, touch, opt.iterations.cpu())
        if not chosen:
            self.seconds += time.perf_counter() - t0
            return False
        if self.fixed is not None:
            free[self.fixed] = False
        sub, verts = e.restrict(x.detach(), touch)
        local_free = free[verts]
        xs, its = _solve(sub, x.detach()[verts], torch.nonzero(~local_free).reshape(-1),
                         tol=self.tol_share * self.tol, max_iter=self.max_iter,
                         preconditioner=self.preconditioner,
                         direct_dofs=DIRECT_DOFS if self.direct_dofs is None else self.direct_dofs)
        with torch.no_grad():
            x[verts[local_free]] = xs[local_free].to(x.dtype)
        # The sub-problem's meshes are the chosen ones, in order (restrict keeps it).
        meshes = torch.as_tensor(chosen, dtype=torch.int64)
        self.iterations[meshes] += its.cpu()
        self.solves[meshes] += 1
        self._last[meshes] = opt.iterations.cpu()[meshes]
        self.seconds += time.perf_counter() - t0
        return True


def _drop_meshes(free, touch, vert_mesh, tet_mesh, drop):
    """Take the meshes ``drop`` (a list) out of a grown region, in place."""
    for b in drop:
        free[vert_mesh == b] = False
        touch[tet_mesh == b] = False


def _solve(sub, x0, fixed, *, tol, max_iter, preconditioner, direct_dofs=0):
    """Projected Newton on ``sub`` from ``x0`` with ``fixed`` (local) vertices held:
    the end positions and the (B,) iterations per mesh."""
    from .optim import FlipFreeGD, NewtonDirection, energy_closure

    x = x0.clone().requires_grad_(True)
    opt = FlipFreeGD([x], sub.tets, NewtonDirection(direct_dofs=direct_dofs),
                     vert_mesh=sub.vert_mesh, tet_mesh=sub.tet_mesh,
                     n_meshes=sub.n_meshes, energy=sub, tol=tol,
                     fixed=fixed if fixed.numel() else None, preconditioner=preconditioner,
                     local_solve=False)
    closure = energy_closure(sub, x)
    for _ in range(max_iter):
        opt.step(closure)
        if not bool(opt.active.any()):
            break
    return x.detach(), opt.iterations
