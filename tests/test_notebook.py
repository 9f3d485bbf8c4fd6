"""notebooks/quickstart.ipynb runs headless, top to bottom, and draws its figures."""

import nbformat
import pytest
from nbclient import NotebookClient

from conftest import REPO_ROOT

NOTEBOOK = REPO_ROOT / "notebooks" / "quickstart.ipynb"


@pytest.fixture(scope="module")
def executed():
    notebook = nbformat.read(NOTEBOOK, as_version=4)
    client = NotebookClient(notebook, timeout=900, kernel_name="python3",
                            resources={"metadata": {"path": str(REPO_ROOT)}})
    client.execute()
    return notebook


def _outputs(notebook, kind):
    return [o for cell in notebook.cells if cell.cell_type == "code"
            for o in cell.get("outputs", []) if kind(o)]


def test_quickstart_executes_without_errors(executed):
    assert not _outputs(executed, lambda o: o.output_type == "error")


def test_quickstart_shows_maps_features_and_the_cloud(executed):
    figures = _outputs(executed, lambda o: "image/png" in o.get("data", {}))
    assert len(figures) == 3  # maps, AMT features, fused cloud
    text = "".join(o.get("text", "") for o in _outputs(executed, lambda o: o.output_type == "stream"))
    assert "parameters from ctmvsnet_synthetic.npz" in text
    assert "points ->" in text and "mean abs error" in text
