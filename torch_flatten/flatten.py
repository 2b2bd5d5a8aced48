"""flatten_mesh / flatten_batch / relax: from a tet mesh to its flip-free flattened map."""
from __future__ import annotations

import logging
import math
import numbers
import time
from dataclasses import dataclass, field
from typing import Optional

import numpy as np
import torch

from . import _ext, ops
from .align import template_frame
from .energy import FlattenEnergy, per_mesh_sum
from .errors import ArgumentError
from .frame import (InPlaneFrame, LandmarkLocation, check_landmark, in_plane_frame,
                    locate_landmark)
from .mesh import MeshError, TetMesh
from .metrics import count_flipped, map_metrics
from .optim import DIRECTIONS, FlipFreeGD, energy_closure, make_direction
from .precondition import check_preconditioner
from .sides import label_sides, swap_sides as _swap_sides
from .template import FETAL, INTERIOR, MATERNAL, RIM, half_height_from_mesh, template_targets
from .threads import with_one_blas_thread

__all__ = ["FlattenResult", "PreparedMesh", "flatten_mesh", "flatten_batch", "relax",
           "RelaxResult", "check_positive", "check_nonnegative", "check_max_iter", "check_method",
           "check_dtype", "check_device", "check_labels", "check_solver_args"]

log = logging.getLogger("torch_flatten")

DEFAULT_MAX_ITER = {"gd": 10000}


# ---- argument checks (shared with the command lines and the cohort) ---------------------
def _real(name, value):
    """``value`` as a float, or :class:`ArgumentError` if it is not a real number."""
    # A 0-d array (what np.load gives back for a saved scalar) is a number too.
    zero_d = isinstance(value, np.ndarray) and value.ndim == 0 and value.dtype.kind in "iuf"
    if isinstance(value, bool) or not (zero_d or isinstance(value, (numbers.Real, np.generic, torch.Tensor))):
        raise ArgumentError(name, f"must be a real number, got {value!r}")
    try:
        return float(value)
    except (TypeError, ValueError, RuntimeError):
        raise ArgumentError(name, f"must be a real number, got {value!r}") from None


def check_positive(name, value, *, optional=False):
    """``value`` as a finite float > 0 (None passes when ``optional``)."""
    if value is None and optional:
        return None
    v = _real(name, value)
    if not (math.isfinite(v) and v > 0):
        raise ArgumentError(name, f"must be a finite number > 0, got {value!r}")
    return v


def check_nonnegative(name, value):
    """``value`` as a finite float >= 0."""
    v = _real(name, value)
    if not (math.isfinite(v) and v >= 0):
        raise ArgumentError(name, f"must be a finite number >= 0, got {value!r}")
    return v


def check_max_iter(value, name="max_iter"):
    """``value`` as an int >= 1 (None passes: the method's default)."""
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, (numbers.Integral, np.integer)):
        raise ArgumentError(name, f"must be an integer >= 1, got {value!r}")
    if int(value) < 1:
        raise ArgumentError(name, f"must be an integer >= 1, got {value!r}")
    return int(value)


def check_method(method, name="method"):
    """A direction name in :data:`~torch_flatten.optim.DIRECTIONS`, or a direction object
    (``setup``, ``update``, ``reset`` and ``__call__``)."""
    if isinstance(method, str):
        if method not in DIRECTIONS:
            raise ArgumentError(name, f"unknown method {method!r}; choose one of "
                                      f"{sorted(DIRECTIONS)}")
        return method
    if not (callable(method) and all(callable(getattr(method, a, None))
                                     for a in ("setup", "update", "reset"))):
        raise ArgumentError(name, f"must be one of {sorted(DIRECTIONS)} or a direction object "
                                  f"(setup/update/reset/__call__), got {method!r}")
    return method


def check_dtype(dtype, name="dtype"):
    """``torch.float32`` or ``torch.float64``."""
    if dtype not in (torch.float32, torch.float64):
        raise ArgumentError(name, f"must be torch.float32 or torch.float64, got {dtype!r}")
    return dtype


def check_device(device, name="device"):
    """A ``torch.device`` the solver can run on: the CPU, or a CUDA device that exists."""
    if device is None:
        return torch.device("cpu")
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError, ValueError):
        raise ArgumentError(name, f"{device!r} is not a device; use 'cpu' or "
                                  "'cuda[:n]'") from None
    if dev.type == "cpu":
        return dev
    if dev.type != "cuda":
        raise ArgumentError(name, f"{str(dev)!r} is not supported; use 'cpu' or 'cuda[:n]'")
    if not torch.cuda.is_available():
        raise ArgumentError(name, f"{str(dev)!r} requested but CUDA is not available here; "
                                  "use 'cpu'")
    n = torch.cuda.device_count()
    if dev.index is not None and not 0 <= dev.index < n:
        raise ArgumentError(name, f"{str(dev)!r} does not exist: {n} CUDA device(s), "
                                  f"cuda:0 .. cuda:{n - 1}")
    return dev


