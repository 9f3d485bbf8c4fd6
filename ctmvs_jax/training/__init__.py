"""Training CT-MVSNet, one module per idea (in the style of the Flax ImageNet example):

- :mod:`.optim`: the paper's optimiser and schedule (``WarmupMultiStepLR``, Adam with coupled
  L2 decay) and the frozen dead branches;
- :mod:`.state`: :class:`TrainState` and its replication over devices;
- :mod:`.steps`: the pmapped train / eval steps (synchronised BatchNorm, non-finite steps
  skipped) and their compiled, cached set;
- :mod:`.checkpoints`: the run's orbax checkpoints (exact resume, retention, best, corrupt-step
  recovery, failed saves surfaced, resume refused on changed settings);
- :mod:`.preemption`: SIGTERM / Ctrl-C -> save and stop;
- :mod:`.summaries`: TensorBoard scalars and images, the training log;
- :mod:`.loop`: set-up, validation and :func:`train_and_evaluate`;
- :mod:`.batch_norm`: BatchNorm statistics re-estimated after training (the shipped weights').

Data flows: config -> :func:`setup_training` (data pipelines, :mod:`ctmvs_jax.weights`, steps)
-> :func:`train_and_evaluate` (steps over batches; summaries; checkpoints).
"""

from .batch_norm import (average_batch_stats, recalibrate_batch_stats,
                         recalibrate_checkpoint)
from .checkpoints import (BEST_METRIC, RESUMABLE_FIELDS, Checkpoints, ConfigChangedError,
                          RunError, check_workdir, config_differences)
from .loop import (STEPS_IN_FLIGHT, BatchSizeError, StepsInFlight, TrainingSetup,
                   check_inputs, device_arrays, evaluate, example_inputs,
                   maybe_initialize_distributed, per_device_batch_size, setup_training,
                   train_and_evaluate)
from .optim import ADAM_EPS, learning_rate_schedule, make_optimizer, unused_parameters
from .preemption import StopRequest
from .state import AXIS, TrainState, create_train_state, replicate, unreplicate
from .steps import (StepFunctions, build_step_functions, compute_gradients, eval_step,
                    loss_weights, model_inputs, summarize_eval_sums, train_step)
from .summaries import SummaryWriter, TrainingLog, depth_images, sample_images

__all__ = [
    "AXIS", "ADAM_EPS", "BEST_METRIC", "RESUMABLE_FIELDS", "TrainState", "create_train_state",
    "replicate", "unreplicate", "learning_rate_schedule", "make_optimizer", "unused_parameters",
    "model_inputs", "compute_gradients", "train_step", "eval_step", "summarize_eval_sums",
    "StepFunctions", "build_step_functions", "loss_weights", "per_device_batch_size",
    "BatchSizeError", "check_inputs", "device_arrays", "example_inputs", "Checkpoints", "RunError",
    "ConfigChangedError", "check_workdir", "config_differences", "StopRequest", "SummaryWriter",
    "TrainingLog", "depth_images", "sample_images", "maybe_initialize_distributed",
    "TrainingSetup", "setup_training", "evaluate", "train_and_evaluate", "STEPS_IN_FLIGHT",
    "StepsInFlight", "average_batch_stats", "recalibrate_batch_stats", "recalibrate_checkpoint",
]
