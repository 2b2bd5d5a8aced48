"""Quality control end to end: a doubtful result is written but flagged ``suspect`` in
metrics.json, on the command line (a warning and exit status 3), in the cohort summary,
and left out of FlattenedCohort unless asked for."""
import json
import os
import shutil

import numpy as np
import pytest

from conftest import make_phantom, save_nifti
from torch_flatten import cohort_cache as cache
from torch_flatten import cohort_summary as summary
from torch_flatten import subjects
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
    subj = [subjects.Subject(f"s{i}", f"s{i}_seg.nii.gz", None) for i in range(3)]
    recs = [summary.subject_record(subj[0], cache.status_of({"status": "ok"}), out="/o"),
            summary.subject_record(subj[1], cache.status_of({"status": "suspect"}), out="/o"),
            summary.subject_record(subj[2], "failed", error="boom")]
    meta = summary.cohort_stats(recs, 60.0, 3)
    assert (meta["ok"], meta["suspect"], meta["failed"], meta["flattened"]) == (1, 1, 1, 2)
    # A suspect subject has its folder (it was written), a failed one has none.
    assert recs[1]["out_dir"] == "/o/s1" and recs[2]["out_dir"] == ""
    assert "1 suspect" in summary._stats_line(meta)
    # Results written before the quality check existed read as ok.
    assert cache.status_of({}) == "ok"


@pytest.fixture(scope="module")
def fluid(tmp_path_factory):
    """A phantom with amniotic fluid (bright) outside its fetal side and the uterine wall
    outside its maternal side, flattened as it is and turned over on the same mesh."""
    from torch_flatten import phantoms
    tmp = tmp_path_factory.mktemp("fluid")
    ph = phantoms.make_family("fluid4d", seed=0, scale=0.6)
    files = phantoms.write_phantom(ph, str(tmp / "in"), "f", surroundings=True)
    common = ["--image", files["image"], "--tets", "2000", "--no-preview", "--quiet"]
    good = tmp / "good"
    rc_good = main([files["seg"], "--out", str(good), *common])
    swapped = tmp / "swapped"
    rc_swapped = main([files["seg"], "--out", str(swapped), "--mesh", str(good / "mesh.npz"),
                       "--swap-sides", *common])
    return {"good": good, "swapped": swapped, "rc": (rc_good, rc_swapped)}


def test_image_evidence_agrees_with_the_right_sides(fluid):
    m = _metrics(fluid["good"])
    ev = m["sides"]["image_evidence"]
    assert fluid["rc"][0] == 0 and m["status"] == "ok"
    assert ev["agrees"] is True and ev["contrast"] > 0.1


def test_image_evidence_flags_an_upside_down_result(fluid):
    m = _metrics(fluid["swapped"])
    ev = m["sides"]["image_evidence"]
    assert ev["agrees"] is False and ev["contrast"] < -0.1
    assert fluid["rc"][1] == EXIT_SUSPECT and m["status"] == "suspect"
    assert "image_side_evidence" in m["qc"]["failed"]
    assert any("upside down" in w for w in m["warnings"])


def test_field_of_view_cut_is_flattened_with_the_cut_as_rim(tmp_path):
    from torch_flatten import phantoms
    from torch_flatten.pipeline import flatten_subject
    ph = phantoms.make_family("fov_cut", seed=0, scale=0.6)
    files = phantoms.write_phantom(ph, str(tmp_path / "in"), "c")
    with pytest.warns(UserWarning, match="cut by the field of view"):
        out = flatten_subject(files["seg"], out_dir=str(tmp_path / "out"), target_tets=2000,
                              preview=False)
    m = out["metrics"]
    res = out["result"]
    assert m["mesh"]["cut_vertices"] > 20 and m["mesh"]["fov_cut"]["share"] > 0.01
    assert m["flipped_tets"] == 0
    # Every boundary vertex on the volume border is rim.
    import nibabel as nib
    from torch_flatten.meshing import field_of_view_cut
    img = nib.load(files["seg"])
    cut, _ = field_of_view_cut(res.rest_verts, res.tets, img.affine, img.shape)
    assert len(cut) == m["sides"]["cut_rim_vertices"] and np.all(res.labels[cut] == 3)


def test_a_placenta_mostly_outside_the_field_of_view_is_refused_with_exit_2(tmp_path, capsys):
    # fov_cut seed 7: an 8-voxel strip with 40 % of its surface on the volume border,
    # where no fetal or maternal side survives the rim.  A clear input error naming the
    # segmentation (exit 2), and nothing written.
    from torch_flatten import phantoms
    ph = phantoms.make_family("fov_cut", seed=7)
    files = phantoms.write_phantom(ph, str(tmp_path / "in"), "c")
    out = tmp_path / "out"
    rc = main([files["seg"], "--out", str(out), "--no-preview", "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2, err
    assert files["seg"] in err and "field of view" in err and "sides" in err
    assert not out.exists() or not os.listdir(out)
