#!/usr/bin/env python
"""Compile-check the CUDA sources of torch_flatten._C with nvcc (no GPU needed).

Every ``csrc/**/*.cu`` is compiled with ``nvcc -c`` (host and device code, real SASS for
the architectures in ``--arch``) against torch's own headers, its
``TORCH_LIBRARY_IMPL(torch_flatten_C, CUDA, m)`` registrations included (each ``m.impl``
infers the kernel's schema from its C++ signature at compile time; a signature that does
not match the ``m.def`` of ``csrc/ext.cpp`` fails only when the library loads).  The .cpp
files are compiled by the ordinary CPU build.  Nothing is linked or run.

A CPU-only torch wheel ships the ATen/c10 CUDA headers except one file generated at
torch's build time, ``c10/cuda/impl/cuda_cmake_macros.h`` (a single
``#define C10_CUDA_BUILD_SHARED_LIBS``); when it is missing this script writes that
one-line stand-in into a temporary include folder and says so.  The kernels include
``c10/cuda/CUDAStream.h`` rather than ``ATen/cuda/CUDAContext.h`` so that they do not need
the cuBLAS/cuSPARSE/cuSOLVER headers that a bare toolkit may lack.

Exit status: 0 when everything compiled or when nvcc is absent (the check is skipped, with
a message); 1 when a compilation failed.

Usage: ``python scripts/check_cuda_compile.py [--arch 80,90] [-j N] [--keep DIR] [-v]``
"""
from __future__ import annotations

import argparse
import glob
import os
import shutil
import subprocess
import sys
import sysconfig
import tempfile
from concurrent.futures import ThreadPoolExecutor

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CSRC = os.path.join(ROOT, "csrc")

_CMAKE_MACROS = """#pragma once
// Stand-in for the file that torch generates at build time (absent from CPU-only wheels);
// written by scripts/check_cuda_compile.py for compile checks only.
#define C10_CUDA_BUILD_SHARED_LIBS
"""


def find_nvcc() -> str | None:
    """nvcc from $CUDA_HOME/bin, $CUDA_PATH/bin, PATH, or /usr/local/cuda/bin."""
    for env in ("CUDA_HOME", "CUDA_PATH"):
        if os.environ.get(env):
            cand = os.path.join(os.environ[env], "bin", "nvcc")
            if os.path.isfile(cand) and os.access(cand, os.X_OK):
                return cand
    found = shutil.which("nvcc")
    if found:
        return found
    cand = "/usr/local/cuda/bin/nvcc"
    return cand if os.path.isfile(cand) and os.access(cand, os.X_OK) else None


def torch_include_dirs() -> list[str]:
    """torch's include folders (the CUDA variant when torch can resolve CUDA_HOME)."""
    from torch.utils import cpp_extension as ce
    try:
        dirs = ce.include_paths(device_type="cuda")
    except TypeError:  # older torch: include_paths(cuda=True)
        try:
            dirs = ce.include_paths(cuda=True)
        except (OSError, RuntimeError, EnvironmentError):
            dirs = ce.include_paths()
    except (OSError, RuntimeError, EnvironmentError):
        dirs = ce.include_paths()  # CUDA_HOME unknown to torch: nvcc adds its own includes
    return list(dict.fromkeys(dirs))


def shim_dir(torch_dirs: list[str], tmp: str) -> str | None:
    """A folder holding the generated c10 CUDA config header when torch lacks it."""
    rel = os.path.join("c10", "cuda", "impl", "cuda_cmake_macros.h")
    if any(os.path.isfile(os.path.join(d, rel)) for d in torch_dirs):
        return None
    path = os.path.join(tmp, "shim", rel)
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with open(path, "w") as fh:
        fh.write(_CMAKE_MACROS)
    return os.path.join(tmp, "shim")


