"""The in-plane frame of the flat map (torch_flatten.frame, docs/frame.md).

- a landmark fixes the frame: the same mesh under random rigid motions gives the same flat
  map, where the solver's own pose (principal axes) does not for a round placenta;
- without a landmark an anatomical axis does (for the conftest phantom the anterior one:
  its plane is within 25 deg of perpendicular to superior): the same world object on two
  scanner grids gives the same flat map (the same world points on the same flat points);
- the framing is exact: energy and every distortion metric unchanged, rotation proper,
  fetal side still +z; the anterior axis takes over when superior is the thickness axis;
- the command line's --landmark / --landmark-mask, and their bad inputs.
"""
import json
import math

import numpy as np
import pytest

from conftest import OBJ_CENTRE, OBJ_ROT, bowl_points, make_phantom, rotation, save_nifti
import torch_flatten
from torch_flatten import frame as F
from torch_flatten.errors import ArgumentError
from torch_flatten.mesh import boundary_faces
from torch_flatten.metrics import map_metrics
from torch_flatten.phantoms import bend_points, curved_slab_mesh

VOXEL = 2.0
SOLVE = dict(voxel_size=VOXEL, max_iter=25, tol=1e-7)

# The 5 tets of a cube (corner index a + 2b + 4c): the central tet on the even corners
# and one tet per odd corner; the odd-parity cubes use the mirror choice, so neighbouring
# cubes share face diagonals.
_EVEN = [[0, 3, 5, 6], [1, 0, 3, 5], [2, 0, 3, 6], [4, 0, 5, 6], [7, 3, 5, 6]]
_ODD = [[1, 2, 4, 7], [0, 1, 2, 4], [3, 1, 2, 7], [5, 1, 4, 7], [6, 2, 4, 7]]


def round_bowl(n=5, spacing=6.0, layers=2, radius=80.0):
    """A round bowl-shaped tet mesh with exact 4-fold symmetry about its axis (z).

    Its in-plane principal axes are degenerate (every direction is one), as for a round
    placenta.  Returns verts (N, 3), tets (K, 4) positively oriented, labels (N,)
    (1 top, 2 bottom, 3 side wall, 0 inside).
    """
    idx = np.arange((2 * n + 1) ** 2 * (layers + 1)).reshape(2 * n + 1, 2 * n + 1, layers + 1)
    tets = []
    for i in range(2 * n):
        for j in range(2 * n):
            if math.hypot(i + 0.5 - n, j + 0.5 - n) > n - 0.5:
                continue
            for k in range(layers):
                c = [idx[i + a, j + b, k + d] for d in (0, 1) for b in (0, 1) for a in (0, 1)]
                for t in (_EVEN if (i + j + k) % 2 == 0 else _ODD):
                    tets.append([c[x] for x in t])
    tets = np.array(tets)
    used = np.unique(tets)
    remap = np.full(idx.size, -1)
    remap[used] = np.arange(len(used))
    tets = remap[tets]
    ii, jj, kk = np.unravel_index(used, idx.shape)
    half = layers * spacing / 2
    flat = np.stack([(ii - n) * spacing, (jj - n) * spacing, kk * spacing - half], 1)
    verts = bend_points(flat.astype(float), "bowl", radius)
    e = verts[tets[:, 1:]] - verts[tets[:, :1]]
    neg = np.linalg.det(e) < 0
    tets[neg, 2], tets[neg, 3] = tets[neg, 3].copy(), tets[neg, 2].copy()
    labels = np.zeros(len(verts), np.int64)
    labels[np.unique(boundary_faces(tets))] = 3
    labels[kk == layers] = 1
    labels[kk == 0] = 2
    return verts, tets.astype(np.int64), labels


def random_motion(rng):
    """A random proper rotation (3, 3) and shift (3,) mm."""
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q, rng.uniform(-100, 100, 3)


def unframed(res):
    """The solver's own output (the principal-axis start pose kept): the frame undone."""
    return res.verts @ res.frame.rotation + res.frame.shift


@pytest.fixture(scope="module")
def moved():
    """The round bowl and three rigid motions of it, landmark moved along, one batch."""
    verts, tets, labels = round_bowl()
    side = np.flatnonzero(labels == 3)
    lm = verts[side[np.argmax(verts[side, 0] + 0.3 * verts[side, 1])]] + [1.0, 0.0, 0.0]
    rng = np.random.default_rng(7)
    motions = [(np.eye(3), np.zeros(3))] + [random_motion(rng) for _ in range(3)]
    items = [{"verts": verts @ q.T + t, "tets": tets, "labels": labels,
              "landmark": lm @ q.T + t} for q, t in motions]
    results = torch_flatten.flatten_batch(items, **SOLVE)
    return {"verts": verts, "tets": tets, "labels": labels, "landmark": lm,
            "motions": motions, "results": results}


