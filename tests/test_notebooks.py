"""The notebooks run top to bottom (JAXFRENET_NOTEBOOK_BUDGET=smoke); a failing cell fails the test.

Each runs in its own kernel, in a temporary working directory (so the runs
and figures it writes stay out of the checkout).  Notebooks 02 and 03 run in
order in one directory, as a user runs them: 03 reuses the DDPG run 02
trained, and does not train its own.  The committed outputs come from the
full budget (see notebooks/README.md).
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


@pytest.mark.slow
@pytest.mark.parametrize("stems", [("01_quickstart",), ("02_train_and_compare", "03_case_studies")],
                         ids=lambda stems: "+".join(stems))
def test_each_notebook_runs_top_to_bottom(stems, tmp_path, monkeypatch):
    monkeypatch.setenv("JAXFRENET_NOTEBOOK_BUDGET", "smoke")
    monkeypatch.setenv("MPLBACKEND", "module://matplotlib_inline.backend_inline")
    for stem in stems:
        path = next(p for p in NOTEBOOKS if p.stem == stem)
        book = nbformat.read(path, as_version=4)
        client = nbclient.NotebookClient(book, timeout=900, kernel_name="python3",
                                         resources={"metadata": {"path": str(tmp_path)}})
        client.execute()          # raises CellExecutionError naming the notebook's failing cell
        assert all(c.get("execution_count") for c in book.cells if c.cell_type == "code"), path.name
        images = [o for o in _outputs(book) if {"image/png", "image/gif"} & set(o.get("data", {}))]
        assert images, f"{path.name} drew no figure"
        if stem == "03_case_studies":       # it reused 02's run
            printed = "".join(o.get("text", "") for o in _outputs(book) if o.get("output_type") == "stream")
            assert "using runs/ddpg-smoke" in printed, printed[-2000:]
