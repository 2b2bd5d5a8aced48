"""One BLAS thread while the library works (torch_flatten.threads).

Read back through threadpoolctl's own view of the loaded BLAS libraries: capped inside
flatten_mesh (its side labels and its solve), relax and FlipFreeGD.step; the limits found
before come back after, also when two threads' calls overlap.
"""
import threading

import numpy as np
import pytest
import scipy.sparse.linalg  # noqa: F401  (loads SciPy's BLAS, as the library does)
import torch
from threadpoolctl import threadpool_info, threadpool_limits

import torch_flatten as tf
from torch_flatten import flatten as flatten_module
from torch_flatten.energy import FlattenEnergy
from torch_flatten.phantoms import curved_slab_mesh
from torch_flatten.threads import one_blas_thread


def blas_threads():
    """Threads of each BLAS library loaded, as threadpoolctl reads them."""
    return [i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"]


@pytest.fixture
def two_blas_threads():
    """Start from two BLAS threads, whatever the environment set."""
    if not blas_threads():
        pytest.skip("no BLAS library visible to threadpoolctl")
    with threadpool_limits(limits=2, user_api="blas"):
        assert set(blas_threads()) == {2}
        yield


@pytest.fixture(scope="module")
def slab():
    v, t, _ = curved_slab_mesh(semi_axes=(20.0, 12.0), half_thickness=5.0, spacing=5.0,
                               layers=2)
    return v, t


def test_the_cap_holds_inside_and_lifts_after(two_blas_threads):
    with one_blas_thread():
        assert set(blas_threads()) == {1}
        with one_blas_thread():
            assert set(blas_threads()) == {1}
        assert set(blas_threads()) == {1}          # the inner exit does not lift it
    assert set(blas_threads()) == {2}


def _limits_set_in_a_thread_apply():
    """Whether a BLAS limit set from a thread other than the main one takes effect: with
    some OpenBLAS builds (libscipy_openblas 0.3.31 here) it does not once the main
    thread has set one, so threadpoolctl cannot observe the cap from such a thread."""
    from threadpoolctl import ThreadpoolController
    got = []

    def probe():
        limiter = ThreadpoolController().select(user_api="blas").limit(limits=1)
        got.append(set(blas_threads()))
        limiter.restore_original_limits()
    t = threading.Thread(target=probe)
    t.start(), t.join(10)
    return got == [{1}]


def _overlap(read):
    """Thread A enters the cap, B enters, A leaves while B still runs, then B leaves:
    ``read()`` as A is inside and as B is inside after A left."""
    a_in, b_in, a_out, b_check = (threading.Event() for _ in range(4))
    seen = {}

    def a():
        with one_blas_thread():
            seen["a_in"] = read()
            a_in.set()
            b_in.wait(10)
        a_out.set()

    def b():
        a_in.wait(10)
        with one_blas_thread():
            b_in.set()
            a_out.wait(10)
            seen["b_after_a_left"] = read()
        b_check.set()

    ta, tb = threading.Thread(target=a), threading.Thread(target=b)
    ta.start(), tb.start()
    ta.join(10), tb.join(10)
    assert b_check.is_set()
    return seen


def test_overlapping_threads_restore_the_limits_found_before(two_blas_threads):
    # B must still be capped after A left, and the two threads found before must come
    # back at the end.
    if not _limits_set_in_a_thread_apply():
        pytest.skip("this BLAS ignores a limit set from a non-main thread (the counting "
                    "itself is checked with a stand-in controller below)")
    seen = _overlap(lambda: set(blas_threads()))
    assert seen["b_after_a_left"] == {1}
    assert set(blas_threads()) == {2}


class _StandInController:
    """Records the cap as ``one_blas_thread`` sets and lifts it (threadpoolctl's
    ``limit`` / ``restore_original_limits``), independently of the BLAS build."""

    def __init__(self):
        self.capped, self.limits, self.restores = False, 0, 0

    def limit(self, limits):
        assert limits == 1 and not self.capped        # never set twice over
        self.capped, self.limits = True, self.limits + 1
        outer = self

        class Limiter:
            def restore_original_limits(self):
                outer.capped, outer.restores = False, outer.restores + 1
        return Limiter()


def test_overlapping_threads_share_one_cap(monkeypatch):
    """The same overlap as above against a stand-in controller: one cap set by the first
    body in, kept while B runs after A left, lifted once by the last body out."""
    from torch_flatten import threads
    ctl = _StandInController()
    monkeypatch.setattr(threads, "_controller", ctl)
    assert _overlap(lambda: ctl.capped) == {"a_in": True, "b_after_a_left": True}
    assert not ctl.capped and ctl.limits == 1 and ctl.restores == 1
    with one_blas_thread():                            # and again from the start
        assert ctl.capped
    assert not ctl.capped and ctl.limits == 2 and ctl.restores == 2


def test_an_exception_lifts_the_cap(two_blas_threads):
    with pytest.raises(RuntimeError):
        with one_blas_thread():
            raise RuntimeError("boom")
    assert set(blas_threads()) == {2}


def test_flatten_mesh_labels_and_solves_on_one_blas_thread(two_blas_threads, slab,
                                                           monkeypatch):
    seen = {"labels": [], "solve": []}
    label_sides = flatten_module.label_sides

    def spy(*args, **kwargs):
        seen["labels"].append(set(blas_threads()))
        return label_sides(*args, **kwargs)

    monkeypatch.setattr(flatten_module, "label_sides", spy)
    r = tf.flatten_mesh(*slab, voxel_size=2.0,
                        callback=lambda it, x, opt: seen["solve"].append(set(blas_threads())))
    assert r.converged and r.metrics["flipped_tets"] == 0
    assert seen["labels"] == [{1}]
    assert seen["solve"] and all(s == {1} for s in seen["solve"])
    assert set(blas_threads()) == {2}


def test_relax_and_a_bare_optimizer_step_run_on_one_blas_thread(two_blas_threads, slab,
                                                               monkeypatch):
    v, t = slab
    seen = []
    run = flatten_module._run

    def spy(*args, **kwargs):
        seen.append(set(blas_threads()))
        return run(*args, **kwargs)

    monkeypatch.setattr(flatten_module, "_run", spy)
    r = tf.relax(v * np.array([1.2, 0.9, 1.0]), t, v, tol=1e-6, max_iter=50)
    assert seen == [{1}] and r.energy < 6.5
    assert set(blas_threads()) == {2}

    # FlipFreeGD used directly, with the Newton direction (its preconditioner's set-up
    # in the constructor, its solves in step): the closure runs inside step().
    e = FlattenEnergy.concatenate([{"rest": v, "tets": t,
                                    "tet_weight": np.full(len(t), 1.0 / len(t)),
                                    "target": np.where(v[:, 2] > 0, 1.0, -1.0),
                                    "vert_weight": np.full(len(v), 1.0 / len(v))}])
    x = e.rest.clone().requires_grad_(True)
    opt = tf.FlipFreeGD([x], e.tets, "newton", energy=e)
    assert set(blas_threads()) == {2}
    inside = []

    def closure():
        inside.append(set(blas_threads()))
        if torch.is_grad_enabled():
            val, x.grad = e.energy_and_grad(x.detach())
            return val
        return e(x)

    before = float(e(x.detach()))
    opt.step(closure)
    assert inside and all(s == {1} for s in inside)
    assert float(e(x.detach())) < before
    assert set(blas_threads()) == {2}


def test_without_threadpoolctl_the_solve_runs_uncapped(slab, monkeypatch):
    import builtins
    import torch_flatten.threads as threads
    real_import = builtins.__import__

    def no_threadpoolctl(name, *args, **kwargs):
        if name == "threadpoolctl":
            raise ImportError("No module named 'threadpoolctl'")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(threads, "_controller", None)
    monkeypatch.setattr(builtins, "__import__", no_threadpoolctl)
    before = blas_threads()
    r = tf.flatten_mesh(*slab, voxel_size=2.0)
    assert r.converged and r.metrics["flipped_tets"] == 0
    assert threads._controller is False and threads._depth == 0
    monkeypatch.setattr(builtins, "__import__", real_import)
    assert blas_threads() == before


@pytest.mark.slow
def test_flatten_mesh_does_not_depend_on_the_blas_thread_count(two_blas_threads):
    # Above about 200k rows OpenBLAS splits a matrix-vector product (the volume-weighted
    # centroid of template_frame) over its threads, which changes its rounding: before
    # the cap this map differed in the last bits between one and two BLAS threads.
    v, t, truth = curved_slab_mesh(semi_axes=(60.0, 40.0), half_thickness=9.0, spacing=1.1,
                                   layers=5)
    assert len(t) > 180_000
    runs = []
    for n in (1, 2):
        with threadpool_limits(limits=n, user_api="blas"):
            r = tf.flatten_mesh(v, t, labels=truth["labels"], voxel_size=3.0, max_iter=1)
        runs.append(np.asarray(r.verts))
    assert np.array_equal(runs[0], runs[1])
