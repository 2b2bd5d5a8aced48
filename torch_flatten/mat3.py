"""Closed-form determinants and inverses of stacks of 3x3 matrices (numpy).

Batched LAPACK (``np.linalg.det`` / ``np.linalg.inv`` on (K, 3, 3)) runs an LU
factorisation per matrix through a generic loop; the cofactor formulas below are a few
elementwise passes over the K matrices and 4-6x faster on a million tets.  They differ
from LAPACK's results in the last bits (another order of the same products); like LU,
the determinant's error is about ``eps * |a1| |a2| |a3|`` (the row norms), so its sign is
reliable wherever LAPACK's is.  A singular matrix gives an inverse of ``inf``/``nan``
entries instead of ``LinAlgError``.
"""
from __future__ import annotations

import numpy as np

from .errors import ArgumentError

__all__ = ["det3", "inv3", "det3_parts", "inv3_parts", "matmul3_parts", "stack3"]


def _check(a, name):
    a = np.asarray(a)
    if a.ndim < 2 or a.shape[-2:] != (3, 3):
        raise ArgumentError(name, f"must have shape (..., 3, 3), got {a.shape}")
    if not np.issubdtype(a.dtype, np.floating):
        a = a.astype(np.float64)
    return a


def _components(a):
    """The entries of (..., 3, 3) ``a`` as a (3, 3, M) array of contiguous rows."""
    return a.reshape(-1, 9).T.reshape(3, 3, -1).copy()


def stack3(parts) -> np.ndarray:
    """(M, 3, 3) matrices from their (3, 3, M) entries (the inverse of the layout of
    :func:`det3_parts`): a new C-contiguous array, never a view of ``parts``."""
    parts = np.asarray(parts)
    return np.array(parts.reshape(9, -1).T, order="C").reshape(-1, 3, 3)


def det3_parts(m):
    """Determinants of 3x3 matrices given entrywise: ``m[i][j]`` is the (M,) array of
    entries (i, j) (e.g. a (3, 3, M) array), expanded along the first row.

    Returns
    -------
    (M,) array.
    """
    d = m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1])
    d -= m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
    d += m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0])
    return d


def inv3_parts(m):
    """Inverses of 3x3 matrices given entrywise (as :func:`det3_parts`).

    Returns
    -------
    inv : (3, 3, M) array, ``inv[i][j]`` the entries (i, j) of the inverses; ``inf`` /
        ``nan`` where a matrix is singular.
    det : (M,) determinants, equal to :func:`det3_parts` of ``m``.
    """
    (a00, a01, a02), (a10, a11, a12), (a20, a21, a22) = m
    o = np.empty((3, 3) + np.shape(a00), np.result_type(a00))
    # Row i of the inverse is column i of the cofactor matrix.
    np.subtract(a11 * a22, a12 * a21, out=o[0, 0])
    np.subtract(a10 * a22, a12 * a20, out=o[1, 0])
    np.subtract(a10 * a21, a11 * a20, out=o[2, 0])
    det = a00 * o[0, 0]
    det -= a01 * o[1, 0]
    det += a02 * o[2, 0]
    np.negative(o[1, 0], out=o[1, 0])
    np.subtract(a02 * a21, a01 * a22, out=o[0, 1])
    np.subtract(a00 * a22, a02 * a20, out=o[1, 1])
    np.subtract(a01 * a20, a00 * a21, out=o[2, 1])
    np.subtract(a01 * a12, a02 * a11, out=o[0, 2])
    np.subtract(a02 * a10, a00 * a12, out=o[1, 2])
    np.subtract(a00 * a11, a01 * a10, out=o[2, 2])
    with np.errstate(divide="ignore", invalid="ignore"):
        o /= det
    return o, det


def matmul3_parts(a, b):
    """(3, 3, M) products ``a @ b`` of 3x3 matrices given entrywise (as :func:`det3_parts`)."""
    out = np.empty((3, 3) + np.shape(a[0][0]), np.result_type(a[0][0], b[0][0]))
    for i in range(3):
        for j in range(3):
            np.multiply(a[i][0], b[0][j], out=out[i, j])
            out[i, j] += a[i][1] * b[1][j]
            out[i, j] += a[i][2] * b[2][j]
    return out


def det3(a) -> np.ndarray:
    """Determinants of 3x3 matrices by cofactor expansion along the first row.

    Parameters
    ----------
    a : (..., 3, 3) float array (an integer array is taken as float64).

    Returns
    -------
    (...) array of the dtype of ``a``.
    """
    a = _check(a, "a")
    if a.size == 0:
        return np.zeros(a.shape[:-2], a.dtype)
    return det3_parts(_components(a)).reshape(a.shape[:-2])


def inv3(a, return_det: bool = False):
    """Inverses of 3x3 matrices: the adjugate divided by the determinant.

    Parameters
    ----------
    a : (..., 3, 3) float array (an integer array is taken as float64).
    return_det : also return the determinants (:func:`det3`, computed on the way).

    Returns
    -------
    inv : (..., 3, 3) C-contiguous array of the dtype of ``a``; ``inf``/``nan`` where
        ``a`` is singular.
    det : (...) determinants, when ``return_det``.
    """
    a = _check(a, "a")
    shape = a.shape
    if a.size == 0:
        out = np.zeros(shape, a.dtype)
        return (out, np.zeros(shape[:-2], a.dtype)) if return_det else out
    o, det = inv3_parts(_components(a))
    inv = stack3(o).reshape(shape)
    return (inv, det.reshape(shape[:-2])) if return_det else inv
