"""Multi-host training on one machine: 2 processes on localhost (``jax.distributed`` with CPU
collectives, 1 CPU device each) train exactly as one process with 2 devices on the same global
batch (bit for bit, across a checkpoint and a resume), each reading its own shard, and write an
orbax checkpoint together that both resume from.

The reference is one process with the same device count: data parallelism sums gradients and
BatchNorm statistics in another order than one device with the whole batch, and that rounding
difference grows. Measured 2026-12-16 (this file's settings): one device with the batch of 2
gives the same losses for steps 1 and 2 (to 3e-7), then 11.4572 vs 11.4056 at step 3, and one
process with 2 devices gives exactly the two hosts' 11.4056. What grows it: Adam normalises the
noise-level gradients of biases that BatchNorm cancels (the DCN biases of the feature heads,
whose true gradient is zero) into full-size steps, and stages 2-3 place their hypotheses around
the previous stage's depth, so rounding moves pixels between hypothesis bins.

Select with ``-k multiprocess``. Every run is a fresh subprocess (the test process keeps its own
JAX); the two hosts and both one-process references run at the same time.
"""

import json
import os
import socket
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from conftest import REPO_ROOT
from ctmvs_jax.data import layouts, synthetic

# Not in the default run (pyproject's addopts deselect the marker): about 10 minutes of
# compilation on 2 cores. Run: pytest -m multiprocess tests
pytestmark = pytest.mark.multiprocess

SIZE, VIEWS, GLOBAL_BATCH, STEPS_BEFORE, STEPS_AFTER = 64, 2, 2, 2, 3
TIMEOUT_S = 3000  # each process compiles an initialiser, a train step and an eval step

