"""The quickstart notebook runs top to bottom (slow: ``python -m pytest -m slow tests/test_notebook.py``)."""

from pathlib import Path

import pytest

NOTEBOOK = Path(__file__).resolve().parents[1] / "experiments" / "notebooks" / "quickstart.ipynb"
# The notebook must finish within this on a 2-core CPU [s].
NOTEBOOK_TIMEOUT_S = 1200


@pytest.mark.slow
def test_quickstart_notebook_executes(tmp_path):
    import nbformat
    from nbclient import NotebookClient

    nb = nbformat.read(NOTEBOOK, as_version=4)
    NotebookClient(
        nb, timeout=NOTEBOOK_TIMEOUT_S, kernel_name="python3", resources={"metadata": {"path": tmp_path}}
    ).execute()
    outputs = "".join(o.get("text", "") for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", []))
    assert "tasks: ('book', 'hanger', 'peanuts', 'racket')" in outputs
    assert "pairs under tau" in outputs and "observation = camera" in outputs
    assert "transfer: dense" in outputs and "user rigid mesh:" in outputs
