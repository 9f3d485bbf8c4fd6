"""Test configuration: full-precision float32 everywhere, one compilation cache per session,
repo-relative paths."""

import atexit
import contextlib
import os
import shutil
import tempfile
from pathlib import Path

os.environ.setdefault("JAX_DEFAULT_MATMUL_PRECISION", "highest")
# XLA's backend (LLVM) optimisation off for the whole session and every subprocess it starts:
# compiling is most of the suite's time, and this takes 33-37 % off each compile of a train step
# (measured 2026-12-23, AMD EPYC AVX2: 56.9 -> 38.2 s for the small model's CPU-tuned step,
# 83.9 -> 52.6 s for its plain-XLA one; the suite 1,064 -> 893 s). The HLO, and so what each test
# asserts about the program, is the same; float rounding may differ in the last bits (no fused
# multiply-adds): the SfM test's photos are sensitive to it and render in ``full_xla_optimization``.
# ``JAX_DISABLE_MOST_OPTIMIZATIONS=0`` runs the suite fully optimised.
os.environ.setdefault("JAX_DISABLE_MOST_OPTIMIZATIONS", "1")
# glibc's allocator keeps its defaults here and in the CLIs the tests start, whatever the caller's
# environment says (``ctmvs_jax.compilation.set_cpu_malloc``, opt-in with
# ``CTMVS_JAX_CPU_MALLOC=1``): in one arena the compiler's blocks make compiles 10-20 % longer.
os.environ["CTMVS_JAX_CPU_MALLOC"] = "0"

# One persistent compilation cache for the whole test session, in a fresh temporary folder:
# pytest's first process creates it (and removes it at exit), its xdist workers and every
# subprocess a test starts inherit it through the environment (JAX reads
# JAX_COMPILATION_CACHE_DIR at import; the CLIs read CTMVS_JAX_CACHE_DIR). A program compiled
# once -- the initialiser each training set-up compiles and drops, a CLI's forward -- is then
# read back from disk by the next test that builds it, and the user's ~/.cache/ctmvs_jax/xla is
# never written. Entries are keyed by the HLO and the devices, so a hit is the same executable.
SESSION_CACHE_ENV = "CTMVS_JAX_TEST_SESSION_CACHE"
if SESSION_CACHE_ENV not in os.environ:
    os.environ[SESSION_CACHE_ENV] = tempfile.mkdtemp(prefix="ctmvs_jax_test_xla_")
    atexit.register(shutil.rmtree, os.environ[SESSION_CACHE_ENV], ignore_errors=True)
os.environ["JAX_COMPILATION_CACHE_DIR"] = os.environ[SESSION_CACHE_ENV]
os.environ["CTMVS_JAX_CACHE_DIR"] = os.environ[SESSION_CACHE_ENV]

import jax  # noqa: E402
import pytest  # noqa: E402

jax.config.update("jax_default_matmul_precision", "highest")
jax.config.update("jax_compilation_cache_dir", os.environ[SESSION_CACHE_ENV])  # if imported before

REPO_ROOT = Path(__file__).resolve().parents[1]
SHARED_DIR = REPO_ROOT.parent / "shared"


def small_model_config():
    """The tests' small network: ``CTMVSNetConfig(ndepths=(16, 8, 8))`` (the full architecture
    with short sweeps: quick to compile; parameter shapes as the default's apart from DFGA)."""
    from ctmvs_jax.config import CTMVSNetConfig

    return CTMVSNetConfig(ndepths=(16, 8, 8))


def fixture_model_config(meta):
    """The ``CTMVSNetConfig`` of an official fixture from its ``.json``'s ``model_kwargs`` (the
    official constructor's names, typo included)."""
    from ctmvs_jax.config import CTMVSNetConfig

    kwargs = meta["model_kwargs"]
    return CTMVSNetConfig(ndepths=tuple(kwargs["ndepths"]),
                          depth_interval_ratios=tuple(kwargs["depth_interals_ratio"]),
                          cost_base_channels=tuple(kwargs["cr_base_chs"]))


