"""Symmetric Dirichlet energy density per tet: the pure-torch reference.

For tet ``k`` with rest edge matrix ``Z_k B`` and current edge matrix ``X_k B`` (columns
``x_i - x_0``), the Jacobian is ``J = (X_k B)(Z_k B)^{-1}`` and

    D(J) = ||J||_F^2 + ||J^{-1}||_F^2,      dD/dJ = 2 J - 2 J^{-T} J^{-1} J^{-T}.

``D`` is ``+inf`` where ``det J <= 0`` (an inverted or collapsed tet), which makes the
energy a barrier that a line search cannot cross.  These functions are the reference the
compiled kernels are tested against and the fallback when the extension is missing.
"""
from __future__ import annotations

import torch

__all__ = ["edge_matrices", "jacobians", "det3", "adjugate3", "sd_density_reference",
           "sd_density_backward_reference", "scatter_edge_gradients",
           "sd_projected_hessian_frames", "sd_hessian_vector_reference", "sd_hessian_blocks",
           "sd_energy_fused_reference", "rotation_svd3"]


def edge_matrices(verts: torch.Tensor, tets: torch.Tensor) -> torch.Tensor:
    """(K, 3, 3) edge matrices: column ``j`` is ``x[tets[:, j+1]] - x[tets[:, 0]]``."""
    v = verts[tets]                                   # (K, 4, 3)
    return (v[:, 1:] - v[:, :1]).transpose(1, 2)


def jacobians(verts, tets, rest_inv):
    """(K, 3, 3) per-tet Jacobians ``J = (X_k B)(Z_k B)^{-1}``."""
    return edge_matrices(verts, tets) @ rest_inv


def det3(a: torch.Tensor) -> torch.Tensor:
    """Determinants of (..., 3, 3) matrices by cofactor expansion."""
    return (a[..., 0, 0] * (a[..., 1, 1] * a[..., 2, 2] - a[..., 1, 2] * a[..., 2, 1])
            - a[..., 0, 1] * (a[..., 1, 0] * a[..., 2, 2] - a[..., 1, 2] * a[..., 2, 0])
            + a[..., 0, 2] * (a[..., 1, 0] * a[..., 2, 1] - a[..., 1, 1] * a[..., 2, 0]))


def adjugate3(a: torch.Tensor) -> torch.Tensor:
    """Adjugates of (..., 3, 3) matrices, ``adj(A) A = det(A) I``."""
    c = torch.cross(a[..., :, 1], a[..., :, 2], dim=-1)   # rows of adj are cross products
    d = torch.cross(a[..., :, 2], a[..., :, 0], dim=-1)
    e = torch.cross(a[..., :, 0], a[..., :, 1], dim=-1)
    return torch.stack([c, d, e], dim=-2)


def sd_density_reference(verts, tets, rest_inv):
    """Symmetric Dirichlet density of every tet.

    Parameters
    ----------
    verts : (N, 3) float tensor, current positions.
    tets : (K, 4) int64 tensor.
    rest_inv : (K, 3, 3) float tensor, ``(Z_k B)^{-1}``.

    Returns
    -------
    (K,) tensor of ``||J||^2 + ||J^{-1}||^2`` (``inf`` where ``det J <= 0``).
    """
    j = jacobians(verts, tets, rest_inv)
    det = det3(j)
    adj = adjugate3(j)
    inv_sq = (adj * adj).sum((-1, -2)) / (det * det)
    out = (j * j).sum((-1, -2)) + inv_sq
    return torch.where(det > 0, out, torch.full_like(out, float("inf")))


def scatter_edge_gradients(grad_edges: torch.Tensor, tets: torch.Tensor, n_verts: int):
    """Vertex gradients (N, 3) from gradients w.r.t. the edge matrices (K, 3, 3).

    Column ``j`` of an edge matrix is ``x_{j+1} - x_0``: vertex ``j+1`` receives column
    ``j`` and vertex 0 minus their sum.  ``index_add_`` keeps the sum deterministic on CPU.
    """
    cols = grad_edges.transpose(1, 2)                          # (K, 3 cols, 3 xyz)
    per_vertex = torch.cat([-cols.sum(1, keepdim=True), cols], dim=1)  # (K, 4, 3)
    out = torch.zeros(n_verts, 3, dtype=grad_edges.dtype, device=grad_edges.device)
    return out.index_add_(0, tets.reshape(-1), per_vertex.reshape(-1, 3))


