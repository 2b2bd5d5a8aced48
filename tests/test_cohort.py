"""Cohort runner: discovery, ids, sharding, a clean run, resume (after SIGKILL too), a
corrupt subject, the demo, torchrun with two CPU ranks.

One small phantom cohort (3 demo-size subjects, ~800 tets) is flattened once per session
(``ref``, tests/cohort_fixtures.py), meshing in a pool of two workers; its mesh cache is
copied into the other runs' output folders so they do not mesh again (fTetWild is slow
and not reproducible).
"""
import csv
import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time

import nibabel as nib
import numpy as np
import pytest

from torch_flatten import cohort, cohort_dist, subjects
from torch_flatten import cohort_cache as cache
from torch_flatten import cohort_summary as summary
from torch_flatten.cmdline import cohort as cohort_cli
from torch_flatten.cmdline.cohort import main
from torch_flatten.subjects import ListingError, Subject, discover, shard
from torch_flatten.pipeline import OUTPUT_FILES

pytest_plugins = ["cohort_fixtures"]      # the session cohort ``ref`` (shared with test_data)

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SCRIPT = os.path.join(ROOT, "scripts", "flatten_cohort.py")
N = 3                                     # as in cohort_fixtures (imported as a plugin)
OPTS = ["--tets", "800", "--max-iter", "150", "--batch-size", "2", "--quiet"]
NIFTIS = ("flat_image.nii.gz", "flat_mask.nii.gz", "flat_labels.nii.gz", "coords.nii.gz")


def _env():
    env = dict(os.environ)
    env["PYTHONPATH"] = ROOT + os.pathsep + env.get("PYTHONPATH", "")
    env.setdefault("OMP_NUM_THREADS", "1")
    return env


def _summary(out):
    with open(os.path.join(out, "summary.csv"), newline="") as fh:
        return list(csv.DictReader(fh))


def _with_cache(ref, out):
    """A fresh output folder holding the reference run's mesh cache."""
    os.makedirs(out)
    shutil.copytree(os.path.join(ref["out"], subjects.MESH_CACHE),
                    os.path.join(out, subjects.MESH_CACHE))
    return str(out)


# ---- discovery and ids ----------------------------------------------------------------
def test_discover_folder_and_manifest(tmp_path):
    d = tmp_path / "flat"
    d.mkdir()
    for name in ("b_seg.nii.gz", "b_image.nii.gz", "a_seg.nii", "notes.txt", "x_truth.npz"):
        (d / name).write_bytes(b"")
    (d / "c").mkdir()
    (d / "c" / "seg.nii.gz").write_bytes(b"")
    (d / "c" / "image.nii").write_bytes(b"")
    (d / "empty").mkdir()
    subs = discover(str(d))
    assert [s.id for s in subs] == ["a", "b", "c"]
    assert subs[0].image is None and subs[1].image.endswith("b_image.nii.gz")
    assert subs[2].seg.endswith(os.path.join("c", "seg.nii.gz"))
    assert subs[2].image.endswith(os.path.join("c", "image.nii"))
    # Manifest: relative paths are relative to the CSV, image optional, sorted by id.
    m = tmp_path / "sub" / "m.csv"
    m.parent.mkdir()
    m.write_text("id,seg,image,extra\nz,../flat/b_seg.nii.gz,,1\ny,/abs/s.nii,i.nii,2\n")
    subs = discover(str(m))
    assert [s.id for s in subs] == ["y", "z"]
    assert subs[1].seg == str(d / "b_seg.nii.gz") and subs[1].image is None
    assert subs[0].seg == "/abs/s.nii" and subs[0].image == str(m.parent / "i.nii")
    with pytest.raises(ListingError, match="columns"):
        (tmp_path / "bad.csv").write_text("name,path\na,b\n")
        discover(str(tmp_path / "bad.csv"))
    with pytest.raises(ListingError, match="twice"):
        (tmp_path / "dup.csv").write_text("id,seg\nA,x\na,y\n")
        discover(str(tmp_path / "dup.csv"))
    with pytest.raises(ListingError, match="no subjects"):
        discover(str(d / "empty"))
    with pytest.raises(ListingError, match="no such"):
        discover(str(tmp_path / "nope"))