def run(cmd: list[str], verbose: bool) -> tuple[bool, str]:
    if verbose:
        print("  $ " + " ".join(cmd))
    proc = subprocess.run(cmd, capture_output=True, text=True)
    return proc.returncode == 0, (proc.stdout + proc.stderr).strip()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--arch", default="80,90",
                    help="comma-separated SM versions to build SASS for (default 80,90)")
    ap.add_argument("--keep", default=None, help="keep the object files in this folder")
    ap.add_argument("-j", "--jobs", type=int, default=os.cpu_count() or 1,
                    help="parallel compilations (default: all cores)")
    ap.add_argument("-v", "--verbose", action="store_true")
    args = ap.parse_args(argv)

    nvcc = find_nvcc()
    if nvcc is None:
        print("check_cuda_compile: nvcc not found (CUDA_HOME, PATH, /usr/local/cuda): "
              "skipping the CUDA compile check")
        return 0
    cu_files = sorted(glob.glob(os.path.join(CSRC, "**", "*.cu"), recursive=True))
    if not cu_files:
        print("check_cuda_compile: no .cu files under csrc/: nothing to check")
        return 0
    try:
        import torch
        from torch.utils import cpp_extension as ce
    except ImportError:
        print("check_cuda_compile: torch is not importable: skipping the CUDA compile check")
        return 0

    version = subprocess.run([nvcc, "--version"], capture_output=True, text=True).stdout
    version = version.strip().splitlines()[-1] if version.strip() else "?"
    tmp = tempfile.mkdtemp(prefix="tf_cuda_check_")
    out_dir = args.keep or tmp
    os.makedirs(out_dir, exist_ok=True)
    try:
        tdirs = torch_include_dirs()
        shim = shim_dir(tdirs, tmp)
        py_inc = sysconfig.get_paths()["include"]
        abi = int(getattr(torch._C, "_GLIBCXX_USE_CXX11_ABI", True))
        incs = ["-I" + CSRC] + (["-I" + shim] if shim else []) + ["-I" + d for d in tdirs]
        incs += ["-isystem", py_inc]
        common = [f"-D_GLIBCXX_USE_CXX11_ABI={abi}", "-DTORCH_EXTENSION_NAME=_C"]
        gencode = []
        for sm in [a.strip() for a in args.arch.split(",") if a.strip()]:
            gencode += ["-gencode", f"arch=compute_{sm},code=sm_{sm}"]
        nvcc_flags = (["-std=c++17", "-O3", "-Xcompiler", "-fPIC", "-Xptxas", "-v"]
                      + list(getattr(ce, "COMMON_NVCC_FLAGS", ["--expt-relaxed-constexpr"]))
                      + gencode)
        print(f"check_cuda_compile: {nvcc} ({version}); torch {torch.__version__} "
              f"(CUDA {torch.version.cuda}); SASS for sm_{args.arch.replace(',', ', sm_')}")
        if shim:
            print("  note: torch lacks c10/cuda/impl/cuda_cmake_macros.h (CPU-only wheel); "
                  "using a one-line stand-in")
        failures = 0
        jobs = []
        for src in cu_files:
            rel = os.path.relpath(src, ROOT)
            obj = os.path.join(out_dir, rel.replace(os.sep, "_") + ".o")
            jobs.append(("cu", src, obj, [nvcc, "-c", src, "-o", obj] + nvcc_flags + common
                         + incs))
        with ThreadPoolExecutor(max_workers=max(1, args.jobs)) as pool:
            results = list(pool.map(lambda j: run(j[3], args.verbose), jobs))
        for (kind, src, obj, _), (ok, log) in zip(jobs, results):
            rel = os.path.relpath(src, ROOT)
            regs = [ln.split("ptxas info    :")[-1].strip() for ln in log.splitlines()
                    if "Used" in ln and "registers" in ln]
            status = "ok" if ok else "FAILED"
            size = f", {os.path.getsize(obj) // 1024} KiB" if ok and os.path.exists(obj) else ""
            print(f"  nvcc -c {rel}: {status}{size}; {len(regs)} kernel images")
            if args.verbose or not ok:
                print("\n".join("    " + ln for ln in log.splitlines()
                                if not ok or "registers" in ln))
            failures += not ok
        if failures:
            print(f"check_cuda_compile: {failures} compilation(s) FAILED")
            return 1
        print("check_cuda_compile: all CUDA sources compiled (compile only: not linked, "
              "not run)")
        return 0
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
