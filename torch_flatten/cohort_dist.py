"""What the ranks of one cohort run share: torch.distributed barriers (gloo), the
per-rank record files, the one lock per output folder, and the clean-up of staging
folders that killed runs left in it.

Only barriers and two small broadcasts cross ranks; the subjects each rank runs are
fixed by :func:`torch_flatten.subjects.shard`.
"""
from __future__ import annotations

import contextlib
import json
import os
import re
import time

from .errors import InputError
from .subjects import STATE_DIR

__all__ = ["dist_env", "Dist", "rank_file", "LOCK_FILE", "out_lock", "check_job_lock",
           "clean_stale_staging"]


def dist_env():
    """``(world, rank, local_rank, local_world)`` from torchrun's environment (1, 0, 0, 1
    without it)."""
    world = int(os.environ.get("WORLD_SIZE", "1") or 1)
    rank = int(os.environ.get("RANK", "0") or 0)
    local = int(os.environ.get("LOCAL_RANK", "0") or 0)
    local_world = int(os.environ.get("LOCAL_WORLD_SIZE", "1") or 1)
    return world, rank, local, local_world


class Dist:
    """torch.distributed with gloo when WORLD_SIZE > 1 (only barriers are needed, and
    gloo's CPU barrier works the same on GPU nodes without tying up NCCL), else no-op."""

    def __init__(self, timeout_s):
        self.world, self.rank, self.local_rank, self.local_world = dist_env()
        self.timeout_s = timeout_s
        self.on = False

    def __enter__(self):
        if self.world > 1:
            import datetime

            import torch.distributed as dist
            if not dist.is_initialized():
                dist.init_process_group("gloo", timeout=datetime.timedelta(seconds=self.timeout_s))
            self.on = True
        return self

    def barrier(self):
        if self.on:
            import torch.distributed as dist
            dist.barrier()

    def __exit__(self, *exc):
        if self.on:
            import torch.distributed as dist
            with contextlib.suppress(Exception):
                dist.destroy_process_group()
        return False


def rank_file(out, rank, world) -> str:
    """Where a rank writes its records for rank 0 to merge."""
    return os.path.join(out, STATE_DIR, f"rank{rank:04d}-of-{world:04d}.json")


LOCK_FILE = ".lock"


def _holder_text(fh):
    with contextlib.suppress(OSError, ValueError):
        os.lseek(fh, 0, os.SEEK_SET)
        info = json.loads(os.read(fh, 4096).decode("utf-8", "replace") or "{}")
        if isinstance(info, dict) and info:
            return (f"pid {info.get('pid')} on host {info.get('host')}, "
                    f"{info.get('world_size', 1)} rank(s), started {info.get('started')}")
    return "holder unknown"


@contextlib.contextmanager
def out_lock(out, dist=None):
    """Hold ``<out>/.lock`` for the whole run: one lock per output folder, whatever the
    world size, so a plain run and a torchrun job (or two jobs) never share ``out``.

    Rank 0 takes an exclusive ``flock`` (it dies with the process, so a killed run
    leaves nothing held) and writes a holder record with a random job token.  Every rank
    then learns through one broadcast whether rank 0 got it (no rank waits on a rank
    that gave up) and the other ranks check that the lock file names their job's token.
    Raises :class:`InputError` naming the folder and the holder.
    """
    import fcntl
    import socket

    world = dist.world if dist is not None else 1
    rank = dist.rank if dist is not None else 0
    path = os.path.join(out, LOCK_FILE)
    fh = None
    problem, token = None, None
    try:
        if rank == 0:
            fh = os.open(path, os.O_RDWR | os.O_CREAT, 0o666)   # no truncation: the holder
            try:                                                # record stays readable
                fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                problem = (f"another cohort run is using this output folder "
                           f"({_holder_text(fh)}); wait for it to end or choose another "
                           "--out")
            else:
                token = os.urandom(8).hex()
                rec = json.dumps({"pid": os.getpid(), "host": socket.gethostname(),
                                  "world_size": world, "token": token,
                                  "started": time.strftime("%Y-%m-%d %H:%M:%S")})
                os.ftruncate(fh, 0)
                os.pwrite(fh, rec.encode(), 0)
        if world > 1 and dist is not None and dist.on:
            import torch.distributed as tdist
            box = [problem, token]
            tdist.broadcast_object_list(box, src=0)
            problem, token = box
            if rank != 0 and problem is None:
                problem = check_job_lock(path, token)
            # Every rank must agree before any of them starts work.
            seen = [None] * world
            tdist.all_gather_object(seen, problem)
            problem = problem or next((p for p in seen if p), None)
        if problem is not None:
            raise InputError(out, problem)
        yield
    finally:
        if fh is not None:
            os.close(fh)         # releases the flock


def check_job_lock(path, token):
    """A non-zero rank: is ``path`` the lock rank 0 of this job holds?"""
    try:
        with open(path) as f:
            info = json.load(f)
    except (OSError, ValueError) as exc:
        return f"cannot read the lock file {path} ({exc}); is --out on a shared file system?"
    if not isinstance(info, dict) or info.get("token") != token:
        return (f"the lock file {path} is not held by this job's rank 0; is --out the same "
                "shared folder on every node?")
    return None


# Staged folders of outputs.staged_output_dir: ".<id>.partial-XXXXXXXX" (tempfile.mkdtemp
# adds 8 characters) and ".<id>.old-XXXXXXXX" (the previous result during the swap).
_STAGE_RE = re.compile(r"^\.(?P<id>[A-Za-z0-9._-]+)\.(?P<kind>partial|old)-[a-z0-9_]{8}$")


def _owned_by_live_process_here(folder):
    """True when ``folder`` carries the owner file of ``outputs.staged_output_dir`` and it
    names a live process of this host (a writer outside the cohort lock, such as a
    ``torch-flatten`` run into ``<out>/<id>``)."""
    import socket

    from . import outputs
    owner = getattr(outputs, "OWNER_FILE", None)
    gone = getattr(outputs, "_owner_gone", None)
    if owner is None or gone is None:
        return False
    try:
        with open(os.path.join(folder, owner)) as fh:
            host = json.load(fh).get("host")
    except (OSError, ValueError, AttributeError):
        return False
    return host == socket.gethostname() and not gone(folder)


def clean_stale_staging(out):
    """Remove staging folders that killed runs left in ``out``; call with ``out``'s lock
    held: then no cohort run can be writing, so only a folder whose owner file names a
    live process of this host is kept.  Only folders directly in ``out`` and named by
    :data:`_STAGE_RE` are touched (never links, files, or anything deeper).  An ``.old-``
    folder whose subject folder is missing (killed between the two renames of the swap)
    holds the previous complete result: it is put back instead.  Returns the names
    removed or put back."""
    import shutil

    from . import outputs
    owner = getattr(outputs, "OWNER_FILE", None)
    done = []
    try:
        names = sorted(os.listdir(out))
    except OSError:
        return done
    for name in names:
        m = _STAGE_RE.match(name)
        path = os.path.join(out, name)
        if m is None or os.path.islink(path) or not os.path.isdir(path) \
                or _owned_by_live_process_here(path):
            continue
        dest = os.path.join(out, m["id"])
        if m["kind"] == "old" and not os.path.lexists(dest):
            try:
                if owner:
                    with contextlib.suppress(FileNotFoundError):
                        os.unlink(os.path.join(path, owner))
                os.replace(path, dest)
                done.append(name)
                continue
            except OSError:
                pass
        shutil.rmtree(path, ignore_errors=True)
        if not os.path.lexists(path):
            done.append(name)
    return done
