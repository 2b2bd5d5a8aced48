"""Property-based fuzzing of the file loaders: whatever the bytes, a loader returns a valid
result or raises InputError (and a loaded mesh then builds or raises MeshError); never
another exception.

Bounded (few examples, no deadline) so it runs in seconds; the settings are per test, no
global hypothesis profile is registered.
"""
import gzip
import os
import struct
import tempfile

import numpy as np
import pytest

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, example, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from torch_flatten import mesh_io, nifti  # noqa: E402
from torch_flatten.errors import InputError, MeshError  # noqa: E402
from torch_flatten.mesh import TetMesh  # noqa: E402

FUZZ = settings(max_examples=50, deadline=None, derandomize=True,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])

RGB = np.dtype([("R", "u1"), ("G", "u1"), ("B", "u1")])
DTYPES = [np.uint8, np.int16, np.int32, np.int64, np.float32, np.float64, np.complex64,
          RGB, RGB]
BAD_FLOATS = [float("nan"), float("inf"), -float("inf"), 1e30, -1e30, 0.0, 1e-30]

# NIfTI-1 header byte offsets (little endian, as nibabel writes on x86).
DIM, DATATYPE, BITPIX, PIXDIM, VOX_OFFSET = 40, 70, 72, 76, 108
QFORM_CODE, SFORM_CODE, SROW = 252, 254, 280


def _affine():
    finite = st.floats(-50, 50, allow_nan=False)
    rows = st.lists(st.lists(st.one_of(finite, st.sampled_from(BAD_FLOATS)), min_size=4,
                             max_size=4), min_size=3, max_size=3)
    return st.one_of(st.just(np.diag([2.0, 1.5, 3.0, 1.0])),
                     st.just(np.zeros((4, 4))),                       # singular
                     rows.map(lambda r: np.vstack([np.array(r), [0, 0, 0, 1]])))


@st.composite
def nifti_bytes(draw):
    """Bytes of a NIfTI-1 file: valid, then maybe with patched header fields (srow,
    dims, datatype, vox_offset), truncated, with garbage appended, or pure garbage."""
    import nibabel as nib

    if draw(st.integers(0, 9)) == 0:
        return draw(st.binary(min_size=0, max_size=600))
    ndim = draw(st.sampled_from([3, 3, 3, 4, 4, 1, 2, 5]))
    size = st.one_of(st.integers(2, 5), st.just(1)) if draw(st.integers(0, 3)) == 0 else st.integers(2, 5)
    shape = tuple(draw(st.lists(size, min_size=ndim, max_size=ndim)))
    dtype = draw(st.sampled_from(DTYPES))
    data = (np.arange(int(np.prod(shape))) % 4).reshape(shape)
    if dtype in (np.float32, np.float64) and draw(st.booleans()):
        data = data + draw(st.sampled_from([0.0, 0.25, float("nan")]))
    data = np.zeros(shape, RGB) if dtype is RGB else np.asarray(data).astype(dtype)
    img = nib.Nifti1Image(data, np.eye(4), dtype=dtype)
    raw = bytearray(img.to_bytes())
    aff = draw(_affine())
    raw[SROW:SROW + 48] = struct.pack("<12f", *np.asarray(aff, np.float32)[:3].ravel())
    raw[SFORM_CODE:SFORM_CODE + 2] = struct.pack("<h", draw(st.sampled_from([0, 1, 2])))
    raw[QFORM_CODE:QFORM_CODE + 2] = struct.pack("<h", draw(st.sampled_from([0, 1])))
    for _ in range(draw(st.sampled_from([0, 0, 0, 1, 2, 3]))):     # random header fields
        field = draw(st.sampled_from(["dim", "datatype", "bitpix", "pixdim", "vox_offset",
                                      "byte"]))
        if field == "dim":
            i = draw(st.integers(0, 7))
            raw[DIM + 2 * i:DIM + 2 * i + 2] = struct.pack("<h", draw(st.integers(-5, 32767)))
        elif field == "datatype":
            raw[DATATYPE:DATATYPE + 2] = struct.pack("<h", draw(st.sampled_from(
                [0, 1, 2, 4, 8, 16, 32, 64, 128, 256, 512, 768, 1024, 1536, 2304, 999])))
        elif field == "bitpix":
            raw[BITPIX:BITPIX + 2] = struct.pack("<h", draw(st.integers(-8, 256)))
        elif field == "pixdim":
            i = draw(st.integers(0, 7))
            raw[PIXDIM + 4 * i:PIXDIM + 4 * i + 4] = struct.pack("<f", draw(st.sampled_from(BAD_FLOATS)))
        elif field == "vox_offset":
            raw[VOX_OFFSET:VOX_OFFSET + 4] = struct.pack("<f", draw(st.sampled_from(
                [0.0, 352.0, 1e9, -4.0, float("nan")])))
        else:
            i = draw(st.integers(0, len(raw) - 1))
            raw[i] = draw(st.integers(0, 255))
    if draw(st.integers(0, 3)) == 0:
        raw = raw[:draw(st.integers(0, len(raw)))]
    if draw(st.integers(0, 4)) == 0:
        raw += draw(st.binary(min_size=1, max_size=64))
    return bytes(raw)


