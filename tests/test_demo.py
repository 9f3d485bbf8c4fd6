"""The README's two commands: the demo command runs end to end with the shipped checkpoint (and
shows it far better than the same network untrained), the test command is what ``.ci/run`` runs;
the shipped checkpoint's size and export path; the notebook is checked in test_notebook.py."""

import json
import os
import re
import subprocess
import sys

import numpy as np
import pytest

from conftest import REPO_ROOT
from ctmvs_jax import demo, weights
from ctmvs_jax.config import get_preset
from ctmvs_jax.data import io as mvs_io
from ctmvs_jax.evaluation import ply_name_for
from ctmvs_jax.ply import read_ply

README = (REPO_ROOT / "README.md").read_text()
MAX_CHECKPOINT_BYTES = 64 * 2 ** 20


def readme_commands() -> list[str]:
    """The shell lines of the README's "Two commands" block (comments dropped)."""
    section = README.split("## Two commands", 1)[1]
    block = re.search(r"```bash\n(.*?)```", section, re.S).group(1)
    return [line.strip() for line in block.splitlines() if line.strip() and not line.startswith("#")]


def test_readme_gives_the_demo_and_the_ci_test_command():
    demo_line, test_line = readme_commands()
    assert "python eval.py --demo" in demo_line and demo_line.startswith("pip install -e .")
    ci = (REPO_ROOT / ".ci" / "run").read_text()
    test_command = test_line.split("&&", 1)[1].strip()
    assert test_command in ci.splitlines(), (test_command, ci)
    assert 'pip install -e ".[test]"' in ci


def test_the_shipped_checkpoint_fits_the_package_limit_and_the_model():
    path = demo.demo_checkpoint()
    assert path.stat().st_size <= MAX_CHECKPOINT_BYTES
    variables = weights.load_variables(path, get_preset("synthetic").model)
    for leaf in __import__("jax").tree.leaves(variables):
        assert np.all(np.isfinite(leaf))


def test_a_missing_checkpoint_says_how_to_rebuild_it(monkeypatch, tmp_path):
    monkeypatch.setattr(demo, "DEMO_CHECKPOINT", tmp_path / "gone.npz")
    with pytest.raises(FileNotFoundError, match=r"gone\.npz is missing.*python train\.py --preset "
                                                r"synthetic.*python -m ctmvs_jax\.demo export"):
        demo.demo_checkpoint()


def test_a_used_out_is_refused_before_the_demo_scene_is_written(tmp_path):
    """``--demo`` into a folder of an earlier run: refused before anything is generated (the
    scene was written into ``OUT/data`` first, and the refusal suggested ``--skip-inference``,
    which the demo does not take)."""
    (tmp_path / "eval_summary.json").write_text("{}")
    with pytest.raises(ValueError, match=r"already holds an earlier run; pass --overwrite") as err:
        demo.run_demo(tmp_path, progress=False)
    assert "--skip-inference" not in str(err.value)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["eval_summary.json"]


@pytest.fixture(scope="module")
def demo_run(tmp_path_factory):
    """The README's demo command (with a temporary --out), in a subprocess."""
    out = tmp_path_factory.mktemp("demo") / "out"
    command = [sys.executable, "eval.py", "--demo", "--out", str(out), "--no-progress"]
    done = subprocess.run(command, cwd=REPO_ROOT, env=dict(os.environ, JAX_PLATFORMS="cpu"),
                          capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-4000:]
    return out, done


def test_demo_writes_depth_confidence_error_pictures_cloud_and_tables(demo_run):
    out, done = demo_run
    scan = f"scan{demo.DEMO_SEED}"
    views = sorted((out / scan / "depth_est").glob("*.pfm"))
    assert len(views) == demo.DEMO_VIEWS
    depth = mvs_io.read_pfm(views[0])[0]
    assert depth.shape == (demo.DEMO_HEIGHT, demo.DEMO_WIDTH) and np.isfinite(depth).all()
    for folder in ("depth_est", "confidence", "depth_error"):
        assert len(list((out / scan / folder).glob("*.png"))) == demo.DEMO_VIEWS, folder
    cloud = read_ply(out / ply_name_for(scan, "dtu"))[0]
    assert len(cloud) > 500
    for name in ("metrics.json", "metrics.md", "depth_metrics.md", "eval_summary.json",
                 "demo_comparison.md", "demo_comparison.json"):
        assert (out / name).is_file(), name
    assert "RANDOM" not in done.stderr.split("untrained")[0]  # the main run used the checkpoint
    assert "trained" in done.stdout and "untrained" in done.stdout


def test_demo_checkpoint_is_far_better_than_the_untrained_network(demo_run):
    out, _ = demo_run
    rows = json.loads((out / "demo_comparison.json").read_text())
    error = rows["depth abs error (mm)"]
    assert error["trained"] < error["untrained"] / 3, error
    within = rows["depth within 4 mm (%)"]
    assert within["trained"] > max(10 * within["untrained"], 15.0), within
    overall = rows["cloud overall (mm)"]
    assert overall["trained"] is not None
    assert overall["untrained"] is None or overall["trained"] < overall["untrained"], overall
    summary = json.loads((out / "eval_summary.json").read_text())
    assert summary["weights"] == str(demo.DEMO_CHECKPOINT)
    # DTU's test setting, N=5 per depth map (the preset's eval.num_views), not the training N=3
    assert summary["data"]["num_views"] == get_preset("synthetic").eval.num_views == 5
    assert "5 views per depth map" in (out / "demo_comparison.md").read_text()


def test_demo_renderer_mesh_reaches_the_scene_generator(monkeypatch, tmp_path):
    """``eval.py --demo --demo-renderer mesh`` evaluates a scene of the second renderer: the flag
    reaches :func:`demo.run_demo`, and :func:`demo.make_demo_scene` writes that renderer's scene."""
    from ctmvs_jax.cli import eval as eval_cli

    seen = {}

    def fake_run_demo(out_dir, checkpoint, overrides, **kwargs):
        seen.update(kwargs)
        return {"per_scan": {}}

    monkeypatch.setattr(demo, "run_demo", fake_run_demo)
    monkeypatch.setattr(eval_cli, "report", lambda summary: None)
    assert eval_cli.main(["--demo", "--demo-renderer", "mesh", "--out", str(tmp_path / "o"),
                          "--no-compilation-cache"]) == 0
    assert seen["renderer"] == "mesh"
    from ctmvs_jax.data.mesh_scenes import make_mesh_scene

    root = demo.make_demo_scene(tmp_path / "data", seed=3, height=32, width=40, num_views=3,
                                renderer="mesh")
    scene = make_mesh_scene(3, 32, 40, 3)
    for view in range(3):  # the mesh scene's GT depth, bit for bit
        written = mvs_io.read_pfm(root / "scan3" / "depth_gt" / f"{view:08d}.pfm")[0]
        np.testing.assert_array_equal(written, np.where(scene.masks[view], scene.depths[view], 0))
    with pytest.raises(ValueError, match="renderer must be one of"):
        demo.make_demo_scene(tmp_path / "x", renderer="raytracer")