@pytest.mark.slow
def test_landmark_frame_is_the_same_under_rigid_motions(moved):
    res = moved["results"]
    ref = res[0]
    framed = [np.abs(r.verts - ref.verts).max() / VOXEL for r in res[1:]]
    raw = [np.abs(unframed(r) - unframed(ref)).max() / VOXEL for r in res[1:]]
    # The framed maps agree far below a voxel; the solver's own poses do not (the round
    # bowl's principal axes are degenerate, so its start pose is arbitrary in-plane).
    assert max(framed) < 0.01, framed
    assert sorted(raw)[1] > 5.0, raw          # two of the three motions at least
    for r in res:
        assert r.metrics["frame"]["rule"] == "landmark"
        lf = r.frame.landmark_flat
        assert lf[0] > 0 and abs(lf[1]) < 1e-9
        # The landmark is 1 mm outside the side wall: its nearest surface point is used.
        assert r.frame.landmark_where == "surface"
        assert 0.0 < r.frame.landmark_distance_mm <= 1.0 + 1e-9
    # The start pose, in the framed coordinates, moves with the mesh.
    for r, (q, t) in zip(res[1:], moved["motions"][1:]):
        np.testing.assert_allclose(r.rotation, ref.rotation @ q.T, atol=1e-9)
        np.testing.assert_allclose(r.center, ref.center @ q.T + t, atol=1e-6)


def test_framing_changes_pose_only():
    verts, tets, labels = round_bowl(n=4)
    side = np.flatnonzero(labels == 3)
    results = torch_flatten.flatten_batch(
        [(verts, tets), {"verts": verts, "tets": tets, "landmark": verts[side[0]]}],
        labels=labels, **{**SOLVE, "max_iter": 6})      # converged or not: exact framing
    assert [r.metrics["frame"]["rule"] for r in results] == ["anterior", "landmark"]
    for r in results:
        rot = r.frame.rotation
        assert np.linalg.det(rot) == pytest.approx(1.0, abs=1e-12)
        np.testing.assert_array_equal(rot[2], [0.0, 0.0, 1.0])
        assert np.linalg.det(r.rotation) == pytest.approx(1.0, abs=1e-12)
        # Fetal up, centred in-plane at the flat solid's centroid.
        assert r.verts[labels == 1, 2].mean() > 0.8 * r.h
        assert r.verts[labels == 2, 2].mean() < -0.8 * r.h
        np.testing.assert_allclose(F.flat_centroid(r.verts, tets)[:2], 0.0, atol=1e-9)
        # Every metric of the unframed map equals the framed one.
        raw = unframed(r)
        m_raw, _ = map_metrics(r.rest_verts, raw, tets, labels, r.h, VOXEL)
        m, _ = map_metrics(r.rest_verts, r.verts, tets, labels, r.h, VOXEL)
        for key in ("distortion_above_min", "template_distance_vox", "log2_detJ",
                    "log2_edge_ratio"):
            a, b = m_raw[key], m[key]
            for k in (a if isinstance(a, dict) else {"": a}):
                x, y = (a[k], b[k]) if k else (a, b)
                assert y == pytest.approx(x, rel=1e-9, abs=1e-12), (key, k)
            assert r.metrics[key] == pytest.approx(m[key], rel=1e-12)
        # The objective (solver units) from its definition, at the framed map, equals the
        # solver's final energy: sum_k lam V_k D_k + sum_m A_m (z_m -+ h)^2.
        e_flat = r.verts / VOXEL
        mesh = torch_flatten.TetMesh(r.rest_verts, tets)
        _, per = map_metrics(r.rest_verts, r.verts, tets, labels, r.h, VOXEL)
        dist = (mesh.normalized_volumes() * per["distortion"]).sum()
        area = mesh.normalized_boundary_areas()
        target = np.where(labels == 1, r.h, -r.h) / VOXEL
        side = (labels == 1) | (labels == 2)
        tmpl = (area[side] * (e_flat[side, 2] - target[side]) ** 2).sum()
        assert dist + tmpl == pytest.approx(r.metrics["energy"], rel=1e-9)