def check_labels(labels, mesh: TetMesh, name="labels"):
    """Validate vertex labels given per input vertex; return them per mesh vertex.

    ``labels`` must have shape ``(N_input,)`` (one per input vertex, unused ones
    included), integer values in {0 interior, 1 fetal, 2 maternal, 3 rim}, at least one
    fetal and one maternal vertex, and fetal / maternal / rim only on boundary vertices:
    the template term weighs a vertex by its boundary area, so a side label inside the
    volume would be ignored by the solver yet counted by the metrics.
    """
    arr = labels.detach().cpu().numpy() if isinstance(labels, torch.Tensor) else labels
    try:
        arr = np.asarray(arr)
    except Exception:
        raise ArgumentError(name, f"must be an array of vertex labels, got {type(labels).__name__}") from None
    n_in = len(mesh.vertex_map)
    if arr.shape != (n_in,):
        raise ArgumentError(name, f"must have shape ({n_in},), one label per input vertex, "
                                  f"got shape {arr.shape}")
    if arr.dtype == bool or not np.issubdtype(arr.dtype, np.number) or np.iscomplexobj(arr):
        raise ArgumentError(name, f"must hold integers in {{0, 1, 2, 3}}, got dtype {arr.dtype}")
    allowed = (INTERIOR, FETAL, MATERNAL, RIM)
    bad = ~np.isin(arr, allowed)
    if bad.any():
        vals = np.unique(arr[bad])[:5].tolist()
        raise ArgumentError(name, f"values must be 0 (interior), 1 (fetal), 2 (maternal) or "
                                  f"3 (rim); {int(bad.sum())} vertices have others "
                                  f"(e.g. {vals})")
    lab = arr[mesh.vertex_map >= 0].astype(np.int64)
    inside = np.ones(mesh.n_verts, bool)
    inside[mesh.boundary_vertices] = False
    wrong = inside & (lab != INTERIOR)
    if wrong.any():
        raise ArgumentError(name, f"{int(wrong.sum())} interior (non-boundary) vertices are "
                                  "labelled fetal, maternal or rim; only boundary vertices "
                                  f"may be (first: {np.flatnonzero(wrong)[:10].tolist()}, "
                                  "mesh vertex indices)")
    for side, what in ((FETAL, "fetal (1)"), (MATERNAL, "maternal (2)")):
        if not (lab == side).any():
            raise ArgumentError(name, f"no {what} vertex: at least one fetal (1) and one "
                                      "maternal (2) boundary vertex are needed")
    return lab


def check_solver_args(*, lam=1.0, voxel_size=1.0, h=None, h_init=None, tol=0.0, rtol=0.0,
                      max_iter=None, rim_voxels=5.0, method="newton", dtype=torch.float64,
                      device=None, preconditioner="auto", local_solve=True):
    """Validate the solver arguments of :func:`flatten_batch`; return them normalised.

    Raises :class:`~torch_flatten.errors.ArgumentError` naming the argument and the
    allowed range: ``lam``, ``voxel_size``, ``rim_voxels`` finite > 0; ``h``, ``h_init``
    finite > 0 when given; ``tol``, ``rtol`` finite >= 0; ``max_iter`` int >= 1 (or None);
    ``method`` known; ``dtype`` float32/float64; ``device`` available; ``preconditioner``
    one of ``"auto"``, ``"lu"``, ``"amg"``; ``local_solve`` a bool.
    """
    if not isinstance(local_solve, (bool, np.bool_)):
        raise ArgumentError("local_solve", f"must be True or False, got {local_solve!r}")
    return {"lam": check_positive("lam", lam),
            "voxel_size": check_positive("voxel_size", voxel_size),
            "h": check_positive("h", h, optional=True),
            "h_init": check_positive("h_init", h_init, optional=True),
            "tol": check_nonnegative("tol", tol), "rtol": check_nonnegative("rtol", rtol),
            "max_iter": check_max_iter(max_iter),
            "rim_voxels": check_positive("rim_voxels", rim_voxels),
            "method": check_method(method), "dtype": check_dtype(dtype),
            "device": check_device(device),
            "preconditioner": check_preconditioner(preconditioner),
            "local_solve": bool(local_solve)}


_OVERRIDES = ("labels", "h", "h_init", "voxel_size", "lam", "swap_sides", "landmark")


