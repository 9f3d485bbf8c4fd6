"""Test configuration: full-precision float32 everywhere, repo-relative paths."""

import os
from pathlib import Path

os.environ.setdefault("JAX_DEFAULT_MATMUL_PRECISION", "highest")

import jax  # noqa: E402

jax.config.update("jax_default_matmul_precision", "highest")

REPO_ROOT = Path(__file__).resolve().parents[1]
SHARED_DIR = REPO_ROOT.parent / "shared"


def fixture_model_config(meta):
    """The ``CTMVSNetConfig`` of an official fixture from its ``.json``'s ``model_kwargs`` (the
    official constructor's names, typo included)."""
    from ctmvs_jax.config import CTMVSNetConfig

    kwargs = meta["model_kwargs"]
    return CTMVSNetConfig(ndepths=tuple(kwargs["ndepths"]),
                          depth_interval_ratios=tuple(kwargs["depth_interals_ratio"]),
                          cost_base_channels=tuple(kwargs["cr_base_chs"]))
