"""The command line: presets, a tiny run writing its files, one-line errors."""

import json

import numpy as np

from jaxsed.cli import main


def test_presets_lists_the_four_regimes(capsys):
    assert main(["presets"]) == 0
    out = capsys.readouterr().out
    for name in ("viscous-bedload", "turbulent-bedload", "viscous-saltation",
                 "turbulent-saltation"):
        assert name in out


def test_tiny_run_writes_summary_samples_and_plot(tmp_path):
    out = tmp_path / "run"
    assert main(["run", "--length", "12", "--bed-layers", "3", "--duration", "0.5", "--spinup", "0.2",
                 "--out", str(out), "--no-progress"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["particles"] == 36 and summary["status"] == 0
    assert np.isfinite(summary["particle_steps_per_second"])
    assert np.all(np.isfinite(np.load(out / "samples.npz")["kinetic_energy"]))
    assert (out / "bed.png").stat().st_size > 10_000
    assert (out / "profiles.png").stat().st_size > 10_000
    bag = summary["bagnold"]
    assert set(bag) >= {"z_r", "mu_b", "Q", "Q_r_over_Q", "M", "phi_r", "tau_f_r", "K_r"}
    assert all(np.isfinite(v) for v in bag.values())
    profiles = np.load(out / "profiles.npz")
    assert np.all(np.isfinite(profiles["P_zz"])) and profiles["phi"].max() > 0.3


def test_invalid_option_exits_nonzero_naming_it(tmp_path, capsys):
    assert main(["run", "--e", "1.5", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "Scene.e" in err
    assert main(["run", "--dtype", "float16", "--out", str(tmp_path)]) == 2
    assert "--dtype" in capsys.readouterr().err
