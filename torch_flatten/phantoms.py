"""Synthetic placentas with known ground truth.

A placenta is built *flat*, in template coordinates ``(u, v, w)``: an elliptic disc
(semi-axes ``a, b``, ~20 x 15 cm) whose half thickness ``t(u, v)`` is smooth, thickest near
a (possibly off-centre) point and thinning towards the rim; ``w`` is the height, the fetal
side at ``w = +t``, the maternal side at ``w = -t``.  A known, analytic, orientation
preserving bend map carries it into the scanner (bowls = spherical caps, cylindrical
wraps, folds = flat part + tight bend, gentle saddles), followed by a rigid pose.  Every
map has a closed-form inverse, so each voxel centre can be rasterised exactly (invert the
map, test whether the flat point lies inside the flat placenta) and every world point gets
its true template coordinates and its true side.

Entry points
------------
- :func:`bend_points` / :func:`curved_slab_mesh`: the original slab phantom (kept as is).
- :class:`Phantom`: one synthetic placenta (geometry, pose, voxel grid, texture), with
  :meth:`Phantom.to_scanner`, :meth:`Phantom.to_flat`, :meth:`Phantom.side_labels`,
  :meth:`Phantom.rasterize`, :meth:`Phantom.image`, :meth:`Phantom.texture`.
- :func:`make_phantom`: a random phantom of a shape family from a seed.
- :func:`phantom_mesh`: a structured (Kuhn) tet mesh of a phantom with per-vertex truth,
  no meshing library, deterministic and fast.
- :func:`write_phantom` / :func:`load_truth`: NIfTI segmentation, BOLD-like image and
  ground truth on disk.
- :func:`make_cohort`: a 28-subject cohort (``size="full"``) or a 4-subject ``"demo"``
  with ``manifest.csv`` (``id,seg,image``).

Ground-truth conventions
------------------------
- True template coordinates are the flat ``(u, v, w)`` in mm.  A flattening that maps to
  two planes at ``+-h`` cannot keep an uneven thickness, so compare in-plane coordinates
  ``(u, v)`` (after a 2D similarity), and heights only through their sign / ``w / t``.
- ``truth["h"]`` is the area-mean half thickness (the plane height that keeps the volume).
- Bowls use the azimuthal-equidistant map of the sphere (radial geodesics are
  preserved, circles shrink by ``sin(theta)/theta``), saddles the composition of two
  opposite cylindrical bends: both are not isometries (non-zero Gaussian curvature), so
  their truth is one reasonable flattening, not the unique optimum.  Wraps and folds are
  isometric on the mid-surface.
"""
from __future__ import annotations

import csv
import itertools
import json
import os
from dataclasses import asdict, dataclass, field

import numpy as np

__all__ = ["curved_slab_mesh", "bend_points", "Phantom", "make_phantom", "phantom_mesh",
           "write_phantom", "load_truth", "make_cohort", "SHAPES", "COHORT_SIZES"]

SHAPES = ("bowl", "wrap", "fold", "saddle", "flat")

# Kuhn split of the unit cube: one tet per permutation of the axes, all sharing the
# diagonal (0,0,0)-(1,1,1); neighbouring cubes then share faces exactly.
_CORNER = {c: i for i, c in enumerate(itertools.product((0, 1), repeat=3))}
_KUHN = []
for perm in itertools.permutations(range(3)):
    path = [(0, 0, 0)]
    for ax in perm:
        nxt = list(path[-1]); nxt[ax] = 1; path.append(tuple(nxt))
    _KUHN.append([_CORNER[p] for p in path])
_KUHN = np.array(_KUHN)


