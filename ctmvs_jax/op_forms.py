"""Which implementation each op family takes: the CPU-tuned forms or the plain XLA ops.

Every CPU-tuned form is an exact rewrite of a plain op that was measured faster on XLA:CPU
(``ctmvs_jax.conv_ops``, ``ctmvs_jax.deform_conv``); on GPUs and TPUs the plain ops are what
XLA's own kernels (cuDNN, the TPU convolution emitter) are built for. Families:

- ``conv3d``: ``cpu_tuned`` = depth taps folded into one 2D convolution
  (``conv3d_depth_folded``); ``xla`` = ``lax.conv_general_dilated`` in 3D.
- ``kernel_grad``: ``cpu_tuned`` = 2D kernel gradients as tap-by-tap matrix products
  (``conv2d_kernel_grad``, also the DFGA deconvolution's); ``xla`` = autodiff.
- ``schedule``: ``cpu_tuned`` = hand-written backward passes that keep only the inputs, recompute
  in the backward pass and order XLA's schedule with data dependencies (``add_dependency``);
  ``xla`` = none of it (autodiff keeps what it keeps, XLA schedules).
- ``transpose``: ``cpu_tuned`` = transposed convolutions as sub-pixel phases of stride-1
  convolutions (``conv_transpose_subpixel``); ``xla`` = one lhs-dilated convolution
  (``lax.conv_transpose``'s form).
- ``dcn``: ``cpu_tuned`` = the row-gather deformable convolution with its hand-written VJP;
  ``xla`` = 36 plain gathers of the projected table, summed; the table's gradient by
  scatter-adds chained into one buffer (``deform_conv.gathered_sum``: autodiff's one zero
  table per gather cost 17 GB more in the 512x640 train step compiled for an H100).
- ``warp``: ``cpu_tuned`` = in inference, each source view's warped squared difference one
  depth plane at a time (``lax.map``), so the four bilinear corner gathers of a whole volume
  (4x its size, the forward's peak at 512x640) never coexist; training and ``xla`` = the whole
  volume at once (``cost_volume.warped_squared_difference``).

A spec string (``CTMVSNetConfig.ops``) is ``"auto"``, ``"cpu_tuned"`` or ``"xla"``, optionally
followed by per-family overrides: ``"xla,dcn=cpu_tuned"``. ``auto`` picks by
``jax.default_backend()`` (:data:`AUTO_EXCEPTIONS`): ``cpu`` -> ``cpu_tuned`` (measured faster
on XLA:CPU, family by family), anything else -> ``xla``, except ``dcn=cpu_tuned`` on GPUs.
The exception is XLA:GPU's buffer assignment for an H100 (``benchmarks/gpu_aot.py``, compiled
without a device, 2026-12-25): the N=5 512x640 train step needs 9.32 GB with every family
plain and 5.52 GB with the row-gather DCN (the plain one holds a 9-tap table and its gradient,
1.9 GB each, for every full-resolution layer), the DTU-size forward 2.47 GB either way. Its
speed on a GPU is not measured yet (``benchmarks/device_check.py`` times ``auto`` first).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

FORMS = ("cpu_tuned", "xla")
FAMILIES = ("conv3d", "kernel_grad", "schedule", "transpose", "dcn", "warp")


@dataclass(frozen=True)
class OpForms:
    """The resolved form (``"cpu_tuned"`` or ``"xla"``) of every op family; hashable, so it can
    be a Flax module attribute. Fields: see the module docstring."""

    conv3d: str = "cpu_tuned"
    kernel_grad: str = "cpu_tuned"
    schedule: str = "cpu_tuned"
    transpose: str = "cpu_tuned"
    dcn: str = "cpu_tuned"
    warp: str = "cpu_tuned"

    def __post_init__(self):
        for family in FAMILIES:
            if getattr(self, family) not in FORMS:
                raise ValueError(f"OpForms.{family}: expected one of {FORMS}, got "
                                 f"{getattr(self, family)!r}")

    def tuned(self, family: str) -> bool:
        """Whether ``family`` takes its CPU-tuned form."""
        return getattr(self, family) == "cpu_tuned"

    def spec(self) -> str:
        """The shortest spec string that :func:`resolve_ops` reads back as these forms: the
        forms of most families, then the others as overrides (``"xla,dcn=cpu_tuned"``)."""
        forms = [getattr(self, family) for family in FAMILIES]
        base = max(FORMS, key=forms.count)
        return ",".join([base] + [f"{family}={form}" for family, form in zip(FAMILIES, forms)
                                  if form != base])


CPU_TUNED = OpForms()
PLAIN_XLA = OpForms(*(("xla",) * len(FAMILIES)))


#: ``auto``'s choices that differ from its rule (``cpu_tuned`` on CPU, ``xla`` elsewhere), per
#: backend (``jax.default_backend()``) and family; the evidence is in the module docstring.
AUTO_EXCEPTIONS = {"gpu": {"dcn": "cpu_tuned"}}


def auto_form(backend: str | None = None, family: str | None = None) -> str:
    """``auto``'s form of ``family`` on ``backend`` (default ``jax.default_backend()``):
    ``"cpu_tuned"`` on the CPU backend, ``"xla"`` elsewhere, but :data:`AUTO_EXCEPTIONS`."""
    if backend is None:
        import jax  # here, so that the config module can validate specs without importing jax

        backend = jax.default_backend()
    exceptions = AUTO_EXCEPTIONS.get(backend, {})
    if family in exceptions:
        return exceptions[family]
    return "cpu_tuned" if backend == "cpu" else "xla"


def resolve_ops(spec: str | OpForms | None, backend: str | None = None) -> OpForms:
    """The :class:`OpForms` of a spec string (see the module docstring), an :class:`OpForms`
    (returned as is) or ``None`` (= ``"auto"``).

    Raises ``ValueError`` naming ``CTMVSNetConfig.ops`` and the accepted values otherwise.
    """
    if isinstance(spec, OpForms):
        return spec
    text = "auto" if spec is None else str(spec)
    base, *overrides = [part.strip() for part in text.split(",")]
    accepted = ("auto",) + FORMS
    if base not in accepted:
        raise ValueError(f"CTMVSNetConfig.ops={text!r}: expected 'auto', 'cpu_tuned' or 'xla', "
                         f"optionally followed by ',family=form' overrides (families: "
                         f"{', '.join(FAMILIES)})")
    forms = {family: auto_form(backend, family) if base == "auto" else base
             for family in FAMILIES}
    for item in overrides:
        family, _, form = (s.strip() for s in item.partition("="))
        if family not in FAMILIES or form not in accepted:
            raise ValueError(f"CTMVSNetConfig.ops={text!r}: override {item!r} must be family=form "
                             f"with family in {FAMILIES} and form in {accepted}")
        forms[family] = auto_form(backend, family) if form == "auto" else form
    return dataclasses.replace(CPU_TUNED, **forms)
