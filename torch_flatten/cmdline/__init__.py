"""Command-line programs, one module each with ``build_parser`` and ``main``:
:mod:`torch_flatten.cmdline.cohort` (``torch-flatten cohort``, ``scripts/flatten_cohort.py``).
"""