# --------------------------------------------------------------------------------------
# Planar curves made of straight and circular pieces (arc length s, offset w).
# --------------------------------------------------------------------------------------
class _Curve:
    """A C1 planar curve of line and arc pieces, parameterised by arc length.

    ``breaks`` (increasing) split ``[s_min, inf)`` into pieces of constant curvature
    ``kappas`` (one more than ``breaks``; ``kappa > 0`` puts the centre of curvature on the
    ``+n`` side).  The curve passes through the origin at ``s = 0`` with tangent ``+x``;
    ``n = (-sin phi, cos phi)`` is the left normal.  ``(s, w) -> gamma(s) + w n(s)``.
    """

    def __init__(self, breaks, kappas, s_min):
        breaks = [float(b) for b in breaks]
        self.starts = np.array([float(s_min)] + breaks)
        self.ends = np.array(breaks + [np.inf])
        self.kappas = np.array([float(k) for k in kappas])
        assert len(self.kappas) == len(self.starts)
        p, phi = np.zeros(2), 0.0
        ps, phis = [], []
        for s0, s1, k in zip(self.starts, self.ends, self.kappas):
            ps.append(p.copy()); phis.append(phi)
            if np.isfinite(s1):
                p, phi = self._eval(p, phi, k, s1 - s0)
        self.p0, self.phi0 = np.array(ps), np.array(phis)
        # Re-anchor: gamma(0) = 0, tangent +x at s = 0.
        i = int(np.searchsorted(self.ends, 0.0))
        g0, f0 = self._eval(self.p0[i], self.phi0[i], self.kappas[i], 0.0 - self.starts[i])
        c, s = np.cos(-f0), np.sin(-f0)
        rot = np.array([[c, -s], [s, c]])
        self.p0 = (self.p0 - g0) @ rot.T
        self.phi0 = self.phi0 - f0

    @staticmethod
    def _eval(p, phi, k, ds):
        ds = np.asarray(ds, float)
        if k == 0.0:
            return p + ds[..., None] * np.array([np.cos(phi), np.sin(phi)]), phi + 0.0 * ds
        c = p + np.array([-np.sin(phi), np.cos(phi)]) / k
        ph = phi + k * ds
        return c + np.stack([np.sin(ph), -np.cos(ph)], -1) / k, ph

    def forward(self, s, w):
        """(P,) arc lengths and offsets -> (P, 2) points."""
        s = np.asarray(s, float); w = np.asarray(w, float)
        i = np.clip(np.searchsorted(self.ends, s), 0, len(self.starts) - 1)
        out = np.empty(s.shape + (2,))
        for j in np.unique(i):
            m = i == j
            g, ph = self._eval(self.p0[j], self.phi0[j], self.kappas[j], s[m] - self.starts[j])
            out[m] = g + w[m][:, None] * np.stack([-np.sin(ph), np.cos(ph)], -1)
        return out

    def inverse_candidates(self, q, tol=1e-9):
        """(P, 2) points -> list of ``(s, w, valid)``, one per curve piece."""
        out = []
        for s0, s1, k, p, phi in zip(self.starts, self.ends, self.kappas, self.p0, self.phi0):
            if k == 0.0:
                d = q - p
                s = s0 + d @ np.array([np.cos(phi), np.sin(phi)])
                w = d @ np.array([-np.sin(phi), np.cos(phi)])
                valid = (s >= s0 - tol) & (s <= s1 + tol)
            else:
                c = p + np.array([-np.sin(phi), np.cos(phi)]) / k
                d = q - c
                r = np.linalg.norm(d, axis=1)
                sg = np.sign(k)
                w = 1.0 / k - sg * r
                ph = np.arctan2(sg * d[:, 0], -sg * d[:, 1])
                dphi = sg * np.mod(sg * (ph - phi), 2 * np.pi)
                s = s0 + dphi / k
                valid = (s <= s1 + tol) & (r > 0) & (sg * (1.0 / k - w) > 0)
            out.append((s, w, valid))
        return out


def _wrap_curve(radius, extent):
    return _Curve([extent], [1.0 / radius, 0.0], -extent)


def _fold_curve(bend_radius, fold_at, fold_angle, extent):
    return _Curve([fold_at, fold_at + fold_angle * bend_radius], [0.0, 1.0 / bend_radius, 0.0],
                  -extent)


def _bend_u(curve, p):
    """Bend along u: (u, v, w) -> (x(u, w), v, z(u, w))."""
    xz = curve.forward(p[:, 0], p[:, 2])
    return np.stack([xz[:, 0], p[:, 1], xz[:, 1]], 1)


def _unbend_u(curve, q):
    return [(np.stack([s, q[:, 1], w], 1), ok)
            for s, w, ok in curve.inverse_candidates(q[:, [0, 2]])]


def _bend_v(curve, p):
    """Bend along v: (x, y, z) -> (x, y'(y, z), z'(y, z))."""
    yz = curve.forward(p[:, 1], p[:, 2])
    return np.stack([p[:, 0], yz[:, 0], yz[:, 1]], 1)


def _unbend_v(curve, q):
    return [(np.stack([q[:, 0], s, w], 1), ok)
            for s, w, ok in curve.inverse_candidates(q[:, [1, 2]])]


def _bowl(flat, radius):
    u, v, w = flat.T
    r = radius - w
    rho = np.hypot(u, v)
    th = rho / radius
    scale = np.where(rho > 0, np.sin(th) / np.where(rho > 0, rho, 1.0), 1.0 / radius)
    return np.stack([r * scale * u, r * scale * v, radius - r * np.cos(th)], axis=1)


def _unbowl(q, radius):
    d = q - np.array([0.0, 0.0, radius])
    r = np.linalg.norm(d, axis=1)
    w = radius - r
    rxy = np.hypot(d[:, 0], d[:, 1])
    th = np.arctan2(rxy, -d[:, 2])
    scale = np.where(rxy > 0, radius * th / np.where(rxy > 0, rxy, 1.0), 0.0)
    return np.stack([d[:, 0] * scale, d[:, 1] * scale, w], 1)


