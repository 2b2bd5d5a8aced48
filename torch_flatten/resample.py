"""Barycentric maps between the original (scanner) grid and the template grid, both ways.

All of it is vectorised torch (runs on the solver's device) and deterministic.

* :func:`locate_grid` finds, for every voxel centre of a regular grid, the tet that
  contains it and its barycentric coordinates: each tet enumerates the voxels of its
  bounding box (``torch.repeat_interleave`` over per-tet counts, in chunks that bound
  memory); a voxel inside several tets (on a shared face, within the tolerance) keeps the
  tet where it lies deepest (largest smallest barycentric), ties to the lowest tet index.
  Barycentric coordinates are invariant under affine maps, so the search runs in the
  grid's voxel index space: anisotropic and oblique grids need nothing special.
* :func:`sample_linear` / :func:`sample_nearest` sample a (X, Y, Z[, T]) volume at
  points given in its voxel index space (all frames at once), 0 outside; with ``mask=``
  only masked voxels are read, and a point next to the mask reads the nearest masked
  voxel within ``reach``.
* :class:`FlatMap` holds one subject's map (rest mesh, flat mesh, both grids) and
  resamples either way: :meth:`FlatMap.to_template` (image -> template, Sec. 2 of the
  paper) and :meth:`FlatMap.to_original` (a template-space volume -> input grid, reading
  only the flat mask, so every mask voxel gets a value).
* :func:`map_to_original` is the one call for a saved result folder (the paper's Fig. 3:
  a landmark drawn in the template mapped back into the curved placenta).
"""
from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np
import torch

from .labels import (FETAL, MATERNAL, VOXEL_FETAL, VOXEL_INTERIOR, VOXEL_MATERNAL,
                     VOXEL_OUTSIDE, VOXEL_RIM)

__all__ = ["tet_inverse_matrices", "barycentric", "locate_grid", "locate_points",
           "sample_linear", "sample_nearest", "template_grid", "world_to_voxel",
           "FlatMap", "map_to_original", "boundary_face_labels", "label_template_voxels",
           "unflatten_reach_vox", "LOCATE_TOL", "UNFLATTEN_REACH"]

# Barycentric tolerance of point location (points this far outside a tet still count).
LOCATE_TOL = 1e-6
# Mapping back: mask voxels whose template coordinates lie outside the flat mask read the
# nearest flat-mask voxel within this many of the larger of (input voxel, template voxel).
UNFLATTEN_REACH = 2.0
# Voxel-tet candidate pairs per chunk of point location (bounds memory, ~100 B a pair).
CHUNK_PAIRS = 1 << 21


def _t(a, device=None, dtype=torch.float64):
    if isinstance(a, torch.Tensor):
        return a.to(device=device if device is not None else a.device, dtype=dtype)
    return torch.as_tensor(np.asarray(a), dtype=dtype, device=device)


def world_to_voxel(points, affine):
    """Map (P, 3) world points (mm) to voxel index coordinates of a grid with ``affine``."""
    inv = np.linalg.inv(np.asarray(affine, np.float64))
    if isinstance(points, torch.Tensor):
        inv_t = torch.as_tensor(inv, dtype=points.dtype, device=points.device)
        return points @ inv_t[:3, :3].T + inv_t[:3, 3]
    return np.asarray(points) @ inv[:3, :3].T + inv[:3, 3]


def tet_inverse_matrices(verts, tets):
    """Per-tet origin ``v0`` (K, 3) and inverse edge matrix (K, 3, 3) (columns v_i - v0).

    ``bary[1:] = Tinv @ (p - v0)``, ``bary[0] = 1 - sum(bary[1:])``.
    """
    verts = _t(verts)
    tets = _t(tets, verts.device, torch.long)
    v = verts[tets]
    edges = (v[:, 1:] - v[:, :1]).transpose(1, 2)         # (K, 3, 3) columns
    return v[:, 0], torch.linalg.inv(edges)


def barycentric(points, verts, tets, tet_index):
    """(P, 4) barycentric coordinates of ``points`` (P, 3) in tets ``tet_index`` (P,)."""
    points = _t(points)
    verts = _t(verts, points.device)
    tets = _t(tets, points.device, torch.long)
    tet_index = _t(tet_index, points.device, torch.long)
    v0, tinv = tet_inverse_matrices(verts, tets[tet_index])
    b = torch.einsum("pij,pj->pi", tinv, points - v0)
    return torch.cat([1.0 - b.sum(1, keepdim=True), b], 1)


