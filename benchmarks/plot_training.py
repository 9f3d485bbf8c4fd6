#!/usr/bin/env python
"""Validation curves of one or more ``train.py`` runs as a PNG (and the numbers as JSON).

Reads the validation lines that the training loop logs (``iteration N: val/stage3/...=v, ...``)
from each run's log file::

    python benchmarks/plot_training.py --out docs/training_curves.png \\
        ce=/work/runs/ce.log fm_paper=/work/runs/fm_paper.log fm_official=/work/runs/fm_official.log

Prints ``{label: [[iteration, {metric: value}], ...]}`` as JSON.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path

LINE = re.compile(r"iteration (\d+): (val/stage3/.*)$")
PANELS = (("val/stage3/abs_depth_error", "validation mean abs depth error (mm)"),
          ("val/stage3/within_4mm", "validation depth within 4 mm (%)"))


def read_log(path: Path) -> list[tuple[int, dict[str, float]]]:
    """``[(iteration, {metric: value})]`` of every validation line in ``path`` (last wins)."""
    points: dict[int, dict[str, float]] = {}
    for line in path.read_text(errors="replace").splitlines():
        match = LINE.search(line)
        if match:
            values = dict(item.split("=", 1) for item in match.group(2).split(", "))
            points[int(match.group(1))] = {k: float(v) for k, v in values.items()}
    return sorted(points.items())


def plot(runs: dict[str, list], out: Path) -> None:
    from bench_common import panel_figure, save_figure  # benchmarks/ is on sys.path

    fig, axes = panel_figure([title for _, title in PANELS], "iteration")
    for ax, (key, _) in zip(axes, PANELS):
        for label, points in runs.items():
            xs = [i for i, m in points if key in m]
            ax.plot(xs, [m[key] for _, m in points if key in m], marker="o", ms=3, label=label)
    errors = [m[PANELS[0][0]] for points in runs.values() for _, m in points if PANELS[0][0] in m]
    if errors and max(errors) > 3 * min(errors):  # a log axis only where it spans a wide range
        axes[0].set_yscale("log")
    save_figure(fig, axes, out)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("runs", nargs="+", metavar="LABEL=LOG")
    parser.add_argument("--out", type=Path, default=Path("docs/training_curves.png"))
    args = parser.parse_args(argv)
    runs = {}
    for item in args.runs:
        label, _, path = item.partition("=")
        if not path:
            parser.error(f"{item!r}: expected LABEL=LOG")
        runs[label] = read_log(Path(path))
    plot(runs, args.out)
    print(json.dumps(runs))
    return 0


if __name__ == "__main__":
    sys.exit(main())
