"""The config tree and its one override mechanism: values parsed by annotation (not guessed from
the current value), unknown keys and wrong types named, range checks with one-line messages,
``--help`` listing every field with its docstring, stored configs read back (older layouts too),
and the presets' values. No JAX work: all of it is plain Python."""

import dataclasses
import json

import pytest

from ctmvs_jax.cli import eval as eval_cli
from ctmvs_jax.cli import train as train_cli
from ctmvs_jax.config import (SECTIONS, Config, ConfigError, CTMVSNetConfig, evaluation_config,
                              get_preset, upgrade_config_dict)
from ctmvs_jax.overrides import (OverrideError, apply_overrides, config_from_dict, field_docs,
                                 fields_help)


def test_values_are_parsed_by_annotation():
    config = apply_overrides(get_preset("dtu"), [
        "data.train_list=123",             # str: a file name, not the int 123
        "data.val_list=none",              # str | None
        "model.ndepths=(32,16,8)",
        "model.cost_base_channels=[8, 8, 16]",
        "model.depth_interval_ratios=4,2,1",  # ints into a float tuple
        "model.amt_layers=(('self',), ('self', 'cross'), ('self', 'self'))",
        "model.remat_cost_regularizer=yes",
        "train.max_val_batches=7",
        "fusion.dynamic_levels=2,3,4",
        "eval.tnt_tau=0.5",
    ])
    assert config.data.train_list == "123" and config.data.val_list is None
    assert config.model.ndepths == (32, 16, 8) and config.model.cost_base_channels == (8, 8, 16)
    assert config.model.depth_interval_ratios == (4.0, 2.0, 1.0)
    assert all(isinstance(r, float) for r in config.model.depth_interval_ratios)
    assert config.model.amt_layers == (("self",), ("self", "cross"), ("self", "self"))
    assert config.model.remat_cost_regularizer is True
    assert config.train.max_val_batches == 7 and config.fusion.dynamic_levels == (2, 3, 4)
    assert config.eval.tnt_tau == 0.5


def _refused_in_one_line(item: str, error: type, message: str) -> None:
    """``--set item`` on the dtu preset raises ``error`` with ``message`` on one line."""
    with pytest.raises(error) as err:
        apply_overrides(get_preset("dtu"), [item])
    assert message in str(err.value) and "\n" not in str(err.value)


@pytest.mark.parametrize("item, message", [
    ("train.nonsense=1", "TrainConfig has no field 'nonsense' (fields: epochs, "),
    ("fusion.nope=1", "FusionConfig has no field 'nope' (fields: method, conf_threshold"),
    ("optimizer.lr=1", "expected section.field with a section of model, data"),
    ("model.ndepths", "expected section.field=value"),
    ("train.max_steps=1.5", "train.max_steps='1.5': expected int | None"),
    ("train.validate_at_start=maybe", "train.validate_at_start='maybe': expected bool"),
    ("model.attention_heads=eight", "model.attention_heads='eight': expected int"),
    ("model.ndepths=(48,x,8)", "model.ndepths='(48,x,8)': expected tuple[int, ...]"),
    ("model.amt_layers=(('self','crosss'),)", "expected tuple[tuple[Literal['self', 'cross']"),
])
def test_unknown_keys_and_wrong_types_are_named(item, message):
    _refused_in_one_line(item, OverrideError, message)


@pytest.mark.parametrize("item, message", [
    ("train.lr=-1", "lr=-1.0: expected a positive rate"),
    ("train.max_steps=-5", "train.max_steps=-5: expected None or >= 1"),
    ("train.keep_checkpoints=0", "train.keep_checkpoints=0: expected >= 1"),
    ("model.ndepths=(0,8,8)", "ndepths[0]=0"),
    ("model.ndepths=(48,-8,8)", "ndepths[1]=-8"),
    ("data.num_depth=0", "data.num_depth=0: expected at least 2"),
    ("data.interval_scale=0", "data.interval_scale=0.0: expected a positive number"),
    ("data.interval_scale=-1", "data.interval_scale=-1.0: expected a positive number"),
    ("data.num_views=1", "data.num_views=1: expected at least 2"),
    ("eval.num_views=1", "eval.num_views=1: expected None or at least 2"),
    ("data.height=500", "data.height=500: expected a positive multiple of 32"),
    ("fusion.method=fusibile", "fusion.method='fusibile'"),
    ("fusion.pix_threshold=-1", "fusion.pix_threshold=-1.0: expected a positive number"),
    ("fusion.rel_depth_threshold=0", "fusion.rel_depth_threshold=0.0: expected a positive"),
    ("fusion.disp_threshold=nan", "fusion.disp_threshold=nan: expected a positive number"),
    ("fusion.conf_threshold=nan", "fusion.conf_threshold=nan: expected a finite number"),
    ("fusion.thres_view=-1", "fusion.thres_view=-1: expected >= 0"),
])
def test_values_out_of_range_are_refused_in_one_line(item, message):
    _refused_in_one_line(item, ValueError, message)


