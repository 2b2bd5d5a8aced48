#!/usr/bin/env python
"""Flatten a cohort of placenta segmentations (see torch_flatten/cmdline/cohort.py,
docs/cohort.md).

    python scripts/flatten_cohort.py [INPUT] [--out DIR] [--device cpu|cuda] [--workers N]
                                     [--batch-size B] [--no-resume] [--lam L] [--tets N] ...

Without INPUT a small demo cohort of phantoms is generated and flattened into ./cohort_out.
Under ``torchrun --nproc-per-node G`` subjects are sharded by rank.
"""
import sys

try:
    from torch_flatten.cmdline.cohort import main
except ImportError as exc:
    sys.exit(f"flatten_cohort.py: cannot import torch_flatten ({exc}); install it with "
             "'pip install -e .' in the repository root")

if __name__ == "__main__":
    sys.exit(main())