def sd_density_backward_reference(grad_density, verts, tets, rest_inv):
    """Vertex gradient (N, 3) of ``sum_k grad_density[k] * D_k`` (analytic).

    ``dD/dJ = 2J - 2 J^{-T} J^{-1} J^{-T}`` and ``dD/d(X_k B) = dD/dJ (Z_k B)^{-T}``.
    Tets with a zero weight contribute nothing, even when inverted.
    """
    j = jacobians(verts, tets, rest_inv)
    jinv = adjugate3(j) / det3(j)[:, None, None]
    jinv_t = jinv.transpose(1, 2)
    g_j = 2.0 * j - 2.0 * jinv_t @ jinv @ jinv_t
    g_edges = (g_j @ rest_inv.transpose(1, 2)) * grad_density[:, None, None]
    g_edges = torch.where(grad_density[:, None, None] != 0, g_edges, torch.zeros_like(g_edges))
    return scatter_edge_gradients(g_edges, tets, verts.shape[0])


def sd_projected_hessian_frames(verts, tets, rest_inv, weights, clamp=True):
    """Per-tet eigensystem of the weighted symmetric Dirichlet Hessian, projected to PSD.

    The torch reference of the fused op :func:`torch_flatten.ops.sd_hessian_frames`
    (which the solver calls), and its fallback where no kernel is compiled.

    With ``F = U diag(s) V^T`` (proper rotations; det F > 0), the Hessian of
    ``sum_i s_i^2 + s_i^-2`` acting on ``R = U^T dF V`` (Smith, de Goes & Kim 2019) has

    * scaling modes ``e_i e_i^T``: ``2 + 6 s_i^-4`` (always > 0);
    * flip modes ``(e_i e_j^T + e_j e_i^T)/sqrt2``:
      ``2 + 2 (s_i^2 + s_i s_j + s_j^2) / (s_i s_j)^3`` (always > 0);
    * twist modes ``(e_i e_j^T - e_j e_i^T)/sqrt2``:
      ``2 - 2 (s_i^2 - s_i s_j + s_j^2) / (s_i s_j)^3``, the only ones that can be
      negative: clamped at 0 (``clamp=False`` keeps them: the exact Hessian, as the
      implicit gradient of :mod:`torch_flatten.nn` needs).

    Returns
    -------
    u : (K, 3, 3) left rotations.
    rv : (K, 3, 3) ``(Z_k B)^{-1} V``, so that ``dF V = dE rv``.
    lam_sym : (K, 3, 3) weights of the symmetric part of ``R`` (scaling modes on the
        diagonal, flips off it), times ``weights``.
    lam_anti : (K, 3, 3) weights of the antisymmetric part (twists), times ``weights``.
    """
    f = jacobians(verts, tets, rest_inv)
    u, s, v = rotation_svd3(f)
    w = weights[:, None]
    pairs = [(0, 1), (0, 2), (1, 2)]
    si = torch.stack([s[:, i] for i, _ in pairs], 1)
    sj = torch.stack([s[:, j] for _, j in pairs], 1)
    p3 = (si * sj) ** 3
    lam_flip = w * (2.0 + 2.0 * (si * si + si * sj + sj * sj) / p3)
    twist = 2.0 - 2.0 * (si * si - si * sj + sj * sj) / p3
    lam_twist = w * (torch.clamp(twist, min=0.0) if clamp else twist)
    k = f.shape[0]
    lam_sym = torch.zeros(k, 3, 3, dtype=f.dtype, device=f.device)
    lam_anti = torch.zeros_like(lam_sym)
    idx = torch.arange(3, device=f.device)
    lam_sym[:, idx, idx] = w * (2.0 + 6.0 * s ** -4)
    for m, (i, j) in enumerate(pairs):
        lam_sym[:, i, j] = lam_sym[:, j, i] = lam_flip[:, m]
        lam_anti[:, i, j] = lam_anti[:, j, i] = lam_twist[:, m]
    return u.contiguous(), (rest_inv @ v).contiguous(), lam_sym, lam_anti


# Cyclic Jacobi sweeps at most; 3x3 Jacobi converges quadratically, four to five sweeps
# reach rounding from any start.
_JACOBI_SWEEPS = 8


def _jacobi_rotation(app, aqq, apq):
    """Cosine, sine and tangent (K,) of the Jacobi rotation zeroing ``apq``."""
    nz = apq != 0
    safe = torch.where(nz, apq, torch.ones_like(apq))
    theta = (aqq - app) / (2.0 * safe)
    t = torch.sign(theta) / (theta.abs() + torch.sqrt(theta * theta + 1.0))
    t = torch.where(theta == 0, torch.ones_like(t), t)
    t = torch.where(nz, t, torch.zeros_like(t))
    c = torch.rsqrt(t * t + 1.0)
    return c, t * c, t


