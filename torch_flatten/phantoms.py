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
           "write_phantom", "load_truth", "make_cohort", "make_family", "SHAPES", "OUTLINES",
           "FAMILIES", "DEFECTS", "ARTEFACT", "COHORT_SIZES"]

SHAPES = ("bowl", "wrap", "fold", "saddle", "flat")
OUTLINES = ("ellipse", "lobulated", "bilobed")
DEFECTS = ("speckle", "holes", "islands", "spur", "bridge", "fov_cut")

# Truth label of boundary points on segmentation artefacts (speckle, spurs, bridges,
# islands): they belong to no side of the placenta and are left out of the scoring.
ARTEFACT = 5

# Intensities around the organ (placenta tissue is 1 to 1.3 plus cotyledons, see
# Phantom.texture): amniotic fluid is the brightest tissue on T2 / BOLD, the uterine wall
# darker than the placenta; fluid and wall layers as thick as a few voxels.
FLUID, WALL = 1.8, 0.75
FLUID_MM, WALL_MM = 15.0, 8.0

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


def _elliptic_kuhn_grid(semi_axes, spacing, layers, inside=None):
    """Kuhn tets (6 per cell) of the grid cells whose centre lies in an ellipse.

    ``inside(u, v) -> bool`` replaces the ellipse test by another outline; ``semi_axes``
    are then the outline's half extents.  Returns the used nodes' ``u``, ``v`` (mm) and
    normalised height ``s`` in [-1, 1] (``layers`` cells through the thickness), and
    (K, 4) tets indexing those nodes.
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
    if inside is None:
        ii, jj = np.nonzero((cx[:, None] / a) ** 2 + (cy[None, :] / b) ** 2 <= 1.0)
    else:
        ii, jj = np.nonzero(inside(cx[:, None] + 0.0 * cy[None, :], 0.0 * cx[:, None] + cy[None, :]))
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
def _ellipse_distance(u, v, a, b):
    """First-order signed distance (mm, < 0 inside) of (u, v) to the ellipse a, b."""
    f = (u / a) ** 2 + (v / b) ** 2 - 1.0
    g = 2.0 * np.hypot(u / a ** 2, v / b ** 2)
    return f / np.maximum(g, 1e-12)


_IDENTITY9 = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0)
# The fields the phantom families added, at the values that give the original phantoms.
_FAMILY_DEFAULTS = {"outline": "ellipse", "outline_params": {}, "grid_rotation": _IDENTITY9,
                    "defects": []}


def _same(x, y) -> bool:
    return json.dumps(x, default=lambda o: np.asarray(o).tolist(), sort_keys=True) == \
        json.dumps(y, sort_keys=True)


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
    seed : seed of the image noise and of the defects.
    outline : flat outline, one of :data:`OUTLINES`: ``"ellipse"`` (semi-axes
        ``semi_axes``), ``"lobulated"`` (the ellipse's radius times ``1 + sum amp
        cos(k theta + phase)`` over ``outline_params["lobes"] = [[k, amp, phase], ...]``),
        ``"bilobed"`` (two elliptic lobes of semi-axes ``outline_params["lobe_axes"]``
        centred at ``u = +-outline_params["sep"]``, joined by a neck of half width
        ``outline_params["neck"]``; each lobe has its own thickness maximum, the neck
        has ``t_rim``).
    outline_params : see ``outline``.
    grid_rotation : 3x3 (row-major) rotation of the voxel axes in the scanner (an oblique
        acquisition); identity gives an axis-aligned grid.
    defects : segmentation artefacts added to the rasterised mask, a list of dicts with
        ``"kind"`` one of :data:`DEFECTS` (see :meth:`rasterize`).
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
    outline: str = "ellipse"
    outline_params: dict = field(default_factory=dict)
    grid_rotation: tuple = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0)
    defects: list = field(default_factory=list)

    def __post_init__(self):
        if self.shape not in SHAPES:
            raise ValueError(f"unknown shape {self.shape!r}; expected one of {SHAPES}")
        if self.outline not in OUTLINES:
            raise ValueError(f"unknown outline {self.outline!r}; expected one of {OUTLINES}")
        for d in self.defects:
            if d.get("kind") not in DEFECTS:
                raise ValueError(f"unknown defect {d!r}; expected a kind in {DEFECTS}")
        a, b = self.outline_extent()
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
        # Family fields at their defaults are left out, so the dicts (and the truth files
        # holding them) of the original phantoms stay as they were.
        for k, v in _FAMILY_DEFAULTS.items():
            if _same(d[k], v):
                del d[k]
        return json.loads(json.dumps(d, default=lambda o: np.asarray(o).tolist()))

    @classmethod
    def from_dict(cls, d) -> "Phantom":
        d = dict(d)
        for k in ("semi_axes", "thick_offset", "rotation", "translation", "voxel_size",
                  "grid_origin_jitter", "grid_rotation"):
            if k in d:
                d[k] = tuple(float(x) for x in d[k])
        return cls(**d)

    # ---- flat geometry --------------------------------------------------------------
    @property
    def R(self) -> np.ndarray:
        return np.asarray(self.rotation, float).reshape(3, 3)

    def outline_extent(self):
        """``(A, B)``: half extents (mm) of the flat outline along u and v."""
        a, b = self.semi_axes
        if self.outline == "lobulated":
            grow = 1.0 + sum(abs(amp) for _, amp, _ in self.outline_params["lobes"])
            return a * grow, b * grow
        if self.outline == "bilobed":
            la, lb = self.outline_params["lobe_axes"]
            return self.outline_params["sep"] + la, max(lb, self.outline_params["neck"])
        return a, b

    def outline_distance(self, u, v):
        """(P,) approximate signed distance (mm) of flat points to the outline, < 0
        inside (exact in sign; the ellipse's first-order ``f / |grad f|``)."""
        u, v = np.asarray(u, float), np.asarray(v, float)
        if self.outline == "bilobed":
            c = self.outline_params["sep"]
            la, lb = self.outline_params["lobe_axes"]
            neck = self.outline_params["neck"]
            qu, qv = np.abs(u) - c, np.abs(v) - neck
            box = (np.hypot(np.maximum(qu, 0), np.maximum(qv, 0))
                   + np.minimum(np.maximum(qu, qv), 0.0))
            return np.minimum(np.minimum(_ellipse_distance(u - c, v, la, lb),
                                         _ellipse_distance(u + c, v, la, lb)), box)
        a, b = self.semi_axes
        if self.outline == "lobulated":
            rho = np.hypot(u / a, v / b)
            th = np.arctan2(v / b, u / a)
            r = 1.0 + sum(amp * np.cos(k * th + ph) for k, amp, ph in self.outline_params["lobes"])
            grad = np.where(rho > 1e-9, np.hypot(u / a ** 2, v / b ** 2) / np.maximum(rho, 1e-9),
                            1.0 / max(a, b))
            return (rho - r) / grad
        return _ellipse_distance(u, v, a, b)

    def inside_outline(self, u, v):
        """(P,) bool: flat ``(u, v)`` inside the outline (the ellipse test unchanged)."""
        if self.outline == "ellipse":
            a, b = self.semi_axes
            return (np.asarray(u) / a) ** 2 + (np.asarray(v) / b) ** 2 <= 1
        return self.outline_distance(u, v) <= 0.0

    def half_thickness(self, u, v):
        """Half thickness ``t(u, v)``: ``t_rim + (t_center - t_rim) (1 - rho^2)``, rho the
        elliptic radius about ``thick_offset`` scaled so ``rho <= 1`` on the whole disc
        (bilobed: the larger of the two lobes' profiles, each about its own centre)."""
        if self.outline == "bilobed":
            c = self.outline_params["sep"]
            la, lb = self.outline_params["lobe_axes"]
            u, v = np.asarray(u, float), np.asarray(v, float)
            bump = np.maximum(np.clip(1.0 - ((u - c) / la) ** 2 - (v / lb) ** 2, 0.0, None),
                              np.clip(1.0 - ((u + c) / la) ** 2 - (v / lb) ** 2, 0.0, None))
            return self.t_rim + (self.t_center - self.t_rim) * bump
        a, b = self.outline_extent()
        cu, cv = self.thick_offset
        aa, bb = a + abs(cu), b + abs(cv)
        rho2 = ((np.asarray(u) - cu) / aa) ** 2 + ((np.asarray(v) - cv) / bb) ** 2
        return self.t_rim + (self.t_center - self.t_rim) * np.clip(1.0 - rho2, 0.0, None)

    def true_h(self, n=401) -> float:
        """Area-mean half thickness over the flat disc (the volume-keeping plane height)."""
        a, b = self.outline_extent()
        uu, vv = np.meshgrid(np.linspace(-a, a, n), np.linspace(-b, b, n), indexing="ij")
        m = self.inside_outline(uu, vv)
        return float(self.half_thickness(uu[m], vv[m]).mean())

    def flat_excess(self, flat):
        """(P,) how far (mm, approx.) a flat point lies outside the flat placenta
        (<= 0 inside): max of the outline's signed distance and ``|w| - t``."""
        flat = np.asarray(flat, float)
        u, v, w = flat.T
        return np.maximum(self.outline_distance(u, v), np.abs(w) - self.half_thickness(u, v))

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
        u, v, w = flat.T
        t = self.half_thickness(u, v)
        d_side = -self.outline_distance(u, v)
        d = np.stack([t - w, w + t, d_side], 1)      # signed distances, > 0 inside
        lab = np.argmin(d, axis=1) + 1
        lab[~np.isfinite(flat).all(1)] = 3
        return lab.astype(np.int64)

    # ---- voxel grid -------------------------------------------------------------------
    def surface_samples(self, n=61):
        if self.outline != "ellipse":
            a, b = self.outline_extent()
            uu, vv = np.meshgrid(np.linspace(-a, a, 4 * n), np.linspace(-b, b, 4 * n))
            m = self.outline_distance(uu, vv) <= 0.0
            u, v = uu[m], vv[m]
            t = self.half_thickness(u, v)
            return np.concatenate([np.stack([u, v, t], 1), np.stack([u, v, -t], 1)])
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
        oblique = not _same(self.grid_rotation, _IDENTITY9)
        rg = np.asarray(self.grid_rotation, float).reshape(3, 3)
        if oblique:                      # box in the frame of the voxel axes (columns)
            pts = pts @ rg
        lo = np.floor(pts.min(0) / vox - margin_vox) * vox + np.asarray(self.grid_origin_jitter)
        hi = pts.max(0) + margin_vox * vox
        shape = tuple(int(x) for x in np.ceil((hi - lo) / vox) + 1)
        affine = np.eye(4)
        affine[:3, :3] = np.diag(vox)
        affine[:3, 3] = lo
        if oblique:
            affine[:3, :3] = rg @ np.diag(vox)
            affine[:3, 3] = rg @ lo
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
        # Room on the grid for what the defects add outside the organ.
        reach = [float(d.get("length", 0)) + 1.0 if d["kind"] == "spur" else
                 float(d.get("height", 4)) + float(d.get("thick", 2)) if d["kind"] == "bridge"
                 else float(d.get("gap", 3)) + 2.0 * float(d.get("radius", 1.5)) + 1.0
                 if d["kind"] == "islands" else 0.0 for d in self.defects]
        margin_vox = max([margin_vox] + [margin_vox + int(np.ceil(x)) for x in reach])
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
        out = {"mask": mask.astype(np.uint8), "coords": coords, "side": side,
               "affine": affine, "artefact": np.zeros(shape, bool)}
        return self._apply_defects(out) if self.defects else out

    # ---- segmentation artefacts ---------------------------------------------------------
    def _apply_defects(self, r):
        """The raster with :attr:`defects` applied, in order, each seeded by
        ``(seed, index)``.  Kinds (parameters in voxels unless said otherwise):

        - ``speckle`` (``rate`` 0.1): each voxel of the one-voxel band either side of the
          mask boundary flips with probability ``rate``.
        - ``holes`` (``n`` 3, ``radius`` 1): balls removed at least ``radius + 1``
          voxels deep (enclosed cavities; a clean-up fills them).
        - ``islands`` (``n`` 2, ``radius`` 1.5, ``gap`` 3): balls centred ``gap +
          radius`` voxels off a random side, never touching the mask (26-connectivity).
        - ``spur`` (``side`` 1, ``length`` 6, ``thick`` 2, ``at`` flat (u, v) as
          fractions of the extents, default random): a straight finger of square
          ``thick x thick`` cross-section along the side's outward normal.
        - ``bridge`` (``side`` 1, ``height`` 4, ``span`` 0.5, ``thick`` 2): a handle of
          three fingers leaving the side at two points ``span`` of the u extent apart,
          ``height`` voxels off it.
        - ``fov_cut`` (``axis`` 0, ``frac`` 0.2, ``end`` "low"): the grid cropped so that
          its face cuts ``frac`` of the mask's extent along ``axis`` away; the mask
          voxels on the cut face get side 3.

        Voxels added by islands, spurs and bridges are marked in ``artefact`` (side
        :data:`ARTEFACT`); speckle is boundary noise and keeps the true side of its
        surface; ``coords`` stay the organ's (NaN outside it).
        """
        from scipy import ndimage
        mask = r["mask"].astype(bool)
        side, art, affine = r["side"].copy(), r["artefact"].copy(), r["affine"].copy()
        coords = r["coords"]
        ball = ndimage.generate_binary_structure(3, 1)
        for i, d in enumerate(self.defects):
            rng = np.random.default_rng([int(self.seed), 23, i])
            kind = d["kind"]
            if kind == "speckle":
                band = (ndimage.binary_dilation(mask, ball) & ~ndimage.binary_erosion(mask, ball))
                flip = band & (rng.random(mask.shape) < d.get("rate", 0.1))
                # Boundary noise, not an artefact: the true side of a flipped voxel is that
                # of the surface it sits on (set below).
                side[flip] = 0
                mask = mask ^ flip
            elif kind == "holes":
                rad = float(d.get("radius", 1.0))
                depth = ndimage.distance_transform_edt(mask)
                cand = np.argwhere(depth >= rad + 1.0)
                for c in cand[rng.choice(len(cand), size=min(int(d.get("n", 3)), len(cand)),
                                         replace=False)]:
                    hole = _index_ball(mask.shape, c, rad)
                    mask &= ~hole
                    side[hole] = 0
            elif kind == "islands":
                rad = float(d.get("radius", 1.5))
                near = ndimage.binary_dilation(mask, np.ones((3, 3, 3), bool))
                for _ in range(int(d.get("n", 2))):
                    p, n_idx = self._surface_point(affine, rng, d.get("side"))
                    c = p + (float(d.get("gap", 3)) + rad) * n_idx
                    blob = _index_ball(mask.shape, c, rad) & ~near
                    mask |= blob
                    art |= blob
            elif kind in ("spur", "bridge"):
                thick = float(d.get("thick", 2))
                if kind == "spur":
                    p, n_idx = self._surface_point(affine, rng, d.get("side", 1), d.get("at"))
                    segs = [(p - n_idx, p + float(d.get("length", 6)) * n_idx)]
                else:
                    du = 0.5 * float(d.get("span", 0.5))
                    v0 = rng.uniform(-0.2, 0.2)
                    p1, n1 = self._surface_point(affine, rng, d.get("side", 1), (-du, v0))
                    p2, n2 = self._surface_point(affine, rng, d.get("side", 1), (du, v0))
                    hgt = float(d.get("height", 4))
                    q1, q2 = p1 + hgt * n1, p2 + hgt * n2
                    segs = [(p1 - n1, q1), (q1, q2), (q2, p2 - n2)]
                finger = np.zeros_like(mask)
                for s0, s1 in segs:
                    finger |= _index_prism(mask.shape, s0, s1, thick)
                add = finger & ~mask
                mask |= finger
                art |= add
            elif kind == "fov_cut":
                ax = int(d.get("axis", 0))
                idx = np.flatnonzero(mask.any(axis=tuple(j for j in range(3) if j != ax)))
                cut = int(round(idx[0] + float(d.get("frac", 0.2)) * (idx[-1] - idx[0])))
                if d.get("end", "low") == "low":
                    sl = slice(cut, None)
                    ijk0 = np.zeros(3); ijk0[ax] = cut
                    affine[:3, 3] = affine[:3, :3] @ ijk0 + affine[:3, 3]
                else:
                    sl = slice(None, cut + 1)
                full = [slice(None)] * 3
                full[ax] = sl
                full = tuple(full)
                mask, side, art, coords = mask[full], side[full], art[full], coords[full]
                face = [slice(None)] * 3
                face[ax] = 0 if d.get("end", "low") == "low" else -1
                face = tuple(face)
                side = side.copy()
                side[face][mask[face]] = 3
        side = side.copy()
        new = mask & (side == 0)
        if new.any():
            ijk = np.argwhere(new)
            side[new] = self.side_labels(ijk @ affine[:3, :3].T + affine[:3, 3])
        side[art & mask] = ARTEFACT
        side[~mask] = 0
        return {"mask": mask.astype(np.uint8), "coords": np.ascontiguousarray(coords),
                "side": side, "affine": affine, "artefact": art & mask}

    def _surface_point(self, affine, rng, side=None, at=None):
        """A point on the fetal (``side`` 1) or maternal (2, default random) surface and
        the unit outward normal there, both in voxel index coordinates of ``affine``.
        ``at`` is the flat (u, v) as fractions of the outline extents (default a random
        point well inside the outline)."""
        side = int(side) if side is not None else int(rng.integers(1, 3))
        ext = np.asarray(self.outline_extent())
        if at is not None:
            uv = np.asarray(at, float) * ext
        else:
            # 10 mm inside the outline: the normal there is the side's, not the rim's.
            while True:
                uv = rng.uniform(-0.6, 0.6, 2) * ext
                if self.outline_distance(uv[0:1], uv[1:2])[0] < -10.0:
                    break
        sign = 1.0 if side == 1 else -1.0
        t = float(self.half_thickness(uv[0:1], uv[1:2])[0])
        flat = np.array([[uv[0], uv[1], sign * t]])
        # Outward normal: the image of the flat normal through the map's Jacobian
        # inverse-transpose, by finite differences (mm).
        eps = 1e-3
        jac = np.stack([(self.to_scanner(flat + eps * e) - self.to_scanner(flat - eps * e))[0]
                        / (2 * eps) for e in np.eye(3)], 1)
        n_world = np.linalg.solve(jac.T, np.array([0.0, 0.0, sign]))
        inv = np.linalg.inv(affine[:3, :3])
        p_idx = inv @ (self.to_scanner(flat)[0] - affine[:3, 3])
        n_idx = inv @ n_world
        return p_idx, n_idx / np.linalg.norm(n_idx)

    def boundary_truth(self, world, raster):
        """(P,) true label of boundary points: :meth:`side_labels` (1 fetal, 2 maternal,
        3 rim), :data:`ARTEFACT` for points within a voxel of an artefact voxel, 3 within
        a voxel of a field-of-view cut face (the cut organ is not a side).

        Parameters
        ----------
        world : (P, 3) scanner points (mm).
        raster : the :meth:`rasterize` output the points were meshed from.
        """
        from scipy import ndimage
        world = np.asarray(world, float).reshape(-1, 3)
        lab = self.side_labels(world)
        ijk = (world - raster["affine"][:3, 3]) @ np.linalg.inv(raster["affine"][:3, :3]).T
        shape = np.array(raster["mask"].shape)
        near_art = ndimage.binary_dilation(raster["artefact"], np.ones((3, 3, 3), bool),
                                           iterations=1)
        cell = np.clip(np.rint(ijk).astype(int), 0, shape - 1)
        lab[near_art[tuple(cell.T)]] = ARTEFACT
        if any(d["kind"] == "fov_cut" for d in self.defects):
            on_face = ((ijk < 1.0) | (ijk > shape - 2.0)).any(1)
            lab[on_face & (lab != ARTEFACT)] = 3
        return lab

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

    def image(self, raster=None, frames=1, background=0.5, surroundings=False):
        """BOLD-like image on the grid: (X, Y, Z) float32, or (X, Y, Z, T) with
        ``frames > 1``; texture inside, ``background`` outside, Gaussian noise.

        ``surroundings=True`` puts the organ in its surroundings (:meth:`surroundings`):
        amniotic fluid on the fetal side, uterine wall on the maternal side."""
        raster = raster if raster is not None else self.rasterize()
        mask = raster["mask"].astype(bool)
        flat = raster["coords"][mask].astype(float)
        if self.defects and not np.isfinite(flat).all():
            flat = _nearest_organ_coords(raster)[mask]
        rng = np.random.default_rng([int(self.seed), 7])
        outside = self.surroundings(raster, background) if surroundings else background
        vols = []
        for t in range(frames):
            vol = np.full(mask.shape, outside, float) if surroundings else \
                np.full(mask.shape, background, float)
            vol[mask] = self.texture(flat, frame=t if frames > 1 else None, n_frames=frames)
            vol += self.noise * rng.standard_normal(mask.shape)
            vols.append(vol.astype(np.float32))
        return vols[0] if frames == 1 else np.stack(vols, -1)

    def surroundings(self, raster, background=0.5, fluid=FLUID, wall=WALL,
                     wall_mm=WALL_MM, fluid_mm=FLUID_MM):
        """(X, Y, Z) noise-free intensity outside the organ: ``fluid`` (amniotic fluid,
        bright on T2 / BOLD) within ``fluid_mm`` of the fetal side, ``wall`` (uterine
        wall, between background and placenta) within ``wall_mm`` of the maternal side,
        ``background`` further out.  The side of an outside voxel is that of the nearest
        organ surface (:meth:`side_labels`); off the rim, the sign of its height."""
        from scipy import ndimage
        mask = raster["mask"].astype(bool)
        affine = raster["affine"]
        zooms = np.linalg.norm(affine[:3, :3], axis=0)
        dist = ndimage.distance_transform_edt(~mask, sampling=zooms)
        out = np.full(mask.shape, float(background))
        near = ~mask & (dist <= max(wall_mm, fluid_mm))
        ijk = np.argwhere(near)
        world = ijk @ affine[:3, :3].T + affine[:3, 3]
        lab = self.side_labels(world)
        flat, _ = self.to_flat(world)
        fetal = np.where(lab == 3, flat[:, 2] > 0, lab == 1)
        d = dist[near]
        val = np.where(fetal & (d <= fluid_mm), fluid,
                       np.where(~fetal & (d <= wall_mm), wall, background))
        out[tuple(ijk.T)] = val
        return out


def _nearest_organ_coords(raster):
    """(X, Y, Z, 3) ``coords`` with every voxel given those of the nearest organ voxel:
    artefact voxels (in the mask, outside the organ) take the texture next to them."""
    from scipy import ndimage
    fin = np.isfinite(raster["coords"]).all(-1)
    _, idx = ndimage.distance_transform_edt(~fin, return_indices=True)
    return raster["coords"][tuple(idx)]


def _index_ball(shape, centre, radius):
    """(X, Y, Z) bool: voxels within ``radius`` (index units) of ``centre``."""
    ijk = np.indices(shape, dtype=float)
    d2 = sum((ijk[k] - centre[k]) ** 2 for k in range(3))
    return d2 <= radius * radius


def _index_prism(shape, p0, p1, thick):
    """(X, Y, Z) bool: voxels whose centre lies in the square prism of side ``thick``
    (index units) about the segment ``p0 -> p1``."""
    axis = np.asarray(p1, float) - np.asarray(p0, float)
    length = float(np.linalg.norm(axis))
    axis /= length
    e1 = np.cross(axis, [1.0, 0.0, 0.0] if abs(axis[0]) < 0.9 else [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(axis, e1)
    d = np.indices(shape, dtype=float).reshape(3, -1).T - np.asarray(p0, float)
    along = d @ axis
    ok = ((along >= 0) & (along <= length) & (np.abs(d @ e1) <= 0.5 * thick)
          & (np.abs(d @ e2) <= 0.5 * thick))
    return ok.reshape(shape)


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


#: Phantom families beyond the five shapes: segmentation artefacts, outlines and grids
#: that side labelling and meshing must survive (see :func:`make_family`).
FAMILIES = ("lobulated", "anisotropic", "oblique", "speckle", "holes", "islands", "spur",
            "bridge", "bilobed", "saddle", "fov_cut", "fluid4d")


def make_family(family, seed=0, *, scale=0.5, voxel_size=None, **overrides) -> Phantom:
    """A random phantom of one of :data:`FAMILIES`, deterministic in ``seed``.

    The base is :func:`make_phantom` (same draws), then the family's own parameters come
    from a separate random stream, so the shape families and the cohort are unchanged.

    ============  ======  ===========  ==================================================
    family        shape   voxels (mm)  what is added
    ============  ======  ===========  ==================================================
    lobulated     bowl    3            outline radius x (1 + 3 cosines, k 2-6, amp 4-9 %)
    anisotropic   wrap    2 x 2 x 5    nothing (fine in-plane, thick slices)
    oblique       bowl    3 x 3 x 4    voxel axes at a random rotation (20-40 deg)
    speckle       bowl    3            boundary voxels flipped (rate 0.1-0.2)
    holes         fold    3            3-5 enclosed cavities
    islands       bowl    3            2-3 detached blobs off the surface
    spur          saddle  2 x 2 x 4    a 2-voxel-thick finger, 6-9 voxels, off the fetal
                                       side
    bridge        wrap    3            a 2-voxel handle over the fetal side
    bilobed       bowl    3            two lobes and a neck (40-55 % of a lobe's width)
    saddle        saddle  3            (the saddle shape family at this scale)
    fov_cut       bowl    3            the grid cuts 15-25 % of the organ off one end
    fluid4d       bowl    3            image noise 0.1-0.15 (use ``surroundings``)
    ============  ======  ===========  ==================================================

    Parameters
    ----------
    family : one of :data:`FAMILIES`.
    seed : int.
    scale : lengths scaled as in :func:`make_phantom` (0.5: ~10 x 7.5 cm, fast).
    voxel_size : override the family's voxels.
    overrides : any :class:`Phantom` field, applied last.
    """
    if family not in FAMILIES:
        raise ValueError(f"unknown family {family!r}; expected one of {FAMILIES}")
    shape = {"anisotropic": "wrap", "spur": "saddle", "bridge": "wrap", "holes": "fold",
             "saddle": "saddle"}.get(family, "bowl")
    vox = {"anisotropic": (2.0, 2.0, 5.0), "oblique": (3.0, 3.0, 4.0),
           "spur": (2.0, 2.0, 4.0)}.get(family, 3.0)
    vox = voxel_size if voxel_size is not None else vox
    base = make_phantom(shape, seed=seed, scale=scale, voxel_size=vox)
    rng = np.random.default_rng([int(seed), 1000 + FAMILIES.index(family)])
    kw = {}
    if family == "lobulated":
        ks = rng.choice(np.arange(2, 7), size=3, replace=False)
        kw["outline"] = "lobulated"
        kw["outline_params"] = {"lobes": [[int(k), float(rng.uniform(0.04, 0.09)),
                                           float(rng.uniform(0, 2 * np.pi))] for k in ks]}
    elif family == "oblique":
        from scipy.spatial.transform import Rotation
        axis = rng.standard_normal(3)
        rot = Rotation.from_rotvec(axis / np.linalg.norm(axis)
                                   * np.deg2rad(rng.uniform(20.0, 40.0)))
        kw["grid_rotation"] = tuple(rot.as_matrix().ravel().tolist())
    elif family == "speckle":
        kw["defects"] = [{"kind": "speckle", "rate": float(rng.uniform(0.1, 0.2))}]
    elif family == "holes":
        kw["defects"] = [{"kind": "holes", "n": int(rng.integers(3, 6)), "radius": 1.0}]
    elif family == "islands":
        kw["defects"] = [{"kind": "islands", "n": int(rng.integers(2, 4)), "radius": 1.5,
                          "gap": 3}]
    elif family == "spur":
        kw["defects"] = [{"kind": "spur", "side": 1, "length": int(rng.integers(6, 10)),
                          "thick": 2, "at": rng.uniform(-0.3, 0.3, 2).tolist()}]
    elif family == "bridge":
        kw["defects"] = [{"kind": "bridge", "side": 1, "height": 4, "span": 0.5, "thick": 2}]
    elif family == "bilobed":
        a, b = base.semi_axes
        la, lb = 0.55 * a, 0.8 * b
        kw["outline"] = "bilobed"
        kw["outline_params"] = {"sep": float(0.9 * la), "lobe_axes": [float(la), float(lb)],
                                "neck": float(rng.uniform(0.4, 0.55) * lb)}
        kw["thick_offset"] = (0.0, 0.0)
    elif family == "fov_cut":
        kw["defects"] = [{"kind": "fov_cut", "axis": int(rng.integers(0, 3)),
                          "frac": float(rng.uniform(0.15, 0.25)),
                          "end": "low" if rng.random() < 0.5 else "high"}]
    elif family == "fluid4d":
        kw["noise"] = float(rng.uniform(0.1, 0.15))
    params = {**base.to_dict(), **kw, **overrides}
    return Phantom.from_dict(params)


# --------------------------------------------------------------------------------------
# Structured tet mesh of a phantom
# --------------------------------------------------------------------------------------
def phantom_mesh(phantom, spacing=6.0, layers=2, *, scanner=True, seed=0, **phantom_kw):
    """A structured Kuhn tet mesh of a phantom with per-vertex truth.

    The flat disc is gridded at ``spacing`` (cells whose centre lies inside the outline),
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
    if ph.outline == "ellipse":
        u, v, s, tets = _elliptic_kuhn_grid(ph.semi_axes, spacing, layers)
    else:
        u, v, s, tets = _elliptic_kuhn_grid(ph.outline_extent(), spacing, layers,
                                            inside=ph.inside_outline)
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


def write_phantom(phantom, out_dir, sid, *, frames=1, surroundings=False):
    """Write one phantom: ``<sid>_seg.nii.gz`` (uint8 0/1), ``<sid>_image.nii.gz``
    (float32, 4D with ``frames > 1``; amniotic fluid and uterine wall around the organ
    with ``surroundings``), ``<sid>_truth_coords.nii.gz`` (X, Y, Z, 3 float32 true
    template mm, NaN outside) and ``<sid>_truth.npz`` (``coords``, ``side``, ``mask``,
    ``affine``, ``h``, ``params`` JSON).  Returns a dict of paths and stats."""
    os.makedirs(out_dir, exist_ok=True)
    r = phantom.rasterize()
    img = phantom.image(r, frames=frames, surroundings=surroundings)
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


def make_cohort(out_dir, n=None, seed=0, *, size="full", frames=1, workers=1,
                surroundings=False):
    """Write a phantom cohort and its ``manifest.csv`` (columns ``id,seg,image`` first,
    then ``truth,shape,voxel_size,n_voxels``).  Returns the manifest rows.

    ``surroundings=True`` puts amniotic fluid and the uterine wall around each organ in
    its image (:meth:`Phantom.surroundings`); the masks and truth are the same."""
    n = n if n is not None else COHORT_SIZES[size]["n"]
    os.makedirs(out_dir, exist_ok=True)
    specs = cohort_specs(n, seed, size)
    rows = []
    if workers > 1:
        from concurrent.futures import ProcessPoolExecutor
        with ProcessPoolExecutor(workers) as ex:
            res = list(ex.map(_write_one, [(ph, out_dir, sid, frames, surroundings)
                                           for sid, ph in specs]))
    else:
        res = [_write_one((ph, out_dir, sid, frames, surroundings)) for sid, ph in specs]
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
    ph, out_dir, sid, frames, surroundings = args
    return write_phantom(ph, out_dir, sid, frames=frames, surroundings=surroundings)