def test_every_field_is_documented_and_listed_by_help():
    for name, cls in SECTIONS.items():
        docs = field_docs(cls)
        missing = [f.name for f in dataclasses.fields(cls) if not docs.get(f.name)]
        assert not missing, f"{cls.__name__}: no docstring for {missing}"
    listing = fields_help(get_preset("synthetic"))
    assert "  data.num_views (int) = 3\n      views per sample (reference + sources)" in listing
    train_help = train_cli.build_parser("synthetic").format_help()
    assert "--set SECTION.FIELD=VALUE" in train_help and "train.keep_checkpoints (int) = 3" in train_help
    assert "optim.lr (float) = 0.001" in train_help and "loss.fm_form (str) = 'paper'" in train_help
    assert "fusion.thres_view" not in train_help  # training has no fusion settings
    eval_help = eval_cli.build_parser("dtu").format_help()
    assert "fusion.method (str) = 'gipuma'" in eval_help
    assert "eval.batch_per_device (int) = 1" in eval_help


def test_eval_offers_only_the_presets_it_can_evaluate(capsys):
    with pytest.raises(SystemExit) as exit_:
        eval_cli.build_parser().parse_args(["--preset", "blendedmvs"])
    assert exit_.value.code == 2
    assert "invalid choice: 'blendedmvs' (choose from" in capsys.readouterr().err


def test_cli_user_errors_are_one_line_with_exit_code_2(capsys):
    assert train_cli.main(["--preset", "dtu", "--set", "train.keep_checkpoints=0",
                           "--print-config"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["train.py: error: train.keep_checkpoints=0: expected >= 1 (the latest "
                   "checkpoint is what --resume continues from)"]
    assert train_cli.main(["--preset", "dtu", "--set", "data.train_list=123",
                           "--print-config"]) == 0
    assert json.loads(capsys.readouterr().out)["data"]["train_list"] == "123"
    for bad in ("data.num_views=1", "data.height=100", "train.lr=abc"):  # were tracebacks
        assert train_cli.main(["--preset", "dtu", "--set", bad, "--print-config"]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("train.py: error: ")


def test_the_older_train_spellings_of_optimiser_and_loss_fields_still_work():
    config = apply_overrides(get_preset("dtu"), ["train.lr=5e-4", "train.fm_clamp=(1.2,3.5)",
                                                 "train.epochs=3"])
    assert config.optim.lr == 5e-4 and config.loss.fm_clamp == (1.2, 3.5)
    assert config.train.epochs == 3
    assert "train.lr -> optim.lr" in fields_help(config)


def test_stored_configs_read_back_also_in_older_layouts():
    config = apply_overrides(get_preset("synthetic"), ["model.ndepths=(16,8,8)"])
    stored = json.loads(json.dumps(dataclasses.asdict(config)))  # as a checkpoint's meta
    assert config_from_dict(stored) == config
    # a config written before the fusion / eval sections existed: their defaults
    older = {k: v for k, v in stored.items() if k in ("name", "model", "data", "optim", "loss",
                                                      "train")}
    restored = config_from_dict(older)
    assert (restored.model, restored.data, restored.optim, restored.loss, restored.train) == (
        config.model, config.data, config.optim, config.loss, config.train)
    assert upgrade_config_dict(older)["train"] == stored["train"]
    # before optim / loss had their own sections their fields were train.*
    flat = dict(older, train={**stored["train"], **stored["optim"], **stored["loss"]})
    assert config_from_dict(flat) == dataclasses.replace(config, fusion=restored.fusion,
                                                         eval=restored.eval)
    with pytest.raises(OverrideError, match="TrainConfig has no field"):
        config_from_dict({**stored, "train": {**stored["train"], "unknown_field": 1}})


def test_presets():
    synthetic = get_preset("synthetic")
    assert (synthetic.data.dataset, synthetic.data.num_views, synthetic.data.height,
            synthetic.data.width, synthetic.data.stream_length,
            synthetic.data.stream_val_length) == ("synthetic", 3, 64, 96, 250, 32)
    assert synthetic.train.epochs == 40 and synthetic.train.checkpoint_every == 250
    assert synthetic.optim.lr_milestones == (24, 32) and synthetic.optim.warmup_iters == 200
    assert synthetic.loss.fm_weight == 0.0
    # CE only by measurement (docs/training.md, "The loss, measured"); the paper's FM form stays
    # the default of LossConfig, so --set loss.fm_weight=1.2 gives the paper's loss.
    dtu_loss = get_preset("dtu").loss
    assert dtu_loss.fm_weight == 0.0 and (dtu_loss.fm_form, dtu_loss.fm_clamp) == ("paper", (0.6, 1.7))
    assert get_preset("blendedmvs").loss.fm_weight == 1.2
    assert get_preset("blendedmvs").data.num_views == 4
    assert get_preset("dtu").model == CTMVSNetConfig() and isinstance(get_preset("tnt"), Config)
    # evaluation reads the synthetic preset's scenes as DTU, at eval.num_views (5, as DTU's test)
    evaluated = evaluation_config(synthetic)
    assert (evaluated.data.dataset, evaluated.data.num_views) == ("dtu", 5)
    assert evaluation_config(get_preset("dtu")).data == get_preset("dtu").data
    three = evaluation_config(apply_overrides(synthetic, ["eval.num_views=3"]))
    assert three.data.num_views == 3 and three.data.height == synthetic.data.height
    with pytest.raises(ConfigError, match="unknown preset 'nope'"):
        get_preset("nope")
