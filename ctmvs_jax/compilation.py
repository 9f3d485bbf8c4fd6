"""JAX's persistent compilation cache, and XLA:CPU's flags, for the CLIs, the demo and the notebook.

A forward (N=3, 128x160) compiles in about 9 s and a train step in about 52 s on a quiet
2-core XLA:CPU; with the cache warm a second process loads the compiled executables from disk
instead (see ``benchmarks/bench_compile.py`` for the measured first-run / second-run times).

Call :func:`enable_compilation_cache` once, before the first compilation::

    from ctmvs_jax.compilation import enable_compilation_cache
    enable_compilation_cache()              # ~/.cache/ctmvs_jax/xla (or $CTMVS_JAX_CACHE_DIR)
    enable_compilation_cache("/tmp/xla")    # another directory
    enable_compilation_cache(enabled=False) # off (also: CTMVS_JAX_COMPILATION_CACHE=0)

and :func:`set_cpu_xla_flags` before JAX's first computation (the CLIs do both).
"""

from __future__ import annotations

import os
from pathlib import Path

CACHE_DIR_ENV = "CTMVS_JAX_CACHE_DIR"
CACHE_SWITCH_ENV = "CTMVS_JAX_COMPILATION_CACHE"  # "0", "false", "no" or "off" disables
DEFAULT_CACHE_DIR = Path("~/.cache/ctmvs_jax/xla")
MIN_COMPILE_SECONDS = 1.0  # compilations faster than this are not worth a disk entry
CPU_FLAGS_SWITCH_ENV = "CTMVS_JAX_CPU_XLA_FLAGS"  # "0", "false", "no" or "off" leaves XLA_FLAGS
CPU_XLA_FLAGS = ("--xla_cpu_experimental_ynn_fusion_type=",)
"""XLA:CPU flags :func:`set_cpu_xla_flags` adds: no YNNPACK library fusions (XLA:CPU then runs
dots and convolutions with its own kernels). Measured on 2026-12-20 (AMD EPYC, AVX2, 2 cores, one
window, see the README): forward N=5 512x640 26.8 -> 19.0 s and peak RSS 1.59 -> 1.31 GB."""


def _switched_off(variable: str) -> bool:
    return os.environ.get(variable, "1").strip().lower() in ("0", "false", "no", "off")


def _backends_started() -> bool:
    try:  # jax 0.10 has no public test for it
        from jax._src.xla_bridge import backends_are_initialized
    except ImportError:  # moved: XLA_FLAGS is then set, and takes effect if nothing started yet
        return False
    return backends_are_initialized()


def default_cache_dir() -> Path:
    """``$CTMVS_JAX_CACHE_DIR`` if set, else ``~/.cache/ctmvs_jax/xla`` (expanded)."""
    return Path(os.environ.get(CACHE_DIR_ENV) or DEFAULT_CACHE_DIR).expanduser()


def cache_enabled_by_env() -> bool:
    """False when ``$CTMVS_JAX_COMPILATION_CACHE`` is ``0``/``false``/``no``/``off``."""
    return not _switched_off(CACHE_SWITCH_ENV)


def set_cpu_xla_flags(enabled: bool = True) -> bool:
    """Add :data:`CPU_XLA_FLAGS` to ``$XLA_FLAGS`` (each unless ``$XLA_FLAGS`` already sets that
    flag), which XLA reads when JAX starts its backends.

    Returns whether ``$XLA_FLAGS`` now holds them. Does nothing, returning False, when
    ``enabled`` is False, ``$CTMVS_JAX_CPU_XLA_FLAGS`` is ``0``/``false``/``no``/``off``, or
    JAX's backends already started in this process (the flags would not take effect: call it
    before the first JAX computation).
    """
    if not enabled or _switched_off(CPU_FLAGS_SWITCH_ENV) or _backends_started():
        return False
    flags = os.environ.get("XLA_FLAGS", "").split()
    names = {flag.split("=", 1)[0] for flag in flags}
    flags += [flag for flag in CPU_XLA_FLAGS if flag.split("=", 1)[0] not in names]
    os.environ["XLA_FLAGS"] = " ".join(flags)
    return True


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
