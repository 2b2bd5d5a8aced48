"""Session fixture shared by tests/test_cohort.py and tests/test_data.py (loaded with
``pytest_plugins``): one small phantom cohort flattened once with the cohort runner."""
import time

import pytest

from torch_flatten.cmdline.cohort import main

N = 3
OPTS = ["--tets", "800", "--max-iter", "150", "--batch-size", "2", "--quiet"]


@pytest.fixture(scope="session")
def ref(tmp_path_factory):
    from torch_flatten.phantoms import make_cohort

    tmp = tmp_path_factory.mktemp("cohort")
    inp = str(tmp / "in")
    rows = make_cohort(inp, n=N, size="demo")
    out = str(tmp / "ref")
    t0 = time.perf_counter()
    rc = main([inp, "--out", out, "--workers", "2", *OPTS])
    return {"in": inp, "out": out, "rc": rc, "rows": rows, "tmp": tmp,
            "ids": sorted(r["id"] for r in rows), "seconds": time.perf_counter() - t0}