def bend_points(flat: np.ndarray, shape: str = "bowl", radius: float = 60.0, *,
                radius2: float | None = None, fold_at: float = 20.0,
                fold_angle: float = 2.0, extent: float | None = None) -> np.ndarray:
    """Map flat template points (u, v, w) into a curved in-vivo shape.

    Parameters
    ----------
    flat : (P, 3) points, ``w`` the height (fetal side ``w > 0``).
    shape : ``"bowl"`` (spherical cap), ``"wrap"`` (cylinder about the y axis),
        ``"fold"`` (flat for ``u < fold_at``, then a bend of radius ``radius`` through
        ``fold_angle`` radians, then flat again), ``"saddle"`` (a wrap about y of radius
        ``radius`` followed by an opposite bend about x of radius ``radius2``),
        ``"flat"`` (identity).
    radius : radius of curvature (mm) of the mid-surface; the centre of curvature lies on
        the fetal side, so the maternal side is convex (the saddle's second bend has it on
        the maternal side).
    radius2 : saddle only, default ``2 * radius``.
    fold_at, fold_angle : fold only.
    extent : how far (mm, |u| or |v|) the curves are defined; default covers ``|flat|``.

    Returns
    -------
    (P, 3) bent points.  The map is an isometry of the mid-surface (wrap, fold) or close to
    one (bowl, saddle) and is orientation preserving where ``|w| < radius``.
    """
    flat = np.asarray(flat, float)
    u, v, w = flat.T
    r = radius - w
    if shape == "flat":
        return flat.copy()
    if shape == "wrap":
        th = u / radius
        return np.stack([r * np.sin(th), v, radius - r * np.cos(th)], axis=1)
    if shape == "bowl":
        return _bowl(flat, radius)
    ext = extent if extent is not None else float(np.abs(flat[:, :2]).max(initial=1.0)) + 10.0
    if shape == "fold":
        return _bend_u(_fold_curve(radius, fold_at, fold_angle, ext), flat)
    if shape == "saddle":
        r2 = radius2 if radius2 is not None else 2.0 * radius
        p = _bend_u(_wrap_curve(radius, ext), flat)
        return _bend_v(_Curve([ext + radius], [-1.0 / r2, 0.0], -(ext + radius)), p)
    raise ValueError(f"unknown shape {shape!r}; expected one of {SHAPES}")


def _elliptic_kuhn_grid(semi_axes, spacing, layers):
    """Kuhn tets (6 per cell) of the grid cells whose centre lies in an ellipse.

    Returns the used nodes' ``u``, ``v`` (mm) and normalised height ``s`` in [-1, 1]
    (``layers`` cells through the thickness), and (K, 4) tets indexing those nodes.
    """
    a, b = semi_axes
    nx, ny = int(np.ceil(a / spacing)), int(np.ceil(b / spacing))
    xs = np.arange(-nx, nx + 1) * spacing
    ys = np.arange(-ny, ny + 1) * spacing
    ss = np.linspace(-1.0, 1.0, layers + 1)
    gx, gy, gs = np.meshgrid(xs, ys, ss, indexing="ij")
    idx = np.arange(gx.size).reshape(gx.shape)
    cx = 0.5 * (xs[:-1] + xs[1:])
    cy = 0.5 * (ys[:-1] + ys[1:])
    ii, jj = np.nonzero((cx[:, None] / a) ** 2 + (cy[None, :] / b) ** 2 <= 1.0)
    corners = np.concatenate([np.stack([idx[ii + dx, jj + dy, k + dz]
                                        for dx, dy, dz in _CORNER], 1) for k in range(layers)])
    tets = corners[:, _KUHN].reshape(-1, 4)
    used = np.unique(tets)
    remap = np.full(gx.size, -1)
    remap[used] = np.arange(len(used))
    return gx.ravel()[used], gy.ravel()[used], gs.ravel()[used], remap[tets]


def _orient_and_label(verts, tets, s):
    """Positively orient ``tets`` on ``verts``; truth labels from the height ``s``:
    1 fetal top (s = 1), 2 maternal bottom (s = -1), 3 other boundary (side wall)."""
    from .mesh import boundary_faces
    e = verts[tets[:, 1:]] - verts[tets[:, :1]]
    neg = np.linalg.det(e) < 0
    tets[neg, 2], tets[neg, 3] = tets[neg, 3].copy(), tets[neg, 2].copy()
    labels = np.zeros(len(verts), np.int64)
    labels[np.unique(boundary_faces(tets))] = 3
    labels[s == 1.0] = 1
    labels[s == -1.0] = 2
    return tets.astype(np.int64), labels


def curved_slab_mesh(semi_axes=(60.0, 40.0), half_thickness=9.0, spacing=6.0, layers=3,
                     shape="bowl", radius=60.0):
    """An elliptic slab tet mesh bent into a curved placenta-like shape.

    Parameters
    ----------
    semi_axes : (a, b) ellipse semi-axes of the flat disc (mm).
    half_thickness : half height of the flat slab (mm); the true ``h``.
    spacing : in-plane grid spacing (mm).
    layers : number of cell layers through the thickness.
    shape, radius : see :func:`bend_points`.

    Returns
    -------
    verts : (N, 3) bent positions (mm).
    tets : (K, 4) int64, positively oriented.
    truth : dict with ``flat`` (N, 3) true template coordinates, ``labels`` (N,) int
        (1 fetal top, 2 maternal bottom, 3 side wall, 0 interior) and ``h``.
    """
    u, v, s, tets = _elliptic_kuhn_grid(semi_axes, spacing, layers)
    flat = np.stack([u, v, s * half_thickness], 1)
    verts = bend_points(flat, shape, radius)
    tets, labels = _orient_and_label(verts, tets, s)
    return verts, tets, {"flat": flat, "labels": labels, "h": half_thickness}


