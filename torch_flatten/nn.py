"""A differentiable flattening layer: :class:`Flatten` and its implicit gradient.

The forward pass solves the flattening of :func:`~torch_flatten.flatten.flatten_batch`
(projected Newton with the flip-free line search), then polishes the minimiser with a few
exact Newton steps until the gradient of the energy is at round-off level; the backward
pass differentiates the *converged* map by the implicit function theorem.  With ``E(x; X)``
the flattening energy of rest positions ``X`` and ``x*`` its minimiser,

    grad_X L = -(d^2 E / dx dX)^T w,      H w = dL/dx*,      H = d^2 E / dx^2 at x*,

one preconditioned conjugate-gradient solve per mesh and per backward (no unrolling).
``H`` is the exact Hessian (the analytic symmetric Dirichlet eigensystem, unclamped, applied
by the solver's fused Hessian-vector kernel); the mixed term is one backward through the
analytic gradient of a pure-torch copy of the energy at ``x*``.

Gauge: ``E`` is invariant under rotations of ``x`` about z and in-plane translations, so
``x*`` is a minimiser only up to that motion and ``H`` has a 3-dimensional null space.  The
layer returns the map Procrustes-aligned in-plane (weighted by vertex mass) to the rest
shape in template axes (centre + axes of :func:`~torch_flatten.align.template_frame`,
recomputed here in torch so that it is differentiable), which makes every output
coordinate a function of ``X``; the conjugate-gradient solve runs in the complement of the
null space.  See docs/nn.md.
"""
from __future__ import annotations

import numbers
import warnings
from dataclasses import dataclass
from typing import List, Optional, Sequence, Union

import numpy as np
import torch
from torch import Tensor

from . import ops
from .energy import FlattenEnergy
from .errors import ArgumentError
from .flatten import check_labels, check_positive, flatten_batch
from .mesh import MeshError, TetMesh
from .optim import DirectionContext, NewtonDirection
from .precondition import choose_preconditioner
from .sides import label_sides
from .symmetric_dirichlet import (adjugate3, det3, edge_matrices,
                                  sd_density_backward_reference, sd_density_reference)
from .template import FETAL, MATERNAL

__all__ = ["Flatten", "FlattenOutput", "flatten_energy", "flatten_energy_gradient",
           "exact_hessian_frames",
           "template_frame_torch", "HESSIANS"]

HESSIANS = ("exact", "autograd", "projected")


@dataclass
class FlattenOutput:
    """One flattened mesh from :class:`Flatten`.

    Attributes
    ----------
    verts : (N, 3) flat positions (mm), in the input's dtype and device; differentiable.
        Fetal side near ``z = +h``, maternal near ``-h``; in-plane, Procrustes-aligned to
        the rest shape in template axes.
    h : () half height (mm); differentiable when fitted, a constant when given.
    grad_norm : gradient norm of the energy at the returned map (solver units).
    converged : ``grad_norm <= polish_tol``: only then is the gradient exact.
    iterations : solver iterations (projected Newton) + polishing Newton steps.
    """

    verts: Tensor
    h: Tensor
    grad_norm: float
    converged: bool
    iterations: int


# ---- the energy in pure torch (differentiable to any order in x, rest and lam) -----------
@dataclass
class _Topology:
    """What stays fixed for one mesh: oriented tets, boundary faces, labels, h."""

    tets: Tensor            # (K, 4) int64, positively oriented
    faces: Tensor           # (F, 3) int64 boundary faces
    labels: np.ndarray      # (N,) int64
    side_sign: Tensor       # (N,) float64: +1 fetal, -1 maternal, 0 elsewhere
    n_verts: int
    h: Optional[float]      # fixed half height (mm), or None (fitted)
    h_init: Optional[float]
    voxel_size: float

    @property
    def fit_h(self) -> bool:
        return self.h is None

    @property
    def h_solver(self) -> Optional[float]:
        """The fixed half height in solver (voxel) units."""
        return None if self.h is None else self.h / self.voxel_size

    def to(self, device):
        if self.tets.device == device:
            return self
        return _Topology(self.tets.to(device), self.faces.to(device), self.labels,
                         self.side_sign.to(device), self.n_verts, self.h, self.h_init,
                         self.voxel_size)