def _check_item(item, i):
    """Per-mesh overrides of a :func:`flatten_batch` dict entry (named ``meshes[i][key]``)."""
    for key in ("lam", "voxel_size"):
        if key in item:
            item[key] = check_positive(f"meshes[{i}][{key!r}]", item[key])
    for key in ("h", "h_init"):
        if key in item:
            item[key] = check_positive(f"meshes[{i}][{key!r}]", item[key], optional=True)
    if "landmark" in item:
        item["landmark"] = check_landmark(item["landmark"], f"meshes[{i}]['landmark']")
    if item.get("rim_vertices") is not None:
        r = np.asarray(item["rim_vertices"])
        n = len(item["verts"])
        if r.ndim != 1 or not np.issubdtype(r.dtype, np.integer) or (r.size and (
                r.min() < 0 or r.max() >= n)):
            raise ArgumentError(f"meshes[{i}]['rim_vertices']",
                                f"must be a 1D array of vertex indices in [0, {n})")
    return item


@dataclass
class FlattenResult:
    """One flattened mesh.

    Attributes
    ----------
    verts : (N, 3) template coordinates (mm); fetal side at z = +h, maternal at z = -h.
    tets : (K, 4) int64 tets as oriented and used.
    rest_verts : (N, 3) input positions of the same vertices (mm).
    vertex_map : (N_input,) index of each input vertex in ``verts`` (-1: unused, dropped).
    labels : (N,) 0 interior, 1 fetal, 2 maternal, 3 rim.
    h : half height (mm).
    iterations, converged, stop_reason, grad_norm : solver outcome.
    history : per iteration ``energy``, ``grad_norm``, ``step``, ``max_step`` (the
        flip-free bound).
    metrics : the metrics dict of docs/outputs.md.
    per_tet_distortion, log2_detJ : (K,); log2_edge_ratio : (K, 6).
    center, rotation : the rigid pose the solve started from, in the framed template
        coordinates of ``verts``: ``(rest_verts - center) @ rotation.T`` (rotation proper).
    frame : the in-plane rigid motion applied after the solve
        (:class:`~torch_flatten.frame.InPlaneFrame`, docs/frame.md); ``metrics["frame"]``.
    """

    verts: np.ndarray
    tets: np.ndarray
    rest_verts: np.ndarray
    vertex_map: np.ndarray
    labels: np.ndarray
    h: float
    iterations: int
    converged: bool
    stop_reason: str
    grad_norm: float
    history: list
    metrics: dict
    per_tet_distortion: np.ndarray
    log2_detJ: np.ndarray
    log2_edge_ratio: np.ndarray
    center: np.ndarray
    rotation: np.ndarray
    frame: Optional[InPlaneFrame] = None
    extra: dict = field(default_factory=dict)


def _unpack(item):
    if isinstance(item, dict):
        if "verts" not in item or "tets" not in item:
            raise ArgumentError("meshes", f"a mesh dict needs 'verts' and 'tets', got keys "
                                          f"{sorted(item)}")
        return dict(item)
    if isinstance(item, TetMesh):
        return {"verts": item.verts, "tets": item.tets}
    verts, tets = item[:2]
    return {"verts": verts, "tets": tets}


@dataclass
class PreparedMesh:
    """One mesh ready for the solver (:func:`flatten_batch`): labelled, posed, weighted.

    Attributes
    ----------
    mesh : the :class:`~torch_flatten.mesh.TetMesh` (world mm, tets positively oriented).
    labels : (N,) 0 interior, 1 fetal, 2 maternal, 3 rim; label_info : how they were
        chosen (:func:`~torch_flatten.sides.label_sides`'s info, ``given``, ``swapped``).
    t_labels : seconds spent labelling.
    h : half height (mm), the given value or the start of the fit; h0 : the same in
        solver units; fit_h : h is solved for.
    center, rotation : the start pose, ``(verts - center) @ rotation.T``
        (:func:`~torch_flatten.align.template_frame`).
    voxel_size : solver unit (mm); lam : distortion weight.
    rest : (N, 3) the start pose in solver units; tets : (K, 4) int64.
    tet_weight : (K,) ``lam`` times the normalised volumes; target, vert_weight : (N,)
        template heights and weights; side_sign : (N,) +1 fetal, -1 maternal, 0 else.
    landmark : (3,) world mm, or None: fixes the in-plane frame (:mod:`torch_flatten.frame`).
    landmark_location : where it lies on ``mesh`` (located before the solve, so that a
        landmark off the placenta fails fast).
    landmark_name : the landmark's argument name in errors.
    """

    mesh: TetMesh
    labels: np.ndarray
    label_info: dict
    t_labels: float
    h: float
    h0: float
    fit_h: bool
    center: np.ndarray
    rotation: np.ndarray
    voxel_size: float
    lam: float
    rest: np.ndarray
    tets: np.ndarray
    tet_weight: np.ndarray
    target: np.ndarray
    vert_weight: np.ndarray
    side_sign: np.ndarray
    landmark: Optional[np.ndarray] = None
    landmark_location: Optional[LandmarkLocation] = None
    landmark_name: str = "landmark"

    def energy_part(self) -> dict:
        """The mesh entry of :meth:`FlattenEnergy.concatenate` (its documented keys)."""
        return {"rest": self.rest, "tets": self.tets, "tet_weight": self.tet_weight,
                "target": self.target, "vert_weight": self.vert_weight, "fit_h": self.fit_h,
                "h0": self.h0, "side_sign": self.side_sign}


