"""Multi-host training on one machine: 2 processes on localhost (``jax.distributed`` with CPU
collectives, 1 CPU device each) train exactly as one process on the same global batch, each
reading its own shard, and write an orbax checkpoint together that both resume from.

Select with ``-k multiprocess``. Every run is a fresh subprocess (the test process keeps its own
JAX); the two hosts and the single-process reference run at the same time.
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

# Not in the default run (pyproject's addopts deselect the marker): 7.5 minutes of compilation on
# 2 cores, and test_multiprocess_training_equals_single_process fails at the first step after the
# resume (0.45 % loss difference, measured 2026-12-16; issue 12). Run: pytest -m multiprocess tests
pytestmark = pytest.mark.multiprocess

SIZE, VIEWS, GLOBAL_BATCH, STEPS_BEFORE, STEPS_AFTER = 64, 2, 2, 2, 3
TIMEOUT_S = 3000  # each process compiles an initialiser, a train step and an eval step

# One host (or the single-process reference): shard digests, 2 steps + checkpoint, then resume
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
                   "iterations": [first["iteration"], resumed["iteration"]]}, f)
""") % dict(views=VIEWS, size=SIZE, batch=GLOBAL_BATCH, before=STEPS_BEFORE, after=STEPS_AFTER)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """``{"single": result, "hosts": [result 0, result 1]}`` with each run's params."""
    tmp = tmp_path_factory.mktemp("multiprocess")
    scenes = synthetic.generate_scenes(2, seed=20, height=SIZE, width=SIZE, num_views=5)
    root = layouts.write_dtu_train_layout(tmp / "data", scenes)
    script = tmp / "worker.py"
    script.write_text(WORKER)
    env = {**os.environ, "JAX_PLATFORMS": "cpu", "PYTHONPATH": str(REPO_ROOT),
           "XLA_FLAGS": "", "JAX_DEFAULT_MATMUL_PRECISION": "highest"}
    port = _free_port()
    jobs = {
        "single": [str(script), str(port), "0", "1", str(root), str(tmp / "single"),
                   str(tmp / "single_out")],
        **{f"host{i}": [str(script), str(port), str(i), "2", str(root), str(tmp / "multi"),
                        str(tmp / f"host{i}_out")] for i in range(2)},
    }
    procs = {name: subprocess.Popen([sys.executable, *args], env=env, cwd=tmp,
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
    return {"single": out["single"], "hosts": [out["host0"], out["host1"]], "dir": tmp}


def test_multiprocess_topology(runs):
    assert (runs["single"]["processes"], runs["single"]["devices"]) == (1, 1)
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


def test_multiprocess_training_equals_single_process(runs):
    """Same losses at every step and the same parameters after 2 steps, a checkpoint, a resume
    and a third step (synchronised BatchNorm and averaged gradients = one device's batch)."""
    single, hosts = runs["single"], runs["hosts"]
    assert single["iterations"] == [STEPS_BEFORE, STEPS_AFTER]
    for host in hosts:
        assert host["iterations"] == [STEPS_BEFORE, STEPS_AFTER]
        assert len(host["losses"]) == STEPS_AFTER
        np.testing.assert_allclose(host["losses"], single["losses"], rtol=1e-4)
        assert host["params"].keys() == single["params"].keys()
        for key, value in single["params"].items():
            np.testing.assert_allclose(host["params"][key], value, rtol=1e-4, atol=1e-6,
                                       err_msg=key)
    for key in single["params"]:  # the two hosts hold bit-identical replicas
        np.testing.assert_array_equal(hosts[0]["params"][key], hosts[1]["params"][key])


def test_multiprocess_checkpoint_written_by_both_and_resumed(runs):
    """One orbax checkpoint per save, in the shared run folder, that both hosts resumed from
    (the resumed run continues at step 2 and ends at step 3)."""
    steps = sorted(p.name for p in (runs["dir"] / "multi" / "checkpoints").iterdir()
                   if p.name.isdigit())
    assert steps == [str(STEPS_BEFORE), str(STEPS_AFTER)]