def _rest_quantities(rest: Tensor, top: _Topology):
    """(rest_inv (K, 3, 3), normalised volumes (K,), template weights (N,))."""
    e = edge_matrices(rest, top.tets)
    det = det3(e)
    rest_inv = adjugate3(e) / det[:, None, None]
    vol = det / det.sum()
    tri = rest[top.faces]
    area = 0.5 * torch.linalg.norm(torch.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0],
                                               dim=-1), dim=-1)
    va = torch.zeros(top.n_verts, dtype=rest.dtype, device=rest.device)
    va = va.index_add(0, top.faces.reshape(-1), (area / 3.0).repeat_interleave(3))
    weight = va / area.sum() * (top.side_sign != 0)
    return rest_inv, vol, weight


def flatten_energy(x: Tensor, rest: Tensor, lam: Tensor, top: _Topology,
                   h: Optional[Tensor] = None) -> Tensor:
    """The flattening energy of one mesh (solver units), pure torch.

    ``lam sum_k V_k D(J_k) + sum_m A_m (x_m,z - s_m h)^2`` with ``V`` the normalised tet
    volumes and ``A`` the normalised boundary areas on the sides (``s`` = +1 fetal, -1
    maternal), as :class:`~torch_flatten.energy.FlattenEnergy` defines it.

    Parameters
    ----------
    x : (N, 3) positions, or (N + 1, 3) with the fitted ``h`` as ``x[N, 2]``.
    rest : (N, 3) rest positions (voxel units; any rigid pose: the energy ignores it).
    lam : () weight of the distortion term.
    top : the mesh's fixed topology and labels.
    h : () half height (voxel units) when it is not a row of ``x``.

    Returns
    -------
    () energy (``inf`` when a tet is inverted).
    """
    n = top.n_verts
    if x.shape[0] == n + 1:
        h = x[n, 2]
    rest_inv, vol, weight = _rest_quantities(rest, top)
    sd = sd_density_reference(x[:n], top.tets, rest_inv)
    return lam * (vol * sd).sum() + (weight * (x[:n, 2] - top.side_sign * h) ** 2).sum()


def flatten_energy_gradient(x: Tensor, rest: Tensor, lam: Tensor, top: _Topology,
                            h: Optional[Tensor] = None) -> Tensor:
    """Gradient of :func:`flatten_energy` with respect to ``x`` (same shape), analytic.

    Differentiable in ``rest`` and ``lam``: one backward through it gives the mixed
    second derivatives of the implicit gradient (cheaper than a double backward).
    """
    n = top.n_verts
    fit = x.shape[0] == n + 1
    if fit:
        h = x[n, 2]
    rest_inv, vol, weight = _rest_quantities(rest, top)
    g = sd_density_backward_reference(lam * vol, x[:n], top.tets, rest_inv)
    r = 2.0 * weight * (x[:n, 2] - top.side_sign * h)
    g = g + torch.stack([torch.zeros_like(r), torch.zeros_like(r), r], 1)
    if fit:
        gh = -(r * top.side_sign).sum()
        g = torch.cat([g, torch.stack([torch.zeros_like(gh), torch.zeros_like(gh), gh])[None]])
    return g


def exact_hessian_frames(x, tets, rest_inv, weights):
    """Per-tet eigensystem of the weighted symmetric Dirichlet Hessian, *not* clamped:
    :func:`~torch_flatten.ops.sd_hessian_frames` with
    ``clamp=False``, so that :func:`torch_flatten.ops.sd_hessian_vector` applies the
    exact Hessian.  Same returns ``(u, rv, lam_sym, lam_anti)``.
    """
    return ops.sd_hessian_frames(x, tets, rest_inv, weights, clamp=False)