def _prepare(item, *, labels, h, lam, voxel_size, dtype, rim_voxels, h_init=None, fit_h=None,
             swap_sides=False, labels_name="labels", landmark=None,
             landmark_name="landmark") -> PreparedMesh:
    t0 = time.perf_counter()
    mesh = TetMesh(item["verts"], item["tets"], dtype=dtype)
    loc = (None if landmark is None else
           locate_landmark(landmark, mesh.verts, mesh.tets, mesh.boundary_faces,
                           name=landmark_name))
    if labels is not None:
        labels = check_labels(labels, mesh, labels_name)
        label_info = {"given": True}
    else:
        forced = None
        if item.get("rim_vertices") is not None and len(item["rim_vertices"]):
            forced = np.zeros(mesh.n_verts, bool)
            idx = mesh.vertex_map[np.asarray(item["rim_vertices"], np.int64)]
            forced[idx[idx >= 0]] = True
        labels, label_info = label_sides(mesh, rim_width=rim_voxels * voxel_size,
                                         forced_rim=forced)
    label_info["swapped"] = bool(swap_sides)
    if swap_sides:
        labels = _swap_sides(labels)
    t_labels = time.perf_counter() - t0
    fit = h is None and (fit_h is None or fit_h)
    if h is None:
        h = h_init if h_init is not None else half_height_from_mesh(
            mesh.verts, mesh.tets, mesh.boundary_faces, volumes=mesh.volumes(),
            centroids=mesh.tet_centroids())
    h = float(h)
    if not (np.isfinite(h) and h > 0):        # only the estimate from the mesh gets here
        raise MeshError(f"half height h estimated from the mesh is not positive and finite "
                        f"({h}); pass h=")
    center, rot = template_frame(mesh, labels)
    rest = (mesh.verts - center) @ rot.T / voxel_size
    target, weight = template_targets(labels, mesh.normalized_boundary_areas(), h / voxel_size)
    return PreparedMesh(
        mesh=mesh, labels=labels, label_info=label_info, t_labels=t_labels, h=h,
        h0=h / voxel_size, fit_h=bool(fit), center=center, rotation=rot,
        voxel_size=float(voxel_size), lam=float(lam), rest=rest, tets=mesh.tets,
        tet_weight=lam * mesh.normalized_volumes(), target=target, vert_weight=weight,
        side_sign=np.where(labels == FETAL, 1.0, np.where(labels == MATERNAL, -1.0, 0.0)),
        landmark=landmark, landmark_location=loc, landmark_name=landmark_name)


def _side_metrics(info):
    """The side decision for metrics.json: how it was made and how sure it is."""
    if info.get("given"):
        return {"source": "given", "swapped": info["swapped"]}
    share = info["hull_area_share"]
    return {"source": "convex-hull area vote", "maternal_hull_share": float(share[0]),
            "fetal_hull_share": float(share[1]), "margin": float(info["side_margin"]),
            "ambiguous": bool(info["ambiguous"]), "swapped": info["swapped"],
            "rim_width_mm": float(info["rim_width"]),
            "rim_narrowed": bool(info.get("rim_narrowed", False)),
            # The safeguards of label_sides: which split was taken and how the rim grew.
            "split": int(info.get("split", 2)), "split_share": info.get("split_share"),
            "maternal_area_share": (info.get("side_area_share") or [None, None])[0],
            "fetal_area_share": (info.get("side_area_share") or [None, None])[1],
            "rim_share": info.get("rim_share"), "rim_cap_hit": info.get("rim_cap_hit"),
            "pieces_to_rim": info.get("pieces_to_rim"),
            "cut_rim_vertices": info.get("forced_rim", 0)}


def _run(energy, x0, *, method, tol, rtol, max_iter, target_energy=None, fixed=None,
         callback=None, progress=False, preconditioner="auto", local_solve=False):
    x = x0.clone().requires_grad_(True)
    direction = make_direction(method)
    opt = FlipFreeGD([x], energy.tets, direction, vert_mesh=energy.vert_mesh,
                     tet_mesh=energy.tet_mesh, n_meshes=energy.n_meshes,
                     energy=energy, tol=tol, rtol=rtol,
                     target_energy=target_energy, fixed=fixed, preconditioner=preconditioner,
                     local_solve=None if local_solve else False)

    closure = energy_closure(energy, x)   # the solver's one energy path

    it = 0
    for it in range(max_iter):
        opt.step(closure)
        if callback is not None:
            callback(it, x.detach(), opt)
        if progress and (it % 25 == 0):
            log.info("iteration %d: energy %s, |grad| %s", it,
                     opt.history[-1]["energy"].tolist(), opt.history[-1]["grad_norm"].tolist())
        if not bool(opt.active.any()):
            break
    # Final energy and gradient norm at the returned point.
    final, g = energy.energy_and_grad(x.detach())
    if fixed is not None:
        g[torch.as_tensor(fixed, device=g.device)] = 0
    gnorm = torch.sqrt(per_mesh_sum(g.double() ** 2, energy.vert_mesh, energy.n_meshes))
    for b in range(energy.n_meshes):
        if not opt.stop_reason[b]:
            if tol > 0 and gnorm[b] < tol:
                opt.stop_reason[b] = "grad_norm"
                opt.converged[b] = True
            else:
                opt.stop_reason[b] = "max_iter"
    return x.detach(), opt, gnorm.cpu(), final.cpu()