# ------------------------------------------------------------------ shared helpers of the tests

@contextlib.contextmanager
def full_xla_optimization():
    """XLA fully optimised inside the block (in-process and in subprocesses started there), as
    users run it: for tests whose assertions sit near float32 rounding of rendered scenes (SfM
    matches change with single pixels of the photos). Compiled programs are
    dropped on entry and exit, so nothing compiled in the other mode is reused."""
    previous = jax.config.values["jax_disable_most_optimizations"]
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("JAX_DISABLE_MOST_OPTIMIZATIONS", "0")
        jax.clear_caches()
        jax.config.update("jax_disable_most_optimizations", False)
        try:
            yield
        finally:
            jax.config.update("jax_disable_most_optimizations", previous)
            jax.clear_caches()


TWO_DEVICE_XLA_FLAGS = "--xla_force_host_platform_device_count=2"


def load_script(name: str):
    """Import a script at the repository root (``"eval.py"``, ``"train.py"``) as a module, to
    call its functions (``main``, the parser) without a subprocess."""
    import importlib.util

    path = REPO_ROOT / name
    spec = importlib.util.spec_from_file_location(f"ctmvs_script_{path.stem}", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def require_file(path, what: str, variable: str) -> Path:
    """``path`` if it is a file; else skip the test (an optional fixture, e.g. from the official
    code), or fail it when ``CI`` is set (where the fixture must exist). The message names the
    file and the environment ``variable`` that points elsewhere."""

    path = Path(path)
    if not path.is_file():
        message = f"{what} not found: {path} (set {variable})"
        if os.environ.get("CI"):
            pytest.fail(message)
        pytest.skip(message)
    return path


def two_device_env() -> dict:
    """The environment of a subprocess with two forced CPU devices (``XLA_FLAGS``, CPU only),
    with the repository and ``tests/`` on ``PYTHONPATH``."""
    paths = [str(REPO_ROOT), str(REPO_ROOT / "tests")] + [p for p in [os.environ.get("PYTHONPATH")] if p]
    return dict(os.environ, XLA_FLAGS=TWO_DEVICE_XLA_FLAGS, JAX_PLATFORMS="cpu",
                PYTHONPATH=os.pathsep.join(paths))


def _two_device_command(script: str, args) -> list:
    import sys

    return [sys.executable, "-c", script, *map(str, args)]


def run_on_two_devices(script: str, *args, timeout: float = 300):
    """Run ``python -c script *args`` on two CPU devices (:func:`two_device_env`) from the
    repository root; returns the ``subprocess.CompletedProcess`` (text stdout / stderr)."""
    import subprocess

    return subprocess.run(_two_device_command(script, args), cwd=REPO_ROOT, env=two_device_env(),
                          capture_output=True, text=True, timeout=timeout)


def start_on_two_devices(script: str, *args):
    """:func:`run_on_two_devices` in the background: a ``subprocess.Popen`` with stdout and
    stderr together in ``stdout`` (text); the caller waits and kills it."""
    import subprocess

    return subprocess.Popen(_two_device_command(script, args), cwd=REPO_ROOT, env=two_device_env(),
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def tnt_layout_scene(root, name: str = "Family", seed: int = 3, height: int = 64,
                     width: int = 96, num_views: int = 6) -> Path:
    """A generated scene written in the T&T test layout (``intermediate/{name}/``: images,
    cams, cams_1, pair.txt and the GT cloud ``{name}.ply``) under ``root``; returns ``root``."""
    from ctmvs_jax.data import layouts, synthetic

    scene = synthetic.generate_scene(seed, height=height, width=width, num_views=num_views)
    return layouts.write_tanks_layout(root, [scene], names=[name])


def tiny_train_batch(height, width, views, depth_range=(400.0, 900.0), num_depth=32, seed=0):
    """A one-sample train batch (random images, a sideways camera rig, random GT depths inside
    the range, full masks): the fields the train step reads with the CE loss."""
    import numpy as np

    rng = np.random.default_rng(seed)
    batch = {"images": rng.uniform(size=(1, views, 3, height, width)).astype(np.float32),
             "proj_matrices": sideways_rig(1, views, height, width), "depth": {}, "mask": {}}
    for stage, scale in ((1, 0.25), (2, 0.5), (3, 1.0)):
        h, w = int(height * scale), int(width * scale)
        batch["depth"][f"stage{stage}"] = rng.uniform(*depth_range, size=(1, h, w)).astype(np.float32)
        batch["mask"][f"stage{stage}"] = np.ones((1, h, w), np.float32)
    batch["depth_values"] = np.linspace(*depth_range, num_depth, dtype=np.float32)[None]
    return batch


def sideways_rig(batch, views, height, width):
    """``{stage: [batch, views, 2, 4, 4]}`` official-layout matrices of a rig whose view ``v``
    sits 10 units along -x, focal = image width, principal point at the centre."""
    import numpy as np

    proj = {}
    for stage, scale in ((1, 0.25), (2, 0.5), (3, 1.0)):
        m = np.zeros((batch, views, 2, 4, 4), np.float32)
        for v in range(views):
            m[:, v, 0] = np.eye(4)
            m[:, v, 0, 0, 3] = -10.0 * v
            m[:, v, 1, :3, :3] = [[width * scale, 0, width * scale / 2],
                                  [0, width * scale, height * scale / 2], [0, 0, 1]]
            m[:, v, 1, 3, 3] = 1
        proj[f"stage{stage}"] = m
    return proj


def random_like(tree, seed: int, scale: float = 0.3):
    """``tree``'s shapes and dtypes (arrays or ``jax.ShapeDtypeStruct``) filled with seeded
    normal noise of standard deviation ``scale``."""
    import jax.numpy as jnp
    import numpy as np

    rng = np.random.default_rng(seed)
    return jax.tree.map(lambda a: jnp.asarray(scale * rng.normal(size=a.shape), a.dtype), tree)


def assert_trees_close(got, want, what: str, atol=None, rtol: float = 2e-4):
    """Leaf by leaf ``|got - want| <= atol + rtol |want|``; ``atol`` defaults to 2e-5 of the
    leaf's largest ``|want|`` (float32 noise of two orders of summation). Names the leaf."""
    import numpy as np

    for (path, x), y in zip(jax.tree_util.tree_leaves_with_path(got), jax.tree.leaves(want)):
        x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
        scale = max(np.abs(y).max(), 1e-6)
        np.testing.assert_allclose(x, y, rtol=rtol, atol=2e-5 * scale if atol is None else atol,
                                   err_msg=f"{what} {jax.tree_util.keystr(path)}")


def adam_first_moments(opt_state) -> dict:
    """``{params path: mu}`` of an optax Adam state (after one step ``(1 - b1) * (g + wd * p)``:
    the gradient up to known terms); frozen parameters have none."""
    import numpy as np

    moments = {}
    for path, x in jax.tree_util.tree_leaves_with_path(opt_state):
        names = [getattr(k, "name", None) for k in path]
        if "mu" in names:
            moments[tuple(k.key for k in path[names.index("mu") + 1:])] = np.asarray(x)
    return moments


def adam_step_gradients(opt_state, params, optim) -> dict:
    """``{params path: g}`` after one optax Adam step from ``params`` (a params tree): the
    gradient recovered from the first moment, ``mu / (1 - b1) - weight_decay * p`` (``optim``: an
    ``OptimConfig``, coupled L2 decay as ``training.optim``); frozen parameters have none."""
    import numpy as np
    from flax.traverse_util import flatten_dict

    start = flatten_dict(jax.device_get(params))
    return {path: mu / (1 - optim.adam_b1) - optim.weight_decay * np.asarray(start[path])
            for path, mu in adam_first_moments(opt_state).items()}
