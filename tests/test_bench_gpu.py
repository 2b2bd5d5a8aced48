"""scripts/bench_gpu.py, the GPU measurements prepared for a short device lease, on the CPU
at tiny sizes: every part runs, and its figures are consistent with what it solved."""
import json
import os
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.mark.slow
def test_bench_gpu_runs_every_part_on_the_cpu(tmp_path):
    out = tmp_path / "out"
    cmd = [sys.executable, os.path.join(ROOT, "scripts", "bench_gpu.py"), "--device", "cpu",
           "--out", str(out), "--batch", "2", "--subject-size", "3k", "--scale-size", "3k",
           "--kernel-sizes", "2000", "--cohort", "1"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    res = json.loads((out / "bench_gpu.json").read_text())["results"]
    assert set(res) == {"kernels", "batch", "scale", "cohort"}
    assert not any("error" in r for r in res.values())
    batch = res["batch"]["value"]
    assert {(r["dtype"], r["subjects"]) for r in batch} == {
        ("float32", 1), ("float32", 2), ("float64", 1), ("float64", 2)}
    for r in batch:
        assert r["converged"] and r["flipped"] == 0
        assert r["subjects_per_minute"] == pytest.approx(60.0 * r["subjects"] / r["seconds"])
    two = [r for r in batch if r["subjects"] == 2]
    one = [r for r in batch if r["subjects"] == 1]
    assert all(b["tets"] > a["tets"] for a, b in zip(one, two))
    scale = res["scale"]["value"]["rows"][0]
    assert scale["converged"] and scale["flipped"] == 0
    cohort = res["cohort"]["value"]
    assert cohort["rc"] == 0 and cohort["ok"] == 1
    assert sum(cohort["stage_share"].values()) == pytest.approx(1.0)
    assert "## batch" in (out / "bench_gpu.md").read_text()


def test_bench_gpu_refuses_bad_arguments(tmp_path):
    script = os.path.join(ROOT, "scripts", "bench_gpu.py")
    for args, msg in ((["--parts", "kernels,nope"], "unknown parts"),
                      (["--batch", "0"], "--batch and --cohort must be >= 1")):
        proc = subprocess.run([sys.executable, script, "--device", "cpu", "--out",
                               str(tmp_path / "o"), *args], capture_output=True, text=True,
                              timeout=120)
        assert proc.returncode == 2 and msg in proc.stderr
        assert not (tmp_path / "o").exists()
