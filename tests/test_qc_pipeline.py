"""Quality control end to end: a doubtful result is written but flagged ``suspect`` in
metrics.json, on the command line (a warning and exit status 3), in the cohort summary,
and left out of FlattenedCohort unless asked for."""
import json
import os
import shutil

import numpy as np
import pytest

from conftest import make_phantom, save_nifti
from torch_flatten import cohort
from torch_flatten.cli import EXIT_SUSPECT, main
from torch_flatten.data import FlattenedCohort

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """One plausible run and one with h fixed five times too thick, on the same mesh."""
    tmp = tmp_path_factory.mktemp("qc")
    ph = make_phantom(zooms=(3.0, 3.0, 4.0), semi_axes=(50.0, 38.0), half_thickness=8.0,
                      radius=120.0)
    seg = save_nifti(tmp / "seg.nii.gz", ph["seg"], ph["affine"])
    common = ["--tets", "1500", "--no-preview", "--quiet"]
    good = tmp / "good"
    rc_good = main([seg, "--out", str(good), *common])
    bad = tmp / "bad"
    rc_bad = main([seg, "--out", str(bad), "--mesh", str(good / "mesh.npz"), "--h", "40",
                   *common])
    return {"tmp": tmp, "good": good, "bad": bad, "rc_good": rc_good, "rc_bad": rc_bad}


def _metrics(d):
    with open(os.path.join(d, "metrics.json")) as fh:
        return json.load(fh)


def test_plausible_result_is_ok_and_exit_0(runs):
    m = _metrics(runs["good"])
    assert runs["rc_good"] == 0
    assert m["status"] == "ok" and m["qc"]["status"] == "ok" and m["qc"]["reasons"] == []


def test_doubtful_result_is_written_flagged_and_exit_3(runs, capsys):
    m = _metrics(runs["bad"])
    assert runs["rc_bad"] == EXIT_SUSPECT == 3
    assert m["status"] == "suspect" and "h_ratio" in m["qc"]["failed"]
    # The reason is in the warnings a user reads, and every output file is there.
    assert any(w.startswith("suspect result") and "h" in w for w in m["warnings"])
    assert os.path.isfile(os.path.join(runs["bad"], "flat_image.nii.gz"))


def test_dataset_leaves_suspect_subjects_out_unless_asked(runs, tmp_path):
    root = tmp_path / "cohort"
    root.mkdir()
    shutil.copytree(runs["good"], root / "a")
    shutil.copytree(runs["bad"], root / "b")
    assert FlattenedCohort(root).ids == ["a"]
    assert FlattenedCohort(root, include_suspect=True).ids == ["a", "b"]
    # With a summary, its status column decides.
    (root / "summary.csv").write_text("id,status\na,ok\nb,suspect\n")
    assert FlattenedCohort(root).ids == ["a"]
    assert FlattenedCohort(root, include_suspect=True).ids == ["a", "b"]


def test_cohort_counts_suspect_subjects_apart():
    subj = [cohort.Subject(f"s{i}", f"s{i}_seg.nii.gz", None) for i in range(3)]
    recs = [cohort._record(subj[0], cohort._status_of({"status": "ok"}), out="/o"),
            cohort._record(subj[1], cohort._status_of({"status": "suspect"}), out="/o"),
            cohort._record(subj[2], "failed", error="boom")]
    meta = cohort.cohort_stats(recs, 60.0, 3)
    assert (meta["ok"], meta["suspect"], meta["failed"], meta["flattened"]) == (1, 1, 1, 2)
    # A suspect subject has its folder (it was written), a failed one has none.
    assert recs[1]["out_dir"] == "/o/s1" and recs[2]["out_dir"] == ""
    assert "1 suspect" in cohort._stats_line(meta)
    # Results written before the quality check existed read as ok.
    assert cohort._status_of({}) == "ok"
