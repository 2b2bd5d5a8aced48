"""The in-plane frame of a flat map: which way is up in the template plane (docs/frame.md).

The flattening energy depends on template z only through the two planes, so it is
unchanged by a rotation about z and a shift in x and y: the solver keeps whatever in-plane
pose it started from.  This module fixes that pose after the solve, from information every
scan has, with one proper in-plane rigid motion (fetal side stays at +z):

- the flat map's volume-weighted centroid is put at x = y = 0;
- **landmark rule** (a landmark given in world mm, e.g. the cord insertion): the
  landmark's flat position lies on the +x axis;
- otherwise an **anatomical axis rule**: the patient's superior direction (world +z in
  RAS+), carried into the flat map by the map's volume-weighted mean Jacobian, points
  along +y once projected on the template plane.  When it lies within
  ``MIN_AXIS_ANGLE_DEG`` of template z (the placenta plane nearly perpendicular to the
  superior axis), the anterior axis (world +y), then the right axis (world +x), is used.
"""
from __future__ import annotations

import math
import numbers
from dataclasses import dataclass
from typing import Optional

import numpy as np

from .errors import ArgumentError
from .mat3 import det3_parts, inv3
from .mesh import tet_corners
from .metrics import _jacobian_parts

__all__ = ["InPlaneFrame", "LandmarkLocation", "AXES", "MIN_AXIS_ANGLE_DEG",
           "MIN_AXIS_PROJECTION", "LANDMARK_REACH_MM", "LANDMARK_MIN_RADIUS_SHARE",
           "check_landmark", "locate_landmark", "flat_centroid", "mean_jacobian",
           "axis_projections", "choose_axis", "rotation_about_z", "in_plane_frame"]

# World directions in RAS+ (nibabel's world space): +x right, +y anterior, +z superior.
AXES = {"superior": np.array([0.0, 0.0, 1.0]), "anterior": np.array([0.0, 1.0, 0.0]),
        "right": np.array([1.0, 0.0, 0.0])}
# An axis that makes less than this angle with template z leaves too short a projection
# on the plane to orient it (its in-plane direction swings with the shape).
MIN_AXIS_ANGLE_DEG = 25.0
MIN_AXIS_PROJECTION = math.sin(math.radians(MIN_AXIS_ANGLE_DEG))
# A landmark farther than this from the mesh is not on this placenta.
LANDMARK_REACH_MM = 20.0
# A landmark closer to the centre (in-plane) than this share of the flat map's RMS radius
# gives no usable direction; the axis rule is used instead and the frame says why.
LANDMARK_MIN_RADIUS_SHARE = 0.15


def check_landmark(value, name="landmark"):
    """``value`` as a (3,) float64 world point (mm), or None.

    Raises
    ------
    ArgumentError
        Not three finite real numbers.
    """
    if value is None:
        return None
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ArgumentError(name, f"must be three numbers (x, y, z) in world mm, got "
                                  f"{value!r}") from None
    if isinstance(value, (str, bytes, numbers.Number)) or arr.shape != (3,):
        raise ArgumentError(name, f"must be three numbers (x, y, z) in world mm, got "
                                  f"{value!r}")
    if not np.isfinite(arr).all():
        raise ArgumentError(name, f"must be finite, got {arr.tolist()}")
    return arr


@dataclass(frozen=True)
class LandmarkLocation:
    """Where a world point lies on a tet mesh.

    Attributes
    ----------
    where : ``"inside"`` (in a tet) or ``"surface"`` (outside: its nearest boundary point).
    vertices : (4,) or (3,) int64 mesh vertices of the tet or boundary face.
    weights : (4,) or (3,) barycentric weights (>= 0, sum 1) of the located point.
    distance_mm : distance from the landmark to the located point (0 inside).
    """

    where: str
    vertices: np.ndarray
    weights: np.ndarray
    distance_mm: float

    def position(self, verts: np.ndarray) -> np.ndarray:
        """(3,) the located point on the mesh with vertex positions ``verts`` (N, 3)."""
        return self.weights @ np.asarray(verts, np.float64)[self.vertices]


