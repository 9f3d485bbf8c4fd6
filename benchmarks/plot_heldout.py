#!/usr/bin/env python
"""Held-out scenes' results (``benchmarks/eval_heldout.py`` JSON lines) against a budget or a
setting, one line per label, as a PNG (and the per-point means as JSON)::

    python benchmarks/plot_heldout.py --out docs/size_ab.png --xlabel "quiet training minutes" \\
        "64x96:15=/tmp/h64_880.log" "64x96:30=/tmp/h64_1760.log" "128x160:30=/tmp/h128_370.log"

Each ``LABEL:X=LOG`` is one point: the mean over the log's scenes of the fused cloud's overall
distance relative to the scene's GT-depth fusion, and of the share of GT pixels within 4 mm.
Dashed lines mark issue 11's bar (2x, 60 %).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

PANELS = (("overall_ratio", "fused cloud overall / GT-depth fusion (mean)", 2.0),
          ("within_4mm", "depth within 4 mm (%, mean)", 60.0))


def read_heldout(path: Path) -> dict[str, float]:
    """Means of ``overall_ratio`` and ``within_4mm`` over the JSON lines in ``path``, and the
    number of scenes; the lines must share one checkpoint, size and view count."""
    records = [json.loads(line) for line in path.read_text().splitlines() if line.startswith("{")]
    if not records:
        raise ValueError(f"{path}: no JSON lines of benchmarks/eval_heldout.py")
    missing = [key for key, _, _ in PANELS if key not in records[0]]
    if missing:
        raise ValueError(f"{path}: the JSON lines have no {', '.join(missing)}")
    for field in ("checkpoint", "size", "views"):
        values = sorted({str(r.get(field)) for r in records})
        if len(values) > 1:
            raise ValueError(f"{path}: one point per log, but its lines mix {field} {values}")
    means = {key: sum(r[key] for r in records) / len(records) for key, _, _ in PANELS}
    return {**means, "scenes": len(records)}


def plot(points: dict[str, list[tuple[float, dict]]], xlabel: str, out: Path) -> None:
    from bench_common import panel_figure, save_figure  # benchmarks/ is on sys.path

    fig, axes = panel_figure([title for _, title, _ in PANELS], xlabel)
    for ax, (key, _, bar) in zip(axes, PANELS):
        for label, series in points.items():
            series = sorted(series)
            ax.plot([x for x, _ in series], [m[key] for _, m in series], marker="o", label=label)
        ax.axhline(bar, color="grey", linestyle="--", linewidth=1)
    save_figure(fig, axes, out)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("points", nargs="+", metavar="LABEL:X=LOG")
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--xlabel", default="budget")
    args = parser.parse_args(argv)
    points: dict[str, list[tuple[float, dict]]] = {}
    for item in args.points:
        key, _, path = item.partition("=")
        label, _, x = key.rpartition(":")
        try:
            x_value = float(x)
        except ValueError:
            parser.error(f"{item!r}: expected LABEL:X=LOG with a number X")
        if not label or not path:
            parser.error(f"{item!r}: expected LABEL:X=LOG")
        points.setdefault(label, []).append((x_value, read_heldout(Path(path))))
    plot(points, args.xlabel, args.out)
    print(json.dumps({label: sorted(series) for label, series in points.items()}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
