#!/usr/bin/env python
"""Flatten a cohort of placenta segmentations (see torch_flatten/cohort.py, docs/cohort.md).

    python scripts/flatten_cohort.py [INPUT] [--out DIR] [--device cpu|cuda] [--workers N]
                                     [--batch-size B] [--no-resume] [--lam L] [--tets N] ...

Without INPUT a small demo cohort of phantoms is generated and flattened into ./cohort_out.
Under ``torchrun --nproc-per-node G`` subjects are sharded by rank.
"""
import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), os.pardir))

from torch_flatten.cohort import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main())
