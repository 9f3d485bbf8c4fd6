"""The command lines: :mod:`.train` (``train.py``, ``ctmvs-train``) and :mod:`.eval`
(``eval.py``, ``ctmvs-eval``, with ``--demo``); :mod:`.common` holds what they share (the
``--set section.field=value`` overrides of :mod:`ctmvs_jax.overrides`, one-line user errors with
exit code 2, the config listing of ``--help``); :mod:`.recalibrate` re-estimates a checkpoint's
BatchNorm statistics.
"""