# ---- the gauge: template axes in torch and the in-plane Procrustes ------------------------
def template_frame_torch(rest: Tensor, top: _Topology):
    """Centre (3,) and rotation (3, 3) of :func:`torch_flatten.align.template_frame`,
    differentiable in ``rest`` (where the in-plane principal axes are distinct).

    Same rules: volume-weighted centroid; z the normalised fetal-minus-maternal sum of the
    area-weighted vertex normals when it is long enough, else the smallest principal axis
    turned towards it; x the largest principal axis in the plane, towards the heavier half.
    """
    e = edge_matrices(rest, top.tets)
    vol = det3(e) / 6.0
    cent = rest[top.tets].mean(1)
    center = (vol[:, None] * cent).sum(0) / vol.sum()
    d = cent - center
    cov = (vol[:, None, None] * d[:, :, None] * d[:, None, :]).sum(0) / vol.sum()
    z = torch.linalg.eigh(cov)[1][:, 0]
    tri = rest[top.faces]
    cr = torch.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0], dim=-1)   # 2 area * normal
    area = 0.5 * torch.linalg.norm(cr, dim=-1)
    n = top.n_verts
    an = torch.zeros(n, 3, dtype=rest.dtype, device=rest.device).index_add(
        0, top.faces.reshape(-1), (0.5 * cr).repeat_interleave(3, 0))
    va = torch.zeros(n, dtype=rest.dtype, device=rest.device).index_add(
        0, top.faces.reshape(-1), (area / 3.0).repeat_interleave(3))
    norm = torch.linalg.norm(an, dim=1, keepdim=True)
    an = torch.where(norm > 0, an / torch.clamp(norm, min=1e-300), 0.0) * va[:, None]
    s = top.side_sign
    up = (an * s[:, None]).sum(0)
    total = va[s != 0].sum()
    # The branch and sign choices are locally constant: decided on detached values.
    if float(torch.linalg.norm(up.detach())) > 0.2 * float(total.detach()):
        z = up / torch.linalg.norm(up)
    elif float((up @ z).detach()) < 0:
        z = -z
    proj = d - (d @ z)[:, None] * z
    cov2 = (vol[:, None, None] * proj[:, :, None] * proj[:, None, :]).sum(0)
    v = torch.linalg.eigh(cov2)[1][:, 2]
    x = v - (v @ z) * z
    x = x / torch.linalg.norm(x)
    if float((((proj @ x) ** 3) * vol).sum().detach()) < 0:
        x = -x
    y = torch.linalg.cross(z, x)
    return center, torch.stack([x, y, z])


def _vertex_mass(rest: Tensor, top: _Topology) -> Tensor:
    """(N,) vertex masses: a quarter of the incident normalised tet volumes."""
    vol = det3(edge_matrices(rest, top.tets))
    vol = vol / vol.sum()
    return torch.zeros(top.n_verts, dtype=rest.dtype, device=rest.device).index_add(
        0, top.tets.reshape(-1), (vol / 4.0).repeat_interleave(4))


def _procrustes_in_plane(x: Tensor, ref: Tensor, mass: Tensor) -> Tensor:
    """``x`` (N, 3) rotated about z and shifted in-plane onto ``ref`` (N, 2), weighted
    least squares; z is left alone.  Invariant to any in-plane rigid motion of ``x``."""
    m = mass / mass.sum()
    ca, cb = (m[:, None] * x[:, :2]).sum(0), (m[:, None] * ref).sum(0)
    a, b = x[:, :2] - ca, ref - cb
    sin = (m * (a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0])).sum()
    cos = (m * (a * b).sum(1)).sum()
    t = torch.atan2(sin, cos)
    c, s = torch.cos(t), torch.sin(t)
    xy = torch.stack([c * a[:, 0] - s * a[:, 1], s * a[:, 0] + c * a[:, 1]], 1) + cb
    return torch.cat([xy, x[:, 2:]], 1)