def _check_volume(vol):
    """A usable volume: 3D/4D grid, numeric voxels, an invertible affine with voxel sizes
    a scanner can produce (what the pipeline's geometry relies on)."""
    assert vol.data.ndim in (3, 4) and min(vol.data.shape[:3]) >= 2
    assert vol.data.dtype == bool or np.issubdtype(vol.data.dtype, np.number)
    assert vol.affine.shape == (4, 4) and np.isfinite(vol.affine).all()
    assert np.all((vol.zooms >= 1e-6) & (vol.zooms <= 1e6))
    assert abs(np.linalg.det(vol.affine[:3, :3] / vol.zooms)) > 0



def _reference_seg():
    return nifti.Volume(np.zeros((5, 5, 5), np.uint8), np.diag([2.0, 1.5, 3.0, 1.0]), None, "ref.nii")


def _nifti(data, affine):
    import nibabel as nib
    return nib.Nifti1Image(data, affine, dtype=data.dtype).to_bytes()


@FUZZ
@given(raw=nifti_bytes(), compress=st.booleans())
# Known hard cases, always run: RGB voxels, and an affine of kilometre-sized voxels.
@example(raw=_nifti(np.zeros((3, 3, 3), RGB), np.eye(4)), compress=False)
@example(raw=_nifti(np.ones((3, 3, 3), np.uint8), np.diag([1e30, 1e30, 1e30, 1.0])),
         compress=True)
def test_nifti_loaders_never_crash(raw, compress):
    with tempfile.TemporaryDirectory(prefix="tf_fuzz_") as tmp:
        path = os.path.join(tmp, "vol.nii.gz" if compress else "vol.nii")
        with open(path, "wb") as fh:
            fh.write(gzip.compress(raw) if compress else raw)
        try:
            vol = nifti.load_segmentation(path)
        except InputError as exc:
            assert exc.path == path
        else:
            _check_volume(vol)
            assert vol.data.ndim == 3 and np.isfinite(vol.data).all()
        try:
            vol = nifti.load_image(path, _reference_seg())
        except InputError as exc:
            assert exc.path == path
        else:
            _check_volume(vol)
            assert vol.data.dtype == np.float32 and np.isfinite(vol.data).all()


def _array(draw, kind):
    n = draw(st.integers(0, 12))
    cols = draw(st.sampled_from([3, 3, 2, 0] if kind == "verts" else [4, 4, 3, 0]))
    shape = (n, cols) if draw(st.integers(0, 5)) else (n,)
    dtype = draw(st.sampled_from([np.float64, np.float32, np.int64, np.int32, np.uint64,
                                  bool, np.complex128]
                                 + ([np.float64, np.float64] if kind == "tets" else [])))
    if kind == "verts":
        vals = st.one_of(st.floats(-100, 100), st.sampled_from(BAD_FLOATS))
    else:
        vals = st.one_of(st.integers(-3, 15), st.sampled_from([0.5, 2.5, 2 ** 62, -2 ** 62]))
    flat = draw(st.lists(vals, min_size=int(np.prod(shape)), max_size=int(np.prod(shape))))
    with np.errstate(all="ignore"):
        return np.asarray(np.asarray(flat, dtype=object).astype(np.float64)
                          if any(isinstance(x, float) for x in flat) else
                          np.asarray(flat, dtype=np.float64)).reshape(shape).astype(dtype)


