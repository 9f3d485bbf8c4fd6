"""JAX's persistent compilation cache, XLA:CPU's flags and glibc's allocator settings, for the
CLIs, the demo, the benchmarks and the notebook.

On 2 CPU cores, with the flags below, a forward (N=3, 128x160) compiles in 10-16 s and a train
step in 64-70 s (AMD EPYC Zen 5, 2026-12-25; 77-120 s on Zen 3 and Zen 5 with the allocator
settings the CLIs applied until then; 9 s and 44-51 s on a Zen 4 machine without either); with
the cache warm a second process loads the compiled executables from disk instead (README and
``docs/performance.md``, "Persistent compilation cache"; ``benchmarks/bench_compile.py``
measures the first-run / second-run times).

Call :func:`enable_compilation_cache` once, before the first compilation::

    from ctmvs_jax.compilation import enable_compilation_cache
    enable_compilation_cache()              # ~/.cache/ctmvs_jax/xla (or $CTMVS_JAX_CACHE_DIR)
    enable_compilation_cache("/tmp/xla")    # another directory
    enable_compilation_cache(enabled=False) # off (also: CTMVS_JAX_COMPILATION_CACHE=0)

and :func:`set_cpu_xla_flags` before JAX's first computation; the CLIs do both
(:func:`prepare_cpu_process`), which applies :func:`set_cpu_malloc` too when
``$CTMVS_JAX_CPU_MALLOC`` is ``1`` (for a process that loads its train step from a warm cache).
"""

from __future__ import annotations

