"""JAX's persistent compilation cache for the CLIs, the demo and the notebook.

A forward (N=3, 128x160) compiles in about 9 s and a train step in about 52 s on a quiet
2-core XLA:CPU; with the cache warm a second process loads the compiled executables from disk
instead (see ``benchmarks/bench_compile.py`` for the measured first-run / second-run times).

Call :func:`enable_compilation_cache` once, before the first compilation::

    from ctmvs_jax.compilation import enable_compilation_cache
    enable_compilation_cache()              # ~/.cache/ctmvs_jax/xla (or $CTMVS_JAX_CACHE_DIR)
    enable_compilation_cache("/tmp/xla")    # another directory
    enable_compilation_cache(enabled=False) # off (also: CTMVS_JAX_COMPILATION_CACHE=0)
"""

from __future__ import annotations

import os
from pathlib import Path

CACHE_DIR_ENV = "CTMVS_JAX_CACHE_DIR"
CACHE_SWITCH_ENV = "CTMVS_JAX_COMPILATION_CACHE"  # "0", "false", "no" or "off" disables
DEFAULT_CACHE_DIR = Path("~/.cache/ctmvs_jax/xla")
MIN_COMPILE_SECONDS = 1.0  # compilations faster than this are not worth a disk entry


def default_cache_dir() -> Path:
    """``$CTMVS_JAX_CACHE_DIR`` if set, else ``~/.cache/ctmvs_jax/xla`` (expanded)."""
    return Path(os.environ.get(CACHE_DIR_ENV) or DEFAULT_CACHE_DIR).expanduser()


def cache_enabled_by_env() -> bool:
    """False when ``$CTMVS_JAX_COMPILATION_CACHE`` is ``0``/``false``/``no``/``off``."""
    return os.environ.get(CACHE_SWITCH_ENV, "1").strip().lower() not in ("0", "false", "no", "off")


def enable_compilation_cache(directory: str | os.PathLike | None = None, enabled: bool = True,
                             min_compile_seconds: float = MIN_COMPILE_SECONDS) -> Path | None:
    """Point JAX's persistent compilation cache at ``directory`` (created if missing).

    Args:
      directory: cache folder; ``None``: :func:`default_cache_dir`.
      enabled: ``False`` leaves the cache off (as does ``$CTMVS_JAX_COMPILATION_CACHE=0``).
      min_compile_seconds: only compilations at least this long are written.
    Returns:
      The cache directory, or ``None`` when the cache stays off.
    Raises:
      OSError naming the directory when it cannot be created.

    Takes effect for compilations after the call (call it before building the model's jitted
    functions). Entries are keyed by the HLO, the JAX/XLA versions and the device, so a cache
    shared between machines or versions only misses, never returns a wrong executable.
    """
    import jax

    if not enabled or not cache_enabled_by_env():
        jax.config.update("jax_enable_compilation_cache", False)
        return None
    path = Path(directory).expanduser() if directory is not None else default_cache_dir()
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise OSError(f"compilation cache directory {path}: cannot create it ({err}); pass "
                      f"another directory or set {CACHE_SWITCH_ENV}=0") from err
    jax.config.update("jax_enable_compilation_cache", True)
    jax.config.update("jax_compilation_cache_dir", os.fspath(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", float(min_compile_seconds))
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return path
