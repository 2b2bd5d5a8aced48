"""report.md and the final stdout table on synthetic records: the warnings column (full
text, Markdown-escaped), cuts at word boundaries, and distortion labelled a fraction."""
import pytest

from torch_flatten import cohort_summary as summary
from torch_flatten.subjects import Subject

LONG = ("the placenta touches the field of view border over 12.5 % of its surface; "
        "the cut faces were labelled rim and the template fit there is weaker")


def _records():
    ok = summary.subject_record(Subject("a", "a_seg.nii.gz"), "ok",
                        metrics={"warnings": ["sides | ambiguous\nsee sides.png", LONG],
                                 "distortion_above_min": 0.0123, "iterations": 5,
                                 "n_tets": 1500, "flipped_tets": 0,
                                 "template_distance_vox": {"median": 0.2, "p95": 0.9}},
                        seconds={"total": 2.0}, out="/o")
    bad = summary.subject_record(Subject("b", "b_seg.nii.gz"), "failed",
                         error="meshing failed: " + " ".join(["wordy"] * 40) + " | end")
    plain = summary.subject_record(Subject("c", "c_seg.nii.gz"), "ok",
                           metrics={"distortion_above_min": 0.5}, out="/o")
    return [ok, bad, plain]


def _md_rows(text):
    """The table rows of report.md as lists of cells, split on unescaped pipes."""
    rows = []
    for line in text.splitlines():
        if line.startswith("| "):
            cells = line.replace("\\|", "\0").strip("|").split("|")
            rows.append([c.strip().replace("\0", "\\|") for c in cells])
    return rows


def test_report_md_has_full_escaped_warnings_and_fraction_header(tmp_path):
    recs = _records()
    summary.write_report(str(tmp_path), recs, summary.cohort_stats(recs, 10.0, 3))
    text = (tmp_path / "report.md").read_text()
    rows = _md_rows(text)
    head, body = rows[0], {r[0]: r for r in rows[1:]}
    assert all(len(r) == len(head) for r in rows)        # no row broken by | or newline
    assert head[-1] == "warnings" and "distortion above min (fraction)" in head
    assert "fraction" in text.split("| id |")[0]          # the unit, above the table
    warn = body["a"][head.index("warnings")]
    assert warn == "sides \\| ambiguous<br>see sides.png; " + LONG      # full text
    assert body["c"][head.index("warnings")] == ""
    assert body["a"][head.index("distortion above min (fraction)")] == "0.0123"
    err = body["b"][head.index("error")]
    assert err.endswith("...") and len(err) <= summary.REPORT_ERROR_CHARS
    assert err[:-3].split(" ")[-1] == "wordy"             # cut between words


def test_format_table_cuts_at_word_boundaries_and_keeps_the_count():
    recs = _records()
    lines = summary.format_table(recs, summary.cohort_stats(recs, 10.0, 3)).splitlines()
    assert "distort frac" in lines[0]
    by_id = {ln.split()[0]: ln for ln in lines[2:5]}
    note_at = lines[0].index("error / warning")
    a, b = by_id["a"][note_at:], by_id["b"][note_at:]
    assert a.startswith("warning: sides | ambiguous see sides.png")   # one line
    assert len(a) <= summary.TABLE_NOTE_CHARS and "\n" not in a
    # The first warning fits whole here, so its count is kept and nothing is cut.
    assert a.endswith("(+1 more)")
    assert len(b) <= summary.TABLE_NOTE_CHARS and b.endswith("...")
    assert all(word in ("meshing", "failed:", "wordy") for word in b[:-3].split())
    assert "0.0123" in by_id["a"]


@pytest.mark.parametrize("width", [37, 45, 60])
def test_long_first_warning_is_cut_between_words(width):
    rec = summary.subject_record(Subject("x", "x"), "ok", metrics={"warnings": [LONG, "two"]})
    note = summary._first_warning(rec, width)
    assert len(note) <= width and note.endswith("... (+1 more)")
    kept = note[len("warning: "):-len("... (+1 more)")]
    assert kept and LONG.startswith(kept) and LONG[len(kept)] in " ,;"   # a whole-word prefix
    assert summary._first_warning(rec) == f"warning: {LONG} (+1 more)"    # no width: full