# --------------------------------------------------------------------------------------
# The phantom
# --------------------------------------------------------------------------------------
@dataclass
class Phantom:
    """One synthetic placenta: flat geometry, bend, pose, voxel grid and texture.

    Parameters (all lengths mm)
    ----------
    shape : one of :data:`SHAPES`.
    semi_axes : (a, b) of the flat elliptic disc.
    t_center, t_rim : half thickness at the thickest point and at the rim.
    thick_offset : (u, v) of the thickest point (off-centre thickness when non-zero).
    radius : bowl / wrap / saddle radius of curvature; the fold's bend radius.
    radius2 : the saddle's second (opposite) radius.
    fold_at, fold_angle : where the fold's bend starts (u) and its angle (radians).
    rotation : 3x3 (row-major, 9 floats) object rotation into the scanner.
    translation : (3,) object offset in the scanner.
    voxel_size : (3,) voxel spacing of the scanner grid.
    grid_origin_jitter : sub-voxel shift of the grid (mm), part of the seeded pose.
    cotyledons : list of ``[u, v, sigma, amplitude, phase]`` hyperintense blobs (flat).
    gradient : maternal-to-fetal intensity drop (maternal side brighter).
    noise : Gaussian noise sd of the image (relative to the placenta's base intensity 1).
    seed : seed of the image noise.
    """

    shape: str = "bowl"
    semi_axes: tuple = (100.0, 75.0)
    t_center: float = 12.0
    t_rim: float = 5.0
    thick_offset: tuple = (0.0, 0.0)
    radius: float = 120.0
    radius2: float = 250.0
    fold_at: float = 30.0
    fold_angle: float = 2.0
    rotation: tuple = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0)
    translation: tuple = (0.0, 0.0, 0.0)
    voxel_size: tuple = (3.0, 3.0, 3.0)
    grid_origin_jitter: tuple = (0.0, 0.0, 0.0)
    cotyledons: list = field(default_factory=list)
    gradient: float = 0.3
    noise: float = 0.05
    seed: int = 0

    def __post_init__(self):
        if self.shape not in SHAPES:
            raise ValueError(f"unknown shape {self.shape!r}; expected one of {SHAPES}")
        a, b = self.semi_axes
        ext = max(a, b) + 20.0
        if self.shape in ("wrap", "saddle"):
            self._cu = _wrap_curve(self.radius, ext)
        elif self.shape == "fold":
            self._cu = _fold_curve(self.radius, self.fold_at, self.fold_angle, ext)
        else:
            self._cu = None
        self._cv = (_Curve([ext + self.radius], [-1.0 / self.radius2, 0.0], -(ext + self.radius))
                    if self.shape == "saddle" else None)

    # ---- (de)serialisation ------------------------------------------------------------
    def to_dict(self) -> dict:
        d = asdict(self)
        return json.loads(json.dumps(d, default=lambda o: np.asarray(o).tolist()))

    @classmethod
    def from_dict(cls, d) -> "Phantom":
        d = dict(d)
        for k in ("semi_axes", "thick_offset", "rotation", "translation", "voxel_size",
                  "grid_origin_jitter"):
            if k in d:
                d[k] = tuple(float(x) for x in d[k])
        return cls(**d)

    # ---- flat geometry --------------------------------------------------------------
    @property
    def R(self) -> np.ndarray:
        return np.asarray(self.rotation, float).reshape(3, 3)

    def half_thickness(self, u, v):
        """Half thickness ``t(u, v)``: ``t_rim + (t_center - t_rim) (1 - rho^2)``, rho the
        elliptic radius about ``thick_offset`` scaled so ``rho <= 1`` on the whole disc."""
        a, b = self.semi_axes
        cu, cv = self.thick_offset
        aa, bb = a + abs(cu), b + abs(cv)
        rho2 = ((np.asarray(u) - cu) / aa) ** 2 + ((np.asarray(v) - cv) / bb) ** 2
        return self.t_rim + (self.t_center - self.t_rim) * np.clip(1.0 - rho2, 0.0, None)

    def true_h(self, n=401) -> float:
        """Area-mean half thickness over the flat disc (the volume-keeping plane height)."""
        a, b = self.semi_axes
        uu, vv = np.meshgrid(np.linspace(-a, a, n), np.linspace(-b, b, n), indexing="ij")
        m = (uu / a) ** 2 + (vv / b) ** 2 <= 1
        return float(self.half_thickness(uu[m], vv[m]).mean())

    def flat_excess(self, flat):
        """(P,) how far (mm, approx.) a flat point lies outside the flat placenta
        (<= 0 inside): max of the outline's signed distance and ``|w| - t``."""
        flat = np.asarray(flat, float)
        a, b = self.semi_axes
        u, v, w = flat.T
        f = (u / a) ** 2 + (v / b) ** 2 - 1.0
        g = 2.0 * np.hypot(u / a ** 2, v / b ** 2)
        d_out = f / np.maximum(g, 1e-12)
        return np.maximum(d_out, np.abs(w) - self.half_thickness(u, v))

    def inside_flat(self, flat):
        return self.flat_excess(flat) <= 0.0

    # ---- maps ---------------------------------------------------------------------
    def bend(self, flat):
        """Flat (P, 3) -> object frame (before the rigid pose)."""
        flat = np.asarray(flat, float)
        if self.shape == "flat":
            return flat.copy()
        if self.shape == "bowl":
            return _bowl(flat, self.radius)
        p = _bend_u(self._cu, flat)
        return _bend_v(self._cv, p) if self._cv is not None else p

    def _unbend_candidates(self, q):
        if self.shape == "flat":
            return [(q.copy(), np.ones(len(q), bool))]
        if self.shape == "bowl":
            return [(_unbowl(q, self.radius), np.ones(len(q), bool))]
        if self._cv is not None:
            out = []
            for p, ok in _unbend_v(self._cv, q):
                out += [(f, ok & ok2) for f, ok2 in _unbend_u(self._cu, p)]
            return out
        return _unbend_u(self._cu, q)

    def to_scanner(self, flat):
        """Flat template points (P, 3) -> scanner world mm (P, 3)."""
        return self.bend(flat) @ self.R.T + np.asarray(self.translation)

    def to_flat(self, world):
        """Scanner points (P, 3) -> ``(flat (P, 3), inside (P,) bool)``.

        Among the inverse's candidates (one per curve piece) the one inside the flat
        placenta is taken (the map is injective there), else the one nearest to it.
        """
        world = np.asarray(world, float).reshape(-1, 3)
        q = (world - np.asarray(self.translation)) @ self.R
        best = np.full((len(q), 3), np.nan)
        best_ex = np.full(len(q), np.inf)
        for f, ok in self._unbend_candidates(q):
            ex = np.where(ok, self.flat_excess(f), np.inf)
            better = ex < best_ex
            best[better] = f[better]
            best_ex[better] = ex[better]
        return best, best_ex <= 0.0

    def side_labels(self, world):
        """(P,) true side of scanner points near the surface: 1 fetal, 2 maternal, 3 rim
        (the side wall), by the nearest of the three flat surfaces."""
        flat, _ = self.to_flat(world)
        a, b = self.semi_axes
        u, v, w = flat.T
        t = self.half_thickness(u, v)
        f = (u / a) ** 2 + (v / b) ** 2 - 1.0
        g = 2.0 * np.hypot(u / a ** 2, v / b ** 2)
        d_side = -f / np.maximum(g, 1e-12)
        d = np.stack([t - w, w + t, d_side], 1)      # signed distances, > 0 inside
        lab = np.argmin(d, axis=1) + 1
        lab[~np.isfinite(flat).all(1)] = 3
        return lab.astype(np.int64)

    # ---- voxel grid -------------------------------------------------------------------
    def surface_samples(self, n=61):
        a, b = self.semi_axes
        th = np.linspace(0, 2 * np.pi, 4 * n, endpoint=False)
        pts = []
        for r in np.linspace(0, 1, n):
            u, v = r * a * np.cos(th), r * b * np.sin(th)
            t = self.half_thickness(u, v)
            pts += [np.stack([u, v, t], 1), np.stack([u, v, -t], 1)]
        return np.concatenate(pts)

    def grid(self, margin_vox=3):
        """Axis-aligned scanner grid covering the placenta: ``(shape, affine)``."""
        vox = np.asarray(self.voxel_size, float)
        pts = self.to_scanner(self.surface_samples())
        lo = np.floor(pts.min(0) / vox - margin_vox) * vox + np.asarray(self.grid_origin_jitter)
        hi = pts.max(0) + margin_vox * vox
        shape = tuple(int(x) for x in np.ceil((hi - lo) / vox) + 1)
        affine = np.eye(4)
        affine[:3, :3] = np.diag(vox)
        affine[:3, 3] = lo
        return shape, affine

    def rasterize(self, margin_vox=3):
        """Voxel-centre rasterisation on :meth:`grid`.

        Returns
        -------
        dict with ``mask`` (X, Y, Z) uint8, ``coords`` (X, Y, Z, 3) float32 true template
        coordinates (NaN outside), ``side`` (X, Y, Z) int8 true side of mask-boundary voxels
        (1 fetal, 2 maternal, 3 rim; 4 inner voxels; 0 outside), ``affine``.
        """
        from scipy import ndimage
        shape, affine = self.grid(margin_vox)
        ijk = np.stack(np.meshgrid(*[np.arange(s) for s in shape], indexing="ij"), -1)
        world = ijk.reshape(-1, 3) @ affine[:3, :3].T + affine[:3, 3]
        flat, inside = self.to_flat(world)
        mask = inside.reshape(shape)
        coords = np.where(inside[:, None], flat, np.nan).astype(np.float32).reshape(shape + (3,))
        edge = mask & ~ndimage.binary_erosion(mask, structure=np.ones((3, 3, 3), bool))
        side = np.zeros(shape, np.int8)
        side[mask] = 4
        side[edge] = self.side_labels(world[edge.ravel()])
        return {"mask": mask.astype(np.uint8), "coords": coords, "side": side,
                "affine": affine}

    # ---- texture ------------------------------------------------------------------------
    def texture(self, flat, frame=None, n_frames=1):
        """Noise-free BOLD-like intensity at flat points (P, 3) (placenta only).

        ``1 + gradient * (1 - w/t)/2`` (maternal side brighter) plus cotyledons: Gaussian
        blobs in (u, v) strongest on the maternal side; with ``frame`` their amplitude
        oscillates (10 %) with their own phase over ``n_frames``.
        """
        flat = np.asarray(flat, float)
        u, v, w = flat.T
        s = np.clip(w / self.half_thickness(u, v), -1, 1)
        out = 1.0 + self.gradient * 0.5 * (1.0 - s)
        prof = np.exp(-((s + 0.3) / 0.9) ** 2)
        for cu, cv, sig, amp, ph in self.cotyledons:
            a = amp
            if frame is not None:
                a = amp * (1.0 + 0.1 * np.sin(2 * np.pi * frame / max(n_frames, 1) + ph))
            out = out + a * prof * np.exp(-((u - cu) ** 2 + (v - cv) ** 2) / (2 * sig * sig))
        return out

    def image(self, raster=None, frames=1, background=0.5):
        """BOLD-like image on the grid: (X, Y, Z) float32, or (X, Y, Z, T) with
        ``frames > 1``; texture inside, ``background`` outside, Gaussian noise."""
        raster = raster if raster is not None else self.rasterize()
        mask = raster["mask"].astype(bool)
        flat = raster["coords"][mask].astype(float)
        rng = np.random.default_rng([int(self.seed), 7])
        vols = []
        for t in range(frames):
            vol = np.full(mask.shape, background, float)
            vol[mask] = self.texture(flat, frame=t if frames > 1 else None, n_frames=frames)
            vol += self.noise * rng.standard_normal(mask.shape)
            vols.append(vol.astype(np.float32))
        return vols[0] if frames == 1 else np.stack(vols, -1)


