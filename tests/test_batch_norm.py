"""Re-estimated BatchNorm statistics (:mod:`ctmvs_jax.training.batch_norm`): the plain average
of every call's statistics, read out of the unmodified layers."""

import flax.linen as nn
import jax
import numpy as np
import pytest

from conftest import small_model_config, tiny_train_batch
from ctmvs_jax.layers import BatchNorm
from ctmvs_jax.training.batch_norm import (PROBE_DECAY, average_batch_stats,
                                           recalibrate_batch_stats, recalibrate_checkpoint)


class _Grouped(nn.Module):
    """A 3-call BatchNorm (``groups=3``, as the feature network's per-view calls) feeding a
    1-call one."""

    decay: float

    @nn.compact
    def __call__(self, x, train: bool = True):
        x = BatchNorm(self.decay, name="grouped")(x, train, groups=3)
        return BatchNorm(self.decay, name="single")(2.0 * x + 1.0, train)


def _update_fn(module):
    @jax.jit
    def update(params, batch_stats, batch):
        _, updates = module.apply({"params": params, "batch_stats": batch_stats}, batch["x"],
                                  mutable=["batch_stats"])
        return updates["batch_stats"]
    return update


def _at(tree, path):
    for key in path:
        tree = tree[key.key]
    return tree


def test_the_average_is_every_calls_statistics_weighted_equally():
    module = _Grouped(PROBE_DECAY)
    rng = np.random.default_rng(0)
    # 4 batches of 3 groups x 5 rows x 2 channels, each group with its own offset and scale.
    batches = [{"x": (rng.normal(size=(15, 2)) * rng.uniform(0.5, 3.0, size=(15, 1))
                      + rng.normal(size=(15, 1)) * 4).astype(np.float32)} for _ in range(4)]
    variables = module.init(jax.random.PRNGKey(0), batches[0]["x"])
    stats, info = average_batch_stats(_update_fn(module), variables["params"],
                                      variables["batch_stats"], batches)
    assert info["batches"] == 4
    assert info["calls_per_batch"] == {"grouped": {"mean": 3, "var": 3},
                                       "single": {"mean": 1, "var": 1}}
    groups = np.concatenate([b["x"].reshape(3, 5, 2) for b in batches])  # 12 calls
    # The calls' weights are equal to within (G - 1)(1 - d) relative (the module docstring), so
    # the result may differ from the exact mean by that share of the calls' spread around it.
    share = (3 - 1) * (1.0 - PROBE_DECAY)
    for name, per_call in (("mean", groups.mean(axis=1)), ("var", groups.var(axis=1, ddof=1))):
        want = per_call.mean(axis=0)
        bound = share * np.max(np.abs(per_call - want), axis=0) + 1e-5 * np.abs(want)
        assert np.all(np.abs(stats["grouped"][name] - want) <= bound), (name, stats, want)
        # ...and a plain EMA (what training keeps) is far from it.
        assert np.max(np.abs(per_call[-1] - want) - bound) > 0
    # The second layer sees each group normalised (mean 0, biased variance 1), doubled, plus 1.
    np.testing.assert_allclose(stats["single"]["mean"], [1.0, 1.0], rtol=1e-4)
    np.testing.assert_allclose(stats["single"]["var"], [4.0 * 15 / 14] * 2, rtol=1e-3)


