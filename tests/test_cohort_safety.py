"""Cohort runner safety: one lock per output folder, a summary that matches the subject
folders, stale staging folders, bad mesh-cache entries, a bounded report, honest
throughput, spreadsheet-safe CSV cells, --threshold and option checks.

Runs reuse the session cohort ``ref`` (tests/cohort_fixtures.py): a copy of its output
folder resumes without solving, so most tests here take about a second.
"""
import csv
import json
import os
import re
import shutil
import subprocess
import sys
import time

import numpy as np
import pytest

from torch_flatten import cohort_dist, mesh_io, subjects
from torch_flatten import cohort_cache as cache
from torch_flatten import cohort_summary as summary
from torch_flatten.cmdline import cohort as cohort_cli
from torch_flatten.cmdline.cohort import main
from torch_flatten.subjects import Subject

pytest_plugins = ["cohort_fixtures"]

OPTS = ["--tets", "800", "--max-iter", "150", "--batch-size", "2", "--quiet"]


def _summary(out):
    with open(os.path.join(out, "summary.csv"), newline="") as fh:
        return {r["id"]: r for r in csv.DictReader(fh)}


def _copy(ref, out):
    shutil.copytree(ref["out"], out)
    for name in ("summary.csv", "summary.json"):
        os.unlink(os.path.join(out, name))
    return str(out)


# ---- item 2: one lock per output folder ------------------------------------------------
HOLDER = r"""
import fcntl, json, os, socket, sys, time
fh = os.open(sys.argv[1], os.O_RDWR | os.O_CREAT)
fcntl.flock(fh, fcntl.LOCK_EX)
os.ftruncate(fh, 0)
os.pwrite(fh, json.dumps({"pid": os.getpid(), "host": socket.gethostname(),
                          "world_size": 2, "token": "x", "started": "now"}).encode(), 0)
print("held", flush=True)
time.sleep(120)
"""