def _split_history(history, b):
    return [{"energy": float(r["energy"][b]), "grad_norm": float(r["grad_norm"][b]),
             "step": float(r["step"][b]), "max_step": float(r["max_step"][b])}
            for r in history]


@with_one_blas_thread
def flatten_batch(meshes, *, labels=None, h=None, lam=1.0, voxel_size=1.0,
                  method="newton", tol=1e-4, rtol=0.0, max_iter=None, device=None,
                  dtype=torch.float64, rim_voxels=5.0, h_init=None, fit_h=None,
                  swap_sides=False, landmark=None, callback=None, progress=False,
                  preconditioner="auto", local_solve=True):
    """Flatten several meshes in one solver run (concatenated, per-mesh convergence).

    Parameters
    ----------
    meshes : list of ``(verts, tets)`` pairs, :class:`TetMesh` or dicts with ``verts``,
        ``tets`` and optionally ``labels``, ``h``, ``h_init``, ``voxel_size``, ``lam``,
        ``swap_sides``, ``landmark`` overriding the shared keyword arguments for that mesh,
        and ``rim_vertices`` ((M,) indices of input vertices that must be rim: the faces
        cut by the field of view).
    Other parameters : as :func:`flatten_mesh`, shared by all meshes.

    Returns
    -------
    list of :class:`FlattenResult`, in input order.

    Raises
    ------
    ArgumentError
        A bad argument (see :func:`check_solver_args` and :func:`check_labels`); a bad
        per-mesh override is named ``meshes[i]['key']``.
    MeshError
        A mesh that cannot be flattened (see :class:`~torch_flatten.mesh.TetMesh`).
    """
    args = check_solver_args(lam=lam, voxel_size=voxel_size, h=h, h_init=h_init, tol=tol,
                             rtol=rtol, max_iter=max_iter, rim_voxels=rim_voxels,
                             method=method, dtype=dtype, device=device,
                             preconditioner=preconditioner, local_solve=local_solve)
    lam, voxel_size, h, h_init = args["lam"], args["voxel_size"], args["h"], args["h_init"]
    tol, rtol, max_iter, rim_voxels = args["tol"], args["rtol"], args["max_iter"], args["rim_voxels"]
    device = args["device"]
    landmark = check_landmark(landmark)
    if len(meshes) == 0:
        return []
    t0 = time.perf_counter()
    method_name = method if isinstance(method, str) else getattr(method, "name", "custom")
    if max_iter is None:
        max_iter = DEFAULT_MAX_ITER.get(method_name, 500)
    parts = []
    for i, item in enumerate(meshes):
        item = _check_item(_unpack(item), i)
        parts.append(_prepare(item, labels=item.get("labels", labels), h=item.get("h", h),
                              labels_name=f"meshes[{i}]['labels']" if "labels" in item else "labels",
                              lam=item.get("lam", lam), voxel_size=item.get("voxel_size", voxel_size),
                              dtype=dtype, rim_voxels=rim_voxels,
                              h_init=item.get("h_init", h_init),
                              swap_sides=item.get("swap_sides", swap_sides),
                              # The paper's plain descent keeps h fixed (as the paper
                              # does): its unit-norm steps barely move the h row.
                              fit_h=fit_h if fit_h is not None else method_name != "gd",
                              landmark=item["landmark"] if "landmark" in item else landmark,
                              landmark_name=(f"meshes[{i}]['landmark']" if "landmark" in item
                                             else "landmark")))
    energy = FlattenEnergy.concatenate([p.energy_part() for p in parts], device=device,
                                       dtype=dtype)
    t_prep = time.perf_counter() - t0
    t1 = time.perf_counter()
    x, opt, gnorm, final = _run(energy, energy.rest, method=method, tol=tol, rtol=rtol,
                                max_iter=max_iter, callback=callback, progress=progress,
                                preconditioner=preconditioner, local_solve=args["local_solve"])
    t_solve = time.perf_counter() - t1
    x = x.cpu().double().numpy()
    vm = energy.vert_mesh.cpu().numpy()
    results = []
    for b, part in enumerate(parts):
        mesh, vs = part.mesh, part.voxel_size
        flat = x[vm == b] * vs
        h_b = part.h
        if part.fit_h:                        # the last row is the fitted h
            h_b, flat = float(flat[-1, 2]), flat[:-1]
        # The energy is blind to in-plane rigid motions: fix the pose (docs/frame.md).
        frame = in_plane_frame(mesh.verts, flat, mesh.tets, mesh.boundary_faces,
                               part.landmark, location=part.landmark_location,
                               name=part.landmark_name,
                               rest_edge_inverse=mesh.edge_inverse_parts())
        flat = frame.apply(flat)
        metrics, per_tet = map_metrics(mesh.verts, flat, mesh.tets, part.labels, h_b, vs,
                                       rest_edge_inverse=mesh.edge_inverse_parts())
        if metrics["flipped_tets"] != 0:      # the line search makes this impossible
            raise RuntimeError(f"solver returned {metrics['flipped_tets']} inverted tets")
        metrics.update(iterations=int(opt.iterations[b]),
                       local_iterations=(0 if opt.local is None
                                         else int(opt.local.iterations[b])),
                       converged=bool(opt.converged[b]),
                       stop_reason=opt.stop_reason[b], grad_norm=float(gnorm[b]),
                       energy=float(final[b]), method=method_name, lam=part.lam,
                       dtype=str(dtype).replace("torch.", ""),
                       mesh_reoriented=bool(mesh.reoriented),
                       h_fitted=bool(part.fit_h), h_start_mm=float(part.h0 * vs),
                       backend=_ext.backend(device), sides=_side_metrics(part.label_info),
                       frame=frame.to_metrics(),
                       seconds={"labels": part.t_labels, "prepare": t_prep,
                                "solve": t_solve, "total": time.perf_counter() - t0})
        # The start pose in the framed coordinates: (rest - center) @ rotation.T.
        center = part.center + frame.shift @ part.rotation
        rotation = frame.rotation @ part.rotation
        results.append(FlattenResult(
            verts=flat, tets=mesh.tets.copy(), rest_verts=mesh.verts.copy(),
            vertex_map=mesh.vertex_map.copy(), labels=part.labels, h=h_b,
            iterations=int(opt.iterations[b]), converged=bool(opt.converged[b]),
            stop_reason=opt.stop_reason[b], grad_norm=float(gnorm[b]),
            history=_split_history(opt.history, b), metrics=metrics,
            per_tet_distortion=per_tet["distortion"], log2_detJ=per_tet["log2_detJ"],
            log2_edge_ratio=per_tet["log2_edge_ratio"], center=center,
            rotation=rotation, frame=frame, extra={"label_info": part.label_info}))
    return results