# ---- linear algebra: Hessian-vector products and the projected PCG ----------------------
class _System:
    """The Hessian of one mesh at ``x`` (N or N + 1 rows), its null space and the
    rest-Laplacian preconditioner (the solver's, through :class:`NewtonDirection`)."""

    def __init__(self, x: Tensor, rest: Tensor, lam: Tensor, top: _Topology, hessian: str):
        self.x, self.rest, self.lam, self.top, self.kind = x, rest, lam, top, hessian
        n = top.n_verts
        rest_inv, vol, weight = (t.detach() for t in _rest_quantities(rest, top))
        sign = top.side_sign.detach().cpu().numpy()
        h0 = float(x[n, 2]) if top.fit_h else top.h_solver
        part = {"rest": rest.detach().cpu().double().numpy(),
                "tets": top.tets.cpu().numpy(),
                "tet_weight": (lam.detach() * vol).cpu().double().numpy(),
                "target": sign * (0.0 if top.fit_h else h0),
                "vert_weight": weight.cpu().double().numpy(),
                "fit_h": top.fit_h, "h0": h0, "side_sign": sign}
        self.energy = FlattenEnergy.concatenate([part], device=x.device, dtype=torch.float64)
        self.direction = NewtonDirection()
        # These solves go to cg_tol (1e-11), where the exact factor pays for itself: the
        # first-order directions' LU/AMG threshold, not Newton's inexact-CG one.
        kind = choose_preconditioner("auto", self.energy.n_verts)
        self.direction.setup(DirectionContext(
            vert_mesh=self.energy.vert_mesh, n_meshes=1, energy=self.energy, fixed=None,
            laplacian=self.energy.laplacian(), vert_weight=part["vert_weight"],
            template_hessian=self.energy.template_hessian(), preconditioner=kind))
        self.move_to(x)

    def move_to(self, x: Tensor) -> "_System":
        """Evaluate the Hessian at ``x`` from now on (the preconditioner is kept: it
        depends on the rest shape and ``lam`` only)."""
        self.x = x
        self.frames = None
        self._graph = None
        self._basis = self._null_basis(x.detach())
        return self

    def _null_basis(self, x):
        """Orthonormal (Q, rows, 3) basis of the in-plane rigid motions of the mesh."""
        n = self.top.n_verts
        b = torch.zeros(3, x.shape[0], 3, dtype=torch.float64, device=x.device)
        b[0, :n, 0] = 1.0
        b[1, :n, 1] = 1.0
        b[2, :n, 0], b[2, :n, 1] = -x[:n, 1], x[:n, 0]
        q = []
        for v in b:
            for u in q:
                v = v - (v * u).sum() * u
            q.append(v / torch.linalg.norm(v))
        return torch.stack(q)

    def project(self, v: Tensor) -> Tensor:
        """``v`` without its null-space part (and the unused x, y of an ``h`` row)."""
        v = v - torch.einsum("q,qij->ij", torch.einsum("qij,ij->q", self._basis, v), self._basis)
        if self.top.fit_h:
            v = v.clone()
            v[self.top.n_verts, :2] = 0.0
        return v

    def hvp(self, v: Tensor) -> Tensor:
        """Hessian of the energy at ``x`` times ``v`` (same shape)."""
        if self.kind == "autograd":
            if self._graph is None:
                xg = self.x.detach().requires_grad_(True)
                with torch.enable_grad():
                    e = flatten_energy(xg, self.rest.detach(), self.lam.detach(), self.top,
                                       None if self.top.fit_h else self._h())
                    g, = torch.autograd.grad(e, xg, create_graph=True)
                self._graph = (xg, g)
            xg, g = self._graph
            with torch.enable_grad():
                hv, = torch.autograd.grad(g, xg, v, retain_graph=True)
            return hv
        if self.frames is None:
            e = self.energy
            make = exact_hessian_frames if self.kind == "exact" else ops.sd_hessian_frames
            self.frames = make(self.x.detach(), e.tets, e.rest_inv, e.tet_weight)
        return self.direction.hessian_vector(v, self.frames)

    def _h(self):
        return torch.tensor(self.top.h_solver, dtype=torch.float64, device=self.x.device)

    def precondition(self, r: Tensor) -> Tensor:
        return self.direction.apply_inverse(r)

    def solve(self, b: Tensor, rtol: float, max_iter: int):
        """Projected PCG for ``H w = b`` in the complement of the null space.

        Returns ``(w, iterations, relative residual)``.
        """
        b = self.project(b)
        bn = float(torch.linalg.norm(b))
        w = torch.zeros_like(b)
        if bn == 0.0:
            return w, 0, 0.0
        r = b.clone()
        z = self.project(self.precondition(r))
        d = z.clone()
        rz = float((r * z).sum())
        rel, it = 1.0, 0
        for it in range(1, max_iter + 1):
            hd = self.project(self.hvp(d))
            dhd = float((d * hd).sum())
            if not dhd > 0:                   # not positive definite here: give up
                break
            alpha = rz / dhd
            w = w + alpha * d
            r = r - alpha * hd
            rel = float(torch.linalg.norm(r)) / bn
            if rel <= rtol:
                break
            z = self.project(self.precondition(r))
            rz_new = float((r * z).sum())
            d = z + (rz_new / rz) * d
            rz = rz_new
        return w, it, rel


