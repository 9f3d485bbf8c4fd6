"""The input pipeline: seeded per-epoch shuffling, batches shaped for ``pmap``, background decoding
with a bounded prefetch queue, exact resumption and multi-host sharding.

Every array leaf of a sample (nested dicts kept) is stacked to ``[num_devices,
batch_size_per_device, ...]``; string leaves become numpy string arrays of shape
``[num_devices, batch_size_per_device]`` (drop them before ``device_put``); a boolean ``"valid"``
leaf ``[num_devices, batch_size_per_device]`` marks padding rows.

Order: epoch ``e`` visits ``default_rng([seed, e]).permutation(len(dataset))`` (or ``0..n-1``
without shuffling), cut into global batches of ``process_count * num_devices *
batch_size_per_device`` samples; process ``p`` reads only the ``p``-th contiguous slice of each
global batch. The last incomplete global batch is dropped (``drop_last=True``) or filled with
samples from the start of the epoch's order marked ``valid=False``. Batches depend only on
``(seed, epoch, step, process_index)``, never on thread timing, so :meth:`Pipeline.state` /
:meth:`Pipeline.restore` resume exactly.
"""

from __future__ import annotations

import queue
import threading
from collections import deque
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any, Iterator, Mapping, Sequence

import numpy as np

__all__ = ["Pipeline", "collate"]

_END = object()


class _Failure:
    def __init__(self, error: BaseException):
        self.error = error


def collate(samples: Sequence[Mapping[str, Any]], leading: tuple[int, ...]) -> dict:
    """Stack samples (nested dicts of arrays / scalars / strings) into arrays of ``leading + shape``."""
    first = samples[0]
    out = {}
    for key, value in first.items():
        values = [s[key] for s in samples]
        if isinstance(value, Mapping):
            out[key] = collate(values, leading)
        elif isinstance(value, str):
            out[key] = np.array(values).reshape(leading)
        else:
            arrays = [np.asarray(v) for v in values]
            shapes = {a.shape for a in arrays}
            if len(shapes) > 1:
                raise ValueError(f"collate: samples disagree on the shape of {key!r}: "
                                 f"{sorted(shapes)} (e.g. few_views='shrink' with batch > 1)")
            out[key] = np.stack(arrays).reshape(leading + arrays[0].shape)
    return out


