"""A cohort's results at a glance: the per-subject records, ``summary.csv`` /
``summary.json``, ``report.md`` / ``report.png``, the final table on stdout, and the
check that the records match the subject folders on disk (:func:`reconcile`).
"""
from __future__ import annotations

import csv
import io
import math
import os

from .cohort_cache import WRITTEN, status_of, subject_status, written

__all__ = ["SUMMARY_COLUMNS", "STAGE_COLUMNS", "NOT_RUN", "subject_record", "csv_escape",
           "csv_unescape", "cohort_stats", "write_summary", "write_report", "format_table",
           "reconcile", "REPORT_BARS_MAX", "REPORT_ERROR_CHARS", "TABLE_NOTE_CHARS"]

SUMMARY_COLUMNS = ("id", "status", "error", "template_distance_median_vox",
                   "template_distance_p95_vox", "distortion_above_min", "flipped_tets",
                   "iterations", "converged", "n_tets", "h_mm", "reused", "rank", "batch",
                   "seconds_load", "seconds_mask", "seconds_surface", "seconds_tets",
                   "seconds_labels", "seconds_solve", "seconds_resample", "seconds_write",
                   "seconds_total", "out_dir", "warnings")     # new columns go last
# The error of a subject a stopped run did not get to.
NOT_RUN = "not run (interrupted)"
STAGE_COLUMNS = ("load", "mask", "surface", "tets", "labels", "solve", "resample", "write")


def _headline(metrics):
    """The summary's headline metrics of a subject's metrics.json (None where absent)."""
    td = metrics.get("template_distance_vox") or {}
    return {"template_distance_median_vox": td.get("median"),
            "template_distance_p95_vox": td.get("p95"),
            "distortion_above_min": metrics.get("distortion_above_min"),
            "flipped_tets": metrics.get("flipped_tets"),
            "iterations": metrics.get("iterations"), "converged": metrics.get("converged"),
            "n_tets": metrics.get("n_tets"), "h_mm": metrics.get("h_mm")}


def subject_record(subject, status, *, error=None, metrics=None, seconds=None,
                   reused=False, rank=0, batch=None, out=None) -> dict:
    """One subject's summary record (a row of summary.csv, an entry of summary.json):
    status (``ok`` / ``suspect`` / ``failed``), error, inputs, headline metrics,
    warnings and seconds per stage, whether it was reused, its rank and batch."""
    rec = {"id": subject.id, "status": status, "error": error or "",
           "seg": subject.seg, "image": subject.image, "reused": bool(reused),
           "rank": rank, "batch": batch,
           "out_dir": os.path.join(out, subject.id) if (out and status in WRITTEN) else ""}
    rec.update(_headline(metrics or {}))
    rec["warnings"] = [str(w) for w in (metrics or {}).get("warnings") or []]
    rec["seconds"] = {k: float(v) for k, v in (seconds or {}).items()
                      if isinstance(v, (int, float))}
    return rec


# A spreadsheet reads a cell starting with one of these as a formula (CSV injection).
_FORMULA_START = ("=", "+", "-", "@", "\t", "\r")


def csv_escape(text) -> str:
    """``text`` made safe as a spreadsheet cell: a leading ``= + - @``, tab or carriage
    return gets a ``'`` in front (the usual defence, shown by spreadsheets as text).
    :func:`csv_unescape` undoes it."""
    text = str(text)
    return "'" + text if text.startswith(_FORMULA_START) else text


def csv_unescape(text) -> str:
    """Undo :func:`csv_escape` (for readers of summary.csv)."""
    text = "" if text is None else str(text)
    return text[1:] if text.startswith("'") and text[1:].startswith(_FORMULA_START) else text


def _csv_value(v):
    if v is None:
        return ""
    if isinstance(v, bool):
        return "1" if v else "0"
    if isinstance(v, float):
        return f"{v:.6g}" if math.isfinite(v) else ""
    if isinstance(v, int):
        return str(v)           # a number we wrote, negative or not, stays a number
    # A bare CR would end the row for readers (lines end in LF, so the csv module does
    # not quote it); as LF the cell is quoted and the file keeps one row per subject.
    return csv_escape(v).replace("\r\n", "\n").replace("\r", "\n")


