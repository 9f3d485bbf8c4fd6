"""The persistent compilation cache switch, XLA:CPU's flags and glibc's allocator settings
(``ctmvs_jax.compilation``)."""

import os
import subprocess
import sys
import textwrap

import jax
import pytest

from ctmvs_jax import compilation


@pytest.fixture
def restore_cache_config():
    names = ("jax_enable_compilation_cache", "jax_compilation_cache_dir",
             "jax_persistent_cache_min_compile_time_secs",
             "jax_persistent_cache_min_entry_size_bytes")
    saved = {name: getattr(jax.config, name) for name in names}
    yield
    for name, value in saved.items():
        jax.config.update(name, value)


def test_enable_compilation_cache(tmp_path, monkeypatch, restore_cache_config):
    monkeypatch.delenv(compilation.CACHE_SWITCH_ENV, raising=False)
    folder = tmp_path / "cache" / "xla"
    assert compilation.enable_compilation_cache(folder) == folder and folder.is_dir()
    assert jax.config.jax_enable_compilation_cache
    assert jax.config.jax_compilation_cache_dir == str(folder)
    assert compilation.enable_compilation_cache(folder, enabled=False) is None
    assert not jax.config.jax_enable_compilation_cache
    monkeypatch.setenv(compilation.CACHE_SWITCH_ENV, "off")
    assert compilation.enable_compilation_cache(folder) is None
    monkeypatch.delenv(compilation.CACHE_SWITCH_ENV)
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    with pytest.raises(OSError, match="compilation cache directory .*file"):
        compilation.enable_compilation_cache(blocker / "xla")


def test_cpu_xla_flags_after_backends_started_change_nothing(monkeypatch):
    jax.devices()  # this process's backends are running
    monkeypatch.setenv("XLA_FLAGS", "--xla_dump_to=/nonexistent")
    assert not compilation.set_cpu_xla_flags()
    assert os.environ["XLA_FLAGS"] == "--xla_dump_to=/nonexistent"


CONV_SCRIPT = """
import jax, jax.numpy as jnp
x, k = jnp.ones((1, 64, 64, 32)), jnp.ones((3, 3, 32, 32))
conv = lambda x, k: jax.nn.relu(jax.lax.conv_general_dilated(
    x, k, (1, 1), "SAME", dimension_numbers=("NHWC", "HWIO", "NHWC")))
print("ynn" in jax.jit(conv).lower(x, k).compile().as_text())
"""


def _fresh_python(script: str) -> str:
    """Run ``script`` in a new CPU-only process without this process's XLA_FLAGS and allocator
    settings; its stdout."""
    env = {k: v for k, v in os.environ.items()
           if k not in ("XLA_FLAGS", "JAX_PLATFORMS", "GLIBC_TUNABLES",
                        compilation.CPU_FLAGS_SWITCH_ENV, compilation.CPU_MALLOC_SWITCH_ENV)}
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                            env={**env, "JAX_PLATFORMS": "cpu"}, timeout=300)
    assert result.returncode == 0, result.stderr[-3000:]
    return result.stdout.strip()


def test_cpu_xla_flags_take_effect_in_a_fresh_process():
    """Without the flags a convolution compiles to a YNNPACK fusion; switched off by the
    environment nothing changes; set, the user's own flag stays and the fusion is gone."""
    assert _fresh_python(CONV_SCRIPT).splitlines()[-1] == "True"
    script = textwrap.dedent("""
        import os
        from ctmvs_jax import compilation
        os.environ["XLA_FLAGS"] = "--xla_force_host_platform_device_count=2"
        os.environ[compilation.CPU_FLAGS_SWITCH_ENV] = "0"
        assert not compilation.set_cpu_xla_flags()
        assert os.environ["XLA_FLAGS"] == "--xla_force_host_platform_device_count=2"
        del os.environ[compilation.CPU_FLAGS_SWITCH_ENV]
        assert compilation.set_cpu_xla_flags()
        assert compilation.set_cpu_xla_flags()  # idempotent: no flag twice
        flags = os.environ["XLA_FLAGS"].split()
        assert flags == ["--xla_force_host_platform_device_count=2", *compilation.CPU_XLA_FLAGS]
        import jax
        assert jax.device_count() == 2
    """) + CONV_SCRIPT
    assert _fresh_python(script).splitlines()[-1] == "False"


