"""Flatten a whole cohort: the scheduling of one rank's subjects (process pool,
fixed batches, batched solve, finish), with progress lines.

The command line is :mod:`torch_flatten.cmdline.cohort` (``torch-flatten cohort``,
``scripts/flatten_cohort.py``; docs/cohort.md); the subjects come from
:mod:`torch_flatten.subjects`, resume and the mesh cache from
:mod:`torch_flatten.cohort_cache`, the summary from :mod:`torch_flatten.cohort_summary`.

How the work is laid out (one rank)
-----------------------------------
* CPU-bound stages (load, mask, meshing) run in a process pool of ``--workers``
  spawned processes (:func:`torch_flatten.cohort_cache.prepare_task`), each with one torch
  / BLAS thread.  Meshes are cached in ``<out>/.mesh_cache/`` keyed by the segmentation's
  content hash, label and target tet count: fTetWild is not reproducible, the cache makes
  reruns and resumed runs use the same mesh.
* The rank's sorted subjects are cut into fixed batches of ``--batch-size``; each batch is
  solved by one :func:`torch_flatten.flatten_batch` run on the device while the pool meshes
  the next ones, then every subject is resampled (on the device) and written
  (:func:`torch_flatten.pipeline.finish_subject`, staged folder renamed into place).
  Batches are fixed by position so that a resumed run solves exactly the same batches as
  an uninterrupted one (a batched solve differs from a single one at rounding level).
* Resume: a subject folder counts as done when every output of docs/outputs.md is present, its
  metrics.json parses and its ``cohort`` record matches the inputs' content hash and the
  result-affecting options (:func:`torch_flatten.cohort_cache.subject_status`); anything
  else is redone.
"""
from __future__ import annotations

import contextlib
import math
import os
import signal
import sys
import time

from .cohort_cache import (CohortOptions, PrepareResult, PrepareTask, cohort_record,
                           describe_error, mesh_cache_path, prepare_task, status_of,
                           subject_hashes, subject_status, warnings_caught, written)
from .cohort_summary import NOT_RUN, subject_record
from .subjects import shard

__all__ = ["run_cohort", "Progress", "PROG"]

PROG = "flatten_cohort"


