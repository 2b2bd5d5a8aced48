"""Install torch_flatten; builds the optional fused kernels (torch_flatten._C).

The extension is built when torch is importable at build time (use
``pip install --no-build-isolation -e .``), with CUDA when a CUDA toolkit is found or
``FORCE_CUDA=1``, and never when ``TORCH_FLATTEN_NO_EXT=1``.  Without it the package runs
on plain torch.

The translation units compile in parallel with ninja (``pip install ninja``; ``MAX_JOBS``
caps the jobs) and without debug information (``-g0``: Python's own CFLAGS carry ``-g``,
which nearly doubled the compile time).  Set ``TORCH_FLATTEN_DEBUG=1`` to keep ``-g``.
``-fno-math-errno``: ``sqrt`` and the other math calls without the branch that sets
``errno`` (which nothing reads); the same IEEE results, bitwise (every kernel's outputs
compared on a 6,300-tet mesh), and GCC then vectorises the frames kernel's last lane loop
(``csrc/sd_hessian_frames``: 4.6 -> 3.9 ms there, float32 3.6 -> 2.8 ms).
"""
import glob
import os

from setuptools import find_packages, setup

ext_modules, cmdclass = [], {}
if os.environ.get("TORCH_FLATTEN_NO_EXT", "") in ("", "0"):
    try:
        import torch  # noqa: F401
        from torch.utils import cpp_extension as ce
    except ImportError:
        ce = None
        print("torch_flatten: torch is not importable at build time; building without the "
              "compiled kernels (use pip install --no-build-isolation)")
    if ce is not None:
        here = os.path.dirname(os.path.abspath(__file__))
        cpp = sorted(glob.glob(os.path.join("csrc", "**", "*.cpp"), recursive=True))
        cu = sorted(glob.glob(os.path.join("csrc", "**", "*.cu"), recursive=True))
        with_cuda = bool(cu) and (os.environ.get("FORCE_CUDA", "0") == "1"
                                  or (ce.CUDA_HOME is not None
                                      and os.environ.get("TORCH_FLATTEN_NO_CUDA", "0") != "1"
                                      and torch.version.cuda is not None))
        if cpp:
            debug = os.environ.get("TORCH_FLATTEN_DEBUG", "0") not in ("", "0")
            extra = {"cxx": ["-O3", "-std=c++17", "-fopenmp", "-fno-math-errno"]
                     + ([] if debug else ["-g0"])}
            sources = cpp
            Ext = ce.CppExtension
            if with_cuda:
                Ext = ce.CUDAExtension
                sources = cpp + cu
                extra["nvcc"] = ["-O3", "-std=c++17"]  # no fast-math: parity with the reference
            ext_modules = [Ext("torch_flatten._C", sources, include_dirs=[os.path.join(here, "csrc")],
                               extra_compile_args=extra,
                               extra_link_args=["-fopenmp"], py_limited_api=False)]
            cmdclass = {"build_ext": ce.BuildExtension.with_options(use_ninja=True)}
            # pip shows this only with -v; the README gives the measured times.
            print(f"torch_flatten: compiling torch_flatten._C ({len(sources)} files"
                  f"{', CUDA' if with_cuda else ''}, "
                  f"{'ninja' if ce.is_ninja_available() else 'no ninja: one file at a time'}); "
                  "TORCH_FLATTEN_NO_EXT=1 skips it")

setup(
    name="torch_flatten",
    version="0.1.0",
    description="Flip-free volumetric flattening of the placenta (MRI) in PyTorch",
    packages=find_packages(include=["torch_flatten", "torch_flatten.*"]),
    python_requires=">=3.10",
    # The default (lattice) mesher needs nothing heavy: fTetWild and the VTK stack that
    # pytetwild imports are an extra (``pip install ".[ftetwild]"``).
    install_requires=["torch>=2.4", "numpy", "scipy", "trimesh", "nibabel", "scikit-image",
                      "matplotlib", "meshio", "pyamg", "threadpoolctl>=3.1"],
    # The pipeline adapters (torch_flatten.integrations.monai / .torchio) import their
    # library only when used.
    extras_require={"ftetwild": ["pytetwild", "pyvista"],
                    "monai": ["monai>=1.3"],
                    "torchio": ["torchio>=0.19"],
                    "test": ["pytest", "hypothesis", "pytetwild", "pyvista"],
                    "bench": ["libigl"]},
    entry_points={"console_scripts": ["torch-flatten=torch_flatten.cli:main"]},
    ext_modules=ext_modules,
    cmdclass=cmdclass,
)