def test_with_decay_zero_each_layers_last_call_is_averaged():
    module = _Grouped(0.0)
    rng = np.random.default_rng(2)
    batches = [{"x": (rng.normal(size=(15, 2)) * rng.uniform(0.5, 3.0, size=(15, 1))
                      + rng.normal(size=(15, 1)) * 4).astype(np.float32)} for _ in range(3)]
    variables = module.init(jax.random.PRNGKey(0), batches[0]["x"])
    stats, info = average_batch_stats(_update_fn(module), variables["params"],
                                      variables["batch_stats"], batches, decay=0.0)
    assert info["calls_per_batch"] == {"grouped": {"mean": 1, "var": 1},
                                       "single": {"mean": 1, "var": 1}}
    last = np.stack([b["x"].reshape(3, 5, 2)[-1] for b in batches])  # each batch's last group
    np.testing.assert_allclose(stats["grouped"]["mean"], last.mean(axis=1).mean(axis=0),
                               rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(stats["grouped"]["var"], last.var(axis=1, ddof=1).mean(axis=0),
                               rtol=1e-5)


def test_a_model_with_another_decay_is_refused():
    x = np.random.default_rng(1).normal(size=(15, 2)).astype(np.float32)
    module = _Grouped(0.9)  # what training uses: the updates cannot be read out
    variables = module.init(jax.random.PRNGKey(0), x)
    params, stats = variables["params"], variables["batch_stats"]
    with pytest.raises(RuntimeError, match="could not count"):
        average_batch_stats(_update_fn(module), params, stats, [{"x": x}])
    with pytest.raises(RuntimeError, match="depends on its initial value"):
        average_batch_stats(_update_fn(module), params, stats, [{"x": x}], decay=0.0)
    with pytest.raises(ValueError, match="no batches"):
        average_batch_stats(_update_fn(_Grouped(PROBE_DECAY)), params, stats, [])


def test_ctmvsnet_each_called_layer_is_re_estimated_and_dead_branches_keep_theirs():
    from ctmvs_jax import weights

    config = small_model_config()
    views = 4
    variables = weights.random_variables(config, seed=0)
    batch = tiny_train_batch(64, 64, views)
    inputs = {k: batch[k] for k in ("images", "proj_matrices", "depth_values")}
    new, info = recalibrate_batch_stats(config, variables, [inputs, inputs])  # calls="last"
    assert info["batches"] == 2
    counts = {"/".join(str(getattr(k, "key", k)) for k in path): calls for path, calls
              in jax.tree_util.tree_flatten_with_path(info["calls_per_batch"])[0]}
    # The official code's dead branches (each stage's unused first U-Net layer) are not
    # called; every other layer is.
    dead = {name for name, called in counts.items() if not called}
    assert dead == {f"cost_regularization_0/conv0_12/bn/{k}" for k in ("mean", "var")} | {
        f"cost_regularization_{s}/conv0_0/bn/{k}" for s in (1, 2) for k in ("mean", "var")}
    for path, called in jax.tree_util.tree_flatten_with_path(info["calls_per_batch"])[0]:
        got, before = _at(new["batch_stats"], path), _at(variables["batch_stats"], path)
        if called:
            assert np.all(np.isfinite(got)) and not np.allclose(got, before), path
        else:
            np.testing.assert_array_equal(got, before)
    assert new["params"] is variables["params"]
    # Two identical batches average to one batch's statistics.
    single, _ = recalibrate_batch_stats(config, variables, [inputs])
    for a, b in zip(jax.tree.leaves(new["batch_stats"]), jax.tree.leaves(single["batch_stats"])):
        np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-7)
    with pytest.raises(ValueError, match="calls must be one of"):
        recalibrate_batch_stats(config, variables, [inputs], calls="first")


def test_recalibrate_checkpoint_refuses_more_batches_than_the_data_has(tmp_path):
    from ctmvs_jax.config import get_preset
    from ctmvs_jax.overrides import apply_overrides

    config = apply_overrides(get_preset("synthetic"), ["data.stream_length=3"])
    out = tmp_path / "recalibrated.npz"
    with pytest.raises(ValueError, match="4 batches asked, the training data has 3"):
        recalibrate_checkpoint("ctmvs_jax/assets/ctmvsnet_synthetic.npz", out, config, 4)
    assert not out.exists()


def test_the_cli_reports_bad_input_in_one_line(capsys, tmp_path, monkeypatch):
    from ctmvs_jax import compilation
    from ctmvs_jax.cli.recalibrate import main

    workloads = []  # the allocator settings it asks for: forwards only, as eval.py
    monkeypatch.setattr(compilation, "prepare_cpu_process", workloads.append)
    out = tmp_path / "recalibrated.npz"
    assert main([str(tmp_path / "gone.npz"), "--out", str(out)]) == 2
    assert "checkpoint not found" in capsys.readouterr().err and workloads == ["inference"]
    assert main(["ctmvs_jax/assets/ctmvsnet_synthetic.npz", "--out", str(out), "--batches",
                 "0"]) == 2
    assert "num_batches must be >= 1, got 0" in capsys.readouterr().err
    assert main(["ctmvs_jax/assets/ctmvsnet_synthetic.npz", "--out", str(out),
                 "--set", "data.nonsense=1"]) == 2
    assert "nonsense" in capsys.readouterr().err
    assert not out.exists()
