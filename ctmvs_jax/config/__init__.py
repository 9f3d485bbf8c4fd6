"""The one typed config tree and its named presets (``from ctmvs_jax.config import ...``).

- :mod:`ctmvs_jax.config.schema`: the sections -- :class:`CTMVSNetConfig` (``model``),
  :class:`DataConfig`, :class:`OptimConfig`, :class:`LossConfig`, :class:`TrainConfig`,
  :class:`FusionConfig`, :class:`EvalConfig` -- in one :class:`Config`; each checks its values
  when built (:class:`ConfigError`, one line naming ``section.field``).
- :mod:`ctmvs_jax.config.presets`: :func:`get_preset`, :func:`fusion_preset`,
  :func:`evaluation_config`.

Overrides ``section.field=value``, typed from the annotations: :mod:`ctmvs_jax.overrides`.
"""

from .presets import (PRESETS, TRAIN_PRESETS, EVAL_PRESETS, fusion_preset, default_fusion,
                      get_preset, evaluation_config)
from .schema import (AttentionKind, FLOAT32_PARTS, CTMVSNetConfig, ConfigError, DATASETS,
                     DataConfig, OptimConfig, FM_FORMS, LossConfig, TrainConfig, Method, METHODS,
                     FusionConfig, EvalConfig, Config, SECTIONS, MOVED_TRAIN_FIELDS,
                     upgrade_config_dict)

__all__ = [
    "AttentionKind", "FLOAT32_PARTS", "CTMVSNetConfig", "ConfigError", "DATASETS",
    "DataConfig", "OptimConfig", "FM_FORMS", "LossConfig", "TrainConfig", "Method", "METHODS",
    "FusionConfig", "EvalConfig", "Config", "SECTIONS", "MOVED_TRAIN_FIELDS",
    "upgrade_config_dict", "PRESETS", "TRAIN_PRESETS", "EVAL_PRESETS", "fusion_preset",
    "default_fusion", "get_preset", "evaluation_config",
]