def test_superior_rule_and_the_anterior_fallback():
    verts, tets, truth = curved_slab_mesh(semi_axes=(30.0, 22.0), half_thickness=6.0,
                                          spacing=6.0, layers=2, radius=60.0)
    # The bowl's axis (template z) turned about world x by beta: it becomes world
    # (0, -sin beta, cos beta), so the superior axis makes beta with the plane's normal.
    out = {}
    for beta in (20.0, 60.0):
        q = rotation(math.radians(beta), 0.0, 0.0)
        out[beta] = torch_flatten.flatten_mesh(verts @ q.T, tets, labels=truth["labels"],
                                               **SOLVE)
    low, high = out[20.0].metrics["frame"], out[60.0].metrics["frame"]
    # sin 20 deg = 0.34 < sin 25 deg: too short, anterior takes over; sin 60 deg: superior.
    assert low["axis_projection"]["superior"] == pytest.approx(math.sin(math.radians(20)),
                                                               abs=0.05)
    assert low["rule"] == "anterior" and high["rule"] == "superior"
    assert high["axis_projection"]["superior"] == pytest.approx(math.sin(math.radians(60)),
                                                                abs=0.05)
    for tilt, r, axis in ((20.0, out[20.0], 1), (60.0, out[60.0], 2)):
        # Independent of the mean Jacobian: a least-squares affine fit of flat x, y
        # against world position; its derivative along the chosen world axis points +y.
        a = np.c_[r.rest_verts, np.ones(len(r.rest_verts))]
        coef = np.linalg.lstsq(a, r.verts[:, :2], rcond=None)[0]          # (4, 2)
        g = coef[axis]                       # d(flat x, y) / d(world y or z)
        assert g[1] > 0 and abs(math.degrees(math.atan2(g[0], g[1]))) < 5.0, (tilt, g)


def test_landmark_errors_and_a_central_landmark():
    verts, tets, truth = curved_slab_mesh(semi_axes=(24.0, 18.0), half_thickness=6.0,
                                          spacing=6.0, layers=2, radius=60.0)
    far = verts[np.argmax(verts[:, 0])] + [25.0, 0.0, 0.0]
    with pytest.raises(ArgumentError, match=r"landmark: .* lies 2\d\.\d mm from the placenta"):
        torch_flatten.flatten_mesh(verts, tets, landmark=far, **SOLVE)
    with pytest.raises(ArgumentError, match=r"meshes\[1\]\['landmark'\]: must be three"):
        torch_flatten.flatten_batch([(verts, tets), {"verts": verts, "tets": tets,
                                                     "landmark": (1.0, 2.0)}], **SOLVE)
    with pytest.raises(ArgumentError, match="landmark: must be finite"):
        torch_flatten.flatten_mesh(verts, tets, landmark=(0.0, np.nan, 0.0), **SOLVE)
    # A landmark at the centre gives no direction: the axis rule, with a note.
    centre = verts.mean(0)
    r = torch_flatten.flatten_mesh(verts, tets, labels=truth["labels"], landmark=centre,
                                   **SOLVE)
    fr = r.metrics["frame"]
    assert fr["rule"] in ("superior", "anterior", "right") and "centre" in fr["note"]
    assert fr["landmark_where"] == "inside" and fr["landmark_distance_mm"] == 0.0