MALLOC_FAULTS_TEMPLATE = """
import ctypes, resource
libc = ctypes.CDLL(None)
libc.malloc.restype, libc.malloc.argtypes = ctypes.c_void_p, (ctypes.c_size_t,)
libc.free.argtypes = (ctypes.c_void_p,)
SIZE = {size}  # a large buffer, as XLA:CPU allocates for every execution

def allocate_touch_free():
    block = libc.malloc(SIZE)
    ctypes.memset(block, 1, SIZE)
    libc.free(block)

allocate_touch_free()
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
allocate_touch_free()
print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
"""
MALLOC_FAULTS_SCRIPT = MALLOC_FAULTS_TEMPLATE.format(size=64 << 20)


def test_cpu_malloc_reuses_freed_pages_in_a_fresh_process():
    """glibc's defaults map a large block afresh at each allocation (a page fault per page on
    first touch); after ``set_cpu_malloc`` a second allocation reuses the first one's pages.
    Switched off by the environment, or with JAX headed for an accelerator, nothing changes."""
    default_faults = int(_fresh_python(MALLOC_FAULTS_SCRIPT).splitlines()[-1])
    assert default_faults >= 32  # 64 MB: 16,384 pages of 4 KB (32 huge pages at the least)
    script = textwrap.dedent("""
        import os
        from ctmvs_jax import compilation
        os.environ[compilation.CPU_MALLOC_SWITCH_ENV] = "off"
        assert not compilation.set_cpu_malloc()
        os.environ[compilation.CPU_MALLOC_SWITCH_ENV] = "1"
        os.environ["JAX_PLATFORMS"] = "cuda,cpu"
        assert not compilation.set_cpu_malloc()
        os.environ["JAX_PLATFORMS"] = "cpu"
        assert compilation.set_cpu_malloc()
    """)
    tuned_faults = int(_fresh_python(script + MALLOC_FAULTS_SCRIPT).splitlines()[-1])
    assert tuned_faults * 10 < default_faults, (tuned_faults, default_faults)


def test_cpu_malloc_for_inference_keeps_glibcs_defaults():
    """Under ``workload="inference"`` nothing is set (it returns False): a large block (above
    glibc's 32 MiB limit for keeping blocks in the heap) is mapped afresh at each allocation, so
    no never-shrinking heap can keep a forward's temporary buffer resident twice; under
    ``"training"`` the same block reuses the last one's pages."""
    size = 48 << 20

    def faults(workload):  # page faults of the second allocation in a fresh process
        setup = textwrap.dedent(f"""
            from ctmvs_jax import compilation
            assert compilation.set_cpu_malloc(workload={workload!r}) == ({workload!r} == "training")
        """)
        return int(_fresh_python(setup + MALLOC_FAULTS_TEMPLATE.format(size=size)).split()[-1])

    inference_faults, training_faults = faults("inference"), faults("training")
    assert inference_faults >= size >> 21  # a fault per page (per huge page at the least)
    assert training_faults * 10 < inference_faults, (training_faults, inference_faults)


def test_prepare_cpu_process_applies_the_allocator_settings_only_when_asked():
    """As the CLIs start, glibc's defaults stay (a large block is mapped afresh at every
    allocation): the training settings slowed every step of a process that compiled its train
    step. ``$CTMVS_JAX_CPU_MALLOC=1`` or ``malloc=True`` applies them (the block's pages are
    reused); never for inference, nor with ``malloc=False``."""
    def faults(setup):  # page faults of the second allocation in a fresh process
        return int(_fresh_python(textwrap.dedent(setup) + MALLOC_FAULTS_SCRIPT).split()[-1])

    default_faults = faults("""
        from ctmvs_jax import compilation
        assert compilation.prepare_cpu_process() == {"xla_flags": True, "malloc": False}
    """)
    opted_in_faults = faults("""
        import os
        from ctmvs_jax import compilation
        os.environ[compilation.CPU_MALLOC_SWITCH_ENV] = "1"
        assert compilation.prepare_cpu_process("inference")["malloc"] is False
        assert compilation.prepare_cpu_process(malloc=False)["malloc"] is False
        assert compilation.prepare_cpu_process()["malloc"] is True
    """)
    assert default_faults >= 32, default_faults  # 64 MB: a fault per (huge) page at the least
    assert opted_in_faults * 10 < default_faults, (opted_in_faults, default_faults)


def test_cpu_malloc_names_an_unknown_workload():
    with pytest.raises(ValueError, match="workload 'serving'.*'inference', 'training'"):
        compilation.set_cpu_malloc(workload="serving")


def test_cpu_malloc_after_backends_started_changes_nothing(monkeypatch):
    jax.devices()  # this process's backends (and their threads) are running
    monkeypatch.delenv(compilation.CPU_MALLOC_SWITCH_ENV, raising=False)
    monkeypatch.setenv("JAX_PLATFORMS", "cpu")
    assert not compilation.set_cpu_malloc()