def flatten_mesh(verts, tets, *, labels=None, h=None, lam=1.0, voxel_size=1.0,
                 method="newton", tol=1e-4, rtol=0.0, max_iter=None, device=None,
                 dtype=torch.float64, rim_voxels=5.0, h_init=None, fit_h=None,
                 swap_sides=False, rim_vertices=None, landmark=None, callback=None,
                 progress=False, preconditioner="auto", local_solve=True):
    """Flatten one placenta tet mesh onto the two-plane template.

    Parameters
    ----------
    verts : (N, 3) numpy array or tensor, positions in mm.
    tets : (K, 4) int array or tensor.
    labels : (N,) vertex labels (0 interior, 1 fetal, 2 maternal, 3 rim), used as given;
        default: spectral clustering of the boundary (Sec. 2.2).
    h : template half height in mm, used as given (fixed).  By default ``h`` is a
        variable solved for jointly with the vertices (the authors' later code does so),
        started from ``h_init`` or, without it, from the mesh depth.
    h_init, fit_h : start of the fitted ``h`` (mm); ``fit_h=False`` keeps the start fixed
        (the default for ``method="gd"``, the paper's setting).
    lam : weight of the distortion term.
    voxel_size : smallest voxel size (mm): the solver works in voxel units (as the
        paper's parameters assume) and template distances are reported in voxels.
    method : ``"newton"`` (default: projected Newton, analytic per-tet eigensystem, CG
        preconditioned by the rest Laplacian), ``"preconditioned"`` (the rest-Laplacian
        metric), ``"lbfgs"`` (L-BFGS in that metric) or ``"gd"`` (the paper's plain
        normalised gradient).  Every one is bounded by the flip-free step.
    tol : stop at gradient norm below ``tol`` (the paper's 1e-4); ``tol=0`` with
        ``max_iter=n`` runs ``n`` iterations.
    rtol : also stop when an iteration lowers the energy by less than ``rtol`` (relative).
    max_iter : iteration cap (default 500, 10000 for ``"gd"``).
    device, dtype : where and in which precision to solve (float64 default).
    rim_voxels : rim half width in voxels for the labelling.
    swap_sides : exchange fetal and maternal after labelling (given or computed): for a
        placenta that came out upside down (``metrics["sides"]`` says how sure the
        automatic choice was).
    rim_vertices : (M,) indices of input vertices that are rim whatever the labelling
        finds, e.g. the boundary cut by the field of view
        (:func:`torch_flatten.meshing.field_of_view_cut`); ignored with ``labels``.
    landmark : (3,) a point in world mm (same space as ``verts``), e.g. the cord
        insertion: the flat map is turned about z so that its flat position lies on the
        +x axis seen from the map's centre.  Without it, the patient's superior axis
        points along +y (docs/frame.md).  It must lie within 20 mm of the mesh.
    callback : ``callback(iteration, x, optimizer)`` after every iteration.
    preconditioner : how the rest-Laplacian metric is inverted by ``"newton"``,
        ``"lbfgs"`` and ``"preconditioned"``: ``"lu"`` (exact sparse LU), ``"amg"`` (one
        algebraic-multigrid V-cycle, linear cost for large meshes) or ``"auto"`` (AMG from
        :data:`~torch_flatten.precondition.NEWTON_AMG_MIN_VERTS` vertices on for Newton,
        :data:`~torch_flatten.precondition.AMG_MIN_VERTS` for the others; docs/solver.md).
    local_solve : with ``"newton"`` (and ``tol > 0``), solve on its own the neighbourhood
        of the few vertices where a crawling solve's gradient has gathered (a thin defect
        folded into a plane), then go on with the whole mesh
        (:class:`~torch_flatten.local_solve.LocalSolver`; docs/solver.md, "Local solves").
        It never runs on a solve whose gradient falls fast or stays spread out.
        ``metrics["local_iterations"]`` counts its Newton iterations.  ``False`` turns it
        off.

    Returns
    -------
    FlattenResult
        In its in-plane frame (docs/frame.md; ``metrics["frame"]`` says which rule fixed
        it).  ``metrics["mesh_reoriented"]`` is True when every input tet was negatively
        oriented (a mirrored mesh) and the mesh was turned over as a whole.

    Raises
    ------
    ArgumentError
        A bad argument value: ``lam``, ``voxel_size``, ``rim_voxels`` must be finite and
        > 0, ``h`` / ``h_init`` finite and > 0 when given, ``tol`` and ``rtol`` finite and
        >= 0, ``max_iter`` an integer >= 1, ``method`` a known name, ``dtype`` float32 or
        float64, ``device`` one that exists, ``preconditioner`` not ``"auto"``, ``"lu"``
        or ``"amg"``, ``local_solve`` not a bool; ``labels`` as :func:`check_labels` says;
        ``landmark`` not three finite numbers or farther than 20 mm from the mesh.
    MeshError
        A mesh that cannot be flattened: tets of both orientations (a tangled mesh),
        degenerate tets, several pieces, ... (see :class:`~torch_flatten.mesh.TetMesh`).
    """
    return flatten_batch([{"verts": verts, "tets": tets, "rim_vertices": rim_vertices}],
                         labels=labels, h=h, lam=lam, landmark=landmark,
                         voxel_size=voxel_size, method=method, tol=tol, rtol=rtol,
                         max_iter=max_iter, device=device, dtype=dtype, rim_voxels=rim_voxels,
                         h_init=h_init, fit_h=fit_h, swap_sides=swap_sides,
                         callback=callback, progress=progress,
                         preconditioner=preconditioner, local_solve=local_solve)[0]