def test_rules_on_known_linear_maps():
    """On a map flat = A rest + b the mean Jacobian is A: each rule's angle by hand."""
    verts, tets, _ = round_bowl(n=3, layers=1)
    faces = boundary_faces(tets)

    def frame_of(a, landmark=None):
        flat = verts @ a.T + np.array([5.0, -3.0, 0.0])
        return F.in_plane_frame(verts, flat, tets, faces, landmark), flat

    # World superior carried to template direction (sin t, 0, cos t) rotated by phi in-plane:
    # the superior rule above t = 25 deg, anterior below; the frame turns it onto +y.
    for t_deg, phi_deg, rule in ((26.0, 40.0, "superior"), (24.0, 40.0, "anterior"),
                                 (80.0, -150.0, "superior")):
        t, phi = math.radians(t_deg), math.radians(phi_deg)
        a = rotation(0.0, 0.0, phi) @ rotation(0.0, t, 0.0)      # proper rotation
        a = a @ np.diag([1.3, 0.9, 1.1])                          # and a stretch
        fr, flat = frame_of(a)
        carried = a @ [0.0, 0.0, 1.0]
        assert fr.axis_projection["superior"] == pytest.approx(
            math.hypot(*carried[:2]) / np.linalg.norm(carried), abs=1e-12)
        assert fr.rule == rule, (t_deg, fr.axis_projection)
        axis = a @ F.AXES[rule]
        got = fr.rotation @ axis
        assert got[1] > 0 and abs(got[0]) < 1e-9 * np.linalg.norm(axis)
        np.testing.assert_allclose(fr.axis_flat, got / np.linalg.norm(got), atol=1e-12)
        assert np.linalg.det(fr.rotation) == pytest.approx(1.0)
        framed = fr.apply(flat)
        np.testing.assert_allclose(F.flat_centroid(framed, tets)[:2], 0.0, atol=1e-9)
        np.testing.assert_allclose(framed[:, 2], flat[:, 2])      # z untouched
    # Landmark rule: the landmark's image on +x.
    a = rotation(0.0, 0.0, 1.1)
    p = verts[np.argmax(verts[:, 1])]
    fr, flat = frame_of(a, landmark=p)
    assert fr.rule == "landmark"
    q = fr.apply((a @ p + [5.0, -3.0, 0.0])[None])[0]
    np.testing.assert_allclose(fr.landmark_flat, q, atol=1e-9)
    assert q[0] > 10.0 and abs(q[1]) < 1e-9
    assert fr.to_metrics()["landmark_mm"] == pytest.approx(p.tolist())


def test_locate_landmark_inside_and_outside():
    verts, tets, _ = round_bowl(n=3, layers=1)
    faces = boundary_faces(tets)
    k = 17
    p = verts[tets[k]].mean(0)
    loc = F.locate_landmark(p, verts, tets, faces)
    assert loc.where == "inside" and loc.distance_mm == 0.0
    np.testing.assert_allclose(loc.position(verts), p, atol=1e-9)
    # 5 mm straight out of a boundary face's centre.
    f = faces[3]
    a, b, c = verts[f]
    n = np.cross(b - a, c - a)
    q = (a + b + c) / 3 + 5.0 * n / np.linalg.norm(n)
    loc = F.locate_landmark(q, verts, tets, faces)
    assert loc.where == "surface" and loc.distance_mm <= 5.0 + 1e-9
    assert np.linalg.norm(loc.position(verts) - q) == pytest.approx(loc.distance_mm)


def _interior_world_points(semi_axes):
    """World points of the conftest bowl phantom at mid-height, well inside."""
    a, b = semi_axes
    u, v = np.meshgrid(np.linspace(-0.6 * a, 0.6 * a, 7), np.linspace(-0.6 * b, 0.6 * b, 5))
    flat = np.stack([u.ravel(), v.ravel(), np.zeros(u.size)], 1)
    return bowl_points(flat) @ OBJ_ROT.T + OBJ_CENTRE


def _flat_of(points, res):
    faces = boundary_faces(res.tets)
    return np.array([F.locate_landmark(p, res.rest_verts, res.tets, faces).position(res.verts)
                     for p in points])


@pytest.mark.slow
def test_two_scanner_grids_give_the_same_flat_map(tmp_path):
    from torch_flatten import pipeline

    semi = (36.0, 26.0)
    grids = [dict(grid_rot=(0.2, 0.1, -0.4)), dict(grid_rot=(-0.5, 0.3, 0.9), perm=[2, 0, 1])]
    flats, zooms = [], []
    for g, kw in enumerate(grids):
        ph = make_phantom(zooms=(2.5, 2.5, 3.5), semi_axes=semi, **kw)
        seg = save_nifti(tmp_path / f"seg{g}.nii.gz", ph["seg"], ph["affine"])
        prep = pipeline.prepare_subject(seg, target_tets=900)
        inp = prep.solver_input()
        res = torch_flatten.flatten_mesh(inp["verts"], inp["tets"], h_init=inp["h_init"],
                                         voxel_size=inp["voxel_size"],
                                         rim_vertices=inp["rim_vertices"], max_iter=40)
        flats.append((_flat_of(_interior_world_points(semi), res), res))
        zooms.append(prep.voxel_min)
    (fa, ra), (fb, rb) = flats
    assert ra.metrics["frame"]["rule"] == rb.metrics["frame"]["rule"] == "anterior"
    vox = min(zooms)
    gap = np.linalg.norm(fa[:, :2] - fb[:, :2], axis=1) / vox
    assert gap.max() < 1.0, gap


