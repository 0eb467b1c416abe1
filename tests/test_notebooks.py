"""Every notebook under notebooks/ executes top to bottom (jupytext percent format -> nbclient).

The bank-anatomy and graft-attention notebooks print the invariant table; their outputs must report a strict
PASS.
"""

from __future__ import annotations

import os
import pathlib

import jupytext
import nbclient
import pytest

pytestmark = pytest.mark.slow  # executes every notebook: `make notebooks`, `make test-all`
ROOT = pathlib.Path(__file__).resolve().parents[1]
NOTEBOOKS = sorted((ROOT / "notebooks").glob("*.py"))


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_notebook_executes(path, monkeypatch):
    monkeypatch.setenv("MPLBACKEND", "Agg")
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]))
    nb = jupytext.read(path)
    resources = {"metadata": {"path": str(ROOT)}}
    nbclient.NotebookClient(nb, kernel_name="python3", timeout=300, resources=resources).execute()
    text = "".join(o.get("text", "") for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", []))
    if path.stem == "01_bank_anatomy":
        assert "criterion strict: PASS" in text
        assert "finite True" in text
    if path.stem == "02_graft_attention":
        assert "criterion strict: PASS" in text
        assert "attention mass on the target's 3x3 cells" in text