def _row(rec):
    s = rec.get("seconds") or {}
    row = {k: rec.get(k) for k in SUMMARY_COLUMNS}
    row["warnings"] = "; ".join(rec["warnings"])
    for st in STAGE_COLUMNS + ("total",):
        row[f"seconds_{st}"] = s.get(st)
    return row


def cohort_stats(records, wall_seconds, processed):
    """Counts, throughput and the share of time per stage.

    ``processed`` is how many subjects this run attempted (failed ones included);
    ``flattened`` counts those it flattened successfully, and only they make
    ``subjects_per_minute`` (failed and reused subjects would inflate it)."""
    done = [r for r in records if written(r)]
    fresh = [r for r in done if not r["reused"]]
    stage = {st: sum((r["seconds"] or {}).get(st, 0.0) for r in fresh) for st in STAGE_COLUMNS}
    tot = sum(stage.values()) or 1.0
    return {"n_subjects": len(records), "ok": sum(r["status"] == "ok" for r in records),
            "suspect": sum(r["status"] == "suspect" for r in records),
            "failed": sum(not written(r) for r in records),
            "reused": sum(bool(r["reused"]) for r in records),
            "processed": processed, "flattened": len(fresh), "wall_seconds": wall_seconds,
            "subjects_per_minute": (60.0 * len(fresh) / wall_seconds)
            if wall_seconds > 0 and fresh else None,
            "stage_seconds": stage,
            "stage_share": {k: v / tot for k, v in stage.items()}}


def write_summary(out, records, meta):
    """Write ``summary.csv`` (columns :data:`SUMMARY_COLUMNS`, one row per subject sorted
    by id) and ``summary.json`` (``cohort``: run statistics and options; ``subjects``: per
    id status, error, headline metrics, seconds per stage) atomically.

    Text cells of the CSV that a spreadsheet would run as a formula are escaped
    (:func:`csv_escape`; ids such as ``-2-3`` too); summary.json keeps the raw values."""
    from .outputs import atomic_path, write_json

    records = sorted(records, key=lambda r: r["id"])
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(SUMMARY_COLUMNS), lineterminator="\n")
    w.writeheader()
    for r in records:
        w.writerow({k: _csv_value(v) for k, v in _row(r).items()})
    with atomic_path(os.path.join(out, "summary.csv")) as tmp:
        with open(tmp, "w", newline="") as fh:
            fh.write(buf.getvalue())
    subjects = {}
    for r in records:
        subjects[r["id"]] = {k: r[k] for k in ("status", "error", "warnings", "seg", "image",
                                               "reused", "rank", "batch", "out_dir")}
        subjects[r["id"]]["metrics"] = {k: r.get(k) for k in _headline({})}
        subjects[r["id"]]["seconds"] = r.get("seconds") or {}
    write_json(os.path.join(out, "summary.json"), {"cohort": meta, "subjects": subjects})


def _stats_line(meta):
    """``"3 ok, 1 failed, 2 reused (*) of 4; 1 flattened in 30.0 s = 2.00 subjects/minute
    (failed and reused subjects not counted)"``."""
    spm = meta.get("subjects_per_minute")
    flat = meta.get("flattened", meta.get("processed"))
    return (f"{meta['ok']} ok, "
            + (f"{meta['suspect']} suspect, " if meta.get("suspect") else "")
            + f"{meta['failed']} failed, {meta['reused']} reused (*) of "
            f"{meta['n_subjects']}; {flat} flattened in {meta['wall_seconds']:.1f} s"
            + (f" = {spm:.2f} subjects/minute" if spm else "")
            + (" (failed and reused subjects not counted)"
               if spm and (meta["failed"] or meta["reused"]) else ""))


def _md_num(v, fmt):
    return "" if v is None else format(v, fmt)


def _one_line(text) -> str:
    """``text`` with every run of whitespace (line breaks included) as one space."""
    return " ".join(str(text).split())


def _shorten(text, width) -> str:
    """``text`` on one line, cut to at most ``width`` characters at a word boundary with
    ``...`` (mid-word only when a single word is longer than half the width)."""
    text = _one_line(text)
    if len(text) <= width:
        return text
    room = max(width - 3, 1)
    cut = text.rfind(" ", 0, room + 1)
    head = text[:cut] if cut >= room // 2 else text[:room]
    return head.rstrip(" ,;:") + "..."