import ctypes
import importlib.util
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
window, see ``docs/performance.md``): forward N=5 512x640 26.8 -> 19.0 s and peak RSS 1.59 ->
1.31 GB."""


# "1"/"true"/"yes"/"on": prepare_cpu_process applies set_cpu_malloc; "0"/"false"/"no"/"off":
# set_cpu_malloc does nothing either; unset: only a direct call of set_cpu_malloc applies it.
CPU_MALLOC_SWITCH_ENV = "CTMVS_JAX_CPU_MALLOC"
# glibc's mallopt() parameters (<malloc.h>) and the values set_cpu_malloc gives them.
_M_TRIM_THRESHOLD, _M_MMAP_MAX, _M_ARENA_MAX = -1, -4, -8
CPU_MALLOC_SETTINGS = {
    "training": ((_M_ARENA_MAX, 1), (_M_MMAP_MAX, 0), (_M_TRIM_THRESHOLD, 2**31 - 1)),
    "inference": (),
}
"""Per workload: for ``"training"`` one arena for all threads, no ``mmap`` and no trimming of the
heap's top (a step reuses the pages of the step before); for ``"inference"`` nothing, glibc's
defaults (measured faster at every forward size, see :func:`set_cpu_malloc`)."""
ACCELERATOR_PLUGINS = ("jax_plugins", "libtpu")  # JAX's GPU plugins live in ``jax_plugins``


def _switch(variable: str) -> bool | None:
    """``$variable`` as a switch: True for 1/true/yes/on, False for 0/false/no/off, else None."""
    value = os.environ.get(variable, "").strip().lower()
    return {"1": True, "true": True, "yes": True, "on": True,
            "0": False, "false": False, "no": False, "off": False}.get(value)


def _switched_off(variable: str) -> bool:
    return _switch(variable) is False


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


def _accelerator_expected() -> bool:
    """Whether JAX will run on something else than the CPU: ``$JAX_PLATFORMS`` names another
    platform first, or (unset) a GPU or TPU plugin is installed."""
    platforms = os.environ.get("JAX_PLATFORMS", "").strip()
    if platforms:
        return platforms.split(",")[0].strip().lower() != "cpu"
    return any(importlib.util.find_spec(name) is not None for name in ACCELERATOR_PLUGINS)


def set_cpu_malloc(enabled: bool = True, workload: str = "training") -> bool:
    """Let glibc's ``malloc`` keep freed memory for reuse (:data:`CPU_MALLOC_SETTINGS`). Opt-in:
    the CLIs call it only with ``$CTMVS_JAX_CPU_MALLOC=1`` (:func:`prepare_cpu_process`).

    XLA:CPU allocates a program's buffers afresh at every execution. With glibc's defaults each
    large one is a fresh ``mmap`` (or a thread arena's heap, unmapped again when it empties), so
    the kernel hands out zeroed pages one fault at a time on first touch, at every step: a
    128x160 train step (N=3) took 121,000-165,000 minor page faults and 0.3-0.4 s of system
    time. With one arena that neither maps large blocks separately nor trims, a step reuses the
    pages of the step before. That pays in a process that loads its train step from a warm
    compilation cache: steps 0.71-0.95x as long (``bench_train.py``, whose timed process loads
    the step; 2026-12-24/25, AMD EPYC Zen 3 and Zen 5). In a process that compiles the step
    itself, as every ``train.py`` run with an empty cache does, the compiler's blocks fragment
    the one arena, and every later step spent its time in malloc's searches (``_int_malloc``,
    23 % of the steps' CPU samples under ``perf``): 3.3-4.5 s against 1.9-2.4 s for the same
    step in a process without the settings (7-12 steps after the compile, four times each),
    ``train.py`` itself (synthetic preset at 128x160, empty cache, twice each) 0.29 / 0.32
    against 0.37 / 0.49 samples/s (medians), and the compile took 10-20 s longer (2026-12-25,
    AMD EPYC Zen 5, 2 cores; ``docs/performance.md``, "glibc's allocator"). Applying them after
    the compile does not help: the threads keep the arenas they have, whose large blocks are
    mapped afresh whatever ``M_MMAP_MAX`` says (148,000-155,000 faults per step), and
    ``malloc_trim`` after the compile did not either.

    ``workload="inference"`` (``eval.py``, the demo, ``recalibrate``) keeps glibc's defaults.
    A heap that never shrinks keeps every page it ever handed out, and a forward's large
    temporary buffer (``memory_analysis().temp_size_in_bytes``: 0.74 GB at N=5 512x640) does
    not always land where the last one was: with the training settings two of them stayed
    resident (2.05-2.09 GB during the runs in 3 of 4 processes against 1.33-1.36 GB). Mapping
    only blocks of 256 MiB and more afresh did not cure it: glibc serves a block from the heap's
    top when the top has room, so over 6 runs the resident set grew to 2.1-2.2 GB in 4 of 4
    processes (2026-12-24). Trimming the top at 256 MiB kept it down but was slower, and glibc's
    defaults were the fastest at every size, with the fastest compilation, interleaved, one
    process per setting (2026-12-24 16:53-17:14 UTC, AMD EPYC Zen 3, 2 cores), median seconds
    per forward (defaults / training settings but ``mmap`` from 256 MiB / that and trimming at
    256 MiB): N=3 128x160 0.38 / 0.50 / 0.42 and 0.38 / 0.43 / 0.46 (20 runs each); N=5 256x320
    1.85 / 2.01 / 2.02 and 2.00 / 2.42 / 2.28 (8 runs); N=5 512x640 9.25 / 9.52 / 10.51 (6
    runs; 7.5 / 8.4-9.5 / 8.4-10.2 s in an earlier pair), at 24,000, 48,000 and 186,000 page
    faults per run, compile 11-18 against 12-25 s. The whole ``eval.py --demo --demo-size
    512x640`` process: 157-163 s, peak 2.55-2.58 GB, against 177-179 s, 2.85-2.86 GB (two each).

    Returns whether settings were applied. Does nothing, returning False, when the workload
    has none (``"inference"``), ``enabled`` is False, ``$CTMVS_JAX_CPU_MALLOC`` is
    ``0``/``false``/``no``/``off``, the C library is not glibc, JAX is going to run on an
    accelerator (``$JAX_PLATFORMS``, or an installed GPU/TPU plugin), or JAX's backends already
    started in this process (their threads already have their arenas: call it before the first
    JAX computation).

    Raises:
      ValueError: ``workload`` is not a key of :data:`CPU_MALLOC_SETTINGS`.
    """
    if workload not in CPU_MALLOC_SETTINGS:
        raise ValueError(f"set_cpu_malloc: workload {workload!r}: expected one of "
                         f"{sorted(CPU_MALLOC_SETTINGS)}")
    settings = CPU_MALLOC_SETTINGS[workload]
    if (not settings or not enabled or _switched_off(CPU_MALLOC_SWITCH_ENV)
            or _accelerator_expected() or _backends_started()):
        return False
    try:
        libc = ctypes.CDLL(None)
        libc.gnu_get_libc_version  # noqa: B018 (glibc only: musl and others lack it)
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
    return all(mallopt(parameter, value) == 1 for parameter, value in settings)


def prepare_cpu_process(workload: str = "training", malloc: bool | None = None) -> dict[str, bool]:
    """:func:`set_cpu_xla_flags`, and :func:`set_cpu_malloc` for ``workload`` (``"training"`` or
    ``"inference"``) when ``malloc`` is True or, left ``None``, when ``$CTMVS_JAX_CPU_MALLOC`` is
    ``1``/``true``/``yes``/``on``: what the CLIs and the benchmarks call before JAX's first
    computation (the notebook calls the first only). Neither does anything once JAX's backends
    started; ``$CTMVS_JAX_CPU_XLA_FLAGS=0`` switches the flags off.

    The allocator settings are opt-in: in a process that compiles its train step itself, as
    every ``train.py`` run with an empty compilation cache does, they made every later step
    slower (see :func:`set_cpu_malloc`); where the step is loaded from a warm cache they save
    page faults.

    Returns ``{"xla_flags": ..., "malloc": ...}``, what each of the two returned."""
    if malloc is None:
        malloc = _switch(CPU_MALLOC_SWITCH_ENV) is True
    return {"xla_flags": set_cpu_xla_flags(),
            "malloc": set_cpu_malloc(enabled=malloc, workload=workload)}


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
