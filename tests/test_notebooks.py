"""Notebooks (jupytext percent scripts) run top to bottom at smoke size."""

import os
import runpy
from pathlib import Path

import pytest

NOTEBOOKS = sorted((Path(__file__).parent.parent / "notebooks").glob("*.py"))


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.name)
def test_notebook_runs_at_smoke_size(path, monkeypatch):
    monkeypatch.setitem(os.environ, "SMOKE", "1")
    runpy.run_path(str(path), run_name="__main__")