def _closest_on_segments(p, a, b):
    """(F, 3) closest points to ``p`` on the segments ``a``-``b`` (F, 3)."""
    d = b - a
    t = np.clip(((p - a) * d).sum(1) / np.maximum((d * d).sum(1), 1e-300), 0.0, 1.0)
    return a + t[:, None] * d


def locate_landmark(point, verts, tets, faces, *, reach_mm=LANDMARK_REACH_MM,
                    name="landmark"):
    """Locate a world point on a tet mesh: the tet holding it, else the nearest boundary
    point.

    Parameters
    ----------
    point : (3,) world mm.
    verts : (N, 3) world mm; tets : (K, 4) positively oriented; faces : (F, 3) boundary.
    reach_mm : a point farther than this from the mesh is refused.

    Returns
    -------
    LandmarkLocation

    Raises
    ------
    ArgumentError
        The point lies more than ``reach_mm`` from the mesh.
    """
    p = np.asarray(point, np.float64)
    verts = np.asarray(verts, np.float64)
    e = (verts[tets[:, 1:]] - verts[tets[:, :1]]).transpose(0, 2, 1)     # (K, 3, 3)
    b123 = np.einsum("kij,kj->ki", inv3(e), p - verts[tets[:, 0]])
    bary = np.concatenate([1.0 - b123.sum(1, keepdims=True), b123], 1)
    depth = bary.min(1)
    k = int(np.argmax(depth))                   # first maximum: deterministic
    if depth[k] >= -1e-12:
        w = np.clip(bary[k], 0.0, None)
        return LandmarkLocation("inside", tets[k].astype(np.int64), w / w.sum(), 0.0)
    # Outside: the nearest point of the boundary, in a face or on one of its edges.
    a, b, c = (verts[faces[:, i]] for i in range(3))
    n = np.cross(b - a, c - a)
    n2 = np.maximum((n * n).sum(1), 1e-300)
    q = p - (((p - a) * n).sum(1) / n2)[:, None] * n                      # plane foot
    wa = (np.cross(c - b, q - b) * n).sum(1) / n2
    wb = (np.cross(a - c, q - c) * n).sum(1) / n2
    wc = 1.0 - wa - wb
    in_face = (wa >= 0) & (wb >= 0) & (wc >= 0)
    cands = [np.where(in_face[:, None], q, np.inf)]
    cands += [_closest_on_segments(p, s, t) for s, t in ((a, b), (b, c), (c, a))]
    dist = np.stack([np.linalg.norm(x - p, axis=1) for x in cands], 1)   # (F, 4)
    dist[~np.isfinite(dist)] = np.inf
    f, j = np.unravel_index(int(np.argmin(dist)), dist.shape)
    d = float(dist[f, j])
    if d > reach_mm:
        raise ArgumentError(name, f"{np.round(p, 1).tolist()} (world mm) lies {d:.1f} mm "
                                  f"from the placenta mesh; a landmark must be within "
                                  f"{reach_mm:g} mm of it (is it in world mm, on this "
                                  "subject?)")
    x = cands[j][f]
    tri = verts[faces[f]]
    # Barycentric weights of x in its face (x is in the face or on its border).
    m = np.stack([tri[1] - tri[0], tri[2] - tri[0]], 1)
    uv = np.linalg.lstsq(m, x - tri[0], rcond=None)[0]
    w = np.clip(np.array([1.0 - uv.sum(), uv[0], uv[1]]), 0.0, None)
    return LandmarkLocation("surface", faces[f].astype(np.int64), w / w.sum(), d)


def _volumes_centroids(corners):
    """(K,) signed volumes and (K, 3) centroids of tets from their (3, 4, K) corners."""
    return det3_parts(corners[:, 1:] - corners[:, :1]) / 6.0, corners.mean(axis=1).T


