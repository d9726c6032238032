"""Every committed notebook runs top to bottom (small sizes, FULL = False): a broken notebook fails CI."""
import os

import nbformat
import pytest
from nbclient import NotebookClient

pytestmark = pytest.mark.slow  # every notebook run top to bottom (the slow tier)

HERE = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "notebooks")
NAMES = ["01_rules", "02_friction", "03_ensembles", "04_calibration", "05_error_vs_runtime", "06_3d"]


def test_every_notebook_is_listed():
    on_disk = sorted(f[:-6] for f in os.listdir(HERE) if f.endswith(".ipynb"))
    assert on_disk == NAMES


@pytest.mark.parametrize("name", NAMES)
def test_notebook_runs(name, tmp_path):
    nb = nbformat.read(os.path.join(HERE, f"{name}.ipynb"), as_version=4)
    assert any(c.get("outputs") for c in nb.cells if c.cell_type == "code"), "committed without outputs"
    src = nb.cells[1].source if nb.cells[1].cell_type == "code" else ""
    assert "FULL = False" in src  # the committed default is the small size
    # Run in a scratch copy of the folder's location: figures land in tmp_path, the repository stays clean.
    client = NotebookClient(nb, timeout=180, kernel_name="python3", resources={"metadata": {"path": str(tmp_path)}})
    nb.cells[1].source = src.replace('ROOT = os.path.abspath("..")', f"ROOT = {os.path.abspath(os.path.join(HERE, '..'))!r}")
    client.execute()
    errors = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", []) if o.output_type == "error"]
    assert not errors
