"""Helpers shared by the benchmarks: a synthetic camera rig, peak-memory measurement and the
plot scripts' figure layout.

``bench_model`` and ``bench_train`` both import this module (and ``bench_model`` runs its
training configuration through ``bench_train.run_one``), so that no benchmark imports another
in a circle.
"""

from __future__ import annotations

import resource


def synthetic_inputs(views, height, width, num_depth=192):
    """Random images ``[1, V, 3, H, W]``, a camera rig turning 0.1 rad per view with a 60 mm
    baseline (``{"stage1".."stage3": [1, V, 2, 4, 4]}`` at 1/4, 1/2, 1 of the size) and DTU-like
    depth values ``[1, num_depth]`` from 425 mm in 2.65 mm steps."""
    import numpy as np

    rng = np.random.default_rng(0)
    images = rng.uniform(size=(1, views, 3, height, width)).astype(np.float32)
    proj = {}
    for stage, scale in ((1, 0.25), (2, 0.5), (3, 1.0)):
        m = np.zeros((1, views, 2, 4, 4), np.float32)
        for v in range(views):
            angle = 0.1 * v
            m[0, v, 0, :3, :3] = [[np.cos(angle), 0, np.sin(angle)], [0, 1, 0],
                                  [-np.sin(angle), 0, np.cos(angle)]]
            m[0, v, 0, :3, 3] = [-60.0 * v, 0.0, 0.0]
            m[0, v, 0, 3, 3] = 1
            f = 1.2 * width * scale
            m[0, v, 1, :3, :3] = [[f, 0, width * scale / 2], [0, f, height * scale / 2], [0, 0, 1]]
            m[0, v, 1, 3, 3] = 1
        proj[f"stage{stage}"] = m
    depth_values = np.arange(425.0, 425.0 + 2.65 * num_depth, 2.65, dtype=np.float32)[None, :num_depth]
    return images, proj, depth_values


def peak_memory_gb(device) -> float:
    """Accelerators: ``peak_bytes_in_use``; CPU: the process's peak RSS (Linux ``VmHWM``: since
    :func:`reset_peak_rss` when that was called, else since the start)."""
    stats = device.memory_stats() if hasattr(device, "memory_stats") else None
    if stats and "peak_bytes_in_use" in stats:
        return stats["peak_bytes_in_use"] / 1e9
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1e6  # KiB -> GB
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6


def reset_peak_rss() -> bool:
    """Reset the peak-RSS mark (Linux ``/proc/self/clear_refs``) so that what is measured next
    excludes compilation; False where that is not possible. First hands the heap the compiler
    freed back to the OS (glibc ``malloc_trim``), or it would still count as resident."""
    try:
        import ctypes

        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):
        pass
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


def panel_figure(titles, xlabel):
    """A row of ``len(titles)`` plot panels, each titled, with ``xlabel`` and a light grid (the
    layout of ``plot_training`` and ``plot_heldout``): ``(figure, axes)``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(titles), figsize=(5.2 * len(titles), 3.6), dpi=110,
                             squeeze=False)
    axes = list(axes[0])
    for ax, title in zip(axes, titles):
        ax.set_title(title, fontsize=10)
        ax.set_xlabel(xlabel)
        ax.grid(alpha=0.3)
    return fig, axes


def save_figure(fig, axes, out):
    """The legend on the first panel, then ``fig`` as ``out`` (its folder created)."""
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out)