def _energy_gradient(x, rest, lam, top):
    """(gradient of the energy at x, its norm), autograd of :func:`flatten_energy`."""
    xg = x.detach().requires_grad_(True)
    with torch.enable_grad():
        e = flatten_energy(xg, rest.detach(), lam.detach(), top, _fixed_h(top, x))
        g, = torch.autograd.grad(e, xg)
    return g, float(torch.linalg.norm(g))


def _fixed_h(top, x):
    return None if top.fit_h else torch.tensor(top.h_solver, dtype=x.dtype, device=x.device)


def _inverted(x, top) -> bool:
    return bool((det3(edge_matrices(x[:top.n_verts], top.tets)) <= 0).any())


def _polish(x, rest, lam, top, opts):
    """Exact Newton steps (projected PCG, flip-free halving) until the gradient norm is
    below ``polish_tol``; returns ``(x, grad_norm, steps, the system at x)``."""
    g, gn = _energy_gradient(x, rest, lam, top)
    system = _System(x, rest, lam, top, "exact")
    steps = 0
    for steps in range(1, opts["polish_steps"] + 1):
        if gn <= opts["polish_tol"]:
            return x, gn, steps - 1, system.move_to(x)
        p, _, _ = system.move_to(x).solve(-g, opts["cg_tol"], opts["cg_max"])
        t = 1.0
        for _ in range(30):
            trial = x + t * p
            if not _inverted(trial, top):
                g_t, gn_t = _energy_gradient(trial, rest, lam, top)
                if gn_t < gn:
                    break
            t *= 0.5
        else:
            return x, gn, steps, system.move_to(x)
        x, g, gn = trial, g_t, gn_t
    return x, gn, steps, system.move_to(x)


# ---- the autograd function --------------------------------------------------------------
class _ImplicitFlatten(torch.autograd.Function):
    """(lam (B,), rests...) -> minimisers (N_b [+1], 3) in the solver's gauge, solver units.

    ``state`` carries the topologies and the options; the forward solves every mesh in
    one :func:`flatten_batch` call, the backward runs one PCG solve per mesh."""

    @staticmethod
    def forward(ctx, state, lam, *rests):
        tops, opts = state["tops"], state["opts"]
        items = []
        for b, (rest, top) in enumerate(zip(rests, tops)):
            item = {"verts": rest.detach().cpu().double().numpy() * opts["voxel_size"],
                    "tets": top.tets.cpu().numpy(), "labels": top.labels,
                    "lam": float(lam[b])}
            if top.fit_h:
                if top.h_init is not None:
                    item["h_init"] = top.h_init
            else:
                item["h"] = top.h
            items.append(item)
        results = flatten_batch(items, voxel_size=opts["voxel_size"], method="newton",
                                tol=opts["tol"], max_iter=opts["max_iter"],
                                device=rests[0].device, dtype=torch.float64)
        xs, info, systems = [], [], []
        vs = opts["voxel_size"]
        for b, (res, rest, top) in enumerate(zip(results, rests, tops)):
            if not np.array_equal(res.tets, top.tets.cpu().numpy()):
                raise MeshError(f"mesh {b}: the tets are oriented the other way round than "
                                f"in the first input (a mirrored input?)")
            x = torch.as_tensor(res.verts / vs, dtype=torch.float64, device=rest.device)
            if top.fit_h:
                x = torch.cat([x, x.new_tensor([[0.0, 0.0, res.h / vs]])])
            x, gn, steps, system = _polish(x, rest.detach(), lam[b].detach(), top, opts)
            system.kind = opts["hessian"]
            xs.append(x)
            systems.append(system)
            info.append({"grad_norm": gn, "converged": gn <= opts["polish_tol"],
                         "iterations": res.iterations + steps})
        state["info"] = info
        ctx.state = state
        ctx.systems = systems                 # their preconditioners serve the backward
        ctx.save_for_backward(lam, *rests, *xs)
        return tuple(xs)

    @staticmethod
    def backward(ctx, *grads):
        state = ctx.state
        tops, opts = state["tops"], state["opts"]
        nb = len(tops)
        saved = ctx.saved_tensors
        lam, rests, xs = saved[0], saved[1:1 + nb], saved[1 + nb:]
        g_lam = torch.zeros_like(lam)
        g_rests = []
        reports = []
        for b in range(nb):
            gx = grads[b]
            if gx is None or not bool(gx.any()):
                g_rests.append(None)
                continue
            system = ctx.systems[b]
            w, its, rel = system.solve(gx.to(torch.float64), opts["cg_tol"], opts["cg_max"])
            reports.append({"cg_iterations": its, "relative_residual": rel})
            if rel > opts["cg_tol"]:
                warnings.warn(f"Flatten backward: mesh {b}: CG stopped at relative residual "
                              f"{rel:.2e} > cg_tol={opts['cg_tol']:.0e} after {its} "
                              "iterations; the gradient is approximate", RuntimeWarning)
            with torch.enable_grad():
                rest = rests[b].detach().requires_grad_(True)
                lb = lam[b].detach().requires_grad_(True)
                ge = flatten_energy_gradient(xs[b], rest, lb, tops[b], _fixed_h(tops[b], xs[b]))
                gr, gl = torch.autograd.grad((ge * w).sum(), (rest, lb))
            g_rests.append(-gr)
            g_lam[b] = -gl
        state["backward"] = reports
        return (None, g_lam if ctx.needs_input_grad[1] else None, *g_rests)