def _md_cell(text) -> str:
    """``text`` as one Markdown table cell: ``|`` escaped, line breaks as ``<br>``."""
    text = str(text).replace("\r\n", "\n").replace("\r", "\n")
    return "<br>".join(line.replace("|", "\\|") for line in text.split("\n"))


def write_report(out, records, meta):
    """``report.md`` (Markdown table + run statistics) and ``report.png`` (template
    distance, distortion, iterations and seconds per stage: per subject up to
    :data:`REPORT_BARS_MAX` subjects, as distributions beyond).

    The table has every subject's warnings in full and its error cut to
    :data:`REPORT_ERROR_CHARS` characters (both escaped for Markdown).  Distortion above
    the minimum is a fraction (0.012 = 1.2 %), as in summary.csv; the paper evaluation
    (``scripts/evaluate.py``) gives it in percent."""
    from .outputs import atomic_path

    records = sorted(records, key=lambda r: r["id"])
    st = meta
    lines = [f"# Cohort report: {meta.get('input') or 'demo'}", "",
             _stats_line(st)
             + f"; {meta.get('world_size', 1)} rank(s), {meta.get('workers')} worker "
               f"process(es) per rank, batch size {meta.get('batch_size')}, device "
               f"{meta.get('device')}.", ""]
    if st.get("flattened"):
        share = ", ".join(f"{k} {100 * v:.0f}%" for k, v in st["stage_share"].items()
                          if v >= 0.005)
        lines += [f"Time per stage (summed over processed subjects): {share}.", ""]
    lines += ["Distortion above min is a fraction (0.012 = 1.2 %), as in summary.csv's "
              "`distortion_above_min`.", "",
              "| id | status | template distance median (vox) | p95 (vox) | distortion above "
              "min (fraction) | flipped | iterations | tets | seconds | error | warnings |",
              "|---|---|---:|---:|---:|---:|---:|---:|---:|---|---|"]
    for r in records:
        err = _md_cell(_shorten(r["error"] or "", REPORT_ERROR_CHARS))
        warn = _md_cell("; ".join(str(w) for w in r.get("warnings") or []))
        lines.append(
            f"| {r['id']} | {r['status']}{' (reused)' if r['reused'] else ''} | "
            f"{_md_num(r['template_distance_median_vox'], '.3f')} | "
            f"{_md_num(r['template_distance_p95_vox'], '.3f')} | "
            f"{_md_num(r['distortion_above_min'], '.4f')} | "
            f"{'' if r['flipped_tets'] is None else r['flipped_tets']} | "
            f"{'' if r['iterations'] is None else r['iterations']} | "
            f"{'' if r['n_tets'] is None else r['n_tets']} | "
            f"{_md_num((r['seconds'] or {}).get('total'), '.1f')} | {err} | {warn} |")
    with atomic_path(os.path.join(out, "report.md")) as tmp:
        with open(tmp, "w") as fh:
            fh.write("\n".join(lines) + "\n")
    _report_png(os.path.join(out, "report.png"), records, meta)


# Up to this many subjects report.png draws one bar per subject; beyond, aggregates.
REPORT_BARS_MAX = 40
# Errors can hold a whole exception text; report.md keeps this much (summary.csv all).
REPORT_ERROR_CHARS = 120
_REPORT_PANELS = (("template_distance_median_vox", "template distance, median (voxels)"),
                  ("distortion_above_min", "distortion above minimum (fraction)"),
                  ("iterations", "solver iterations"))


