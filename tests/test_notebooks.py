"""The notebooks run top to bottom (JAXFRENET_NOTEBOOK_BUDGET=smoke); a failing cell fails the test.

They run in order, each in its own kernel, in one temporary working
directory (so the runs and figures they write stay out of the checkout, and
notebook 03 reuses notebook 02's DDPG run as it does for a user).  The
committed outputs come from the full budget (see notebooks/README.md).
"""
from pathlib import Path

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")

NOTEBOOKS = sorted((Path(__file__).resolve().parents[1] / "notebooks").glob("*.ipynb"))


def _outputs(book):
    return [o for c in book.cells if c.cell_type == "code" for o in c.get("outputs", [])]


def test_the_three_notebooks_are_there_with_their_committed_pictures():
    assert [p.stem for p in NOTEBOOKS] == ["01_quickstart", "02_train_and_compare", "03_case_studies"]
    for path in NOTEBOOKS:
        assert path.stat().st_size < 2_000_000, f"{path.name} is over 2 MB"
        book = nbformat.read(path, as_version=4)
        images = [o for o in _outputs(book) if {"image/png", "image/gif"} & set(o.get("data", {}))]
        assert images, f"{path.name} was committed without its figures"
        assert not [o for o in _outputs(book) if o.get("output_type") == "error"], path.name


def test_every_notebook_runs_top_to_bottom(tmp_path, monkeypatch):
    monkeypatch.setenv("JAXFRENET_NOTEBOOK_BUDGET", "smoke")
    monkeypatch.setenv("MPLBACKEND", "module://matplotlib_inline.backend_inline")
    for path in NOTEBOOKS:
        book = nbformat.read(path, as_version=4)
        client = nbclient.NotebookClient(book, timeout=900, kernel_name="python3",
                                         resources={"metadata": {"path": str(tmp_path)}})
        client.execute()          # raises CellExecutionError naming the notebook's failing cell
        assert all(c.get("execution_count") for c in book.cells if c.cell_type == "code"), path.name
        images = [o for o in _outputs(book) if {"image/png", "image/gif"} & set(o.get("data", {}))]
        assert images, f"{path.name} drew no figure"