def _honeycomb(a, b, spacing, rng):
    """Cotyledon centres on a jittered hexagonal lattice inside the disc."""
    out = []
    dy = spacing * np.sqrt(3) / 2
    off = rng.uniform(0, spacing, 2)
    for j in range(-int(b / dy) - 2, int(b / dy) + 3):
        for i in range(-int(a / spacing) - 2, int(a / spacing) + 3):
            u = (i + 0.5 * (j % 2)) * spacing + off[0] - spacing / 2
            v = j * dy + off[1] - dy / 2
            u, v = np.array([u, v]) + rng.normal(0, 0.12 * spacing, 2)
            if (u / a) ** 2 + (v / b) ** 2 <= 0.85 ** 2:
                out.append([float(u), float(v), float(spacing * rng.uniform(0.18, 0.26)),
                            float(rng.uniform(0.4, 0.9)), float(rng.uniform(0, 2 * np.pi))])
    return out


def _random_rotation(rng):
    from scipy.spatial.transform import Rotation
    q = rng.standard_normal(4)
    return Rotation.from_quat(q / np.linalg.norm(q)).as_matrix()


def make_phantom(shape="bowl", seed=0, *, scale=1.0, voxel_size=None, offcentre=None,
                 rotate=True, **overrides) -> Phantom:
    """A random, realistic phantom of a shape family, deterministic in ``seed``.

    Parameters
    ----------
    shape : one of :data:`SHAPES`.
    seed : int; draws size (~20 x 15 cm at ``scale=1``), thickness (2-2.8 cm centre,
        0.8-1.2 cm rim), curvature, pose and texture.
    scale : lengths are scaled (``scale < 1`` gives small, fast phantoms).
    voxel_size : (3,) mm, or one number for isotropic voxels; default 3 mm isotropic.
    offcentre : True / False to force an off-centre thickness maximum; default random.
    rotate : random rotation and translation (else identity pose).
    overrides : any :class:`Phantom` field, applied last.
    """
    if shape not in SHAPES:
        raise ValueError(f"unknown shape {shape!r}; expected one of {SHAPES}")
    rng = np.random.default_rng([int(seed), SHAPES.index(shape)])
    a = rng.uniform(88.0, 108.0) * scale
    b = a * rng.uniform(0.68, 0.82)
    tc = rng.uniform(10.0, 14.0) * scale
    tr = rng.uniform(4.0, 6.0) * scale
    if offcentre is None:
        offcentre = bool(rng.random() < 0.5)
    off = (0.0, 0.0)
    if offcentre:
        ang = rng.uniform(0, 2 * np.pi)
        frac = rng.uniform(0.3, 0.5)
        off = (float(frac * a * np.cos(ang)), float(frac * b * np.sin(ang)))
    kw = {}
    if shape == "bowl":
        kw["radius"] = rng.uniform(90.0, 200.0) * scale
    elif shape == "wrap":
        kw["radius"] = rng.uniform(70.0, 150.0) * scale
    elif shape == "saddle":
        kw["radius"] = rng.uniform(180.0, 300.0) * scale
        kw["radius2"] = rng.uniform(220.0, 350.0) * scale
    elif shape == "fold":
        kw["fold_at"] = float(rng.uniform(0.15, 0.45) * a)
        kw["fold_angle"] = float(rng.uniform(np.deg2rad(100), np.deg2rad(140)))
        kw["radius"] = 1.0   # placeholder, set below from the local thickness
    rot = _random_rotation(rng) if rotate else np.eye(3)
    trans = rng.uniform(-25.0, 25.0, 3) if rotate else np.zeros(3)
    jitter = rng.uniform(0, 1, 3)
    vox = np.broadcast_to(np.asarray(voxel_size if voxel_size is not None else 3.0, float),
                          (3,)).copy()
    cot = _honeycomb(a, b, rng.uniform(28.0, 36.0) * scale, rng)
    params = dict(shape=shape, semi_axes=(float(a), float(b)), t_center=float(tc),
                  t_rim=float(tr), thick_offset=off, rotation=tuple(rot.ravel().tolist()),
                  translation=tuple(trans.tolist()), voxel_size=tuple(vox.tolist()),
                  grid_origin_jitter=tuple((jitter * vox).tolist()), cotyledons=cot,
                  seed=int(seed), **kw)
    params.update(overrides)
    if shape == "fold" and "radius" not in overrides:
        tmp = Phantom(**{**params, "shape": "flat"})
        # Largest half thickness along the bend's strip, plus two voxels of inner radius.
        us = np.linspace(params["fold_at"], a, 50)
        vs = np.linspace(-b, b, 50)
        uu, vv = np.meshgrid(us, vs)
        tmax = float(tmp.half_thickness(uu, vv).max())
        params["radius"] = float(tmax + 2.0 * float(vox.max()) + rng.uniform(0.0, 3.0) * scale)
    return Phantom(**params)


