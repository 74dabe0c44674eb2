"""Notebooks (jupytext percent scripts) run top to bottom at smoke size, and what they print
holds: each notebook's namespace is checked against an independent value."""

import os
import runpy
from pathlib import Path

import numpy as np
import pytest

NOTEBOOKS = sorted((Path(__file__).parent.parent / "notebooks").glob("*.py"))


def _dem_basics(g):
    assert abs(g["measured"] - 0.3) < 0.01  # the last head-on pair, e = 0.3
    assert g["sol"].samples["kinetic_energy"][-1] < 1e-6  # the settled bed stays at rest


def _quickstart(g):
    assert abs(float(g["coarse"].z_r) - float(g["bag"].z_r)) < 0.1  # below one coarse bin
    assert float(g["more"].state.t) > float(g["restored"].state.t)  # the restart ran on


def _sweep_and_threshold(g):
    res, fit = g["res"], g["fit"]
    assert res.size == len(g["THETAS"]) * len(g["SEEDS"]) and np.all(np.asarray(res.status) == 0)
    assert np.isfinite(fit.theta_t) and fit.slope > 0  # M grows with Θ, even at smoke size


def _bagnold_interface(g):
    rows = g["rows"]  # every run ran clean, and the table lists each one
    assert rows and all(r["status"] == 0 for r in rows)
    assert g["table"].count("\n") == len(rows) + 1
    # the interface lies in the bed's top layers (z_r a few d above the glued row)
    assert all(1.0 < r["z_r"] < 30.0 for r in rows if r["alive"]), [r["z_r"] for r in rows]


CHECKS = {"dem_basics.py": _dem_basics, "quickstart.py": _quickstart,
          "sweep_and_threshold.py": _sweep_and_threshold,
          "bagnold_interface.py": _bagnold_interface}


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.name)
def test_notebook_runs_at_smoke_size(path, monkeypatch):
    monkeypatch.setitem(os.environ, "SMOKE", "1")
    namespace = runpy.run_path(str(path), run_name="__main__")
    CHECKS[path.name](namespace)
