"""What makes the values of an MVSNet camera usable (pure numpy; :func:`ctmvs_jax.data.io.read_cam`
turns each problem into an error naming the file and line).

- **Rotation**: the extrinsic's 3x3 block ``R`` must be orthonormal,
  ``max|R^T R - I| <= ROTATION_TOLERANCE``, with ``det R > 0`` (a rotation, not a reflection).
  1e-3 leaves room for the 6 significant digits of the shipped files (~1e-6) and is far below
  what a wrong matrix gives.
- **Intrinsic**: positive focal lengths ``K[0, 0]``, ``K[1, 1]`` and an invertible ``K``
  (condition number below ``1e12``).
- **Sweep** (the depth line ``DEPTH_MIN DEPTH_INTERVAL [DEPTH_NUM [DEPTH_MAX]]``):
  ``DEPTH_INTERVAL > 0``, ``DEPTH_NUM >= 1`` and ``DEPTH_MAX > DEPTH_MIN`` where given.

Each function returns ``None`` when the values are fine, else a message saying what was expected
and what was found.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

ROTATION_TOLERANCE = 1e-3
MAX_INTRINSIC_CONDITION = 1e12

__all__ = ["ROTATION_TOLERANCE", "rotation_problem", "intrinsic_problem", "sweep_problem"]


def rotation_problem(rotation: np.ndarray) -> str | None:
    """``rotation`` ``[3, 3]``: why it is not a rotation, or None."""
    rotation = np.asarray(rotation, np.float64)
    error = float(np.abs(rotation.T @ rotation - np.eye(3)).max())
    if not error <= ROTATION_TOLERANCE:
        return (f"expected an orthonormal rotation R, max|R^T R - I| <= {ROTATION_TOLERANCE:g}, "
                f"got {error:.3g}")
    det = float(np.linalg.det(rotation))
    if det <= 0:
        return f"expected a rotation R with det +1, got a reflection (det {det:.3g})"
    return None


def intrinsic_problem(intrinsic: np.ndarray) -> tuple[int, str] | None:
    """``intrinsic`` ``[3, 3]``: ``(row, message)`` of the first problem, or None."""
    k = np.asarray(intrinsic, np.float64)
    for row, name in ((0, "fx = K[0, 0]"), (1, "fy = K[1, 1]")):
        if not k[row, row] > 0:
            return row, f"expected a positive focal length {name}, got {k[row, row]:g}"
    if not np.linalg.cond(k) < MAX_INTRINSIC_CONDITION:
        return 0, f"expected an invertible intrinsic K, got a singular one (det {np.linalg.det(k):.3g})"
    return None


def sweep_problem(fields: Sequence[float]) -> str | None:
    """The depth line's 2-4 ``fields``: why they describe no depth sweep, or None."""
    if not fields[1] > 0:
        return f"expected DEPTH_INTERVAL (2nd field) > 0, got {fields[1]:g}"
    if len(fields) >= 3 and not fields[2] >= 1:
        return f"expected DEPTH_NUM (3rd field) >= 1, got {fields[2]:g}"
    if len(fields) == 4 and not fields[3] > fields[0]:
        return (f"expected DEPTH_MAX (4th field) > DEPTH_MIN (1st field), got "
                f"{fields[3]:g} <= {fields[0]:g}")
    return None