@st.composite
def mesh_case(draw):
    """What to write: the arrays of an .npz or .vtu mesh, and the damage to do."""
    suffix = draw(st.sampled_from([".npz", ".vtu"]))
    if draw(st.integers(0, 9)) == 0:
        return {"suffix": suffix, "garbage": draw(st.binary(max_size=400))}
    if draw(st.booleans()):                     # a valid small mesh as the base
        verts = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 1.0]])
        tets = np.array([[0, 1, 2, 3], [1, 2, 3, 4]])
        if draw(st.booleans()):
            tets = tets[:, [0, 2, 1, 3]]
        if draw(st.booleans()):
            verts = verts * draw(st.sampled_from([-1.0, 1e30, 1e-30, float("nan")]))
        if draw(st.booleans()):                 # indices stored as floats, maybe fractional
            tets = tets + draw(st.sampled_from([0.0, 0.5]))
    else:
        verts, tets = _array(draw, "verts"), _array(draw, "tets")
    damage = draw(st.sampled_from(["none", "none", "flip", "cut", "both"]))
    return {"suffix": suffix, "verts": verts, "tets": tets,
            "keys": draw(st.sampled_from([("verts", "tets")] * 3 + [("verts",), ("points", "tets")])),
            "binary": draw(st.booleans()),
            "flips": draw(st.lists(st.tuples(st.floats(0, 1, exclude_max=True),
                                             st.integers(0, 255)), min_size=1, max_size=4))
            if damage in ("flip", "both") else [],
            "cut": draw(st.floats(0, 1)) if damage in ("cut", "both") else None}


def _mesh_bytes(case, tmp):
    import io
    import warnings

    import meshio

    if "garbage" in case:
        return case["garbage"]
    verts, tets = case["verts"], case["tets"]
    if case["suffix"] == ".npz":
        buf = io.BytesIO()
        np.savez(buf, **dict(zip(case["keys"], (verts, tets))))
        raw = bytearray(buf.getvalue())
    else:
        p = os.path.join(tmp, "src.vtu")
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                pts = np.asarray(verts, np.float64).reshape(-1, 3)
                cells = np.asarray(tets).astype(np.int64).reshape(-1, 4)
            meshio.write(p, meshio.Mesh(pts, [("tetra", cells)]), binary=case["binary"])
            with open(p, "rb") as fh:
                raw = bytearray(fh.read())
        except Exception:                     # arrays meshio cannot write: a stub file
            raw = bytearray(b'<?xml version="1.0"?><VTKFile type="UnstructuredGrid">')
    for where, value in case["flips"]:
        if raw:
            raw[int(where * len(raw))] = value
    if case["cut"] is not None:
        raw = raw[:int(case["cut"] * len(raw))]
    return bytes(raw)


@FUZZ
@given(case=mesh_case())
# Fractional indices in a .vtu (stored as written: cast to int64 by _mesh_bytes).
@example(case={"suffix": ".vtu", "verts": np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0],
                                                    [0, 0, 1], [1, 1, 1.0]]),
               "tets": np.array([[0.5, 1.5, 2.5, 3.5], [1.5, 2.5, 3.5, 4.5]]),
               "keys": ("verts", "tets"), "binary": False, "flips": [], "cut": None})
def test_mesh_loader_never_crashes(case):
    with tempfile.TemporaryDirectory(prefix="tf_fuzz_") as tmp:
        path = os.path.join(tmp, "mesh" + case["suffix"])
        with open(path, "wb") as fh:
            fh.write(_mesh_bytes(case, tmp))
        try:
            verts, tets = mesh_io.load_mesh(path)
        except InputError as exc:
            assert exc.path == path
            return
    assert verts.dtype == np.float64 and verts.ndim == 2 and verts.shape[1] == 3
    assert tets.dtype == np.int64 and tets.ndim == 2 and tets.shape[1] == 4
    assert np.isfinite(verts).all()
    if "verts" in case and not case["flips"] and case["cut"] is None:
        # An undamaged file loads as exactly what was stored (no silent rounding).
        stored = np.asarray(case["tets"])
        if case["suffix"] == ".vtu":
            with np.errstate(invalid="ignore"):
                stored = stored.astype(np.int64)    # _mesh_bytes writes .vtu cells as int64
        want = np.asarray(case["verts"], np.float64).reshape(-1, 3)
        with np.errstate(invalid="ignore"):
            assert np.array_equal(tets, stored.reshape(-1, 4))
            if case["suffix"] == ".vtu" and not case.get("binary", True):
                # meshio's ASCII writer prints floats to ~1e-13 relative (it is the
                # test's writer that rounds, not the loader).
                assert np.allclose(verts, want, rtol=1e-12, atol=0.0)
            else:
                assert np.array_equal(verts, want)
    try:
        m = TetMesh(verts, tets, allow_disconnected=True)
    except MeshError:
        return
    assert np.all(m.volumes() > 0)
