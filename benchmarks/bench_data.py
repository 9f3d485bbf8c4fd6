"""Data benchmarks: the synthetic generator's seconds per scene and the DTU-layout loader's samples
per second at 5 views 512x640 (DTU's real sizes: 640x512 rectified PNGs, 1600x1200 Depths_raw
PFMs and masks), single-threaded and through the threaded :class:`Pipeline`.

    python benchmarks/bench_data.py [--views 49] [--samples 60] [--workers 1 2 4] [--keep DIR]

Prints one JSON object.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import shutil
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from ctmvs_jax.config import DataConfig  # noqa: E402
from ctmvs_jax.data import layouts, synthetic  # noqa: E402
from ctmvs_jax.data.datasets import DTUTrainDataset  # noqa: E402
from ctmvs_jax.data.pipeline import Pipeline  # noqa: E402


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--views", type=int, default=49)
    parser.add_argument("--height", type=int, default=512)
    parser.add_argument("--width", type=int, default=640)
    parser.add_argument("--samples", type=int, default=60, help="samples timed per loader setting")
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2, 4])
    parser.add_argument("--keep", type=Path, default=None, help="write the data set here and keep it")
    args = parser.parse_args(argv)
    out = args.keep or Path(tempfile.mkdtemp(prefix="ctmvs_bench_"))
    result = {"machine": {"cpus": os.cpu_count(), "python": platform.python_version()},
              "height": args.height, "width": args.width, "views": args.views}
    try:
        t = time.perf_counter()
        synthetic.generate_scene(0, 64, 96, num_views=3)  # compile the renderer
        result["renderer_compile_s"] = round(time.perf_counter() - t, 2)

        t = time.perf_counter()
        scene = synthetic.generate_scene(1, args.height, args.width, num_views=args.views)
        result["generate_scene_s"] = round(time.perf_counter() - t, 2)
        result["gt_points"] = int(len(scene.points))

        t = time.perf_counter()
        root = layouts.write_dtu_train_layout(out / "dtu_train", [scene])
        result["write_dtu_train_layout_s"] = round(time.perf_counter() - t, 2)
        t = time.perf_counter()
        layouts.write_dtu_eval_layout(out / "dtu_eval", [scene])
        result["write_dtu_eval_layout_s"] = round(time.perf_counter() - t, 2)

        cfg = dataclasses.replace(DataConfig(), root=str(root), num_views=5, height=args.height,
                                  width=args.width, train_list=str(root / "train.txt"))
        ds = DTUTrainDataset(cfg, "train")
        ds[0]  # warm the page cache and the camera cache
        n = min(args.samples, len(ds))
        t = time.perf_counter()
        for i in range(n):
            ds[i * 7 % len(ds)]
        result["loader_samples_per_s_1_thread"] = round(n / (time.perf_counter() - t), 2)
        for workers in args.workers:
            pipe = Pipeline(ds, batch_size_per_device=1, num_devices=1, seed=0, num_workers=workers,
                            prefetch=4)
            t = time.perf_counter()
            count = 0
            for batch in pipe:
                count += 1
                if count == n:
                    break
            result[f"pipeline_samples_per_s_{workers}_workers"] = round(count / (time.perf_counter() - t), 2)
    finally:
        if args.keep is None:
            shutil.rmtree(out, ignore_errors=True)
    result["load_average_1min"] = round(os.getloadavg()[0], 2)  # other processes share the CPUs
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
