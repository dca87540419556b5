"""The quickstart notebook runs top to bottom on its tiny configuration and shows its results."""
import os
import pathlib

import nbformat
import pytest
from nbclient import NotebookClient

NOTEBOOK = pathlib.Path(__file__).resolve().parents[1] / "experiments" / "quickstart.ipynb"


@pytest.fixture(scope="module")
def executed():
    nb = nbformat.read(NOTEBOOK, as_version=4)
    old = os.environ.get("HEPN_QUICKSTART_TINY")
    os.environ["HEPN_QUICKSTART_TINY"] = "1"          # inherited by the kernel process
    try:
        NotebookClient(nb, timeout=300, kernel_name="python3",
                       resources={"metadata": {"path": str(NOTEBOOK.parent)}}).execute()
    finally:
        if old is None:
            os.environ.pop("HEPN_QUICKSTART_TINY")
        else:
            os.environ["HEPN_QUICKSTART_TINY"] = old
    return nb


def _text(cell) -> str:
    return "".join(o.get("text", "") for o in cell.get("outputs", []) if o.get("output_type") == "stream")


def test_parameter_cell_is_tagged():
    nb = nbformat.read(NOTEBOOK, as_version=4)
    tagged = [c for c in nb.cells if "parameters" in c.get("metadata", {}).get("tags", [])]
    assert len(tagged) == 1 and "HEPN_QUICKSTART_TINY" in tagged[0].source


def test_notebook_trains_sweeps_and_renders(executed):
    code = [c for c in executed.cells if c.cell_type == "code"]
    errors = [o for c in code for o in c.get("outputs", []) if o.get("output_type") == "error"]
    assert not errors, errors
    out = "\n".join(_text(c) for c in code)
    assert "trained 3 seeds x 2 updates" in out          # the tiny config was picked up
    sweep_lines = [line for line in out.splitlines() if line.startswith("partition_coef=")]
    assert len(sweep_lines) == 3                          # one line per coefficient
    assert all("nan" not in line for line in sweep_lines)
    assert "episode rendered: 10 steps" in out
    images = [o for c in code for o in c.get("outputs", []) if "image/png" in o.get("data", {})]
    assert len(images) >= 3                               # curve, sweep, trajectories