def test_optional_inputs_are_guarded_like_the_segmentation(tmp_path):
    # Optional inputs are Subject's fields after id and seg, read from the manifest
    # column of the same name; an image inside another subject's output folder would be
    # overwritten, so the layout check refuses it as it refuses a segmentation there.
    assert subjects.OPTIONAL_INPUTS == ("image",)
    out = str(tmp_path / "out")
    a = Subject("a", str(tmp_path / "a_seg.nii.gz"), os.path.join(out, "b", "image.nii.gz"))
    assert a.input_paths() == [a.seg, a.image]
    subjects.check_layout([a], out)                    # no subject b: nothing to overwrite
    with pytest.raises(ListingError, match="inside the output folder"):
        subjects.check_layout([a, Subject("b", str(tmp_path / "b_seg.nii.gz"))], out)


def test_manifest_landmark_column_gives_points_and_mask_paths(tmp_path):
    # A point (quoted, comma-separated; or with ';' or spaces) in world mm, or a mask path
    # relative to the CSV, which then is an input file; an empty cell means none.
    m = tmp_path / "m.csv"
    m.write_text('id,seg,landmark\na,a.nii.gz,"12.5,-3,40"\nb,b.nii.gz,1 2 3\n'
                 "c,c.nii.gz,marks/cord.nii.gz\nd,d.nii.gz,\n")
    a, b, c, d = discover(str(m))
    assert a.landmark == (12.5, -3.0, 40.0) and b.landmark == (1.0, 2.0, 3.0)
    assert c.landmark == str(tmp_path / "marks" / "cord.nii.gz")
    assert c.input_paths() == [c.seg, c.landmark] and d.landmark is None
    for bad in ('"1,2"', '"1,2,3,4"', '"1,nan,3"'):
        m.write_text(f"id,seg,landmark\na,a.nii.gz,{bad}\n")
        with pytest.raises(ListingError, match=r"m.csv, line 2: landmark .* three finite"):
            discover(str(m))


def test_landmark_changes_the_input_hash_only_when_given(tmp_path):
    # Resume must redo a subject whose landmark changed, and keep cohorts without one.
    seg = tmp_path / "s.nii.gz"
    seg.write_bytes(b"segmentation")
    plain = cache.subject_hashes(Subject("a", str(seg)))
    text = f"seg:{cache.content_sha256(str(seg))};image:None"
    assert plain["input"] == hashlib.sha256(text.encode()).hexdigest()
    p1 = cache.subject_hashes(Subject("a", str(seg), landmark=(1.0, 2.0, 3.0)))
    p2 = cache.subject_hashes(Subject("a", str(seg), landmark=(1.0, 2.0, 3.5)))
    assert len({plain["input"], p1["input"], p2["input"]}) == 3
    mask = tmp_path / "cord.nii.gz"
    mask.write_bytes(b"one")
    h1 = cache.subject_hashes(Subject("a", str(seg), landmark=str(mask)))
    mask.write_bytes(b"two")
    assert cache.subject_hashes(Subject("a", str(seg), landmark=str(mask)))["input"] != h1["input"]


@pytest.mark.slow
def test_manifest_landmark_fixes_the_frame_of_its_subject(ref, tmp_path):
    # Two subjects of the demo cohort again, one with a landmark: its flat map turns the
    # landmark onto +x (metrics.frame); the other keeps the anatomical rule.
    rows = sorted(ref["rows"], key=lambda r: r["id"])[:2]
    img = nib.load(rows[0]["seg"])
    ijk = np.argwhere(np.asarray(img.dataobj) > 0)
    far = ijk[np.argmax(((ijk - ijk.mean(0)) ** 2).sum(1))]      # a voxel at the rim
    point = far @ img.affine[:3, :3].T + img.affine[:3, 3]
    m = tmp_path / "m.csv"
    m.write_text("id,seg,landmark\n"
                 f'{rows[0]["id"]},{rows[0]["seg"]},"{point[0]},{point[1]},{point[2]}"\n'
                 f'{rows[1]["id"]},{rows[1]["seg"]},\n')
    out = tmp_path / "out"
    assert main([str(m), "--out", str(out), "--workers", "0", *OPTS]) == 0
    with open(out / rows[0]["id"] / "metrics.json") as fh:
        fa = json.load(fh)["frame"]
    with open(out / rows[1]["id"] / "metrics.json") as fh:
        fb = json.load(fh)["frame"]
    assert fa["rule"] == "landmark" and np.allclose(fa["landmark_mm"], point)
    x, y = fa["landmark_flat"][:2]
    assert x > 10.0 and abs(y) < 1e-6 * max(1.0, x)
    assert fb["rule"] in ("superior", "anterior", "right")