# --------------------------------------------------------------------------------------
# Structured tet mesh of a phantom
# --------------------------------------------------------------------------------------
def phantom_mesh(phantom, spacing=6.0, layers=2, *, scanner=True, seed=0, **phantom_kw):
    """A structured Kuhn tet mesh of a phantom with per-vertex truth.

    The flat disc is gridded at ``spacing`` (cells whose centre lies inside the ellipse),
    each column split into ``layers`` cells of normalised height, so ``w = s t(u, v)``
    with ``s`` in ``[-1, 1]``; then bent (and posed, with ``scanner``).

    Parameters
    ----------
    phantom : :class:`Phantom`, or a shape name: then ``make_phantom(shape, seed,
        **phantom_kw)``.
    spacing : in-plane grid spacing (mm).  ~6 mm and 2 layers gives ~7,000 tets for the
        full-size placenta (the paper's meshes: ~6,500).
    layers : cell layers through the thickness.
    scanner : apply the phantom's rigid pose (else the object frame).

    Returns
    -------
    verts : (N, 3) float64 positions (mm).
    tets : (K, 4) int64, positively oriented.
    truth : dict with ``flat`` (N, 3) true template coordinates, ``labels`` (N,) int64
        (1 fetal top, 2 maternal bottom, 3 side wall, 0 interior), ``h`` (area-mean half
        thickness), ``phantom`` (the :class:`Phantom`).
    """
    ph = phantom if isinstance(phantom, Phantom) else make_phantom(phantom, seed=seed,
                                                                    **phantom_kw)
    u, v, s, tets = _elliptic_kuhn_grid(ph.semi_axes, spacing, layers)
    flat = np.stack([u, v, s * ph.half_thickness(u, v)], 1)
    verts = ph.to_scanner(flat) if scanner else ph.bend(flat)
    tets, labels = _orient_and_label(verts, tets, s)
    return verts, tets, {"flat": flat, "labels": labels, "h": ph.true_h(),
                                          "phantom": ph}


