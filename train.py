#!/usr/bin/env python
"""Train CT-MVSNet, the paper's recipe (``python train.py --help``).

A shim over :mod:`ctmvs_jax.cli.train` (installed as ``ctmvs-train``), which runs
:func:`ctmvs_jax.training.train_and_evaluate`.
"""

import sys

from ctmvs_jax.cli.train import *  # noqa: F401,F403 - the CLI's functions, for scripts and tests
from ctmvs_jax.cli.train import main

if __name__ == "__main__":
    sys.exit(main())
