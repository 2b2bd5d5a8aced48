"""``python -m torch_flatten``: the ``torch-flatten`` command line (see :mod:`torch_flatten.cli`)."""
import sys

from .cli import main

sys.exit(main())