# ---- command line -------------------------------------------------------------------
@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("frame_cli")
    ph = make_phantom(zooms=(3.0, 3.0, 4.0), semi_axes=(40.0, 30.0), half_thickness=7.0,
                      radius=120.0)
    seg = save_nifti(tmp / "seg.nii.gz", ph["seg"], ph["affine"])
    ijk = np.argwhere(ph["seg"] > 0)
    world = ijk @ ph["affine"][:3, :3].T + ph["affine"][:3, 3]
    return {"tmp": tmp, "seg": seg, "ph": ph, "world": world}


@pytest.mark.slow
def test_cli_landmark_and_landmark_mask(tiny, capsys):
    from torch_flatten.cli import main

    tmp, ph, world = tiny["tmp"], tiny["ph"], tiny["world"]
    # A mask of a few voxels at one end of the placenta, on a grid of its own (2 mm,
    # axis-aligned): its world centroid is the landmark.
    end = world[np.argmax(world @ OBJ_ROT[:, 0])]
    aff = np.diag([2.0, 2.0, 2.0, 1.0])
    aff[:3, 3] = end - 10.0
    m = np.zeros((11, 11, 11), np.uint8)
    m[4:7, 4:7, 4:7] = 1                       # centred at index 5: world = end
    mask = save_nifti(tmp / "cord.nii.gz", m, aff)
    common = ["--tets", "600", "--max-iter", "20", "--no-preview", "--quiet"]
    rc = main([tiny["seg"], "--out", str(tmp / "o_mask"), "--landmark-mask", mask] + common)
    cap = capsys.readouterr()
    assert rc in (0, 3), cap.err
    fr = json.load(open(tmp / "o_mask" / "metrics.json"))["frame"]
    assert fr["rule"] == "landmark"
    np.testing.assert_allclose(fr["landmark_mm"], end, atol=1e-6)
    assert fr["landmark_flat"][0] > 10.0 and abs(fr["landmark_flat"][1]) < 1e-6
    assert "frame       landmark on +x" in cap.out
    # The same point typed: the same frame.
    rc = main([tiny["seg"], "--out", str(tmp / "o_pt"), "--landmark",
               ",".join(f"{x:.6f}" for x in end)] + common)
    assert rc in (0, 3), capsys.readouterr().err
    fr2 = json.load(open(tmp / "o_pt" / "metrics.json"))["frame"]
    assert fr2["angle_deg"] == pytest.approx(fr["angle_deg"], abs=1e-3)


def test_cli_bad_landmarks_exit_2(tiny, capsys):
    from torch_flatten.cli import main

    tmp, world = tiny["tmp"], tiny["world"]
    seg = tiny["seg"]
    # Parse-time: not three numbers; both options.
    for bad in ("1,2", "1,2,x", "1,2,nan"):
        with pytest.raises(SystemExit) as ei:
            main([seg, "--out", str(tmp / "never"), "--landmark", bad])
        assert ei.value.code == 2
        assert capsys.readouterr().err.splitlines()[-1] == (
            f"torch-flatten: error: argument --landmark: must be three finite numbers "
            f"X,Y,Z (world mm), got {bad!r}")
    with pytest.raises(SystemExit) as ei:
        main([seg, "--out", str(tmp / "never"), "--landmark", "1,2,3", "--landmark-mask", seg])
    assert ei.value.code == 2 and "not allowed with argument" in capsys.readouterr().err
    # Far from the placenta: refused before meshing, naming the option or the mask file.
    far = world.max(0) + 40.0
    rc = main([seg, "--out", str(tmp / "never"), "--quiet", "--landmark",
               ",".join(map(str, far))])
    err = capsys.readouterr().err
    assert rc == 2 and err.startswith("torch-flatten: error: --landmark: ") and \
        "from the placenta" in err, err
    aff = np.eye(4)
    aff[:3, 3] = far
    far_mask = save_nifti(tmp / "far.nii.gz", np.ones((3, 3, 3), np.uint8), aff)
    empty = save_nifti(tmp / "empty.nii.gz", np.zeros((3, 3, 3), np.uint8), np.eye(4))
    for path, problem in ((far_mask, "from the placenta"),
                          (empty, "landmark mask has no non-zero voxel"),
                          (str(tmp / "missing.nii.gz"), "landmark mask file does not exist")):
        rc = main([seg, "--out", str(tmp / "never"), "--quiet", "--landmark-mask", path])
        err = capsys.readouterr().err
        assert rc == 2 and err.startswith(f"torch-flatten: error: {path}: "), err
        assert problem in err, err
    assert not (tmp / "never").exists()