def rotation_svd3(f: torch.Tensor, chunk: int = 8192):
    """Rotation-variant SVD of (K, 3, 3) matrices: ``f = U diag(s) V^T`` with
    ``det U = det V = +1`` (a reflection lands in the sign of ``s[:, 2]``).

    Vectorised over ``K`` with elementwise ops on (K,) components (no per-matrix LAPACK
    call, no small batched matmuls or reductions, which are slow on the CPU): cyclic
    Jacobi on ``f^T f`` gives ``V``; ``U`` comes from ``f V`` by Gram-Schmidt, its third
    column the cross product of the first two, so it is a rotation even for nearly
    singular ``f``.  Singular values are ``u_i . f v_i`` (not square roots of
    eigenvalues, which would lose the small ones), in decreasing order of ``|s|``.

    Work goes in chunks of ``chunk`` matrices so that the many (chunk,) temporaries stay
    in the cache and the allocator's free lists.

    Returns
    -------
    u : (K, 3, 3), s : (K, 3), v : (K, 3, 3).
    """
    k = f.shape[0]
    if k <= chunk or f.device.type != "cpu":
        return _rotation_svd3(f)
    u = f.new_empty(k, 3, 3)
    v = f.new_empty(k, 3, 3)
    sv = f.new_empty(k, 3)
    for a in range(0, k, chunk):
        u[a:a + chunk], sv[a:a + chunk], v[a:a + chunk] = _rotation_svd3(f[a:a + chunk])
    return u, sv, v


def _rotation_svd3(f):
    fc = [[f[:, i, j].contiguous() for j in range(3)] for i in range(3)]   # fc[row][col]

    def col_dot(i, j):
        return fc[0][i] * fc[0][j] + fc[1][i] * fc[1][j] + fc[2][i] * fc[2][j]

    a00, a11, a22 = col_dot(0, 0), col_dot(1, 1), col_dot(2, 2)
    a01, a02, a12 = col_dot(0, 1), col_dot(0, 2), col_dot(1, 2)
    one, zero = torch.ones_like(a00), torch.zeros_like(a00)
    vc = [[one, zero, zero], [zero, one, zero], [zero, zero, one]]   # vc[row][col]
    eps2 = torch.finfo(f.dtype).eps ** 2
    for _ in range(_JACOBI_SWEEPS):
        off = a01 * a01 + a02 * a02 + a12 * a12
        scale = a00 * a00 + a11 * a11 + a22 * a22
        if not bool((off > eps2 * scale).any()):
            break
        # Rotations in the planes (0, 1), (0, 2), (1, 2); NR's update formulas.
        c, s, t = _jacobi_rotation(a00, a11, a01)
        a00, a11 = a00 - t * a01, a11 + t * a01
        a02, a12 = c * a02 - s * a12, s * a02 + c * a12
        a01 = zero
        for r in vc:
            r[0], r[1] = c * r[0] - s * r[1], s * r[0] + c * r[1]
        c, s, t = _jacobi_rotation(a00, a22, a02)
        a00, a22 = a00 - t * a02, a22 + t * a02
        a01, a12 = c * a01 - s * a12, s * a01 + c * a12
        a02 = zero
        for r in vc:
            r[0], r[2] = c * r[0] - s * r[2], s * r[0] + c * r[2]
        c, s, t = _jacobi_rotation(a11, a22, a12)
        a11, a22 = a11 - t * a12, a22 + t * a12
        a01, a02 = c * a01 - s * a02, s * a01 + c * a02
        a12 = zero
        for r in vc:
            r[1], r[2] = c * r[1] - s * r[2], s * r[1] + c * r[2]
    lam = [a00, a11, a22]
    vcols = [[vc[0][j], vc[1][j], vc[2][j]] for j in range(3)]
    # Sorting network on three eigenvalues (decreasing); a swap negates one column so
    # that V stays a rotation.
    for i, j in ((0, 1), (1, 2), (0, 1)):
        sw = lam[j] > lam[i]
        lam[i], lam[j] = torch.where(sw, lam[j], lam[i]), torch.where(sw, lam[i], lam[j])
        ci, cj = vcols[i], vcols[j]
        vcols[i] = [torch.where(sw, b, a) for a, b in zip(ci, cj)]
        vcols[j] = [torch.where(sw, -a, b) for a, b in zip(ci, cj)]
    fv = [[fc[r][0] * vc_[0] + fc[r][1] * vc_[1] + fc[r][2] * vc_[2] for r in range(3)]
          for vc_ in vcols]                                           # fv[col][row]
    tiny = torch.finfo(f.dtype).tiny

    def normalised(w):
        n = torch.sqrt(w[0] * w[0] + w[1] * w[1] + w[2] * w[2])
        n = torch.clamp(n, min=tiny)
        return [w[0] / n, w[1] / n, w[2] / n]

    def dot(p, q):
        return p[0] * q[0] + p[1] * q[1] + p[2] * q[2]

    u0 = normalised(fv[0])
    d = dot(u0, fv[1])
    u1 = normalised([fv[1][r] - d * u0[r] for r in range(3)])
    u2 = [u0[1] * u1[2] - u0[2] * u1[1], u0[2] * u1[0] - u0[0] * u1[2],
          u0[0] * u1[1] - u0[1] * u1[0]]
    uc = [u0, u1, u2]
    sv = torch.stack([dot(uc[i], fv[i]) for i in range(3)], -1)
    u = torch.stack([torch.stack([uc[j][r] for j in range(3)], -1) for r in range(3)], -2)
    v = torch.stack([torch.stack([vcols[j][r] for j in range(3)], -1) for r in range(3)], -2)
    return u, sv, v


