#!/usr/bin/env python
"""Evaluate CT-MVSNet: depth maps -> fused point clouds -> metrics (``python eval.py --help``).

A shim over :mod:`ctmvs_jax.cli.eval` (installed as ``ctmvs-eval``); ``python eval.py --demo``
runs the out-of-the-box demo.
"""

import sys

from ctmvs_jax.cli.eval import *  # noqa: F401,F403 - the CLI's functions, for scripts and tests
from ctmvs_jax.cli.eval import main

if __name__ == "__main__":
    sys.exit(main())