def _report_png(path, records, meta):
    """report.png: per-subject bars for a small cohort, histograms, box plots and status
    counts beyond :data:`REPORT_BARS_MAX` subjects, so the figure size and the time to
    draw it stay bounded at any cohort size."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .outputs import atomic_path

    if len(records) <= REPORT_BARS_MAX:
        fig = _report_bars(plt, records)
    else:
        fig = _report_aggregate(plt, records)
    spm = meta.get("subjects_per_minute")
    fig.suptitle(f"{meta['ok']} ok, {meta['failed']} failed (red) of {meta['n_subjects']}"
                 + (f"; {spm:.2f} subjects/min" if spm else ""), fontsize=10)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=80, format="png")
    plt.close(fig)


def _values(records, key):
    import numpy as np
    return np.array([np.nan if r.get(key) is None else float(r[key]) for r in records])


def _report_bars(plt, records):
    import numpy as np

    ids = [r["id"] for r in records]
    x = np.arange(len(ids))
    ok = np.array([written(r) for r in records], bool)
    fig, axes = plt.subplots(2, 2, figsize=(max(8, 0.45 * len(ids) + 4), 7.5))
    for ax, (key, title) in zip(axes.flat[:3], _REPORT_PANELS):
        v = _values(records, key)
        ax.bar(x[ok], np.nan_to_num(v[ok]), color="tab:blue")
        if key == "template_distance_median_vox":
            p95 = _values(records, "template_distance_p95_vox")
            ax.plot(x[ok], p95[ok], "k_", markersize=12, label="p95")
            ax.legend(loc="upper right", fontsize=7)
        for xi in x[~ok]:
            ax.axvline(xi, color="tab:red", alpha=0.3, lw=6)
        ax.set_title(title, fontsize=9)
    ax = axes.flat[3]
    bottom = np.zeros(len(ids))
    for st, col in zip(STAGE_COLUMNS, plt.cm.tab10.colors):
        v = np.array([(r["seconds"] or {}).get(st, 0.0) if written(r) else 0.0
                      for r in records])
        ax.bar(x, v, bottom=bottom, color=col, label=st)
        bottom += v
    ax.set_title("seconds per stage (reused: from the earlier run)", fontsize=9)
    ax.legend(fontsize=6, ncol=4, loc="upper right")
    for a in axes.flat:
        a.set_xticks(x)
        a.set_xticklabels(ids, rotation=60, ha="right", fontsize=6)
    return fig


def _report_aggregate(plt, records):
    import numpy as np

    ok = [r for r in records if written(r)]
    fig, axes = plt.subplots(2, 3, figsize=(15, 8))
    for ax, (key, title) in zip(axes.flat[:3], _REPORT_PANELS):
        v = _values(ok, key)
        v = v[np.isfinite(v)]
        if v.size:
            ax.hist(v, bins=min(50, max(5, int(np.sqrt(v.size)))), color="tab:blue")
            ax.axvline(np.median(v), color="k", lw=1, label=f"median {np.median(v):.3g}")
            ax.legend(loc="upper right", fontsize=7)
        ax.set_title(f"{title}: {v.size} subjects with outputs", fontsize=9)
        ax.set_ylabel("subjects")
    ax = axes.flat[3]
    p95 = _values(ok, "template_distance_p95_vox")
    p95 = p95[np.isfinite(p95)]
    if p95.size:
        ax.hist(p95, bins=min(50, max(5, int(np.sqrt(p95.size)))), color="tab:gray")
    ax.set_title("template distance, p95 (voxels)", fontsize=9)
    ax.set_ylabel("subjects")
    ax = axes.flat[4]
    fresh = [r for r in ok if not r["reused"]]
    data = [[(r["seconds"] or {}).get(st, 0.0) for r in fresh] for st in STAGE_COLUMNS]
    if fresh:
        ax.boxplot(data, showfliers=False)
        ax.set_xticks(range(1, len(STAGE_COLUMNS) + 1))
        ax.set_xticklabels(STAGE_COLUMNS, rotation=45, ha="right", fontsize=7)
    ax.set_title(f"seconds per stage, {len(fresh)} subjects flattened now", fontsize=9)
    ax = axes.flat[5]
    counts = {"ok": sum(r["status"] == "ok" and not r["reused"] for r in ok),
              "ok (reused)": sum(r["status"] == "ok" and bool(r["reused"]) for r in ok),
              "suspect": sum(r["status"] == "suspect" for r in ok),
              "failed": sum(not written(r) for r in records)}
    bars = ax.bar(list(counts), list(counts.values()),
                  color=["tab:blue", "tab:cyan", "tab:orange", "tab:red"])
    for b_, n in zip(bars, counts.values()):
        ax.annotate(str(n), (b_.get_x() + b_.get_width() / 2, b_.get_height()),
                    ha="center", va="bottom", fontsize=8)
    ax.set_title("subjects by status (failed ones: summary.csv, report.md)", fontsize=9)
    return fig


def _first_warning(rec, width=None):
    """``"warning: <first> (+N more)"`` (empty without warnings); with ``width``, the
    first warning is cut at a word boundary so that the whole fits in ``width``
    characters and the ``(+N more)`` count stays."""
    w = rec.get("warnings") or []
    if not w:
        return ""
    head, more = "warning: ", (f" (+{len(w) - 1} more)" if len(w) > 1 else "")
    first = _one_line(w[0])
    if width is not None:
        first = _shorten(first, max(width - len(head) - len(more), 8))
    return head + first + more


# Width of the error / warning column of the final table.
TABLE_NOTE_CHARS = 60


def format_table(records, meta, max_rows=30):
    """The final one-screen table (stdout).  ``distort frac`` is distortion above the
    minimum as a fraction (summary.csv's ``distortion_above_min``); errors and warnings
    are cut at a word boundary (``...``) to :data:`TABLE_NOTE_CHARS` characters, in full
    in summary.csv and report.md."""
    records = sorted(records, key=lambda r: r["id"])
    w = max([len(r["id"]) for r in records] + [2])
    head = (f"{'id':<{w}}  {'status':<7} {'dist med':>8} {'distort frac':>12} {'iters':>5} "
            f"{'tets':>6} {'sec':>6}  error / warning")
    lines = [head, "-" * len(head)]
    shown = records
    failed_first = sorted(records, key=lambda r: ("failed", "suspect", "ok").index(
        r["status"] if r["status"] in WRITTEN else "failed"))
    if len(records) > max_rows:
        shown = sorted(failed_first[:max_rows], key=lambda r: r["id"])
    for r in shown:
        f = lambda v, fmt: "" if v is None else format(v, fmt)  # noqa: E731
        note = (_shorten(r["error"], TABLE_NOTE_CHARS) if r["error"]
                else _first_warning(r, TABLE_NOTE_CHARS))
        lines.append(f"{r['id']:<{w}}  {r['status'] + ('*' if r['reused'] else ''):<7} "
                     f"{f(r['template_distance_median_vox'], '8.3f'):>8} "
                     f"{f(r['distortion_above_min'], '12.4f'):>12} "
                     f"{f(r['iterations'], 'd'):>5} {f(r['n_tets'], 'd'):>6} "
                     f"{f((r['seconds'] or {}).get('total'), '6.1f'):>6}  {note}")
    if len(records) > max_rows:
        lines.append(f"... {len(records) - max_rows} more rows in summary.csv")
    lines.append(_stats_line(meta))
    if meta.get("flattened"):
        lines.append("time per stage: " + ", ".join(
            f"{k} {100 * v:.0f}%" for k, v in meta["stage_share"].items() if v >= 0.005))
    return "\n".join(lines)


def reconcile(records, out, options):
    """The records as the subject folders now are: every ``ok`` record is checked against
    ``<out>/<id>`` (:func:`~torch_flatten.cohort_cache.subject_status` with the record's input hash) and its headline
    metrics, warnings, seconds and batch are read back from the folder's metrics.json, so
    the summary says what is on disk even if something rewrote a folder during the run.
    A folder that no longer holds this run's result turns its record ``failed``, with
    the reason.  Failed records are kept as they are."""
    fixed = []
    for r in records:
        if not written(r):
            fixed.append(r)
            continue
        sdir = os.path.join(out, r["id"])
        done, why, metrics = subject_status(sdir, {"input": r.get("input_sha256")}, options,
                                            r["id"] in options.swap_sides)
        r = dict(r)
        if not done:
            r.update(_headline({}))
            r.update(status="failed", out_dir="", warnings=[], reused=False,
                     error=f"{sdir}: the folder no longer holds this run's result "
                           f"({why}); was another run writing to this output folder? "
                           "Rerun the cohort")
        else:
            r.update(_headline(metrics))
            r["status"] = status_of(metrics)
            r["warnings"] = [str(w) for w in metrics.get("warnings") or []]
            sec = metrics.get("seconds")
            if isinstance(sec, dict):
                r["seconds"] = {k: float(v) for k, v in sec.items()
                                if isinstance(v, (int, float))}
            r["batch"] = ((metrics.get("cohort") or {}).get("batch") or {}).get("index",
                                                                               r["batch"])
        fixed.append(r)
    return fixed