def sd_hessian_vector_reference(v, tets, u, rv, lam_sym, lam_anti):
    """Projected Hessian of ``sum_k w_k D_k`` times ``v`` (N, 3), matrix-free.

    Per tet: ``R = U^T dE rv`` (``dE`` the edge matrix of ``v``),
    ``out = lam_sym * sym(R) + lam_anti * skew(R)``, ``dE-gradient = U out rv^T``,
    scattered to the vertices like the gradient.
    """
    r = u.transpose(1, 2) @ edge_matrices(v, tets) @ rv
    rt = r.transpose(1, 2)
    out = lam_sym * (0.5 * (r + rt)) + lam_anti * (0.5 * (r - rt))
    return scatter_edge_gradients(u @ out @ rv.transpose(1, 2), tets, v.shape[0])


# Edge column j of a tet is x_{j+1} - x_0: (3 edges, 4 vertices).
_EDGE_OF_VERTEX = ((-1.0, 1.0, 0.0, 0.0), (-1.0, 0.0, 1.0, 0.0), (-1.0, 0.0, 0.0, 1.0))


def sd_hessian_blocks(u, rv, lam_sym, lam_anti):
    """Per-tet 12x12 matrices of the Hessian that :func:`sd_hessian_vector_reference`
    applies (projected or exact, as the frames are).

    With ``R = U^T dE rv = B x`` (``B`` 9x12, ``B[(i, j), (v, a)] = U[a, i] W[v, j]``,
    ``W = S^T rv`` where ``S`` maps the 4 vertices to the 3 edges), the product is
    ``B^T (l_d * B + l_o * B_T)``: ``l_d = (lam_sym + lam_anti) / 2`` weighs ``R_ij``
    and ``l_o = (lam_sym - lam_anti) / 2`` weighs ``R_ji`` (rows ``B_T``), which is
    ``lam_sym * sym(R) + lam_anti * skew(R)`` entry by entry.

    Parameters
    ----------
    u, rv, lam_sym, lam_anti : (K, 3, 3) frames of :func:`sd_projected_hessian_frames`.

    Returns
    -------
    (K, 12, 12) symmetric blocks; row and column ``3 v + a`` is coordinate ``a`` of the
    tet's vertex ``v`` (its order in ``tets``).
    """
    k = u.shape[0]
    s = torch.tensor(_EDGE_OF_VERTEX, dtype=u.dtype, device=u.device)
    wt = (s.t() @ rv).transpose(1, 2)                     # (K, 3, 4 vertices): W^T
    b = (u.transpose(1, 2)[:, :, None, None, :] * wt[:, None, :, :, None]).reshape(k, 9, 12)
    ld = (0.5 * (lam_sym + lam_anti)).reshape(k, 9, 1)
    lo = (0.5 * (lam_sym - lam_anti)).reshape(k, 9, 1)
    swap = torch.arange(9, device=u.device).reshape(3, 3).t().reshape(-1)
    return b.transpose(1, 2) @ (ld * b + lo * b[:, swap])


def sd_energy_fused_reference(verts, tets, rest_inv, weights):
    """Weighted energy ``sum_{k: w_k != 0} w_k D_k`` of the fused op ``sd_energy_fused``.

    Tets of zero weight add exactly 0, even inverted ones (where ``D_k`` is ``inf`` and
    ``w_k * D_k`` would be NaN); ``inf`` when a tet of nonzero weight is inverted.

    Parameters
    ----------
    verts : (N, 3) float tensor, current positions.
    tets : (K, 4) int64 tensor.
    rest_inv : (K, 3, 3) float tensor, ``(Z_k B)^{-1}``.
    weights : (K,) float tensor, per-tet weights (e.g. normalised volumes).

    Returns
    -------
    0-dim tensor of the dtype of ``verts``.
    """
    d = sd_density_reference(verts, tets, rest_inv)
    return torch.where(weights != 0, weights * d, torch.zeros_like(d)).sum()
