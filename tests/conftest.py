"""Shared fixtures: small synthetic NIfTI placentas with known geometry.

The phantom is a bowl-shaped slab (spherical shell piece) defined implicitly in world mm:
for a world point, ``w`` is its signed height above the mid-surface (fetal side ``w > 0``,
the centre of curvature lies on the fetal side) and ``(u, v)`` its in-plane geodesic
position.  It is sampled on an oblique, anisotropic voxel grid (rotated affine).
"""
from __future__ import annotations

import os

import numpy as np
import pytest


def rotation(ax, ay, az):
    """Rotation matrix from three angles (radians) about x, y, z."""
    cx, sx, cy, sy, cz, sz = np.cos(ax), np.sin(ax), np.cos(ay), np.sin(ay), np.cos(az), np.sin(az)
    rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return rz @ ry @ rx


# The object's pose in the world (a rotation and an offset), shared by all phantoms.
OBJ_ROT = rotation(0.3, -0.2, 0.5)
OBJ_CENTRE = np.array([12.0, -30.0, 25.0])


def bowl_coords(world, radius=70.0):
    """(u, v, w) of world points for the bowl phantom (inverse of a spherical bend)."""
    q = (world - OBJ_CENTRE) @ OBJ_ROT        # object frame (rows: q = R^T (p - c))
    d = q - np.array([0.0, 0.0, radius])
    r = np.linalg.norm(d, axis=-1)
    w = radius - r
    th = np.arccos(np.clip(-d[..., 2] / np.maximum(r, 1e-9), -1, 1))
    rho_xy = np.hypot(d[..., 0], d[..., 1])
    geo = th * radius
    scale = np.where(rho_xy > 0, geo / np.maximum(rho_xy, 1e-9), 0.0)
    return d[..., 0] * scale, d[..., 1] * scale, w


def bowl_points(flat, radius=70.0):
    """Object-frame points of flat (u, v, w): the forward map of :func:`bowl_coords`."""
    u, v, w = flat.T
    r = radius - w
    rho = np.hypot(u, v)
    th = rho / radius
    scale = np.where(rho > 0, np.sin(th) / np.where(rho > 0, rho, 1.0), 1.0 / radius)
    return np.stack([r * scale * u, r * scale * v, radius - r * np.cos(th)], axis=1)


def make_phantom(zooms=(2.5, 2.5, 3.5), semi_axes=(36.0, 26.0), half_thickness=7.5,
                 grid_rot=(0.2, 0.1, -0.4), frames=None, margin_mm=8.0, perm=None, flip=None,
                 radius=70.0):
    """Sample the bowl phantom on a voxel grid.

    Returns ``seg`` (uint8, 1 inside), ``image`` (float32 ramp through the thickness plus
    an in-plane pattern; 4D with ``frames``), ``affine``, and ``w`` (the true height of
    each voxel centre).  ``perm``/``flip`` re-index the same samples along permuted /
    mirrored voxel axes with the affine adjusted, so the world geometry is identical.
    """
    zooms = np.asarray(zooms, float)
    r = rotation(*grid_rot)
    a, b = semi_axes
    # Bounding box of the object (its flat footprint bent), in the grid's frame.
    u = np.linspace(-a, a, 21)
    v = np.linspace(-b, b, 21)
    pts = []
    for w in (-half_thickness, half_thickness):
        uu, vv = np.meshgrid(u, v, indexing="ij")
        flat = np.stack([uu.ravel(), vv.ravel(), np.full(uu.size, w)], 1)
        pts.append(bowl_points(flat, radius))
    pts = np.concatenate(pts) @ OBJ_ROT.T + OBJ_CENTRE
    local = pts @ r                                   # grid frame coordinates
    lo = local.min(0) - margin_mm
    hi = local.max(0) + margin_mm
    shape = tuple(int(np.ceil(x)) + 1 for x in (hi - lo) / zooms)
    affine = np.eye(4)
    affine[:3, :3] = r * zooms[None, :]
    affine[:3, 3] = r @ lo
    ijk = np.stack(np.meshgrid(*[np.arange(s) for s in shape], indexing="ij"), -1).reshape(-1, 3)
    world = ijk @ affine[:3, :3].T + affine[:3, 3]
    uu, vv, ww = bowl_coords(world, radius)
    inside = (np.abs(ww) <= half_thickness) & ((uu / a) ** 2 + (vv / b) ** 2 <= 1.0)
    seg = inside.reshape(shape).astype(np.uint8)
    ramp = 100.0 + 40.0 * ww / half_thickness + 10.0 * np.sin(uu / 9.0) * np.cos(vv / 7.0)
    image = ramp.reshape(shape).astype(np.float32)
    w = ww.reshape(shape)
    if frames:
        image = np.stack([image * (1.0 + 0.1 * t) + 5.0 * t for t in range(frames)], -1)
    if perm is not None or flip is not None:
        seg, image, w, affine = reorient(seg, image, w, affine, perm, flip)
    return {"seg": seg, "image": image, "affine": affine, "w": w, "h": half_thickness,
            "radius": radius}


def reorient(seg, image, w, affine, perm=None, flip=None):
    """Same world geometry on permuted / mirrored voxel axes (affine adjusted)."""
    perm = list(perm) if perm is not None else [0, 1, 2]
    flip = list(flip) if flip is not None else []
    shape = np.array(seg.shape)
    aff = affine.copy()
    for ax in flip:   # index i' = n-1-i: world = A (n-1-i')
        aff[:3, 3] = aff[:3, 3] + aff[:3, ax] * (shape[ax] - 1)
        aff[:3, ax] = -aff[:3, ax]
    seg = np.flip(seg, flip) if flip else seg
    w = np.flip(w, flip) if flip else w
    image = np.flip(image, flip) if flip else image
    extra = list(range(3, image.ndim))
    seg = np.ascontiguousarray(np.transpose(seg, perm))
    w = np.ascontiguousarray(np.transpose(w, perm))
    image = np.ascontiguousarray(np.transpose(image, perm + extra))
    aff2 = aff.copy()
    aff2[:3, :3] = aff[:3, perm]
    return seg, image, w, aff2


def save_nifti(path, data, affine):
    import nibabel as nib
    nib.save(nib.Nifti1Image(np.asarray(data), affine), str(path))
    return str(path)


# Small meshes keep the tests fast (fTetWild and the solver dominate).
TEST_TETS = int(os.environ.get("TORCH_FLATTEN_TEST_TETS", "1500"))


def pytest_configure(config):
    config.addinivalue_line(
        "markers", "slow: seconds-to-minutes tests (meshing, subprocess cohorts, signals, "
                   "long plain descents); the quick suite is pytest -m 'not slow'")


def pytest_collection_modifyitems(config, items):
    # The session cohort ``ref`` (tests/cohort_fixtures.py) is a whole cohort run,
    # 30-60 s on 2 shared cores: every test that needs it is slow.
    for item in items:
        if "ref" in getattr(item, "fixturenames", ()):
            item.add_marker(pytest.mark.slow)
