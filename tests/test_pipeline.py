"""The input pipeline: pmap-shaped batches, seeded per-epoch order, drop/pad, exact resumption,
multi-host sharding, background decoding and its failure modes."""

import dataclasses
import threading
import time

import numpy as np
import pytest

from ctmvs_jax.config import get_preset
from ctmvs_jax.data import layouts, synthetic
from ctmvs_jax.data.datasets import DTUTrainDataset
from ctmvs_jax.data.pipeline import Pipeline, collate


class Toy:
    """A map-style dataset whose samples carry their own index (and count their loads)."""

    def __init__(self, n, fail_at=None, delay=0.0):
        self.n, self.fail_at, self.delay = n, fail_at, delay
        self.loaded = []
        self._lock = threading.Lock()

    def __len__(self):
        return self.n

    def __getitem__(self, i):
        if self.delay:
            time.sleep(self.delay)
        if i == self.fail_at:
            raise RuntimeError(f"cannot decode sample {i}")
        with self._lock:
            self.loaded.append(i)
        return {"index": np.int64(i), "image": np.full((3, 4, 5), i, np.float32),
                "nested": {"stage1": np.full((2, 2), -i, np.float32)}, "scan": f"scan{i}"}


def indices(batches):
    return [b["index"].reshape(-1)[b["valid"].reshape(-1)].tolist() for b in batches]


def test_batches_are_shaped_for_pmap():
    pipe = Pipeline(Toy(20), batch_size_per_device=3, num_devices=2, seed=1, num_workers=2)
    batch = next(iter(pipe))
    assert batch["image"].shape == (2, 3, 3, 4, 5) and batch["image"].dtype == np.float32
    assert batch["nested"]["stage1"].shape == (2, 3, 2, 2)
    assert batch["index"].shape == (2, 3) and batch["valid"].shape == (2, 3)
    assert batch["scan"].shape == (2, 3) and batch["scan"][1, 2] == f"scan{batch['index'][1, 2]}"
    np.testing.assert_array_equal(batch["image"][:, :, 0, 0, 0], batch["index"])
    assert batch["valid"].all() and pipe.steps_per_epoch == 3 == len(pipe)


def test_order_is_seeded_per_epoch_and_covers_the_dataset():
    a = Pipeline(Toy(24), 2, 2, seed=7, num_workers=2)
    b = Pipeline(Toy(24), 2, 2, seed=7, num_workers=0)
    ea0, ea1 = indices(list(a)), indices(list(a))
    eb0 = indices(list(b))
    assert ea0 == eb0  # threads or not, same batches
    assert ea0 != ea1  # reshuffled each epoch
    assert sorted(sum(ea0, [])) == list(range(24)) == sorted(sum(ea1, []))
    assert indices(list(Pipeline(Toy(24), 2, 2, seed=8))) != ea0
    assert sum(indices(list(Pipeline(Toy(24), 2, 2, shuffle=False))), []) == list(range(24))
    assert a.state() == {"epoch": 2, "step": 0}


def test_drop_last_and_padding():
    dropped = list(Pipeline(Toy(10), 2, 2, seed=0, drop_last=True))
    assert len(dropped) == 2 and all(b["valid"].all() for b in dropped)
    padded = list(Pipeline(Toy(10), 2, 2, seed=0, drop_last=False))
    assert len(padded) == 3
    assert padded[-1]["valid"].sum() == 2 and padded[-1]["valid"].reshape(-1).tolist() == [True, True, False, False]
    assert sorted(sum(indices(padded), [])) == list(range(10))
    assert indices(padded)[:2] == indices(dropped)
    assert indices(list(Pipeline(Toy(10), 2, 2, seed=0, drop_last="pad"))) == indices(padded)
    with pytest.raises(ValueError, match="'drop' or 'pad'"):
        Pipeline(Toy(10), 2, 2, drop_last="keep")
    with pytest.raises(ValueError, match="no complete global batch of 8"):
        Pipeline(Toy(5), 4, 2)
    tiny = list(Pipeline(Toy(3), 4, 2, drop_last=False))
    assert len(tiny) == 1 and tiny[0]["valid"].sum() == 3