def locate_grid(verts_vox, tets, shape, *, tol=LOCATE_TOL, candidates=None,
                chunk_pairs=CHUNK_PAIRS):
    """Locate every voxel centre of a grid in a tet mesh.

    Parameters
    ----------
    verts_vox : (N, 3) vertex positions in the grid's voxel index space (tensor or array;
        its device is used).
    tets : (K, 4) int.
    shape : (X, Y, Z) grid shape.
    tol : barycentric tolerance (points with all barycentrics >= -tol are inside).
    candidates : optional (X, Y, Z) bool: only these voxels are located (others -1).

    Returns
    -------
    tet : (X*Y*Z,) int64 tensor, containing tet of each voxel (C order), -1 outside.
    bary : (X*Y*Z, 4) float64 tensor, barycentric coordinates (0 where outside).
    """
    verts_vox = _t(verts_vox)
    dev = verts_vox.device
    tets = _t(tets, dev, torch.long)
    shape = tuple(int(s) for s in shape)
    P = shape[0] * shape[1] * shape[2]
    dims = torch.tensor(shape, device=dev)
    v0, tinv = tet_inverse_matrices(verts_vox, tets)
    tv = verts_vox[tets]                                    # (K, 4, 3)
    slack = 1e-9 + tol * (tv.max(1).values - tv.min(1).values).max(1).values[:, None]
    lo = torch.ceil(tv.min(1).values - slack).clamp(min=0).long()
    hi = torch.minimum(torch.floor(tv.max(1).values + slack).long(), dims - 1)
    n = (hi - lo + 1).clamp(min=0)                          # (K, 3)
    counts = n.prod(1)
    best_score = torch.full((P,), -torch.inf, dtype=torch.float64, device=dev)
    best_tet = torch.full((P,), -1, dtype=torch.long, device=dev)
    cand_score = torch.full((P,), -torch.inf, dtype=torch.float64, device=dev)
    cand_tet = torch.full((P,), torch.iinfo(torch.long).max, dtype=torch.long, device=dev)
    cmask = None if candidates is None else _t(candidates, dev, torch.bool).reshape(-1)
    strides = torch.tensor([shape[1] * shape[2], shape[2], 1], device=dev)
    # Split the tets into chunks of about chunk_pairs candidate pairs.
    csum = torch.cumsum(counts, 0)
    total = int(csum[-1]) if len(csum) else 0
    bounds = [0]
    if total:
        if total > chunk_pairs:
            cuts = torch.arange(chunk_pairs, total, chunk_pairs, device=dev)
            bounds += torch.searchsorted(csum, cuts, right=True).tolist()
    bounds.append(len(tets))
    bounds = sorted(set(bounds))
    for a, b in zip(bounds[:-1], bounds[1:]):
        if b <= a:
            continue
        c = counts[a:b]
        m = int(c.sum())
        if m == 0:
            continue
        tid = torch.repeat_interleave(torch.arange(a, b, device=dev), c)
        start = torch.cumsum(c, 0) - c
        off = torch.arange(m, device=dev) - torch.repeat_interleave(start, c)
        nt = n[tid]
        k = off % nt[:, 2]
        j = (off // nt[:, 2]) % nt[:, 1]
        i = off // (nt[:, 2] * nt[:, 1])
        ijk = lo[tid] + torch.stack([i, j, k], 1)
        lin = (ijk * strides).sum(1)
        if cmask is not None:
            keep = cmask[lin]
            tid, ijk, lin = tid[keep], ijk[keep], lin[keep]
        bb = torch.einsum("pij,pj->pi", tinv[tid], ijk.to(torch.float64) - v0[tid])
        score = torch.minimum(1.0 - bb.sum(1), bb.min(1).values)
        inside = score >= -tol
        tid, lin, score = tid[inside], lin[inside], score[inside]
        if len(lin) == 0:
            continue
        cand_score.scatter_reduce_(0, lin, score, reduce="amax")
        top = score == cand_score[lin]
        cand_tet.scatter_reduce_(0, lin[top], tid[top], reduce="amin")
        ul = torch.unique(lin)
        better = cand_score[ul] > best_score[ul]
        upd = ul[better]
        best_score[upd] = cand_score[upd]
        best_tet[upd] = cand_tet[upd]
        cand_score[ul] = -torch.inf
        cand_tet[ul] = torch.iinfo(torch.long).max
    bary = torch.zeros((P, 4), dtype=torch.float64, device=dev)
    found = torch.nonzero(best_tet >= 0).squeeze(1)
    if len(found):
        pts = torch.stack(torch.unravel_index(found, shape), 1).to(torch.float64)
        bary[found] = barycentric(pts, verts_vox, tets, best_tet[found])
    return best_tet, bary


def locate_points(points, verts, tets, *, k=16):
    """Nearest-tet location of arbitrary points (for points outside or near the mesh).

    Among the ``k`` tets with the nearest centroids, the one where the point lies deepest
    (largest smallest barycentric coordinate, possibly negative: outside) is taken.

    Returns ``(tet (P,) int64, bary (P, 4) float64)`` tensors; barycentrics may be
    negative (the tet's affine map extrapolated).
    """
    from scipy.spatial import cKDTree

    points = _t(points)
    dev = points.device
    verts = _t(verts, dev)
    tets = _t(tets, dev, torch.long)
    if len(points) == 0:
        return (torch.zeros(0, dtype=torch.long, device=dev),
                torch.zeros((0, 4), dtype=torch.float64, device=dev))
    cent = verts[tets].mean(1).cpu().numpy()
    k = int(min(k, len(cent)))
    _, idx = cKDTree(cent).query(points.cpu().numpy(), k=k)
    idx = torch.as_tensor(np.asarray(idx).reshape(len(points), k), device=dev)
    P = len(points)
    b = barycentric(points.repeat_interleave(k, 0), verts, tets, idx.reshape(-1)).reshape(P, k, 4)
    score = b.min(2).values
    best = torch.argmax(score, 1)                            # first max: deterministic
    ar = torch.arange(P, device=dev)
    return idx[ar, best], b[ar, best]


def _gather_frames(flat, lin, valid):
    out = flat[lin.clamp(0, flat.shape[0] - 1)]
    return out * valid[:, None].to(out.dtype)


def sample_linear(volume, points_vox, *, mask=None, chunk=None, reach=2.0):
    """Trilinear samples of ``volume`` (X, Y, Z[, T]) at (P, 3) voxel index coordinates.

    Voxels outside the grid count as 0 (like ``grid_sample`` with zero padding).  With
    ``mask`` (X, Y, Z bool), only voxels inside it contribute and the weights are
    renormalised over them (normalised convolution: no blending with what lies outside,
    e.g. the zeros around a flattened placenta).  A point none of whose 8 neighbours is
    masked takes the value of the nearest masked voxel within ``reach`` voxels (points
    just past the mask's edge: segmentation voxels outside the meshed surface, mapped by
    extrapolation); farther points get 0.
    Returns (P,) or (P, T) tensors in the volume's dtype (float).
    """
    vol = volume if isinstance(volume, torch.Tensor) else torch.as_tensor(np.asarray(volume))
    pts = _t(points_vox, vol.device)
    if not torch.is_floating_point(vol):
        vol = vol.to(torch.float32)
    shape = vol.shape[:3]
    frames = vol.shape[3:]
    flat = vol.reshape(shape[0] * shape[1] * shape[2], -1)
    dims = torch.tensor(shape, device=vol.device)
    strides = torch.tensor([shape[1] * shape[2], shape[2], 1], device=vol.device)
    if chunk is None:                 # bound the (chunk, frames) gathers to ~2^24 values
        chunk = max(4096, (1 << 24) // max(flat.shape[1], 1))
    mflat = tree = None
    if mask is not None:
        mflat = _t(mask, vol.device, torch.bool).reshape(-1)
    outs = []
    for s in range(0, len(pts), chunk):
        p = pts[s:s + chunk]
        base = torch.floor(p)
        frac = (p - base).to(flat.dtype)
        base = base.long()
        acc = torch.zeros((len(p), flat.shape[1]), dtype=flat.dtype, device=vol.device)
        wsum = torch.zeros(len(p), dtype=flat.dtype, device=vol.device)
        for corner in range(8):
            off = torch.tensor([(corner >> 2) & 1, (corner >> 1) & 1, corner & 1], device=vol.device)
            idx = base + off
            valid = ((idx >= 0) & (idx < dims)).all(1)
            lin = (idx * strides).sum(1)
            if mflat is not None:
                valid = valid & mflat[lin.clamp(0, len(mflat) - 1)]
            w = torch.where(off.bool(), frac, 1.0 - frac).prod(1)
            acc += _gather_frames(flat, lin, valid) * w[:, None]
            wsum += w * valid.to(w.dtype)
        if mflat is not None:
            ok = wsum > 1e-6
            acc = torch.where(ok[:, None], acc / torch.where(ok, wsum, 1.0)[:, None],
                              torch.zeros((), dtype=acc.dtype, device=acc.device))
            if reach > 0 and not bool(ok.all()):
                lost = torch.nonzero(~ok).squeeze(1)
                if tree is None:
                    tree = _masked_voxel_tree(mflat, shape)
                lin = _nearest_masked_voxel(tree, p[lost], reach)
                hit = lin >= 0
                acc[lost[hit]] = flat[lin[hit]]
        outs.append(acc)
    out = torch.cat(outs) if outs else torch.zeros((0, flat.shape[1]), dtype=flat.dtype, device=vol.device)
    return out.reshape((len(pts),) + tuple(frames))


def _masked_voxel_tree(mflat, shape):
    """(KD-tree over the masked voxels' indices, their linear indices) for the
    nearest-masked-voxel fallback of :func:`sample_linear`."""
    from scipy.spatial import cKDTree

    lin = torch.nonzero(mflat).squeeze(1).cpu()
    ijk = np.stack(np.unravel_index(lin.numpy(), shape), 1).astype(np.float64)
    return (cKDTree(ijk) if len(ijk) else None), lin


def _nearest_masked_voxel(tree, points, reach):
    """Linear index of the nearest masked voxel within ``reach`` voxels of each point,
    -1 where there is none (ties: the lowest index, as cKDTree is deterministic)."""
    kd, lin = tree
    out = torch.full((len(points),), -1, dtype=torch.long)
    if kd is not None and len(points):
        dist, idx = kd.query(points.cpu().numpy(), k=1, distance_upper_bound=float(reach))
        found = np.isfinite(dist)
        out[torch.as_tensor(found)] = lin[torch.as_tensor(idx[found], dtype=torch.long)]
    return out.to(points.device)


def sample_nearest(volume, points_vox, fill=0, *, mask=None, reach=2.0):
    """Nearest-voxel samples of ``volume`` (X, Y, Z[, T]) at (P, 3) voxel coordinates
    (for label maps); ``fill`` outside the grid.  Keeps the volume's dtype.

    With ``mask`` (X, Y, Z bool), a point whose nearest voxel is outside the mask (or
    outside the grid) reads the nearest masked voxel within ``reach`` voxels instead,
    ``fill`` when there is none: points just past the mask's edge (mask voxels of the
    input whose template coordinates fall between the flat mask's rim voxels) keep the
    label next to them rather than the 0 outside.
    """
    vol = volume if isinstance(volume, torch.Tensor) else torch.as_tensor(np.asarray(volume))
    pts = _t(points_vox, vol.device)
    shape = vol.shape[:3]
    flat = vol.reshape(shape[0] * shape[1] * shape[2], -1)
    idx = torch.floor(pts + 0.5).long()
    dims = torch.tensor(shape, device=vol.device)
    valid = ((idx >= 0) & (idx < dims)).all(1)
    strides = torch.tensor([shape[1] * shape[2], shape[2], 1], device=vol.device)
    lin = (idx * strides).sum(1).clamp(0, flat.shape[0] - 1)
    if mask is not None:
        mflat = _t(mask, vol.device, torch.bool).reshape(-1)
        if mflat.shape[0] != flat.shape[0]:
            raise ValueError(f"mask grid {tuple(np.shape(mask))} is not the volume grid "
                             f"{tuple(shape)}")
        valid = valid & mflat[lin]
        lost = torch.nonzero(~valid).squeeze(1)
        if len(lost) and reach > 0:
            near = _nearest_masked_voxel(_masked_voxel_tree(mflat, shape), pts[lost], reach)
            hit = near >= 0
            lin[lost[hit]] = near[hit]
            valid[lost[hit]] = True
    out = flat[lin]
    out = torch.where(valid[:, None], out, torch.as_tensor(fill, dtype=out.dtype, device=out.device))
    return out.reshape((len(pts),) + tuple(vol.shape[3:]))


def template_grid(flat_verts, spacing, margin_vox=1):
    """Template grid around the flattened mesh.

    Isotropic ``spacing`` (mm); the bounding box of ``flat_verts`` plus ``margin_vox``
    voxels on every side.  Returns ``(shape, affine)``, the affine mapping voxel indices
    to template mm (axes aligned with the template's x, y, z).
    """
    v = np.asarray(flat_verts.cpu() if isinstance(flat_verts, torch.Tensor) else flat_verts,
                   np.float64)
    s = float(spacing)
    lo = np.floor(v.min(0) / s) * s - margin_vox * s
    hi = np.ceil(v.max(0) / s) * s + margin_vox * s
    shape = tuple(int(round(x)) + 1 for x in (hi - lo) / s)
    affine = np.diag([s, s, s, 1.0])
    affine[:3, 3] = lo
    return shape, affine


def boundary_face_labels(tets, labels):
    """Outward boundary faces (F, 3) and their voxel labels (:mod:`torch_flatten.labels`):
    fetal or maternal when all three vertices carry that vertex label, else rim."""
    from .mesh import boundary_faces

    tets = np.asarray(tets)
    labels = np.asarray(labels)
    faces = boundary_faces(tets)
    fl = labels[faces]
    lab = np.full(len(faces), VOXEL_RIM, np.int64)
    for vertex, voxel in ((FETAL, VOXEL_FETAL), (MATERNAL, VOXEL_MATERNAL)):
        lab[(fl == vertex).all(1)] = voxel
    return faces, lab


def label_template_voxels(points, flat_verts, tets, labels, spacing):
    """Voxel labels of template points inside the flattened mesh.

    A point within one voxel (``spacing``) of a fetal / maternal / rim boundary face gets
    that face's label, the rest :data:`~torch_flatten.labels.VOXEL_INTERIOR`.  Distances to the faces are
    measured to a dense sampling of the faces (about a third of a voxel apart).

    Returns (P,) uint8.
    """
    from scipy.spatial import cKDTree

    points = np.asarray(points, np.float64)
    out = np.full(len(points), VOXEL_INTERIOR, np.uint8)
    if len(points) == 0:
        return out
    v = np.asarray(flat_verts, np.float64)
    faces, flab = boundary_face_labels(tets, labels)
    tri = v[faces]
    # Sample spacing <= a third of a voxel on 95 % of the faces (a few long outliers
    # must not blow up the sample count).
    longest = np.percentile(np.linalg.norm(tri - np.roll(tri, 1, axis=1), axis=2).max(1), 95)
    nsub = int(min(max(np.ceil(longest / (spacing / 3.0)), 1), 16))
    ii, jj = np.meshgrid(np.arange(nsub + 1), np.arange(nsub + 1), indexing="ij")
    keep = ii + jj <= nsub
    b1, b2 = ii[keep] / nsub, jj[keep] / nsub
    bw = np.stack([1 - b1 - b2, b1, b2], 1)                 # (S, 3)
    samples = np.einsum("sc,fcd->fsd", bw, tri).reshape(-1, 3)
    slab = np.repeat(flab, len(bw))
    dist, idx = cKDTree(samples).query(points, distance_upper_bound=float(spacing))
    near = np.isfinite(dist)
    out[near] = slab[idx[near]]
    return out


@dataclass
class FlatMap:
    """One subject's map between the input grid and the template grid.

    Attributes
    ----------
    rest_verts : (N, 3) world mm (input space); flat_verts : (N, 3) template mm;
    tets : (K, 4); labels : (N,) solver vertex labels (0..3).
    input_shape, input_affine : the input grid (voxel -> world mm).
    template_shape, template_affine : the template grid (voxel -> template mm).
    device : where the resampling runs.
    """

    rest_verts: np.ndarray
    flat_verts: np.ndarray
    tets: np.ndarray
    labels: np.ndarray
    input_shape: tuple
    input_affine: np.ndarray
    template_shape: tuple
    template_affine: np.ndarray
    device: str = "cpu"

    @classmethod
    def from_result(cls, result, input_shape, input_affine, spacing=None, device="cpu"):
        """Build from a :class:`~torch_flatten.FlattenResult`; template spacing defaults
        to the smallest input voxel size."""
        from .nifti import voxel_sizes

        if spacing is None:
            spacing = float(voxel_sizes(input_affine).min())
        shape, affine = template_grid(result.verts, spacing)
        return cls(np.asarray(result.rest_verts, np.float64), np.asarray(result.verts, np.float64),
                   np.asarray(result.tets, np.int64), np.asarray(result.labels),
                   tuple(int(s) for s in input_shape[:3]), np.asarray(input_affine, np.float64),
                   shape, affine, str(device))

    # ---- template side -----------------------------------------------------------
    def locate_template(self):
        """(tet, bary) of every template voxel centre in the flattened mesh (cached)."""
        if not hasattr(self, "_tmpl"):
            vox = world_to_voxel(_t(self.flat_verts, self.device), self.template_affine)
            self._tmpl = locate_grid(vox, self.tets, self.template_shape)
        return self._tmpl

    def flat_mask(self):
        """(X', Y', Z') uint8 template mask: 1 where the voxel centre is in the flat mesh."""
        tet, _ = self.locate_template()
        return (tet >= 0).reshape(self.template_shape).to(torch.uint8).cpu().numpy()

    def template_source_points(self):
        """(P_in, 3) input voxel coordinates of the template voxels inside the flat mesh,
        and their (P_in,) linear template indices."""
        tet, bary = self.locate_template()
        inside = torch.nonzero(tet >= 0).squeeze(1)
        src = world_to_voxel(_t(self.rest_verts, self.device), self.input_affine)
        tt = _t(self.tets, self.device, torch.long)[tet[inside]]     # (P, 4)
        pts = (bary[inside][:, :, None] * src[tt]).sum(1)
        return pts, inside

    def to_template(self, volume, order=1, mask=None):
        """Resample an input-grid volume (X, Y, Z[, T]) into the template grid.

        ``order=1`` trilinear (intensities, all frames at once), ``0`` nearest (labels).
        With ``mask`` (X, Y, Z bool, e.g. the segmentation) and ``order=1``, only voxels
        inside it are interpolated (see :func:`sample_linear`): the meshed surface lies
        up to half a voxel outside the segmentation, and plain trilinear weights there
        blend in the background (the uterine wall, amniotic fluid).
        Voxels outside the flattened mesh are 0.  Returns a numpy array (float32 for
        ``order=1``, the input dtype for ``order=0``).
        """
        vol = np.asarray(volume)
        if vol.shape[:3] != tuple(self.input_shape):
            raise ValueError(f"volume grid {vol.shape[:3]} is not the input grid {self.input_shape}")
        if mask is not None:
            mask = np.asarray(mask, bool)
            if mask.shape != tuple(self.input_shape):
                raise ValueError(f"mask grid {mask.shape} is not the input grid {self.input_shape}")
        pts, inside = self.template_source_points()
        P = int(np.prod(self.template_shape))
        frames = vol.shape[3:]
        if order == 1:
            vt = torch.as_tensor(np.ascontiguousarray(vol, dtype=np.float32), device=self.device)
            vals = sample_linear(vt, pts, mask=mask)
            out = torch.zeros((P,) + tuple(frames), dtype=torch.float32, device=self.device)
        else:
            vt = torch.as_tensor(np.ascontiguousarray(vol), device=self.device)
            vals = sample_nearest(vt, pts)
            out = torch.zeros((P,) + tuple(frames), dtype=vt.dtype, device=self.device)
        out[inside] = vals.to(out.dtype)
        return out.reshape(tuple(self.template_shape) + tuple(frames)).cpu().numpy()

    def flat_labels(self):
        """(X', Y', Z') uint8 template labels: 1 fetal, 2 maternal, 3 rim (voxels within
        one voxel of those boundary faces), 4 interior, 0 outside the flat mesh."""
        tet, _ = self.locate_template()
        inside = torch.nonzero(tet >= 0).squeeze(1).cpu().numpy()
        ijk = np.stack(np.unravel_index(inside, self.template_shape), 1).astype(np.float64)
        pts = ijk @ self.template_affine[:3, :3].T + self.template_affine[:3, 3]
        out = np.full(int(np.prod(self.template_shape)), VOXEL_OUTSIDE, np.uint8)
        out[inside] = label_template_voxels(pts, self.flat_verts, self.tets, self.labels,
                                            float(self.template_affine[0, 0]))
        return out.reshape(self.template_shape)

    # ---- original side -----------------------------------------------------------
    def coords(self, mask):
        """Template coordinates (mm) of every input voxel centre inside ``mask``.

        Voxels inside the mesh use the containing tet's barycentric map; voxels of the
        mask outside the mesh (the meshed surface lies up to about half a voxel inside or
        outside the mask boundary) use the affine map of the nearest tet, extrapolated
        (see :func:`locate_points`).  NaN outside the mask.

        Returns ``(coords (X, Y, Z, 3) float32, info dict)`` with the counts of located
        and extrapolated voxels and the largest extrapolation (barycentric units).
        """
        mask = np.asarray(mask, bool)
        if mask.shape != tuple(self.input_shape):
            raise ValueError(f"mask grid {mask.shape} is not the input grid {self.input_shape}")
        dev = self.device
        src = world_to_voxel(_t(self.rest_verts, dev), self.input_affine)
        tets = _t(self.tets, dev, torch.long)
        tet, bary = locate_grid(src, tets, self.input_shape, candidates=mask)
        m = torch.as_tensor(mask.reshape(-1), device=dev)
        missing = torch.nonzero(m & (tet < 0)).squeeze(1)
        extrap = 0.0
        if len(missing):
            pts = torch.stack(torch.unravel_index(missing, self.input_shape), 1).to(torch.float64)
            t2, b2 = locate_points(pts, src, tets)
            tet[missing] = t2
            bary[missing] = b2
            extrap = float(-b2.min()) if len(b2) else 0.0
        sel = torch.nonzero(m).squeeze(1)
        flat = _t(self.flat_verts, dev)
        vals = (bary[sel][:, :, None] * flat[tets[tet[sel]]]).sum(1)
        out = torch.full((int(np.prod(self.input_shape)), 3), float("nan"), dtype=torch.float32,
                         device=dev)
        out[sel] = vals.to(torch.float32)
        info = {"voxels": int(len(sel)), "extrapolated_voxels": int(len(missing)),
                "max_extrapolation_bary": extrap}
        return out.reshape(tuple(self.input_shape) + (3,)).cpu().numpy(), info

    def to_original(self, template_volume, coords, order=0, fill=0, masked=True, reach_mm=None):
        """Map a volume on this map's template grid onto the input grid, given the
        ``coords`` from :meth:`coords`.  ``order`` 0 nearest (labels), 1 trilinear; with
        ``masked``, only voxels inside the flat mask are read and mask voxels whose
        coordinates fall just outside it read the nearest one within ``reach_mm`` (see
        :func:`map_to_original`)."""
        vol = np.asarray(template_volume)
        if vol.shape[:3] != tuple(self.template_shape):
            from .errors import ArgumentError

            raise ArgumentError("template_volume", f"grid {vol.shape[:3]} is not the "
                                f"template grid {tuple(self.template_shape)}")
        tmask = self.flat_mask() > 0 if masked else None
        reach = unflatten_reach_vox(self.input_affine, self.template_affine, reach_mm)
        return _coords_to_original(coords, vol, self.template_affine, order, fill,
                                   template_mask=tmask, reach=reach)


def unflatten_reach_vox(input_affine, template_affine, reach_mm=None):
    """How far (template voxels) a mask voxel's template coordinates may lie from the
    flat mask and still read its nearest voxel when mapping back.

    Default: :data:`UNFLATTEN_REACH` times the larger of the largest input voxel size and
    the template spacing.  Mask voxels outside the tet mesh are mapped by extrapolation up
    to about one input voxel beyond the flat mesh, whose own rim voxels lie up to half a
    template voxel diagonal inside it; only mask voxels are ever mapped, so a generous
    reach cannot reach into another structure.
    """
    from .nifti import voxel_sizes

    t = float(voxel_sizes(template_affine).min())
    if reach_mm is None:
        reach_mm = UNFLATTEN_REACH * max(float(voxel_sizes(input_affine).max()), t)
    else:
        from .errors import ArgumentError

        try:
            value = float(reach_mm)
        except (TypeError, ValueError):
            value = float("nan")
        if not (np.isfinite(value) and value >= 0):
            raise ArgumentError("reach_mm", f"must be a finite number >= 0 (got {reach_mm!r})")
        reach_mm = value
    return reach_mm / t


def _coords_to_original(coords, template_volume, template_affine, order=0, fill=0,
                        template_mask=None, reach=2.0):
    """Sample a template volume at the template coordinates ``coords`` (X, Y, Z, 3; NaN
    outside) of the input grid: nearest (``order=0``) or trilinear (``order=1``), only
    over ``template_mask`` voxels when given, with the nearest-masked-voxel fallback
    within ``reach`` template voxels (see :func:`sample_nearest`, :func:`sample_linear`)."""
    coords = np.asarray(coords)
    vol = np.asarray(template_volume)
    shape = coords.shape[:3]
    flat = coords.reshape(-1, 3)
    ok = np.isfinite(flat).all(1)
    frames = vol.shape[3:]
    dtype = vol.dtype if order == 0 else np.float32
    out = np.full((flat.shape[0],) + frames, fill, dtype=dtype)
    if ok.any():
        vox = world_to_voxel(torch.as_tensor(flat[ok].astype(np.float64)), template_affine)
        vt = torch.as_tensor(np.ascontiguousarray(vol if order == 0 else vol.astype(np.float32)))
        if order == 0:
            vals = sample_nearest(vt, vox, fill=fill, mask=template_mask, reach=reach)
        else:
            vals = sample_linear(vt, vox, mask=template_mask, reach=reach)
        out[ok] = vals.numpy().astype(dtype)
    return out.reshape(shape + frames)


def map_to_original(source, template_volume, order=0, *, template_affine=None, fill=0,
                    out_path=None, coords=None, masked=True, reach_mm=None):
    """Map a template-space volume back onto the original (input) grid.

    Every voxel of the segmentation mask (the voxels with finite ``coords``) reads the
    template volume at its template coordinates; the rest get ``fill``.

    Parameters
    ----------
    source : a result folder written by :func:`torch_flatten.pipeline.flatten_subject`
        (its ``coords.nii.gz`` and ``flat_mask.nii.gz`` are read), or a :class:`FlatMap`
        together with ``coords`` (from :meth:`FlatMap.coords`).
    template_volume : (X', Y', Z'[, T]) array in template space, or the path of a NIfTI
        file in template space (any grid: its own affine maps its voxels to template mm).
    order : 0 nearest (labels, a drawn landmark), 1 trilinear (intensities, statistics).
    template_affine : voxel -> template mm of ``template_volume`` when it is an array
        (default: the result's template grid).
    fill : value outside the segmentation (0).
    out_path : when given, also write the result as NIfTI with the input header/affine.
    coords : with a :class:`FlatMap` source, its :meth:`FlatMap.coords` output.
    masked : when ``template_volume`` is on the result's own template grid, read only
        voxels inside ``flat_mask``: order 0 takes the nearest voxel when it is inside,
        else the nearest voxel of ``flat_mask`` within ``reach_mm``; order 1 interpolates
        over the flat-mask voxels only (renormalised weights) with the same fallback
        (:func:`sample_linear`).  The segmentation's rim voxels map to template points at
        or just past the flat mask's edge (between its rim voxels and the zeros outside,
        or beyond the planes z = +-h for voxels outside the tet mesh); without this 12-15 %
        of the mask voxels of a 3 mm phantom read the 0 outside.  On another grid the volume
        is sampled plainly (a warning says so).
    reach_mm : how far from the flat mask the fallback looks (mm); default
        :data:`UNFLATTEN_REACH` times the larger of the largest input voxel size and
        the template spacing (see :func:`unflatten_reach_vox`).

    Returns
    -------
    (X, Y, Z[, T]) numpy array on the input grid.
    """
    import warnings

    import nibabel as nib

    from .errors import ArgumentError

    if order not in (0, 1):
        raise ArgumentError("order", f"must be 0 (nearest) or 1 (trilinear) (got {order!r})")
    header = None
    if isinstance(source, FlatMap):
        if coords is None:
            raise ValueError("map_to_original(FlatMap, ...) needs coords= (from FlatMap.coords)")
        tmpl_aff = source.template_affine
        in_aff = source.input_affine
        tmask = source.flat_mask() > 0 if masked else None
    else:
        d = os.fspath(source)
        cimg = nib.load(os.path.join(d, "coords.nii.gz"))
        coords = np.asarray(cimg.dataobj, np.float32)
        in_aff, header = cimg.affine, cimg.header
        mimg = nib.load(os.path.join(d, "flat_mask.nii.gz"))
        tmpl_aff = mimg.affine
        tmask = np.asarray(mimg.dataobj) > 0 if masked else None
    grid_aff, grid_shape = tmpl_aff, (tmask.shape if tmask is not None else None)
    reach = unflatten_reach_vox(in_aff, grid_aff, reach_mm)
    if isinstance(template_volume, (str, os.PathLike)):
        timg = nib.load(os.fspath(template_volume))
        vol = np.asarray(timg.dataobj)
        tmpl_aff = timg.affine
    else:
        vol = np.asarray(template_volume)
        if template_affine is not None:
            tmpl_aff = np.asarray(template_affine, np.float64)
    # A thousandth of a voxel: affines written and read back through NIfTI's float32
    # fields by other tools still count as the same grid.
    tol = 1e-3 * abs(float(grid_aff[0, 0]) or 1.0)
    if tmask is not None and (vol.shape[:3] != grid_shape
                              or not np.allclose(tmpl_aff, grid_aff, atol=tol)):
        warnings.warn(f"the template volume (grid {vol.shape[:3]}) is not on the result's "
                      f"template grid {grid_shape}: sampled without the flat mask, so mask "
                      "voxels near the rim may read 0", stacklevel=2)
        tmask = None
    out = _coords_to_original(coords, vol, tmpl_aff, order=order, fill=fill,
                              template_mask=tmask, reach=reach)
    if out_path is not None:
        from .outputs import write_nifti

        dtype = out.dtype if order == 0 else np.float32
        if dtype == np.bool_:
            dtype = np.uint8
        hdr = header.copy() if header is not None else None
        if hdr is not None:
            hdr.set_intent("none")
        write_nifti(out_path, out, in_aff, hdr, dtype=dtype)
    return out
