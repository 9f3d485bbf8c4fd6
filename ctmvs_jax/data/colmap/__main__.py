"""``python -m ctmvs_jax.data.colmap``: see :mod:`ctmvs_jax.data.colmap.cli`."""

import sys

from .cli import main

if __name__ == "__main__":
    sys.exit(main())
