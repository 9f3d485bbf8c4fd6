"""Result tables and files: the paper's DTU tables, generic Markdown, ``{name}.json`` / ``.md``.

Files are written atomically; JSON through :func:`ctmvs_jax.atomic.write_json` (numpy values
as Python values, non-finite floats as ``null``).
"""

from __future__ import annotations

import math
import os
from typing import Any, Mapping

import numpy as np

from ctmvs_jax.atomic import atomic_write_bytes, write_json

__all__ = ["DTU_MEAN_KEYS", "mean_dtu_results", "format_dtu_table", "format_results_markdown",
           "save_results"]

DTU_MEAN_KEYS = ("accuracy", "completeness", "overall", "acc_median", "comp_median", "overall_median")


def mean_dtu_results(results: Mapping[Any, Mapping[str, float]]) -> dict[str, float]:
    """Mean of accuracy / completeness / overall (and medians) over scans."""
    return {k: float(np.mean([r[k] for r in results.values()])) if results else math.nan
            for k in DTU_MEAN_KEYS}


def format_dtu_table(results: Mapping[Any, Mapping[str, float]], method: str = "CT-MVSNet (JAX)",
                     digits: int = 3) -> str:
    """Markdown tables in the paper's format: the method's mean Acc. / Comp. / Overall (mm),
    then one row per scan."""
    mean = mean_dtu_results(results)
    f = lambda x: "nan" if x is None or not np.isfinite(x) else f"{x:.{digits}f}"  # noqa: E731
    lines = ["| Method | Acc. (mm) | Comp. (mm) | Overall (mm) |",
             "| --- | ---: | ---: | ---: |",
             f"| {method} | {f(mean['accuracy'])} | {f(mean['completeness'])} | {f(mean['overall'])} |",
             "",
             "| Scan | Acc. (mm) | Comp. (mm) | Overall (mm) | Acc. median | Comp. median |",
             "| --- | ---: | ---: | ---: | ---: | ---: |"]
    for scan, r in results.items():
        lines.append(f"| {scan} | {f(r['accuracy'])} | {f(r['completeness'])} | {f(r['overall'])} "
                     f"| {f(r['acc_median'])} | {f(r['comp_median'])} |")
    lines.append(f"| **Mean** | {f(mean['accuracy'])} | {f(mean['completeness'])} | "
                 f"{f(mean['overall'])} | {f(mean['acc_median'])} | {f(mean['comp_median'])} |")
    return "\n".join(lines)


def format_results_markdown(results: Mapping[Any, Any], title: str | None = None) -> str:
    """Markdown for a results mapping: the DTU tables when every entry has accuracy /
    completeness / overall, otherwise one row per entry and one column per scalar field."""
    rows = {k: (v._asdict() if hasattr(v, "_asdict") else v) for k, v in results.items()}
    lines = [f"# {title}", ""] if title else []
    if rows and all(isinstance(v, Mapping) and {"accuracy", "completeness", "overall"} <= set(v)
                    for v in rows.values()):
        return "\n".join(lines + [format_dtu_table(rows)]) + "\n"
    if rows and all(isinstance(v, Mapping) for v in rows.values()):
        cols = [c for c in dict.fromkeys(c for v in rows.values() for c in v)
                if all(isinstance(v.get(c), (int, float, np.number)) for v in rows.values() if c in v)]
        lines += ["| name | " + " | ".join(cols) + " |", "| --- |" + " ---: |" * len(cols)]
        for name, v in rows.items():
            cells = [f"{float(v[c]):.4g}" if c in v else "" for c in cols]
            lines.append(f"| {name} | " + " | ".join(cells) + " |")
    else:
        lines += ["| name | value |", "| --- | ---: |"]
        lines += [f"| {k} | {v} |" for k, v in rows.items()]
    return "\n".join(lines) + "\n"


def save_results(out_dir: str | os.PathLike, results: Mapping[Any, Any], name: str = "results",
                 title: str | None = None) -> tuple[str, str]:
    """Write ``out_dir/{name}.json`` (results, plus ``mean`` for DTU results) and
    ``out_dir/{name}.md`` atomically. Returns the two paths."""
    out_dir = os.fspath(out_dir)
    payload: dict[str, Any] = {"results": results}
    if results and all(isinstance(v, Mapping) and "accuracy" in v for v in results.values()):
        payload["mean"] = mean_dtu_results(results)
    json_path = os.path.join(out_dir, f"{name}.json")
    md_path = os.path.join(out_dir, f"{name}.md")
    write_json(json_path, payload)
    atomic_write_bytes(md_path, format_results_markdown(results, title).encode())
    return json_path, md_path