# --------------------------------------------------------------------------------------
# Files and cohorts
# --------------------------------------------------------------------------------------
def _save_nifti(path, data, affine, zooms):
    import nibabel as nib
    img = nib.Nifti1Image(np.asarray(data), affine)
    img.header.set_xyzt_units("mm", "sec")
    img.header.set_qform(affine, code=1)
    img.header.set_sform(affine, code=1)
    if np.asarray(data).ndim == 4:
        img.header.set_zooms(tuple(zooms) + (3.0,))   # TR-like frame spacing
    nib.save(img, str(path))
    return str(path)


def write_phantom(phantom, out_dir, sid, *, frames=1):
    """Write one phantom: ``<sid>_seg.nii.gz`` (uint8 0/1), ``<sid>_image.nii.gz``
    (float32, 4D with ``frames > 1``), ``<sid>_truth_coords.nii.gz`` (X, Y, Z, 3 float32
    true template mm, NaN outside) and ``<sid>_truth.npz`` (``coords``, ``side``,
    ``mask``, ``affine``, ``h``, ``params`` JSON).  Returns a dict of paths and stats."""
    os.makedirs(out_dir, exist_ok=True)
    r = phantom.rasterize()
    img = phantom.image(r, frames=frames)
    aff = r["affine"]
    vox = phantom.voxel_size
    p = {"id": sid}
    p["seg"] = _save_nifti(os.path.join(out_dir, f"{sid}_seg.nii.gz"), r["mask"], aff, vox)
    p["image"] = _save_nifti(os.path.join(out_dir, f"{sid}_image.nii.gz"), img, aff, vox)
    p["truth_coords"] = _save_nifti(os.path.join(out_dir, f"{sid}_truth_coords.nii.gz"),
                                    r["coords"], aff, vox)
    p["truth"] = os.path.join(out_dir, f"{sid}_truth.npz")
    np.savez_compressed(p["truth"], coords=r["coords"], side=r["side"], mask=r["mask"],
                        affine=aff, h=phantom.true_h(),
                        params=np.array(json.dumps(phantom.to_dict(), sort_keys=True)))
    p["n_voxels"] = int(r["mask"].sum())
    p["grid"] = "x".join(str(s) for s in r["mask"].shape)
    return p