@pytest.mark.parametrize("bad", ["../evil", "a/b", "..", ".hidden", "", "a b", "x..y",
                                 "summary.csv", "/abs", "é"])
def test_unsafe_ids_are_refused(tmp_path, bad):
    m = tmp_path / "m.csv"
    m.write_text(f"id,seg\n{bad},s.nii.gz\n", encoding="utf-8")
    with pytest.raises(ListingError):
        discover(str(m))


def test_path_traversal_manifest_writes_nothing_outside(tmp_path, capsys):
    m = tmp_path / "in" / "m.csv"
    m.parent.mkdir()
    m.write_text("id,seg\nok1,s.nii.gz\n../../escape,s.nii.gz\n")
    out = tmp_path / "in" / "out"
    before = sorted(os.listdir(tmp_path))
    assert main([str(m), "--out", str(out), "--quiet"]) == cohort_cli.EXIT_USAGE
    assert "escape" in capsys.readouterr().err
    assert sorted(os.listdir(tmp_path)) == before
    assert not os.path.exists(tmp_path / "escape")
    # An output folder that would overwrite inputs (sub-folder layout, --out = input).
    d = tmp_path / "layout"
    (d / "s1").mkdir(parents=True)
    (d / "s1" / "seg.nii.gz").write_bytes(b"x")
    assert main([str(d), "--out", str(d), "--quiet"]) == cohort_cli.EXIT_USAGE
    assert os.listdir(d / "s1") == ["seg.nii.gz"]


def test_shard_every_subject_once():
    subs = [Subject(f"s{i:02d}", "x") for i in (7, 3, 11, 0, 5, 1, 9)]
    for world in (1, 2, 3, 8):
        parts = [shard(subs, r, world) for r in range(world)]
        got = [s.id for p in parts for s in p]
        assert sorted(got) == sorted(s.id for s in subs) and len(set(got)) == len(got)
        order = sorted(s.id for s in subs)
        for r, p in enumerate(parts):
            assert [s.id for s in p] == order[r::world]


def test_content_hash_ignores_gzip_header(tmp_path):
    import gzip
    raw = os.urandom(1000)
    for i, mtime in enumerate((0, 12345)):
        with gzip.GzipFile(tmp_path / f"{i}.gz", "wb", mtime=mtime) as fh:
            fh.write(raw)
    assert (tmp_path / "0.gz").read_bytes() != (tmp_path / "1.gz").read_bytes()
    assert cache.content_sha256(tmp_path / "0.gz") == cache.content_sha256(tmp_path / "1.gz")


# ---- runs -----------------------------------------------------------------------------
def test_clean_run_outputs(ref):
    assert ref["rc"] == 0
    out = ref["out"]
    rows = _summary(out)
    with open(os.path.join(out, "summary.csv")) as fh:
        assert fh.readline().startswith("id,status,error,template_distance_median_vox,")
    assert [r["id"] for r in rows] == ref["ids"]
    assert all(r["status"] == "ok" and r["flipped_tets"] == "0" for r in rows)
    for sid in ref["ids"]:
        files = set(os.listdir(os.path.join(out, sid)))
        assert set(OUTPUT_FILES) <= files
        m = json.load(open(os.path.join(out, sid, "metrics.json")))
        assert m["cohort"]["batch"]["index"] == ref["ids"].index(sid) // 2
    js = json.load(open(os.path.join(out, "summary.json")))
    assert set(js["subjects"]) == set(ref["ids"])
    assert js["cohort"]["subjects_per_minute"] > 0 and js["cohort"]["processed"] == N
    for sid, s in js["subjects"].items():
        assert s["status"] == "ok" and "solve" in s["seconds"]
        m = json.load(open(os.path.join(out, sid, "metrics.json")))
        assert s["warnings"] == m["warnings"]
        assert s["metrics"]["template_distance_median_vox"] is not None
    for f in ("report.png", "report.md"):
        assert os.path.getsize(os.path.join(out, f)) > 0
    assert len(os.listdir(os.path.join(out, subjects.MESH_CACHE))) == N
    # No staged leftovers, nothing from fTetWild in the cwd.
    assert not [n for n in os.listdir(out) if ".partial-" in n]
    assert not os.path.exists("__tracked_surface.stl")