# ---------------------------------------------------------------------------------------
# Worker side (spawned pool processes)
# ---------------------------------------------------------------------------------------
def _worker_init():
    """Pool worker: one thread for torch / BLAS (the pool is the parallelism), ignore
    SIGINT (the parent decides how to stop)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _die_with_parent()
    try:
        import torch
        torch.set_num_threads(1)
    except Exception:  # pragma: no cover
        pass


def _die_with_parent():
    """Linux: end this worker when the parent dies (a SIGKILLed run must not leave
    workers meshing for nobody).  Elsewhere a no-op: workers exit at their next task."""
    if not sys.platform.startswith("linux"):
        return
    try:
        import ctypes
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, signal.SIGKILL, 0, 0, 0)        # PR_SET_PDEATHSIG
        if os.getppid() == 1:                          # parent already gone
            os._exit(1)
    except Exception:  # pragma: no cover
        pass


# ---------------------------------------------------------------------------------------
# Progress
# ---------------------------------------------------------------------------------------
def _fmt_s(s):
    if s is None or not math.isfinite(s):
        return "--:--"
    s = int(round(s))
    return f"{s // 3600}:{s % 3600 // 60:02d}:{s % 60:02d}" if s >= 3600 else f"{s // 60}:{s % 60:02d}"


class Progress:
    """One line per finished subject on stderr with a bar, counts, elapsed and ETA."""

    def __init__(self, total, *, rank=0, world=1, quiet=False, stream=None):
        self.total, self.done, self.ok, self.failed, self.reused = total, 0, 0, 0, 0
        self.suspect = 0
        self.t0 = time.perf_counter()
        self.quiet = quiet
        self.stream = stream or sys.stderr
        self.prefix = f"[rank {rank}/{world}] " if world > 1 else ""
        self.processed = 0

    def note(self, msg):
        if not self.quiet:
            print(f"{self.prefix}{msg}", file=self.stream, flush=True)

    def update(self, rec):
        self.done += 1
        if rec["status"] == "ok":
            self.ok += 1
        elif rec["status"] == "suspect":
            self.suspect += 1
        else:
            self.failed += 1
        if rec.get("reused"):
            self.reused += 1
        else:
            self.processed += 1
        if self.quiet:
            return
        el = time.perf_counter() - self.t0
        todo = self.total - self.done
        rate = el / self.processed if self.processed else None
        eta = rate * todo if rate is not None else (0.0 if todo == 0 else None)
        width = 20
        fill = int(width * self.done / max(self.total, 1))
        bar = "#" * fill + "-" * (width - fill)
        s = rec.get("seconds") or {}
        what = ("reused" if rec.get("reused") else
                f"{rec['status']} {s.get('total', 0.0):.1f}s" if rec["status"] == "ok"
                else f"SUSPECT {s.get('total', 0.0):.1f}s" if rec["status"] == "suspect"
                else "FAILED")
        err = f": {rec['error'][:80]}" if not written(rec) else ""
        print(f"{self.prefix}[{bar}] {self.done:>{len(str(self.total))}}/{self.total} "
              f"{rec['id']} {what}{err} | {self.ok} ok, "
              + (f"{self.suspect} suspect, " if self.suspect else "")
              + f"{self.failed} failed | elapsed "
              f"{_fmt_s(el)}, ETA {_fmt_s(eta)}", file=self.stream, flush=True)
        if written(rec) and not rec.get("reused"):
            for w in rec.get("warnings") or []:
                print(f"{self.prefix}  {rec['id']}: warning: {w}", file=self.stream, flush=True)


# ---------------------------------------------------------------------------------------
# Scheduling
# ---------------------------------------------------------------------------------------
class _Stop:
    """SIGINT: the first one asks for a clean stop after the subject being written, a
    second one interrupts at once."""

    def __init__(self):
        self.requested = False
        self._old = None

    def __enter__(self):
        import threading
        if threading.current_thread() is threading.main_thread():
            self._old = signal.signal(signal.SIGINT, self._handler)
        return self

    def _handler(self, signum, frame):
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True
        print(f"{PROG}: interrupted: stopping after the subject being written (Ctrl-C "
              "again to stop at once)", file=sys.stderr, flush=True)

    def __exit__(self, *exc):
        if self._old is not None:
            signal.signal(signal.SIGINT, self._old)
        return False


@contextlib.contextmanager
def _single_thread_env():
    """Spawned pool workers inherit these: one BLAS / OpenMP thread each."""
    keys = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")
    old = {k: os.environ.get(k) for k in keys}
    os.environ.update({k: "1" for k in keys})
    try:
        yield
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


class _Preparer:
    """Runs :func:`~torch_flatten.cohort_cache.prepare_task` in order, inline (``workers=0``) or in a spawned process
    pool that keeps at most ``window`` subjects ahead of the consumer.  A worker that
    dies (a crash in fTetWild) breaks the pool: a fresh pool is made and unfinished
    subjects are retried once; a subject that breaks the pool twice fails."""

    def __init__(self, tasks, workers, window):
        self.tasks = list(tasks)
        self.workers = int(workers)
        self.window = max(int(window), 1)
        self.next = 0
        self.futures = {}
        self.crashes = {}
        self.pool = None
        self._env = None

    def __enter__(self):
        if self.workers > 0 and self.tasks:
            self._env = _single_thread_env()
            self._env.__enter__()
            self._new_pool()
        return self

    def _new_pool(self):
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor
        self.pool = ProcessPoolExecutor(max_workers=min(self.workers, len(self.tasks)),
                                        mp_context=mp.get_context("spawn"),
                                        initializer=_worker_init)

    def _fill(self, upto):
        while self.pool is not None and self.next < len(self.tasks) and (
                self.next <= upto or len(self.futures) < self.window):
            i = self.next
            self.futures[i] = self.pool.submit(prepare_task, self.tasks[i])
            self.next += 1

    def get(self, i):
        """The result of task ``i`` (tasks are consumed in increasing order)."""
        if self.pool is None:
            return prepare_task(self.tasks[i])
        from concurrent.futures.process import BrokenProcessPool
        while True:
            self._fill(i)
            fut = self.futures[i]
            try:
                out = fut.result()
                del self.futures[i]
                self._fill(i)
                return out
            except BrokenProcessPool:
                pending = sorted(self.futures)
                ok = {j for j in pending if self._finished_ok(self.futures[j])}
                for j in pending:
                    if j not in ok:
                        self.crashes[j] = self.crashes.get(j, 0) + 1
                with contextlib.suppress(Exception):
                    self.pool.shutdown(wait=False, cancel_futures=True)
                keep = {j: f for j, f in self.futures.items() if j in ok}
                self.futures = keep
                self._new_pool()
                for j in pending:
                    if j in keep:
                        continue
                    if self.crashes.get(j, 0) >= 2:
                        from concurrent.futures import Future
                        f = Future()
                        f.set_result(PrepareResult(
                            self.tasks[j].id, False,
                            error="the worker process died while preparing this subject "
                                  "(crash in meshing?)"))
                        self.futures[j] = f
                    else:
                        self.futures[j] = self.pool.submit(prepare_task, self.tasks[j])

    @staticmethod
    def _finished_ok(f):
        return f.done() and not f.cancelled() and f.exception() is None

    def cancel(self):
        if self.pool is not None:
            for f in self.futures.values():
                f.cancel()
            self.pool.shutdown(wait=False, cancel_futures=True)
            self.pool = None

    def __exit__(self, *exc):
        if self.pool is not None:
            self.pool.shutdown(wait=True, cancel_futures=True)
            self.pool = None
        if self._env is not None:
            self._env.__exit__(None, None, None)
        return False


def run_cohort(subjects, out, options=None, *, device="cpu", workers=0, batch_size=4,
               resume=True, rank=0, world_size=1, quiet=False, progress=None):
    """Flatten this rank's share of ``subjects`` into ``out`` (one folder per subject).

    Parameters
    ----------
    subjects : all subjects of the cohort (:func:`torch_flatten.subjects.discover`);
        this call handles ``shard(subjects, rank, world_size)``.
    out : output folder.
    options : :class:`~torch_flatten.cohort_cache.CohortOptions`.
    device : solver / resampling device.
    workers : process-pool size for the CPU-bound stages (0: in this process).
    batch_size : subjects per :func:`torch_flatten.flatten_batch` solve (fixed batches by
        position).
    resume : skip subjects whose outputs are complete and match
        (:func:`~torch_flatten.cohort_cache.subject_status`).

    Returns
    -------
    dict with ``records`` (one per subject of the shard, sorted by id), ``wall_seconds``,
    ``processed`` (subjects run now, not reused), ``interrupted``.
    """
    from .flatten import flatten_batch
    from .pipeline import finish_subject

    options = options or CohortOptions()
    out = os.path.abspath(out)
    batch_size = max(int(batch_size), 1)
    mine = shard(subjects, rank, world_size)
    prog = progress or Progress(len(mine), rank=rank, world=world_size, quiet=quiet)
    t_start = time.perf_counter()
    records = {}
    solver_opts = dict(options.solver_options)

    # ---- hashes (threads: hashlib and zlib release the GIL) and resume state ---------
    from concurrent.futures import ThreadPoolExecutor

    def _hash(s):
        try:
            return s.id, subject_hashes(s), None
        except Exception as exc:
            return s.id, None, describe_error(exc)

    with ThreadPoolExecutor(max(1, min(4, workers or 1))) as tp:
        hashed = {sid: (h, e) for sid, h, e in tp.map(_hash, mine)}
    state = {}
    for s in mine:
        h, err = hashed[s.id]
        if err is not None:
            records[s.id] = subject_record(s, "failed", error=err, rank=rank)
            state[s.id] = "failed"
            continue
        sdir = os.path.join(out, s.id)
        done, why, metrics = (subject_status(sdir, h, options, s.id in options.swap_sides)
                              if resume else (False, "", None))
        if done:
            batch = (metrics.get("cohort") or {}).get("batch", {}).get("index")
            records[s.id] = subject_record(s, status_of(metrics), metrics=metrics,
                                           seconds=metrics.get("seconds"), reused=True,
                                           rank=rank, batch=batch, out=out)
            state[s.id] = "done"
        else:
            state[s.id] = "todo"
    batches = [mine[i:i + batch_size] for i in range(0, len(mine), batch_size)]
    # Which subjects must be prepared: every valid member of a batch with work left (done
    # members too: the batch must be solved exactly as an uninterrupted run solves it).
    tasks, task_of = [], {}
    for b in batches:
        if not any(state[s.id] == "todo" for s in b):
            continue
        for s in b:
            if state[s.id] == "failed":
                continue
            h = hashed[s.id][0]
            cache = mesh_cache_path(out, h, options)
            fallback = os.path.join(out, s.id, "mesh.npz") if state[s.id] == "done" else None
            if state[s.id] == "done" and not os.path.isfile(cache) and not (
                    fallback and os.path.isfile(fallback)):
                continue                     # cannot reproduce its mesh: leave it out
            task_of[s.id] = len(tasks)
            tasks.append(PrepareTask(
                s.id, s.seg, s.image, options, cache, fallback,
                # fTetWild threads itself; pool workers get one thread each.
                {"num_threads": 1} if workers > 0 and options.mesher == "ftetwild" else {},
                landmark=s.landmark))
    for s in mine:                           # reused / failed-early show up at once
        if state[s.id] != "todo" and s.id in records:
            prog.update(records[s.id])
    n_todo = sum(v == "todo" for v in state.values())
    prog.note(f"{len(mine)} subjects on this rank: {n_todo} to do, "
              f"{sum(v == 'done' for v in state.values())} already done, "
              f"{len(batches)} batch(es) of <= {batch_size}; {workers} worker process(es); "
              f"device {device}")
    interrupted = False
    window = max(workers, 1) + batch_size
    with _Stop() as stop, _Preparer(tasks, workers, window) as prep:
        for bi, b in enumerate(batches):
            if stop.requested:
                interrupted = True
                break
            members = [s for s in b if s.id in task_of]
            if not any(state[s.id] == "todo" for s in members):
                continue
            got = []
            for s in members:
                r = prep.get(task_of[s.id])
                for note in r.notes:
                    print(f"{getattr(prog, 'prefix', '')}{PROG}: {s.id}: warning: {note}",
                          file=getattr(prog, "stream", sys.stderr), flush=True)
                if r.ok:
                    got.append((s, r.prepared))
                elif state[s.id] == "todo":
                    rec = subject_record(s, "failed", error=r.error, rank=rank, batch=bi,
                                         seconds={"prepare": r.seconds})
                    records[s.id] = rec
                    state[s.id] = "failed"
                    prog.update(rec)
            if not got:
                continue
            results, solve_err, t_solve = _solve(got, options, solver_opts, device,
                                                 flatten_batch)
            tets_total = sum(len(p.tets) for _, p in got) or 1
            for (s, p), res in zip(got, results):
                if state[s.id] != "todo":
                    continue
                if stop.requested:
                    interrupted = True
                    break
                if isinstance(res, BaseException) or res is None:
                    err = solve_err.get(s.id, "solver failed")
                    rec = subject_record(s, "failed", error=err, rank=rank, batch=bi,
                                         seconds=p.seconds)
                else:
                    rec = _finish(s, p, res, out, options, device, hashed[s.id][0], bi,
                                  [m.id for m, _ in got], t_solve * len(p.tets) / tets_total,
                                  t_solve, rank, finish_subject)
                records[s.id] = rec
                state[s.id] = rec["status"]
                prog.update(rec)
            if interrupted:
                break
        if interrupted or stop.requested:
            prep.cancel()
    interrupted = False
    for s in mine:
        if s.id not in records:            # only after a stop request
            records[s.id] = subject_record(s, "failed", error=NOT_RUN, rank=rank)
            interrupted = True
        h = hashed[s.id][0]
        records[s.id]["input_sha256"] = h["input"] if h else None     # for reconcile()
    return {"records": [records[s.id] for s in mine],
            "wall_seconds": time.perf_counter() - t_start,
            "processed": sum(1 for r in records.values() if not r["reused"]
                             and r["error"] != NOT_RUN),
            "interrupted": interrupted}


def _solve(got, options, solver_opts, device, flatten_batch):
    """One flatten_batch over the prepared subjects; if it fails, each alone (so one bad
    mesh fails alone).  Returns (results list, errors by id, seconds)."""
    t0 = time.perf_counter()
    errors = {}
    inputs = [{**p.solver_input(), "swap_sides": s.id in options.swap_sides} for s, p in got]
    try:
        results = flatten_batch(inputs, lam=options.lam, device=device, **solver_opts)
    except Exception:
        if len(got) == 1:
            results = [None]
            errors[got[0][0].id] = describe_error(sys.exc_info()[1])
        else:
            results = []
            for (s, _), inp in zip(got, inputs):
                try:
                    results.append(flatten_batch([inp], lam=options.lam, device=device,
                                                 **solver_opts)[0])
                except Exception as exc:
                    results.append(None)
                    errors[s.id] = describe_error(exc)
    return results, errors, time.perf_counter() - t0


def _finish(s, p, res, out, options, device, hashes, bi, member_ids, share, t_batch, rank,
            finish_subject):
    sdir = os.path.join(out, s.id)
    extra = {"cohort": cohort_record(hashes, options, sid=s.id,
                                     swap=s.id in options.swap_sides,
                                     batch={"index": bi, "members": member_ids,
                                            "solve_seconds": t_batch})}
    try:
        if os.path.islink(sdir):
            raise ValueError(f"{sdir}: subject folder is a symbolic link; refusing to write")
        force = os.path.isdir(sdir)
        with warnings_caught():     # they are in metrics["warnings"]; Progress shows them
            out_ = finish_subject(p, res, sdir, device=device, voxel_size=options.voxel_size,
                                  force=force, preview=options.preview, solve_seconds=share,
                                  extra_metrics=extra,
                                  swap_hint=f"rerun the cohort with --swap-sides {s.id}")
        return subject_record(s, status_of(out_["metrics"]), metrics=out_["metrics"],
                              seconds=out_["seconds"], rank=rank, batch=bi, out=out)
    except Exception as exc:
        return subject_record(s, "failed", error=describe_error(exc), rank=rank,
                              batch=bi, seconds=p.seconds)