class Pipeline:
    """Batches of a map-style dataset (``len`` / ``getitem``) for ``pmap`` training.

    Args:
      dataset: anything with ``__len__`` and ``__getitem__(int) -> sample dict``.
      batch_size_per_device: samples per device per step.
      num_devices: local devices (the leading batch axis).
      shuffle: reshuffle every epoch (seeded); False keeps dataset order.
      seed: shuffling seed.
      drop_last: True (or ``"drop"``) drops the last incomplete global batch, False (or
        ``"pad"``) pads it with rows marked ``valid=False``.
      num_workers: decoding threads (0 = decode in the consuming thread, no prefetch).
      prefetch: batches decoded ahead; the ready queue holds at most this many.
      process_index / process_count: this host's slice of every global batch
        (``jax.process_index()`` / ``jax.process_count()``).

    Iterating yields the batches from the current position (:meth:`state`) to the end of that
    epoch and then moves to the next epoch, so ``for epoch ...: for batch in pipeline:`` works.
    """

    def __init__(self, dataset, batch_size_per_device: int = 1, num_devices: int = 1,
                 shuffle: bool = True, seed: int = 0, drop_last: bool | str = True, num_workers: int = 4,
                 prefetch: int = 4, process_index: int = 0, process_count: int = 1):
        if batch_size_per_device < 1 or num_devices < 1:
            raise ValueError(f"Pipeline: expected batch_size_per_device >= 1 and num_devices >= 1, "
                             f"got {batch_size_per_device} and {num_devices}")
        if not 0 <= process_index < process_count:
            raise ValueError(f"Pipeline: expected 0 <= process_index < process_count, got "
                             f"{process_index} / {process_count}")
        if num_workers < 0 or prefetch < 1:
            raise ValueError(f"Pipeline: expected num_workers >= 0 and prefetch >= 1, got "
                             f"{num_workers} / {prefetch}")
        if isinstance(drop_last, str):
            if drop_last not in ("drop", "pad"):
                raise ValueError(f"Pipeline: drop_last must be True/False, 'drop' or 'pad', got "
                                 f"{drop_last!r}")
            drop_last = drop_last == "drop"
        self.dataset = dataset
        self.batch_size_per_device = int(batch_size_per_device)
        self.num_devices = int(num_devices)
        self.shuffle = bool(shuffle)
        self.seed = int(seed)
        self.drop_last = bool(drop_last)
        self.num_workers = int(num_workers)
        self.prefetch = int(prefetch)
        self.process_index = int(process_index)
        self.process_count = int(process_count)
        self.local_batch_size = self.batch_size_per_device * self.num_devices
        self.global_batch_size = self.local_batch_size * self.process_count
        n = len(dataset)
        self.steps_per_epoch = (n // self.global_batch_size if self.drop_last
                                else -(-n // self.global_batch_size))
        if self.steps_per_epoch == 0:
            raise ValueError(f"Pipeline: {n} samples give no complete global batch of "
                             f"{self.global_batch_size} ({self.process_count} processes x "
                             f"{self.num_devices} devices x {self.batch_size_per_device}); use "
                             f"drop_last=False to pad")
        self._epoch, self._step = 0, 0

    # -- position ----------------------------------------------------------------------------
    def state(self) -> dict[str, int]:
        """The position of the next batch: ``{"epoch": e, "step": s}`` (save it with a checkpoint)."""
        if self._step >= self.steps_per_epoch:
            return {"epoch": self._epoch + 1, "step": 0}
        return {"epoch": self._epoch, "step": self._step}

    def restore(self, state: Mapping[str, int]) -> None:
        """Continue from a :meth:`state` (the next batch is exactly the one that followed it)."""
        epoch, step = int(state["epoch"]), int(state["step"])
        if epoch < 0 or not 0 <= step < self.steps_per_epoch:
            raise ValueError(f"Pipeline.restore: expected epoch >= 0 and 0 <= step < "
                             f"{self.steps_per_epoch}, got {dict(state)}")
        self._epoch, self._step = epoch, step

    def __len__(self) -> int:
        return self.steps_per_epoch

    # -- the plan ----------------------------------------------------------------------------
    def epoch_order(self, epoch: int) -> np.ndarray:
        """The dataset indices of ``epoch`` in visiting order (all processes)."""
        n = len(self.dataset)
        if not self.shuffle:
            return np.arange(n)
        return np.random.default_rng([self.seed, epoch]).permutation(n)

    def plan(self, epoch: int) -> tuple[np.ndarray, np.ndarray]:
        """This process's ``(indices, valid)``, each ``[steps_per_epoch, local_batch_size]``."""
        order = self.epoch_order(epoch)
        total = self.steps_per_epoch * self.global_batch_size
        valid = np.arange(total) < len(order)
        if total > len(order):
            order = np.resize(order, total)  # repeats from the start of the order
        order, valid = order[:total], valid[:total]
        shape = (self.steps_per_epoch, self.process_count, self.local_batch_size)
        p = self.process_index
        return order.reshape(shape)[:, p], valid.reshape(shape)[:, p]

    # -- iteration ---------------------------------------------------------------------------
    def fetch(self, epoch: int, index: int):
        """Sample ``index`` of ``epoch``: ``dataset.epoch_item(epoch, index)`` where the dataset
        has it (data that differs per epoch, e.g. :class:`~ctmvs_jax.data.stream.SyntheticStream`'s
        fresh scenes), else ``dataset[index]``."""
        epoch_item = getattr(self.dataset, "epoch_item", None)
        return epoch_item(epoch, index) if epoch_item is not None else self.dataset[index]

    def _collate(self, samples, valid) -> dict:
        leading = (self.num_devices, self.batch_size_per_device)
        batch = collate(samples, leading)
        batch["valid"] = np.asarray(valid, bool).reshape(leading)
        return batch

    def __iter__(self) -> Iterator[dict]:
        start = self.state()
        return self._iterate(start["epoch"], start["step"])

    def _iterate(self, epoch: int, start_step: int) -> Iterator[dict]:
        indices, valid = self.plan(epoch)
        steps = range(start_step, self.steps_per_epoch)
        if self.num_workers == 0:
            for step in steps:
                batch = self._collate([self.fetch(epoch, int(i)) for i in indices[step]], valid[step])
                self._epoch, self._step = epoch, step + 1
                yield batch
            self._epoch, self._step = epoch + 1, 0
            return
        ready: queue.Queue = queue.Queue(maxsize=self.prefetch)
        stop = threading.Event()
        thread = threading.Thread(target=self._produce, args=(epoch, indices, valid, steps, ready, stop),
                                  name="ctmvs-data-producer", daemon=True)
        thread.start()
        try:
            while True:
                item = ready.get()
                if item is _END:
                    break
                if isinstance(item, _Failure):
                    raise item.error
                step, batch = item
                self._epoch, self._step = epoch, step + 1
                yield batch
            self._epoch, self._step = epoch + 1, 0
        finally:
            stop.set()
            while thread.is_alive():  # unblock a producer waiting on a full queue
                try:
                    ready.get(timeout=0.05)
                except queue.Empty:
                    pass
            thread.join()

    def _produce(self, epoch, indices, valid, steps, ready: queue.Queue, stop: threading.Event) -> None:
        """Submit decoding ``prefetch`` batches ahead, collate in order, hand over through ``ready``."""

        def put(item) -> bool:
            while not stop.is_set():
                try:
                    ready.put(item, timeout=0.05)
                    return True
                except queue.Full:
                    continue
            return False

        pool = ThreadPoolExecutor(max_workers=self.num_workers, thread_name_prefix="ctmvs-data")
        pending: deque[tuple[int, list[Future]]] = deque()
        try:
            for step in steps:
                if stop.is_set():
                    return
                pending.append((step, [pool.submit(self.fetch, epoch, int(i))
                                       for i in indices[step]]))
                if len(pending) > self.prefetch:
                    s, futures = pending.popleft()
                    if not put((s, self._collate([f.result() for f in futures], valid[s]))):
                        return
            while pending and not stop.is_set():
                s, futures = pending.popleft()
                if not put((s, self._collate([f.result() for f in futures], valid[s]))):
                    return
            put(_END)
        except BaseException as err:  # noqa: BLE001 - re-raised in the consuming thread
            put(_Failure(err))
        finally:
            pool.shutdown(wait=True, cancel_futures=True)