def test_subject_warnings_reach_summary_and_table(tmp_path):
    """A subject's metrics.json warnings (e.g. ambiguous sides) appear in summary.csv,
    summary.json, the final table and the progress line; failed subjects show errors."""
    import io
    ok = summary.subject_record(Subject("a", "a_seg.nii.gz", None), "ok",
                        metrics={"warnings": ["sides ambiguous", "two pieces"],
                                 "iterations": 4}, seconds={"total": 1.0}, out=str(tmp_path))
    bad = summary.subject_record(Subject("b", "b_seg.nii.gz", None), "failed", error="empty mask")
    meta = summary.cohort_stats([ok, bad], 10.0, 2)
    summary.write_summary(str(tmp_path), [ok, bad], meta)
    rows = _summary(str(tmp_path))
    assert [r["warnings"] for r in rows] == ["sides ambiguous; two pieces", ""]
    js = json.load(open(tmp_path / "summary.json"))
    assert js["subjects"]["a"]["warnings"] == ["sides ambiguous", "two pieces"]
    assert js["subjects"]["b"]["warnings"] == []
    table = summary.format_table([ok, bad], meta).splitlines()
    assert "warning: sides ambiguous (+1 more)" in table[2] and "empty mask" in table[3]
    buf = io.StringIO()
    prog = cohort.Progress(2, stream=buf)
    prog.update(ok)
    assert "warning: sides ambiguous" in buf.getvalue() and "warning: two pieces" in buf.getvalue()


def test_resume_skips_complete_subjects(ref, tmp_path, capsys):
    out = str(tmp_path / "resumed")               # a copy: ref["out"] stays as written
    shutil.copytree(ref["out"], out)
    mt = {s: os.path.getmtime(os.path.join(out, s, "metrics.json")) for s in ref["ids"]}
    assert main([ref["in"], "--out", out, "--workers", "0", *OPTS]) == 0
    rows = _summary(out)
    assert all(r["status"] == "ok" and r["reused"] == "1" for r in rows)
    assert {s: os.path.getmtime(os.path.join(out, s, "metrics.json")) for s in ref["ids"]} == mt
    assert "3 reused" in capsys.readouterr().out


def test_swap_sides_redoes_only_the_named_subject(ref, tmp_path, capsys):
    """--swap-sides ID: that subject is solved again with fetal and maternal exchanged
    (same cached mesh, so exactly the swapped labels), the others are reused; dropping
    the option later redoes it the normal way; an unknown id is refused."""
    import pyvista as pv

    out = str(tmp_path / "o")
    shutil.copytree(ref["out"], out)
    sid = ref["ids"][1]
    assert main([ref["in"], "--out", out, "--workers", "0", *OPTS,
                 "--swap-sides", "nobody"]) == cohort_cli.EXIT_USAGE
    assert "nobody" in capsys.readouterr().err
    assert main([ref["in"], "--out", out, "--workers", "0", *OPTS, "--swap-sides", sid]) == 0
    rows = {r["id"]: r for r in _summary(out)}
    assert [i for i in ref["ids"] if rows[i]["reused"] == "0"] == [sid]

    def labels(d):
        return pv.read(os.path.join(d, sid, "mesh_flat.vtu")).point_data["labels"]

    from torch_flatten.sides import swap_sides
    np.testing.assert_array_equal(labels(out), swap_sides(labels(ref["out"])))
    m = json.load(open(os.path.join(out, sid, "metrics.json")))
    assert m["sides"]["swapped"] and m["cohort"]["swap_sides"]
    assert not any("ambiguous" in w for w in m["warnings"])
    assert main([ref["in"], "--out", out, "--workers", "0", *OPTS]) == 0
    rows = {r["id"]: r for r in _summary(out)}
    assert [i for i in ref["ids"] if rows[i]["reused"] == "0"] == [sid]
    np.testing.assert_array_equal(labels(out), labels(ref["out"]))


def _arrays(d):
    return {n: nib.load(os.path.join(d, n)).get_fdata() for n in NIFTIS}