class _DirichletEnergy(FlattenEnergy):
    """The energy of :func:`relax`: the weighted symmetric Dirichlet term of one mesh
    alone (no template term), so an evaluation is one fused pass over the tets.

    ``__call__`` (the line search) runs :func:`~torch_flatten.ops.sd_energy_fused`, which
    sums in float64; in float32 its scalar would be rounded to float32, so float32 keeps
    the float64-summed paths of :class:`~torch_flatten.energy.FlattenEnergy`, for the
    energy and for the gradient's reference energy alike (the line search compares the
    two).
    """

    def _fused(self, x: torch.Tensor) -> bool:
        return self.n_meshes == 1 and x.dtype == torch.float64

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        if not self._fused(x):
            return super().__call__(x)
        return ops.sd_energy_fused(x, self.tets, self.rest_inv, self.tet_weight).reshape(1)

    def energy_and_grad(self, x: torch.Tensor):
        if not self._fused(x):
            return super().energy_and_grad(x)
        e, g = ops.sd_energy_and_grad(x.detach(), self.tets, self.rest_inv, self.tet_weight)
        return e.reshape(1).double(), g


@dataclass
class RelaxResult:
    """Outcome of :func:`relax`: ``verts`` (N, 3), ``energy`` (normalised, minimum 6),
    ``iterations``, ``converged``, ``stop_reason``, ``grad_norm``, ``history``, ``seconds``."""

    verts: np.ndarray
    energy: float
    iterations: int
    converged: bool
    stop_reason: str
    grad_norm: float
    history: list
    seconds: float


