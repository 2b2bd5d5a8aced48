"""docs/layout.md names every module of the package (a new module gets a line there)."""
import os
import re

import torch_flatten

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_layout_doc_lists_every_module():
    pkg = os.path.dirname(torch_flatten.__file__)
    modules = set()
    for folder, _, files in os.walk(pkg):
        rel = os.path.relpath(folder, pkg)
        if "__pycache__" in rel:
            continue
        for f in files:
            if f.endswith(".py") and not (f == "__init__.py" and rel != "."):
                modules.add(f if rel == "." else f"{rel}/{f}")
    with open(os.path.join(ROOT, "docs", "layout.md")) as fh:
        named = {n for n in re.findall(r"`([\w/]+\.py)`", fh.read())
                 if not n.startswith("scripts/")}
    assert modules - {"__init__.py"} <= named, sorted(modules - named)
    assert named <= modules, sorted(named - modules)      # no module the package lacks


def test_cuda_registrations_match_the_cpu_only_list():
    # scripts/gpu_check.sh requires a CUDA kernel for every name in _ext.KERNELS except
    # _ext.CPU_ONLY_KERNELS: the .cu sources must register exactly those.
    from pathlib import Path

    from torch_flatten import _ext
    root = Path(__file__).resolve().parents[1] / "csrc"
    impl = re.compile(r'm\.impl\("(\w+)"')
    cuda = {n for f in root.rglob("*.cu") for n in impl.findall(f.read_text())}
    cpu = {n for f in root.rglob("*_cpu.cpp") for n in impl.findall(f.read_text())}
    assert cpu == set(_ext.KERNELS)
    assert cuda == set(_ext.KERNELS) - set(_ext.CPU_ONLY_KERNELS)