def test_sigkill_then_resume_equals_clean_run(ref, tmp_path):
    out = _with_cache(ref, tmp_path / "killed")
    cmd = [sys.executable, SCRIPT, ref["in"], "--out", out, "--workers", "0", *OPTS]
    proc = subprocess.Popen(cmd, env=_env(), stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    first = os.path.join(out, ref["ids"][0], "metrics.json")
    t0 = time.time()
    while not os.path.exists(first) and proc.poll() is None and time.time() - t0 < 120:
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert os.path.exists(first), "the run ended before writing a subject"
    # Also leave a half-written staging folder behind, as a kill mid-write does.
    part = os.path.join(out, f".{ref['ids'][1]}.partial-k1ll3d00")
    os.makedirs(part, exist_ok=True)
    open(os.path.join(part, "flat_image.nii.gz"), "wb").close()
    assert main([ref["in"], "--out", out, "--workers", "0", *OPTS]) == 0
    rows = {r["id"]: r for r in _summary(out)}
    assert rows[ref["ids"][0]]["reused"] == "1" and rows[ref["ids"][1]]["reused"] == "0"
    assert not [n for n in os.listdir(out) if ".partial-" in n]
    for sid in ref["ids"]:
        a, b = _arrays(os.path.join(ref["out"], sid)), _arrays(os.path.join(out, sid))
        for n in NIFTIS:
            assert np.array_equal(a[n], b[n], equal_nan=True), (sid, n)


def test_corrupt_subject_fails_alone(ref, tmp_path):
    good = [r for r in ref["rows"]][:2]
    bad = tmp_path / "bad_seg.nii.gz"
    bad.write_bytes(b"\x1f\x8b not really a gzip file")     # fails while hashing
    junk = tmp_path / "junk_seg.nii"
    junk.write_bytes(b"no NIfTI here" * 50)                    # fails while loading
    empty = tmp_path / "empty_seg.nii.gz"
    nib.save(nib.Nifti1Image(np.zeros((8, 8, 8), np.uint8), np.eye(4)), str(empty))
    m = tmp_path / "m.csv"
    lines = ["id,seg,image"] + [f"{r['id']},{r['seg']},{r['image']}" for r in good]
    lines += [f"zz_bad,{bad},", f"zz_empty,{empty},", "zz_missing,nowhere_seg.nii.gz,",
              f"zz_junk,{junk},"]
    m.write_text("\n".join(lines) + "\n")
    out = _with_cache(ref, tmp_path / "out")
    assert main([str(m), "--out", out, "--workers", "0", *OPTS]) == cohort_cli.EXIT_FAILED
    rows = {r["id"]: r for r in _summary(out)}
    assert [rows[r["id"]]["status"] for r in good] == ["ok", "ok"]
    assert rows["zz_bad"]["status"] == "failed" and rows["zz_bad"]["error"]
    assert "empty mask" in rows["zz_empty"]["error"]
    assert "does not exist" in rows["zz_missing"]["error"]
    assert "NIfTI" in rows["zz_junk"]["error"]
    assert not os.path.exists(os.path.join(out, "zz_bad"))
    js = json.load(open(os.path.join(out, "summary.json")))
    assert js["cohort"]["failed"] == 4 and js["subjects"]["zz_bad"]["status"] == "failed"


def test_demo_run(ref, tmp_path, capsys):
    # The demo cohort is make_cohort(size="demo"): the same phantoms as ``ref``, so its
    # cached meshes apply (same segmentation content).  Reduced to N subjects.
    out = _with_cache(ref, tmp_path / "demo_out")
    rc = main(["--out", out, "--demo-dir", str(tmp_path / "demo_in"), "--demo-n", str(N),
               "--workers", "0", *OPTS[:-1]])
    assert rc == 0
    cap = capsys.readouterr()
    assert "demo cohort" in cap.err and "subjects/minute" in cap.out
    assert [r["status"] for r in _summary(out)] == ["ok"] * N
    assert sorted(os.listdir(tmp_path / "demo_in"))[:1] == ["manifest.csv"]


def test_torchrun_two_cpu_ranks(ref, tmp_path):
    out = _with_cache(ref, tmp_path / "dist")
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone",
           "--nproc-per-node", "2", SCRIPT, ref["in"], "--out", out, "--workers", "0",
           "--batch-size", "1", *OPTS[:4], "--quiet"]
    r = subprocess.run(cmd, env=_env(), capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    rows = _summary(out)
    assert [x["id"] for x in rows] == ref["ids"]               # each exactly once
    assert all(x["status"] == "ok" for x in rows)
    assert [int(x["rank"]) for x in rows] == [i % 2 for i in range(N)]
    js = json.load(open(os.path.join(out, "summary.json")))
    assert js["cohort"]["world_size"] == 2
    for rk in (0, 1):
        assert os.path.exists(cohort_dist.rank_file(out, rk, 2))


@pytest.mark.slow
def test_sigint_stops_cleanly(ref, tmp_path):
    """SIGINT sent as soon as the first subject's progress line appears (two of three
    subjects still to do): the run stops after the subject being written, exits 130,
    and the summary lists the others as not run."""
    import queue
    import threading

    out = _with_cache(ref, tmp_path / "int")
    cmd = [sys.executable, SCRIPT, ref["in"], "--out", out, "--workers", "0",
           "--batch-size", "1", *OPTS[:4]]                 # not quiet: progress lines
    proc = subprocess.Popen(cmd, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    lines = queue.Queue()

    def pump():
        for line in proc.stderr:
            lines.put(line)
        lines.put(None)

    threading.Thread(target=pump, daemon=True).start()
    err, t0 = [], time.time()
    while time.time() - t0 < 120:
        try:
            line = lines.get(timeout=1.0)
        except queue.Empty:
            continue
        if line is None:
            break
        err.append(line)
        if f" 1/{N} " in line:
            proc.send_signal(signal.SIGINT)
            break
    else:
        proc.kill()
    proc.stdout.read()
    proc.wait(timeout=120)
    while (line := lines.get(timeout=10)) is not None:
        err.append(line)
    err = "".join(err)
    assert f" 1/{N} " in err, err[-2000:]
    assert proc.returncode == cohort_cli.EXIT_INTERRUPTED, err[-2000:]
    assert "interrupted" in err
    rows = {r["id"]: r for r in _summary(out)}
    assert set(rows) == set(ref["ids"])                 # the summary covers everyone
    assert rows[ref["ids"][0]]["status"] == "ok"
    not_run = [sid for sid, r in rows.items() if r["error"] == summary.NOT_RUN]
    assert not_run and ref["ids"][0] not in not_run
    for sid, r in rows.items():                          # what is there is complete
        if r["status"] == "ok":
            assert set(OUTPUT_FILES) <= set(os.listdir(os.path.join(out, sid)))
        else:
            assert not os.path.exists(os.path.join(out, sid))
    assert not [n for n in os.listdir(out) if ".partial-" in n]


def test_code_fingerprint_tracks_output_code_only(tmp_path, monkeypatch):
    import torch_flatten
    src = os.path.dirname(torch_flatten.__file__)
    pkg = tmp_path / "pkg"
    pkg.mkdir()
    for name in ("optim.py", "resample.py", "phantoms.py", "cli.py", "cohort.py"):
        shutil.copy(os.path.join(src, name), pkg / name)
    (pkg / "notes.txt").write_text("a")
    fp = lambda: cache.code_fingerprint.__wrapped__(str(pkg))  # noqa: E731 (uncached)
    a = fp()
    for name in ("phantoms.py", "cli.py", "cohort.py"):     # they do not shape outputs
        with open(pkg / name, "a") as fh:
            fh.write("\nx = 2\n")
        assert fp() == a, name
    (pkg / "notes.txt").write_text("b")
    (pkg / "new_helper.py").write_text("x = 1\n")        # nor does an unlisted module
    assert fp() == a
    with open(pkg / "optim.py", "a") as fh:               # the solver does
        fh.write("\nx = 2\n")
    b = fp()
    assert b != a
    os.unlink(pkg / "resample.py")                       # and so does losing one
    assert fp() not in (a, b)
    # A different fingerprint is a different options hash: resume redoes the subject.
    opts = cache.CohortOptions()
    h0 = opts.result_hash()
    monkeypatch.setattr(cache, "code_fingerprint", lambda: "another build")
    assert opts.result_hash() != h0


def _relative_imports(path):
    """Package modules a module imports (``from .x import``, ``from . import x``),
    at any depth of the file (imports inside functions count)."""
    import ast
    with open(path) as fh:
        tree = ast.parse(fh.read())
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.level == 1:
            out |= {node.module.split(".")[0]} if node.module else {a.name for a in node.names}
    return out


def test_output_modules_cover_what_the_pipeline_imports():
    """OUTPUT_MODULES lists exactly the package modules torch_flatten.pipeline reaches
    through its imports (a module added to the flow must be added to the allowlist)."""
    import torch_flatten
    root = os.path.dirname(torch_flatten.__file__)
    seen, todo = set(), ["pipeline"]
    while todo:
        name = todo.pop()
        path = os.path.join(root, name + ".py")
        if name in seen or not os.path.isfile(path):     # __version__, the _C extension
            continue
        seen.add(name)
        todo += sorted(_relative_imports(path))
    assert {n + ".py" for n in seen} == set(cache.OUTPUT_MODULES)
    assert "phantoms.py" not in cache.OUTPUT_MODULES and "cohort.py" not in cache.OUTPUT_MODULES