@with_one_blas_thread
def relax(init_verts, tets, rest_verts, *, fixed=None, tol=1e-8, max_iter=1000,
          target_energy=None, method="lbfgs", device=None, dtype=torch.float64, callback=None,
          preconditioner="auto"):
    """Minimise the volume-weighted symmetric Dirichlet energy alone from an injective map.

    Parameters
    ----------
    init_verts : (N, 3) injective start (every tet positively oriented relative to rest).
    tets : (K, 4) int.
    rest_verts : (N, 3) rest shape.
    fixed : indices of vertices that stay put (in ``[0, N)``).
    tol : stop at gradient norm below ``tol`` (finite, >= 0).
    max_iter : iteration cap (an integer >= 1).
    target_energy : stop once the energy (normalised so its minimum is 6) is at or below.
    method : direction (``"lbfgs"`` default: fastest from twisted starts, see
        ``scripts/benchmark.py slim``; ``"newton"``, ``"preconditioned"``, ``"gd"``).
    preconditioner : ``"auto"``, ``"lu"`` or ``"amg"``, as in :func:`flatten_mesh`.

    Returns
    -------
    RelaxResult

    Raises
    ------
    ArgumentError
        ``tol`` < 0 or not finite, ``max_iter`` < 1, an unknown ``method``, a ``dtype``
        other than float32/float64, an unavailable ``device``, a non-finite
        ``target_energy``, ``fixed`` indices out of range or an unknown ``preconditioner``.
    MeshError
        An unusable rest mesh or a start that is not injective.
    """
    t0 = time.perf_counter()
    tol = check_nonnegative("tol", tol)
    max_iter = check_max_iter(max_iter)
    if max_iter is None:
        max_iter = DEFAULT_MAX_ITER.get(method if isinstance(method, str) else "", 1000)
    check_method(method)
    check_preconditioner(preconditioner)
    dtype = check_dtype(dtype)
    device = check_device(device)
    if target_energy is not None:
        te = np.asarray(target_energy.detach().cpu() if isinstance(target_energy, torch.Tensor)
                        else target_energy, dtype=np.float64)
        if te.size != 1 or not np.isfinite(te).all():
            raise ArgumentError("target_energy", f"must be one finite number (the normalised "
                                                 f"energy, minimum 6), got {target_energy!r}")
        target_energy = float(te.reshape(()))
    rest = TetMesh(rest_verts, tets, allow_disconnected=True)
    if fixed is not None:
        fx = np.asarray(fixed.detach().cpu() if isinstance(fixed, torch.Tensor) else fixed)
        if fx.ndim != 1 or not (fx.size == 0 or np.issubdtype(fx.dtype, np.integer)):
            raise ArgumentError("fixed", f"must be a 1D array of integer vertex indices, got "
                                         f"shape {fx.shape}, dtype {fx.dtype}")
        if fx.size and (fx.min() < 0 or fx.max() >= rest.n_verts):
            raise ArgumentError("fixed", f"vertex indices must lie in [0, {rest.n_verts}), got "
                                         f"[{fx.min()}, {fx.max()}]")
        fixed = fx.astype(np.int64)
    if rest.n_unused or rest.reoriented:
        raise MeshError("relax needs a rest mesh with positively oriented tets and no unused "
                        "vertices")
    init = np.asarray(init_verts.detach().cpu() if isinstance(init_verts, torch.Tensor) else init_verts,
                      dtype=np.float64)
    if init.shape != rest.verts.shape:
        raise MeshError(f"init_verts must have shape {rest.verts.shape}, got {init.shape}")
    n_bad = count_flipped(init, rest.tets)
    if n_bad:
        raise MeshError(f"the start map is not injective: {n_bad} inverted tets")
    part = {"rest": rest.verts, "tets": rest.tets, "tet_weight": rest.normalized_volumes(),
            "target": np.zeros(rest.n_verts), "vert_weight": np.zeros(rest.n_verts)}
    energy = _DirichletEnergy.concatenate([part], device=device, dtype=dtype)
    x0 = torch.as_tensor(init, dtype=dtype, device=device)
    x, opt, gnorm, final = _run(energy, x0, method=method, tol=tol, rtol=0.0,
                                max_iter=max_iter, target_energy=target_energy, fixed=fixed,
                                callback=callback, preconditioner=preconditioner)
    return RelaxResult(verts=x.cpu().double().numpy(), energy=float(final[0]),
                       iterations=int(opt.iterations[0]), converged=bool(opt.converged[0]),
                       stop_reason=opt.stop_reason[0], grad_norm=float(gnorm[0]),
                       history=_split_history(opt.history, 0),
                       seconds=time.perf_counter() - t0)