# One host (or a one-process reference): shard digests, 2 steps + checkpoint, then resume
# from that checkpoint for a third step; writes its results as JSON and the final params as npz.
WORKER = textwrap.dedent("""
    import dataclasses, json, sys
    import numpy as np
    import jax

    port, process_id, num_processes, root, workdir, out = sys.argv[1:7]
    process_id, num_processes = int(process_id), int(num_processes)
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    if num_processes > 1:
        jax.distributed.initialize(coordinator_address=f"localhost:{port}",
                                   num_processes=num_processes, process_id=process_id)
    from flax.traverse_util import flatten_dict
    from ctmvs_jax import train as T
    from ctmvs_jax.config import Config, CTMVSNetConfig, DataConfig, LossConfig, OptimConfig, TrainConfig
    from ctmvs_jax.data import Pipeline, build_dataset

    data = DataConfig(dataset="dtu", root=root, train_list=root + "/train.txt",
                      val_list=root + "/val.txt", num_views=%(views)d, height=%(size)d,
                      width=%(size)d, num_workers=1, prefetch=2)
    train = TrainConfig(global_batch_size=%(batch)d, epochs=1, log_every=1, image_every=0,
                        max_val_batches=1, max_steps=%(before)d)
    config = Config("multiprocess", CTMVSNetConfig(ndepths=(16, 8, 8)), data,
                    OptimConfig(lr=1e-3, warmup_iters=0), LossConfig(fm_weight=0.0), train)

    # This host's shard of the first global batches, as train_and_evaluate's pipeline reads it.
    pipe = Pipeline(build_dataset(data, "train"), batch_size_per_device=%(batch)d // jax.device_count(),
                    num_devices=jax.local_device_count(), shuffle=True, seed=train.seed,
                    drop_last=True, num_workers=0, process_index=jax.process_index(),
                    process_count=jax.process_count())
    shards = []
    for _, batch in zip(range(%(after)d), pipe):
        images = np.asarray(batch["images"]).reshape(-1, *batch["images"].shape[-4:])
        shards.append([float(np.float64(image).sum()) for image in images])

    first = T.train_and_evaluate(config, workdir, progress=False)
    config = dataclasses.replace(config, train=dataclasses.replace(train, max_steps=%(after)d))
    resumed = T.train_and_evaluate(config, workdir, resume=True, progress=False)
    params = flatten_dict(jax.device_get(resumed["state"].params), sep="/")
    np.savez(out + ".npz", **params)
    with open(out + ".json", "w") as f:
        json.dump({"devices": jax.device_count(), "processes": jax.process_count(),
                   "shards": shards,
                   "losses": [float(m["loss/total"]) for _, m in first["train_history"]]
                             + [float(m["loss/total"]) for _, m in resumed["train_history"]],
                   "grad_norms": [float(m["grad_norm"]) for _, m in first["train_history"]]
                                 + [float(m["grad_norm"]) for _, m in resumed["train_history"]],
                   "iterations": [first["iteration"], resumed["iteration"]]}, f)
""") % dict(views=VIEWS, size=SIZE, batch=GLOBAL_BATCH, before=STEPS_BEFORE, after=STEPS_AFTER)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """``{"single": 1 process x 1 device, "local2": 1 process x 2 devices, "hosts": [result 0,
    result 1]}`` with each run's params."""
    tmp = tmp_path_factory.mktemp("multiprocess")
    scenes = synthetic.generate_scenes(2, seed=20, height=SIZE, width=SIZE, num_views=5)
    root = layouts.write_dtu_train_layout(tmp / "data", scenes)
    script = tmp / "worker.py"
    script.write_text(WORKER)
    env = {**os.environ, "JAX_PLATFORMS": "cpu", "PYTHONPATH": str(REPO_ROOT),
           "XLA_FLAGS": "", "JAX_DEFAULT_MATMUL_PRECISION": "highest"}
    two_devices = {**env, "XLA_FLAGS": "--xla_force_host_platform_device_count=2"}
    port = _free_port()
    jobs = {
        **{name: [str(script), str(port), "0", "1", str(root), str(tmp / name),
                  str(tmp / f"{name}_out")] for name in ("single", "local2")},
        **{f"host{i}": [str(script), str(port), str(i), "2", str(root), str(tmp / "multi"),
                        str(tmp / f"host{i}_out")] for i in range(2)},
    }
    procs = {name: subprocess.Popen([sys.executable, *args],
                                    env=two_devices if name == "local2" else env, cwd=tmp,
                                    stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
             for name, args in jobs.items()}
    try:
        logs = {name: proc.communicate(timeout=TIMEOUT_S)[0] for name, proc in procs.items()}
    finally:
        for proc in procs.values():
            if proc.poll() is None:
                proc.kill()
    for name, proc in procs.items():
        assert proc.returncode == 0, f"{name} failed:\n{logs[name][-4000:]}"
    out = {}
    for name, args in jobs.items():
        result = json.loads(open(args[-1] + ".json").read())
        with np.load(args[-1] + ".npz") as npz:
            result["params"] = {k: npz[k] for k in npz.files}
        out[name] = result
    return {"single": out["single"], "local2": out["local2"], "hosts": [out["host0"], out["host1"]],
            "dir": tmp}


def test_multiprocess_topology(runs):
    assert (runs["single"]["processes"], runs["single"]["devices"]) == (1, 1)
    assert (runs["local2"]["processes"], runs["local2"]["devices"]) == (1, 2)
    for host in runs["hosts"]:
        assert (host["processes"], host["devices"]) == (2, 2)


def test_multiprocess_hosts_read_their_own_shards(runs):
    """Each host reads one sample of every global batch; together they are the single-process
    batch, in order."""
    single = runs["single"]["shards"]
    host0, host1 = (host["shards"] for host in runs["hosts"])
    assert all(len(b) == 1 for b in host0 + host1) and all(len(b) == 2 for b in single)
    for step, batch in enumerate(single):
        assert host0[step][0] != host1[step][0]
        np.testing.assert_allclose([host0[step][0], host1[step][0]], batch, rtol=1e-6)


def test_multiprocess_training_equals_one_process(runs):
    """Bit for bit the losses of every step and the parameters after 2 steps, a checkpoint, a
    resume and a third step of one process with the same 2 devices (synchronised BatchNorm and
    averaged gradients over hosts = over local devices); the two hosts hold identical replicas."""
    local, hosts = runs["local2"], runs["hosts"]
    assert local["iterations"] == [STEPS_BEFORE, STEPS_AFTER]
    for host in hosts:
        assert host["iterations"] == [STEPS_BEFORE, STEPS_AFTER]
        assert len(host["losses"]) == STEPS_AFTER
        assert host["losses"] == local["losses"]
        assert host["params"].keys() == local["params"].keys()
        for key, value in local["params"].items():
            np.testing.assert_array_equal(host["params"][key], value, err_msg=key)


def test_multiprocess_first_steps_equal_one_device(runs):
    """The same global batch on one device: the same losses until the data-parallel rounding
    has had a step to grow (see the module docstring), and the same gradient norm at step 1."""
    single, hosts = runs["single"], runs["hosts"]
    np.testing.assert_allclose(hosts[0]["losses"][:STEPS_BEFORE], single["losses"][:STEPS_BEFORE],
                               rtol=1e-5)
    np.testing.assert_allclose(hosts[0]["grad_norms"][0], single["grad_norms"][0], rtol=1e-5)


def test_multiprocess_checkpoint_written_by_both_and_resumed(runs):
    """One orbax checkpoint per save, in the shared run folder, that both hosts resumed from
    (the resumed run continues at step 2 and ends at step 3)."""
    steps = sorted(p.name for p in (runs["dir"] / "multi" / "checkpoints").iterdir()
                   if p.name.isdigit())
    assert steps == [str(STEPS_BEFORE), str(STEPS_AFTER)]