# ---- the module -------------------------------------------------------------------------
def _as_list(value, n, name):
    if isinstance(value, (list, tuple)):
        if len(value) != n:
            raise ArgumentError(name, f"must have one entry per mesh ({n}), got {len(value)}")
        return list(value)
    return [value] * n


class Flatten(torch.nn.Module):
    """Differentiable flattening of tet meshes with fixed connectivity.

    Parameters
    ----------
    tets : (K, 4) int array or tensor, or a list of them (one topology per mesh).
    labels : (N,) vertex labels (0 interior, 1 fetal, 2 maternal, 3 rim) or a list per
        mesh; None: computed once, by :func:`~torch_flatten.sides.label_sides`, from the
        first positions the module sees for that mesh, then kept fixed.
    h : fixed half height (mm), a list per mesh, or None to fit ``h`` (returned, and
        differentiable).
    h_init : start of a fitted ``h`` (mm); default the mesh depth of the input.
    lam : default weight of the distortion term (a call may pass its own).
    voxel_size : the solver's length unit (mm), as in :func:`~torch_flatten.flatten_mesh`.
    tol : gradient-norm tolerance of the projected-Newton solve (:func:`flatten_batch`).
    polish_tol : gradient norm the exact Newton polish must reach (solver units); the
        gradient is exact only then (``FlattenOutput.converged``).
    polish_steps : most exact Newton steps after the solve.
    cg_tol, cg_max : relative residual and iteration cap of the PCG solves (polish and
        backward).
    max_iter : iteration cap of the projected-Newton solve.
    hessian : Hessian used by the backward solve: ``"exact"`` (analytic, unclamped, fused
        kernel; default), ``"autograd"`` (double backward of the torch energy; slower,
        same values) or ``"projected"`` (the solver's PSD-clamped one: approximate
        wherever a twist mode is clamped at the minimum).
    rim_voxels : rim half width (voxels) for the automatic labels.
    strict : raise instead of warn when the forward does not reach ``polish_tol``.

    Raises
    ------
    ArgumentError
        A bad option, or in :meth:`forward` bad positions (shape, dtype, non-finite
        values, vertices used by no tet, a list of the wrong length) or ``lam``.
    MeshError
        From the solver: positions whose tets are inverted or degenerate.
    """

    def __init__(self, tets, labels=None, h=None, *, h_init=None, lam=1.0, voxel_size=1.0,
                 tol=1e-8, polish_tol=1e-11, polish_steps=8, cg_tol=1e-11, cg_max=2000,
                 max_iter=None, hessian="exact", rim_voxels=5.0, strict=False):
        super().__init__()
        single = not isinstance(tets, (list, tuple))
        tet_list = [tets] if single else list(tets)
        if not tet_list:
            raise ArgumentError("tets", "needs at least one mesh")
        n = len(tet_list)
        self._tets_in = []
        for i, t in enumerate(tet_list):
            arr = t.detach().cpu().numpy() if isinstance(t, Tensor) else np.asarray(t)
            name = "tets" if single else f"tets[{i}]"
            if arr.ndim != 2 or arr.shape[1] != 4 or len(arr) == 0:
                raise ArgumentError(name, f"must have shape (K, 4), K >= 1, got {arr.shape}")
            if not np.issubdtype(arr.dtype, np.integer):
                raise ArgumentError(name, f"must hold integer vertex indices, got {arr.dtype}")
            self._tets_in.append(arr.astype(np.int64))
        self._labels_in = [labels] if single else _as_list(labels, n, "labels")
        hs = _as_list(h, n, "h")
        self._h = [check_positive("h" if single else f"h[{i}]", v, optional=True)
                   for i, v in enumerate(hs)]
        self._h_init = check_positive("h_init", h_init, optional=True)
        self.lam = check_positive("lam", lam)
        self.voxel_size = check_positive("voxel_size", voxel_size)
        self.rim_voxels = check_positive("rim_voxels", rim_voxels)
        if hessian not in HESSIANS:
            raise ArgumentError("hessian", f"must be one of {HESSIANS}, got {hessian!r}")
        for name, v in (("tol", tol), ("polish_tol", polish_tol), ("cg_tol", cg_tol)):
            check_positive(name, v)
        for name, v in (("polish_steps", polish_steps), ("cg_max", cg_max)):
            if isinstance(v, bool) or not isinstance(v, numbers.Integral) or v < 1:
                raise ArgumentError(name, f"must be an integer >= 1, got {v!r}")
        self.single = single
        self.strict = bool(strict)
        self.opts = {"voxel_size": self.voxel_size, "tol": float(tol),
                     "polish_tol": float(polish_tol), "polish_steps": int(polish_steps),
                     "cg_tol": float(cg_tol), "cg_max": int(cg_max), "max_iter": max_iter,
                     "hessian": hessian}
        self._tops: List[Optional[_Topology]] = [None] * n
        self.last_state = None

    @property
    def n_meshes(self) -> int:
        return len(self._tets_in)

    def labels(self, i: int = 0) -> Optional[np.ndarray]:
        """(N,) fixed vertex labels of mesh ``i``; None before its first forward."""
        top = self._tops[i]
        return None if top is None else top.labels.copy()

    def _topology(self, i: int, verts: np.ndarray, name: str) -> _Topology:
        """The fixed topology of mesh ``i``, built (and labelled) from its first input."""
        if self._tops[i] is not None:
            return self._tops[i]
        mesh = TetMesh(verts, self._tets_in[i])
        if mesh.n_unused:
            raise ArgumentError(name, f"{mesh.n_unused} vertices are used by no tet; drop "
                                      "them before flattening")
        lab_in = self._labels_in[i]
        if lab_in is None:
            labels, _ = label_sides(mesh, rim_width=self.rim_voxels * self.voxel_size)
        else:
            labels = check_labels(lab_in, mesh, "labels" if self.single else f"labels[{i}]")
        sign = np.where(labels == FETAL, 1.0, np.where(labels == MATERNAL, -1.0, 0.0))
        top = _Topology(torch.tensor(mesh.tets), torch.tensor(mesh.boundary_faces),
                        labels, torch.as_tensor(sign), mesh.n_verts, self._h[i], self._h_init,
                        self.voxel_size)
        self._tops[i] = top
        return top

    def _check_verts(self, v, name) -> Tensor:
        if not isinstance(v, Tensor):
            raise ArgumentError(name, f"must be a torch tensor, got {type(v).__name__}")
        if v.dim() != 2 or v.shape[1] != 3:
            raise ArgumentError(name, f"must have shape (N, 3), got {tuple(v.shape)}")
        if v.dtype not in (torch.float32, torch.float64):
            raise ArgumentError(name, f"must be float32 or float64, got {v.dtype}")
        if not bool(torch.isfinite(v).all()):
            raise ArgumentError(name, "holds NaN or inf")
        return v

    def _check_lam(self, lam, n) -> Tensor:
        if lam is None:
            lam = self.lam
        if isinstance(lam, Tensor):
            if lam.dim() > 1 or (lam.dim() == 1 and lam.shape[0] != n):
                raise ArgumentError("lam", f"must be a scalar or have shape ({n},), got "
                                           f"{tuple(lam.shape)}")
            bad = ~torch.isfinite(lam.detach()) | (lam.detach() <= 0)
            if bool(bad.any()):
                raise ArgumentError("lam", f"must be finite and > 0, got {lam.detach().tolist()}")
            return lam.to(torch.float64).expand(n)
        return torch.full((n,), check_positive("lam", lam), dtype=torch.float64)

    def forward(self, verts: Union[Tensor, Sequence[Tensor]], lam=None):
        """Flatten.

        Parameters
        ----------
        verts : (N, 3) tensor (one mesh), or a list of (N_b, 3) tensors (one per mesh
            topology given at construction, or any number sharing the single topology),
            or a (B, N, 3) tensor; positions in mm.
        lam : this call's distortion weight: a float, a () tensor or a (B,) tensor (may
            require grad); default the module's ``lam``.

        Returns
        -------
        FlattenOutput for a single (N, 3) input, else a list of them.
        """
        one = isinstance(verts, Tensor) and verts.dim() == 2
        if isinstance(verts, Tensor) and verts.dim() == 3:
            vlist = list(verts.unbind(0))
        elif one:
            vlist = [verts]
        elif isinstance(verts, (list, tuple)):
            vlist = list(verts)
        else:
            raise ArgumentError("verts", f"must be an (N, 3) tensor, a (B, N, 3) tensor or a "
                                         f"list of (N, 3) tensors, got {type(verts).__name__}")
        if not vlist:
            raise ArgumentError("verts", "no meshes given")
        shared = self.n_meshes == 1
        if not shared and len(vlist) != self.n_meshes:
            raise ArgumentError("verts", f"must hold one position tensor per mesh "
                                         f"({self.n_meshes}), got {len(vlist)}")
        names = ["verts"] if one else [f"verts[{b}]" for b in range(len(vlist))]
        vlist = [self._check_verts(v, nm) for v, nm in zip(vlist, names)]
        device = vlist[0].device
        if any(v.device != device for v in vlist):
            raise ArgumentError("verts", "all position tensors must be on one device")
        tops = []
        for b, (v, nm) in enumerate(zip(vlist, names)):
            i = 0 if shared else b
            top = self._topology(i, v.detach().cpu().double().numpy(), nm)
            if v.shape[0] != top.n_verts:
                raise ArgumentError(nm, f"must have {top.n_verts} vertices (as the first "
                                        f"input), got {v.shape[0]}")
            tops.append(top.to(device))
        lam_t = self._check_lam(lam, len(vlist)).to(device)
        rests = [v.to(torch.float64) / self.voxel_size for v in vlist]
        state = {"tops": tops, "opts": self.opts}
        xs = _ImplicitFlatten.apply(state, lam_t, *rests)
        self.last_state = state
        vs = self.voxel_size
        outs = []
        for b, (x, rest, top, v) in enumerate(zip(xs, rests, tops, vlist)):
            inf = state["info"][b]
            if not inf["converged"]:
                msg = (f"Flatten: mesh {b}: gradient norm {inf['grad_norm']:.2e} > polish_tol="
                       f"{self.opts['polish_tol']:.0e}; its gradient is not exact")
                if self.strict:
                    raise RuntimeError(msg)
                warnings.warn(msg, RuntimeWarning)
            center, rot = template_frame_torch(rest, top)
            ref = (rest - center) @ rot.T
            flat = _procrustes_in_plane(x[:top.n_verts], ref[:, :2], _vertex_mass(rest, top))
            h = x[top.n_verts, 2] * vs if top.fit_h else torch.tensor(top.h, dtype=torch.float64,
                                                                      device=device)
            outs.append(FlattenOutput(verts=(flat * vs).to(v.dtype), h=h.to(v.dtype),
                                      grad_norm=inf["grad_norm"], converged=inf["converged"],
                                      iterations=inf["iterations"]))
        return outs[0] if one else outs
