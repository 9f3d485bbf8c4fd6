"""The training API under its earlier name: everything is :mod:`ctmvs_jax.training` (one module
per idea: optimiser, state, steps, checkpoints, preemption, summaries, loop)."""

from ctmvs_jax.training import *  # noqa: F401,F403
from ctmvs_jax.training import __all__  # noqa: F401