def test_resumption_is_exact_within_and_across_epochs():
    reference = Pipeline(Toy(30), 2, 2, seed=3, drop_last=False, num_workers=3)
    full = [indices(list(reference)) for _ in range(3)]
    flat = sum(full, [])
    pipe = Pipeline(Toy(30), 2, 2, seed=3, drop_last=False, num_workers=3)
    seen = []
    for batch in pipe:
        seen += indices([batch])
        if len(seen) == 5:
            break
    state = pipe.state()
    assert state == {"epoch": 0, "step": 5}
    resumed = Pipeline(Toy(30), 2, 2, seed=3, drop_last=False, num_workers=1)
    resumed.restore(state)
    for _ in range(3):
        seen += indices(list(resumed))
    assert seen[:len(flat)] == flat
    assert resumed.state() == {"epoch": 3, "step": 0}
    with pytest.raises(ValueError, match="0 <= step < 8"):
        resumed.restore({"epoch": 0, "step": 8})


def test_multi_host_sharding_reads_only_the_own_slice():
    datasets = [Toy(26) for _ in range(2)]
    pipes = [Pipeline(d, 2, 3, seed=5, drop_last=False, process_index=p, process_count=2, num_workers=2)
             for p, d in enumerate(datasets)]
    single = Pipeline(Toy(26), 2, 6, seed=5, drop_last=False)  # one host with all 12 "devices"
    assert all(p.steps_per_epoch == single.steps_per_epoch == 3 for p in pipes)
    per_host = [list(p) for p in pipes]
    for step, global_batch in enumerate(single):
        mine = [b[step]["index"].reshape(-1) for b in per_host]
        np.testing.assert_array_equal(np.concatenate(mine), global_batch["index"].reshape(-1))
        assert not set(mine[0][per_host[0][step]["valid"].reshape(-1)]) & set(
            mine[1][per_host[1][step]["valid"].reshape(-1)])
    for p, d in zip(per_host, datasets):  # each host decoded exactly its own samples
        assert sorted(d.loaded) == sorted(np.concatenate([b["index"].reshape(-1) for b in p]).tolist())
    assert len(set(datasets[0].loaded) & set(datasets[1].loaded)) <= 2  # only padding repeats


def test_worker_errors_reach_the_consumer():
    pipe = Pipeline(Toy(16, fail_at=None), 2, 1, shuffle=False, num_workers=2)
    pipe.dataset.fail_at = 9
    got = []
    with pytest.raises(RuntimeError, match="cannot decode sample 9"):
        for batch in pipe:
            got.append(batch)
    assert len(got) == 4  # batches before the failing one arrive in order
    assert pipe.state() == {"epoch": 0, "step": 4}


def test_prefetch_is_bounded_and_threads_stop_on_break():
    before = threading.active_count()
    data = Toy(400, delay=0.001)
    pipe = Pipeline(data, 2, 1, num_workers=2, prefetch=3)
    it = iter(pipe)
    next(it)
    time.sleep(0.3)  # let the producer run as far ahead as it may
    # consumed 1 + ready queue 3 + in flight (prefetch + 1) batches of 2 samples, at most
    assert len(data.loaded) <= 2 * (1 + 3 + 4)
    it.close()
    deadline = time.time() + 5
    while threading.active_count() > before and time.time() < deadline:
        time.sleep(0.01)
    assert threading.active_count() == before


def test_collate_rejects_ragged_samples():
    with pytest.raises(ValueError, match="disagree on the shape of 'images'"):
        collate([{"images": np.zeros((3, 2))}, {"images": np.zeros((4, 2))}], (1, 2))


def test_pipeline_over_the_dtu_loader(tmp_path):
    scene = synthetic.generate_scene(21, 128, 160, num_views=5)
    root = layouts.write_dtu_train_layout(tmp_path / "dtu", [scene])
    cfg = dataclasses.replace(get_preset("synthetic").data, dataset="dtu", root=str(root),
                              num_views=3, height=128, width=160,
                              train_list=str(root / "train.txt"), train_light_idx=3)
    pipe = Pipeline(DTUTrainDataset(cfg, "train"), batch_size_per_device=2, num_devices=1,
                    seed=0, num_workers=2, prefetch=2)
    batches = list(pipe)
    assert len(batches) == 2  # 5 reference views, batches of 2, last one dropped
    b = batches[0]
    assert b["images"].shape == (1, 2, 3, 3, 128, 160)
    assert b["proj_matrices"]["stage2"].shape == (1, 2, 3, 2, 4, 4)
    assert b["src_depths"]["stage1"].shape == (1, 2, 2, 32, 40)
    assert b["depth_values"].shape == (1, 2, 192) and b["valid"].all()