def flat_centroid(flat, tets):
    """(3,) volume-weighted centroid of the flat map (the flat solid's centre of mass)."""
    vol, cent = _volumes_centroids(tet_corners(np.asarray(flat, np.float64), tets))
    return vol @ cent / vol.sum()


def _mean_jacobian(corners_rest, corners_flat, rest_edge_inverse=None):
    j, rdet = _jacobian_parts(corners_rest, corners_flat, rest_edge_inverse)
    vol = np.abs(rdet) / 6.0
    return (j.reshape(9, -1) @ vol).reshape(3, 3) / vol.sum()


def mean_jacobian(rest, flat, tets):
    """(3, 3) volume-weighted (rest volumes) mean Jacobian of the map rest -> flat: the
    linear map that carries a rest direction into the flat map on average."""
    return _mean_jacobian(tet_corners(np.asarray(rest, np.float64), tets),
                          tet_corners(np.asarray(flat, np.float64), tets))


def axis_projections(jac):
    """``{axis: (projection, direction)}`` for the axes of :data:`AXES`.

    ``direction`` (3,) is the unit flat direction ``J a / |J a|`` of world axis ``a``;
    ``projection`` is the length of its in-plane (x, y) part: the sine of its angle with
    template z (1: in the plane, 0: along z).
    """
    out = {}
    for name, a in AXES.items():
        d = jac @ a
        d = d / np.linalg.norm(d)
        out[name] = (float(np.hypot(d[0], d[1])), d)
    return out


def choose_axis(projections):
    """The first of superior, anterior, right whose projection is at least
    :data:`MIN_AXIS_PROJECTION` (if none is, the one with the longest)."""
    for name in AXES:
        if projections[name][0] >= MIN_AXIS_PROJECTION:
            return name
    return max(AXES, key=lambda n: projections[n][0])


def rotation_about_z(angle):
    """(3, 3) proper rotation by ``angle`` (radians) about +z, counter-clockwise seen
    from +z (the fetal side)."""
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _wrap_deg(angle):
    """Radians -> degrees in (-180, 180]."""
    d = math.degrees(math.atan2(math.sin(angle), math.cos(angle)))
    return 180.0 if d == -180.0 else d


@dataclass(frozen=True)
class InPlaneFrame:
    """The in-plane rigid motion that puts a flat map in its frame (docs/frame.md).

    Framed positions are ``(flat - shift) @ rotation.T``.

    Attributes
    ----------
    rule : ``"landmark"``, ``"superior"``, ``"anterior"`` or ``"right"``: what fixed the
        rotation.
    angle_deg : rotation applied about +z (degrees, counter-clockwise seen from the
        fetal side), in (-180, 180].
    rotation : (3, 3) that rotation (det +1, z unchanged).
    shift : (3,) template mm subtracted first: the flat map's centroid, z set to 0.
    axis_projection : ``{axis: sine}`` of the carried superior / anterior / right axes
        with template z (:func:`axis_projections`).
    axis_flat : (3,) unit flat direction of the chosen axis after framing (None for the
        landmark rule); its (x, y) part points along +y.
    landmark_mm : (3,) the given landmark (world mm), or None.
    landmark_flat : (3,) its flat position after framing (template mm), or None.
    landmark_where, landmark_distance_mm : how it was located (:class:`LandmarkLocation`).
    note : why a landmark was not used, or None.
    """

    rule: str
    angle_deg: float
    rotation: np.ndarray
    shift: np.ndarray
    axis_projection: dict
    axis_flat: Optional[np.ndarray] = None
    landmark_mm: Optional[np.ndarray] = None
    landmark_flat: Optional[np.ndarray] = None
    landmark_where: Optional[str] = None
    landmark_distance_mm: Optional[float] = None
    note: Optional[str] = None

    def apply(self, flat):
        """(N, 3) framed positions of flat template positions ``flat`` (N, 3)."""
        return (np.asarray(flat, np.float64) - self.shift) @ self.rotation.T

    def to_metrics(self) -> dict:
        """The ``metrics.json`` ``frame`` entry (docs/frame.md)."""
        lst = lambda a: None if a is None else [float(x) for x in a]  # noqa: E731
        return {"rule": self.rule, "angle_deg": float(self.angle_deg),
                "shift_mm": lst(self.shift[:2]),
                "axis_projection": {k: float(v) for k, v in self.axis_projection.items()},
                "min_axis_projection": float(MIN_AXIS_PROJECTION),
                "axis_flat": lst(self.axis_flat),
                "landmark_mm": lst(self.landmark_mm), "landmark_flat": lst(self.landmark_flat),
                "landmark_where": self.landmark_where,
                "landmark_distance_mm": (None if self.landmark_distance_mm is None
                                         else float(self.landmark_distance_mm)),
                "note": self.note}