def test_second_run_on_locked_folder_is_refused_until_holder_dies(ref, tmp_path, capsys):
    """A run holding ``OUT/.lock`` (here a 2-rank job's rank 0) refuses a plain run on the
    same folder with exit 2 naming the folder and the holder; once the holder is killed
    (SIGKILL) the lock is free and the run goes ahead."""
    out = _copy(ref, tmp_path / "o")
    holder = subprocess.Popen([sys.executable, "-c", HOLDER, os.path.join(out, ".lock")],
                              stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        assert main([ref["in"], "--out", out, "--workers", "0", *OPTS]) == cohort_cli.EXIT_USAGE
        err = capsys.readouterr().err
        assert out in err and f"pid {holder.pid}" in err and "2 rank(s)" in err
        assert not os.path.exists(os.path.join(out, "summary.csv"))
    finally:
        holder.kill()
        holder.wait()
    assert main([ref["in"], "--out", out, "--workers", "0", *OPTS]) == 0
    assert set(_summary(out)) == set(ref["ids"])


def test_lock_is_per_folder_not_per_world_size(tmp_path):
    """The lock file does not depend on the rank or the world size: a 2-rank job's rank 0
    cannot take a folder a plain run holds, and a non-zero rank accepts only its own
    job's lock record."""
    class FakeDist:
        world, rank, on = 2, 0, False

    out = str(tmp_path)
    with cohort_dist.out_lock(out):
        with pytest.raises(cohort_dist.InputError, match="another cohort run") as e:
            with cohort_dist.out_lock(out, FakeDist()):
                pass
        assert e.value.path == out and f"pid {os.getpid()}" in str(e.value)
        lock = os.path.join(out, cohort_dist.LOCK_FILE)
        token = json.load(open(lock))["token"]
        assert cohort_dist.check_job_lock(lock, token) is None
        assert "not held by this job" in cohort_dist.check_job_lock(lock, "another job")
    with cohort_dist.out_lock(out, FakeDist()):     # released on exit
        pass


def test_summary_matches_subject_folders_after_concurrent_change(ref, tmp_path, monkeypatch):
    """Folders changed by something else during the run (deleted, rewritten by a run with
    the same options, rewritten by a run with other options) are reported as they are on
    disk, not as this run's records remember them."""
    out = _copy(ref, tmp_path / "o")
    a, b, c = ref["ids"]
    real = cohort_cli.run_cohort

    def concurrent(*args, **kw):
        res = real(*args, **kw)
        shutil.rmtree(os.path.join(out, a))
        for sid, change in ((b, {"iterations": 999, "warnings": ["rewritten"]}),
                            (c, {"cohort": "other options"})):
            p = os.path.join(out, sid, "metrics.json")
            m = json.load(open(p))
            if "cohort" in change:
                m["cohort"]["options_sha256"] = "0" * 64
            else:
                m.update(change)
            json.dump(m, open(p, "w"))
        return res

    monkeypatch.setattr(cohort_cli, "run_cohort", concurrent)
    assert main([ref["in"], "--out", out, "--workers", "0", *OPTS]) == cohort_cli.EXIT_FAILED
    rows = _summary(out)
    assert rows[a]["status"] == "failed" and os.path.join(out, a) in rows[a]["error"]
    assert "no output yet" in rows[a]["error"] and rows[a]["out_dir"] == ""
    assert rows[b]["status"] == "ok" and rows[b]["iterations"] == "999"
    assert rows[b]["warnings"] == "rewritten"
    assert rows[c]["status"] == "failed" and "options changed" in rows[c]["error"]
    assert rows[c]["iterations"] == ""
    js = json.load(open(os.path.join(out, "summary.json")))
    assert js["cohort"]["ok"] == 1 and js["cohort"]["failed"] == 2
    assert js["subjects"][b]["metrics"]["iterations"] == 999


# ---- item 3: stale staging folders -----------------------------------------------------
def test_stale_staging_folders_are_removed_and_nothing_else(ref, tmp_path, capsys):
    out = _copy(ref, tmp_path / "o")
    a, b, c = ref["ids"]
    outside = tmp_path / "outside"
    outside.mkdir()
    (outside / "keep.txt").write_text("x")
    stale = [f".{a}.partial-abcd1234", f".gone.partial-k3j_x9q2", f".{b}.old-q1w2e3r4"]
    for name in stale:
        os.makedirs(os.path.join(out, name))
        open(os.path.join(out, name, "flat_image.nii.gz"), "wb").close()
    keep = [f".{a}.partial-keep", "notes.partial-abcd1234", f"{a}.partial-abcd1234"]
    for name in keep:
        os.makedirs(os.path.join(out, name))
    open(os.path.join(out, f".{a}.partial-filefile"), "w").close()      # a file
    os.symlink(outside, os.path.join(out, f".{a}.partial-linklink"))    # a link
    os.makedirs(os.path.join(out, "deeper", f".{a}.partial-abcd1234"))
    # Killed between the two renames of a swap: the previous result waits in .old-.
    os.replace(os.path.join(out, c), os.path.join(out, f".{c}.old-r5t6y7u8"))
    assert main([ref["in"], "--out", out, "--workers", "0", *OPTS[:-1]]) == 0
    err = capsys.readouterr().err
    assert "cleaned up 4 staging folder(s)" in err
    names = set(os.listdir(out))
    assert not names & set(stale) and f".{c}.old-r5t6y7u8" not in names
    assert set(keep) | {f".{a}.partial-filefile", f".{a}.partial-linklink", "deeper"} <= names
    assert os.listdir(os.path.join(out, "deeper")) == [f".{a}.partial-abcd1234"]
    assert (outside / "keep.txt").exists()
    rows = _summary(out)
    assert rows[c]["status"] == "ok" and rows[c]["reused"] == "1"     # put back, reused


# ---- item 9: a bad mesh-cache entry ----------------------------------------------------
@pytest.mark.slow
def test_bad_mesh_cache_entry_is_meshed_again_and_replaced(ref, tmp_path, capsys):
    """A readable but unusable cache entry (tets pointing past the vertices; a mesh that
    does not lie on the segmentation) is a cache miss: warned about by file name, meshed
    again, replaced; the subject succeeds."""
    rows = ref["rows"][:2]
    m = tmp_path / "m.csv"
    m.write_text("id,seg,image\n" + "".join(f"{r['id']},{r['seg']},{r['image']}\n"
                                             for r in rows))
    out = str(tmp_path / "o")
    shutil.copytree(os.path.join(ref["out"], subjects.MESH_CACHE),
                    os.path.join(out, subjects.MESH_CACHE))
    opts = cache.CohortOptions(target_tets=800)
    caches = [cache.mesh_cache_path(out, cache.subject_hashes(
        Subject(r["id"], r["seg"], r["image"])), opts) for r in rows]
    v, t, _ = mesh_io.load_cached_mesh(caches[0])
    np.savez(caches[0], verts=v, tets=t + len(v))                     # indices past the end
    np.savez(caches[1], verts=v + 1e4, tets=t)                         # somewhere else
    assert main([str(m), "--out", out, "--workers", "0", *OPTS]) == 0
    err = capsys.readouterr().err
    assert f"{caches[0]}: unusable cached mesh" in err
    assert f"{caches[1]}: cached mesh does not fit" in err
    assert all(r["status"] == "ok" for r in _summary(out).values())
    for path in caches:
        v2, t2, info = mesh_io.load_cached_mesh(path)                 # replaced, valid
        assert info.get("source") == "lattice" and np.abs(v2).max() < 5e3


# ---- item 11: report size and throughput -----------------------------------------------
def _synthetic(n):
    rng = np.random.default_rng(0)
    recs = []
    for i in range(n):
        ok = i % 50 != 0
        m = {"template_distance_vox": {"median": rng.random(), "p95": 1 + rng.random()},
             "distortion_above_min": rng.random(), "iterations": int(rng.integers(3, 10)),
             "n_tets": 6500} if ok else None
        sec = {k: float(rng.random()) for k in summary.STAGE_COLUMNS} if ok else None
        recs.append(summary.subject_record(Subject(f"s{i:05d}", "x"), "ok" if ok else "failed",
                                   metrics=m, seconds=sec, reused=i % 3 == 0,
                                   error=None if ok else "boom"))
    return recs


@pytest.mark.slow          # about 3 s alone, up to 12 s on a loaded 2-core machine
def test_report_png_for_10000_subjects_is_fast_and_bounded(tmp_path):
    import matplotlib.image

    recs = _synthetic(10000)
    meta = summary.cohort_stats(recs, 100.0, 10000)
    t0 = time.perf_counter()
    summary.write_report(str(tmp_path), recs, meta)
    assert time.perf_counter() - t0 < 30          # was > 8 min (4,500 inches wide)
    h, w = matplotlib.image.imread(str(tmp_path / "report.png")).shape[:2]
    assert w <= 1600 and h <= 1000
    assert len((tmp_path / "report.md").read_text().splitlines()) > 10000
    few = _synthetic(8)
    summary.write_report(str(tmp_path), few, summary.cohort_stats(few, 1.0, 8))
    assert matplotlib.image.imread(str(tmp_path / "report.png")).shape[1] <= 1600


def test_throughput_counts_only_subjects_flattened_now():
    sub = lambda i: Subject(f"s{i}", "x")  # noqa: E731
    recs = [summary.subject_record(sub(0), "ok", seconds={"solve": 1.0}),
            summary.subject_record(sub(1), "ok", seconds={"solve": 1.0}),
            summary.subject_record(sub(2), "failed", error="bad"),
            summary.subject_record(sub(3), "ok", reused=True, seconds={"solve": 9.0})]
    meta = summary.cohort_stats(recs, 60.0, 3)
    assert meta["flattened"] == 2 and meta["subjects_per_minute"] == pytest.approx(2.0)
    table = summary.format_table(recs, meta)
    assert "2 flattened in 60.0 s = 2.00 subjects/minute" in table
    assert "failed and reused subjects not counted" in table
    none = summary.cohort_stats(recs[2:], 60.0, 1)           # nothing flattened now
    assert none["subjects_per_minute"] is None


# ---- item 12: spreadsheet-safe CSV -----------------------------------------------------
def _col(name):
    return summary.SUMMARY_COLUMNS.index(name)


def test_summary_csv_escapes_formula_cells_json_keeps_raw(tmp_path):
    hostile = ["=HYPERLINK(\"http://x\")", "+1+2", "-3", "@SUM(A1)", "\tTAB", "\rCR"]
    recs = []
    for i, w in enumerate(hostile):
        rec = summary.subject_record(Subject(f"-{i}-3", "x"), "failed", error=w)
        rec["warnings"] = [w, "plain"]
        recs.append(rec)
    recs.append(summary.subject_record(Subject("plain", "x"), "ok", metrics={"flipped_tets": 0},
                               out=str(tmp_path)))
    recs[-1]["out_dir"] = "=cmd|' /C calc'!A0"
    summary.write_summary(str(tmp_path), recs, summary.cohort_stats(recs, 1.0, 1))
    with open(tmp_path / "summary.csv", newline="") as fh:
        rows = list(csv.reader(fh))[1:]
    for row in rows:
        for cell in row:
            assert not cell.startswith(summary._FORMULA_START), (row, cell)
    by_id = {r[0]: r for r in rows}
    for i, w in enumerate(hostile):
        row = by_id[f"'-{i}-3"]
        cell = "'" + w.replace("\r", "\n")       # a CR is kept as a (quoted) line break
        assert row[2] == cell and row[-1] == cell + "; plain"
        assert summary.csv_unescape(row[0]) == f"-{i}-3"
    assert by_id["plain"][_col("flipped_tets")] == "0"
    assert by_id["plain"][_col("out_dir")] == "'=cmd|' /C calc'!A0"
    js = json.load(open(tmp_path / "summary.json"))
    assert js["subjects"]["-0-3"]["error"] == hostile[0]
    assert js["subjects"]["-5-3"]["warnings"] == ["\rCR", "plain"]



# ---- --threshold and option checks -----------------------------------------------------
def test_threshold_shapes_results_and_reaches_prepare(tmp_path, monkeypatch):
    args = cohort_cli.build_parser().parse_args(["in", "--threshold", "0.4"])
    opts = cohort_cli._options(args)
    assert opts.threshold == 0.4
    plain = cohort_cli._options(cohort_cli.build_parser().parse_args(["in"]))
    assert plain.threshold is None and opts.result_hash() != plain.result_hash()
    assert opts.result_key()["threshold"] == 0.4 and "threshold" not in plain.result_key()
    h = {"seg": "ab"}
    assert cache.mesh_cache_path("o", h, opts) != cache.mesh_cache_path("o", h, plain)
    seen = {}

    def fake(seg, image=None, **kw):
        seen.update(kw)
        raise RuntimeError("stop here")

    import torch_flatten.pipeline as pipeline
    monkeypatch.setattr(pipeline, "prepare_subject", fake)
    r = cache.prepare_task(cache.PrepareTask("a", "seg.nii.gz", None, opts))
    assert not r.ok and "stop here" in r.error and seen["threshold"] == 0.4


@pytest.mark.parametrize("opt,value", [("--lam", "0"), ("--lam", "nan"), ("--lam", "-1"),
                                       ("--max-iter", "0"), ("--tets", "99"),
                                       ("--batch-size", "0"), ("--workers", "-1"),
                                       ("--voxel-size", "0"), ("--threshold", "inf"),
                                       ("--threshold", "0")])
def test_bad_numeric_options_are_refused_naming_the_option(tmp_path, capsys, opt, value):
    d = tmp_path / "in"
    d.mkdir()
    out = tmp_path / "out"
    assert main([str(d), "--out", str(out), opt, value]) == cohort_cli.EXIT_USAGE
    err = capsys.readouterr().err
    # argparse names an option by all its spellings: "argument --template-voxel/--voxel-size"
    assert re.search(rf"argument (\S+/)*{re.escape(opt)}\b", err) and value in err
    assert not out.exists()


def test_label_and_threshold_together_are_refused(tmp_path, capsys):
    assert main([str(tmp_path), "--label", "1", "--threshold", "0.5"]) == cohort_cli.EXIT_USAGE
    err = capsys.readouterr().err
    assert "give either --label" in err and "--threshold" in err and "not both" in err