def load_truth(path):
    """Read ``<id>_truth.npz``: dict with arrays and ``phantom`` (a :class:`Phantom`)."""
    with np.load(path, allow_pickle=False) as z:
        d = {k: z[k] for k in z.files}
    d["params"] = json.loads(str(d["params"]))
    d["phantom"] = Phantom.from_dict(d["params"])
    d["h"] = float(d["h"])
    return d


#: Cohort recipes: (shapes cycle, scale, anisotropic voxel sizes, default n).
COHORT_SIZES = {
    "full": dict(scale=1.0, iso=(3.0, 3.0, 3.0), aniso=((2.5, 2.5, 4.0), (3.0, 3.0, 4.5)),
                 n=28),
    "demo": dict(scale=0.55, iso=(3.0, 3.0, 3.0), aniso=((3.0, 3.0, 4.0),), n=4),
}
_CYCLE = ("bowl", "wrap", "fold", "saddle", "bowl", "wrap", "bowl")


def cohort_specs(n=28, seed=0, size="full"):
    """The phantoms of a cohort (no files): list of ``(id, Phantom)``.

    Shapes cycle bowl, wrap, fold, saddle, bowl, wrap, bowl (28 subjects: 12 bowls,
    8 wraps, 4 folds, 4 saddles); every 4th subject has anisotropic voxels; about half
    have an off-centre thickness; poses are random.
    """
    rec = COHORT_SIZES[size]
    out = []
    for i in range(n):
        shape = _CYCLE[i % len(_CYCLE)]
        vox = rec["aniso"][(i // 4) % len(rec["aniso"])] if i % 4 == 3 else rec["iso"]
        ph = make_phantom(shape, seed=seed * 1000 + i, scale=rec["scale"], voxel_size=vox)
        out.append((f"sub{i + 1:02d}_{shape}", ph))
    return out


def make_cohort(out_dir, n=None, seed=0, *, size="full", frames=1, workers=1):
    """Write a phantom cohort and its ``manifest.csv`` (columns ``id,seg,image`` first,
    then ``truth,shape,voxel_size,n_voxels``).  Returns the manifest rows."""
    n = n if n is not None else COHORT_SIZES[size]["n"]
    os.makedirs(out_dir, exist_ok=True)
    specs = cohort_specs(n, seed, size)
    rows = []
    if workers > 1:
        from concurrent.futures import ProcessPoolExecutor
        with ProcessPoolExecutor(workers) as ex:
            res = list(ex.map(_write_one, [(ph, out_dir, sid, frames) for sid, ph in specs]))
    else:
        res = [_write_one((ph, out_dir, sid, frames)) for sid, ph in specs]
    for (sid, ph), p in zip(specs, res):
        rows.append({"id": sid, "seg": os.path.abspath(p["seg"]),
                     "image": os.path.abspath(p["image"]),
                     "truth": os.path.abspath(p["truth"]), "shape": ph.shape,
                     "voxel_size": "x".join(f"{x:g}" for x in ph.voxel_size),
                     "n_voxels": p["n_voxels"]})
    with open(os.path.join(out_dir, "manifest.csv"), "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    return rows


def _write_one(args):
    ph, out_dir, sid, frames = args
    return write_phantom(ph, out_dir, sid, frames=frames)