def in_plane_frame(rest, flat, tets, faces, landmark=None, *, location=None,
                   name="landmark", rest_edge_inverse=None):
    """The in-plane frame of the map ``rest -> flat`` (the rules of the module docstring).

    Parameters
    ----------
    rest : (N, 3) world mm; flat : (N, 3) template mm; tets : (K, 4) positively oriented
        in both; faces : (F, 3) boundary faces (for a landmark outside the mesh).
    landmark : (3,) world mm, or None.
    location : :func:`locate_landmark` of ``landmark`` on ``rest`` when already known.
    name : the landmark's argument name in errors.
    rest_edge_inverse : the rest mesh's :meth:`TetMesh.edge_inverse_parts
        <torch_flatten.mesh.TetMesh.edge_inverse_parts>` when at hand (not recomputed).

    Returns
    -------
    InPlaneFrame

    Raises
    ------
    ArgumentError
        A landmark that is not three finite numbers, or lies more than
        :data:`LANDMARK_REACH_MM` from the mesh.
    """
    landmark = check_landmark(landmark, name)
    rest = np.asarray(rest, np.float64)
    flat = np.asarray(flat, np.float64)
    corners = tet_corners(flat, tets)
    flat_vol, flat_cent = _volumes_centroids(corners)
    centre = flat_vol @ flat_cent / flat_vol.sum()
    shift = np.array([centre[0], centre[1], 0.0])
    proj = axis_projections(_mean_jacobian(
        None if rest_edge_inverse is not None else tet_corners(rest, tets), corners,
        rest_edge_inverse))
    del corners
    shares = {k: v[0] for k, v in proj.items()}
    extra, note = {}, None
    if landmark is not None:
        loc = location if location is not None else locate_landmark(landmark, rest, tets,
                                                                     faces, name=name)
        q = loc.position(flat) - shift
        # In-plane RMS radius of the flat solid about its centroid (flat volumes).
        c = flat_cent - shift
        rms = math.sqrt(float((flat_vol * (c[:, 0] ** 2 + c[:, 1] ** 2)).sum()
                              / flat_vol.sum()))
        r = math.hypot(q[0], q[1])
        extra = {"landmark_mm": landmark, "landmark_where": loc.where,
                 "landmark_distance_mm": loc.distance_mm}
        if r >= LANDMARK_MIN_RADIUS_SHARE * rms:
            angle = -math.atan2(q[1], q[0])
            rot = rotation_about_z(angle)
            return InPlaneFrame("landmark", _wrap_deg(angle), rot, shift, shares,
                                landmark_flat=rot @ q, **extra)
        note = (f"the landmark lies {r:.1f} mm from the flat map's centre, less than "
                f"{LANDMARK_MIN_RADIUS_SHARE:g} x its RMS radius ({rms:.1f} mm): it gives "
                "no reliable direction, so the anatomical axis rule fixed the frame")
    axis = choose_axis(proj)
    d = proj[axis][1]
    angle = math.pi / 2 - math.atan2(d[1], d[0])
    rot = rotation_about_z(angle)
    if landmark is not None:
        extra["landmark_flat"] = rot @ (loc.position(flat) - shift)
    return InPlaneFrame(axis, _wrap_deg(angle), rot, shift, shares, axis_flat=rot @ d,
                        note=note, **extra)
