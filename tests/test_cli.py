"""The command line: presets, a tiny run writing its files, one-line errors."""

import json

import numpy as np
import pytest

import jaxsed as js
from jaxsed.cli import main


def test_presets_lists_the_four_regimes(capsys):
    assert main(["presets"]) == 0
    out = capsys.readouterr().out
    for name in ("viscous-bedload", "turbulent-bedload", "viscous-saltation",
                 "turbulent-saltation"):
        assert name in out


def test_tiny_run_writes_summary_samples_and_plot(tmp_path):
    out = tmp_path / "run"
    assert main(["run", "--length", "12", "--bed-layers", "3", "--duration", "0.5",
                 "--spinup", "0.2", "--out", str(out), "--no-progress"]) == 0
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


def test_compile_cache_is_enabled_unless_asked_not_to(tmp_path, monkeypatch, capsys):
    from jaxsed import compile_cache

    calls = []
    monkeypatch.setattr(compile_cache, "enable", lambda *a, **k: calls.append(a))
    bad = ["run", "--e", "1.5", "--out", str(tmp_path)]  # rejected before anything compiles
    assert main(bad) == 2 and len(calls) == 1
    assert main([*bad, "--no-compile-cache"]) == 2 and len(calls) == 1
    assert main(["sweep", "--theta", "0.1", "--e", "1.5", "--no-compile-cache",
                 "--out", str(tmp_path)]) == 2 and len(calls) == 1
    capsys.readouterr()


TINY = ["--length", "12", "--bed-layers", "3", "--spinup", "0.2", "--duration", "1.0",
        "--checkpoint-every", "0.25", "--save-every", "0.05", "--no-progress"]


def test_automatic_spinup_reports_its_verdict_and_error_bars(tmp_path, capsys):
    """--spinup auto (the default) on a tiny bed at a stage where it moves: summary.json has
    the steady verdict with every criterion and an error bar for every Bagnold field; a spin-up
    limit shorter than the test span cannot be steady and says so."""
    out = tmp_path / "run"
    assert main(["run", "--length", "12", "--bed-layers", "6", "--theta", "0.4", "--window", "1",
                 "--max-spinup", "8", "--duration", "4", "--out", str(out), "--no-progress",
                 "--dtype", "float32"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    steady = summary["steady"]
    assert set(steady) >= {"reached", "time", "spinup_time", "reason", "criteria", "died_at"}
    assert set(steady["criteria"]["trends"]) == {"Q", "M", "fluid_momentum"}
    printed = capsys.readouterr().out
    assert ("NOT STEADY" in printed) != steady["reached"]
    if steady["reached"]:
        assert set(summary["bagnold_stderr"]) == set(summary["bagnold"])
        assert "+-" in printed
    short = tmp_path / "short"
    assert main(["run", "--length", "12", "--bed-layers", "6", "--theta", "0.4", "--window", "1",
                 "--max-spinup", "2", "--duration", "2", "--out", str(short), "--no-progress",
                 "--dtype", "float32"]) == 0
    verdict = json.loads((short / "summary.json").read_text())["steady"]
    assert not verdict["reached"] and "not steady after a spin-up of 2" in verdict["reason"]
    assert "NOT STEADY" in capsys.readouterr().out


def test_a_stopped_run_prints_one_message_with_the_fix(tmp_path, capsys, monkeypatch):
    """A SimulationError is one message (no traceback) with the command that resumes the
    checkpointed run with the stiffness it asks for; the command resumes it. (The overlap is
    raised by a stand-in for js.simulate at its third segment: the CLI's handling is tested,
    the physics of an overlap is test_simulate's.)"""
    import jaxsed as js

    real, calls = js.simulate, []

    def overlapping(*args, **kwargs):
        calls.append(1)
        if len(calls) == 3:
            raise js.SimulationError(js.ErrorCode.OVERLAP, 7, 0.4)
        return real(*args, **kwargs)

    out = tmp_path / "run"
    args = ["run", "--length", "12", "--bed-layers", "3", "--spinup", "0.2", "--duration", "0.4",
            "--checkpoint-every", "0.2", "--out", str(out), "--no-progress"]
    monkeypatch.setattr(js, "simulate", overlapping)
    assert main(args) == 3
    monkeypatch.setattr(js, "simulate", real)
    err = capsys.readouterr().err
    assert "Traceback" not in err and "overlap beyond" in err
    fix = err.strip().splitlines()[-1]
    assert fix.startswith("resume with the fix: jaxsed run --resume ")
    assert "--stiffness 20000" in fix
    assert main(fix.split("jaxsed ", 1)[1].split() + ["--no-progress"]) == 0
    assert "stiffness = 20000.0 from here on" in capsys.readouterr().out


def test_killed_run_resumes_to_the_uninterrupted_result(tmp_path):
    """SIGKILL a run after its second checkpoint, resume it: the summary's Bagnold interface and
    transport rate equal those of an uninterrupted run (float64, CPU), bit for bit."""
    import os
    import signal
    import subprocess
    import sys
    import time

    whole = tmp_path / "whole"
    assert main(["run", *TINY, "--out", str(whole)]) == 0
    killed = tmp_path / "killed"
    proc = subprocess.Popen([sys.executable, "-m", "jaxsed.cli", "run", *TINY, "--out",
                             str(killed)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 300
    while time.time() < deadline and proc.poll() is None:
        steps = [p.name for p in (killed / "checkpoints").glob("*") if p.name.isdigit()]
        if len(steps) >= 2:
            break
        time.sleep(0.2)
    assert proc.poll() is None, "the run ended before it could be killed"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert not (killed / "summary.json").exists()
    assert main(["run", "--resume", str(killed), "--no-progress"]) == 0
    a = json.loads((whole / "summary.json").read_text())
    b = json.loads((killed / "summary.json").read_text())
    assert a["bagnold"] == b["bagnold"] and a["Q_second_half"] == b["Q_second_half"]
    assert a["profile_samples"] == b["profile_samples"] > 0
    np.testing.assert_array_equal(np.load(whole / "samples.npz")["Q"],
                                  np.load(killed / "samples.npz")["Q"])


def test_resume_with_other_options_fails_naming_them(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["run", *TINY[:-7], "--duration", "0.2", "--checkpoint-every", "0.1",
                 "--no-progress", "--out", str(out)]) == 0
    assert main(["run", "--resume", str(out), "--theta", "0.3"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "theta" in err
    assert main(["run", "--resume", str(out), "--dtype", "float32"]) == 2
    assert "float32" in capsys.readouterr().err
    assert main(["run", "--resume", str(out), "--numerics-preset", "accurate"]) == 2
    assert "'accurate' preset" in capsys.readouterr().err
    assert main(["run", *TINY, "--out", str(out)]) == 2  # a second run into the same folder
    assert "--resume" in capsys.readouterr().err


def test_physical_units_options_build_the_scene(capsys):
    from jaxsed.cli import _parser, _scene

    args = _parser().parse_args(["run", "--d", "2e-4", "--rho-p", "2650", "--rho-f", "1000",
                                 "--nu", "1e-6", "--u-star", "0.02"])
    scene = _scene(args)
    assert float(scene.s) == pytest.approx(2.65) and scene.scales.d == 2e-4
    assert "Ga = 11.38" in capsys.readouterr().out
    assert main(["run", "--d", "2e-4", "--rho-p", "2650", "--nu", "1e-6", "--u-star",
                 "0.02"]) == 2
    assert "--rho-f" in capsys.readouterr().err
    assert main(["run", "--d", "2e-4", "--rho-p", "2650", "--rho-f", "1000", "--nu", "1e-6",
                 "--u-star", "0.02", "--theta", "0.1"]) == 2
    assert "--theta" in capsys.readouterr().err


def test_every_scene_and_numerics_field_is_an_option(capsys):
    import dataclasses

    import jaxsed as js
    from jaxsed.cli import _given, _parser, _scene

    args = _parser().parse_args(["run", "--stiffness", "8000", "--k-t-ratio", "0.3",
                                 "--rotation", "false", "--fluid-every", "5", "--theta", "0.2"])
    scene = _scene(args)
    numerics = js.Numerics(**_given(args, "numerics"))
    assert (scene.k_t_ratio, scene.rotation, float(scene.theta)) == (0.3, False, 0.2)
    assert (numerics.stiffness, numerics.fluid_every) == (8000.0, 5)
    help_text = _parser()._subparsers._group_actions[0].choices["run"].format_help()
    for cls in (js.Scene, js.Numerics):
        for field in dataclasses.fields(cls):
            if field.name != "scales":
                assert f"--{field.name.replace('_', '-')}" in help_text, field.name
    assert main(["run", "--stiffness", "-1"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "Numerics.stiffness" in err


def test_numerics_preset_option_with_overrides():
    import jaxsed as js
    from jaxsed.cli import _numerics, _parser

    for command in (["run"], ["sweep", "--theta", "0.1"]):
        fast = _numerics(_parser().parse_args(command + ["--numerics-preset", "fast"]), js)
        assert fast == js.Numerics.preset("fast")
        mixed = _numerics(_parser().parse_args(command + ["--numerics-preset", "fast", "--dtype",
                                                          "float64", "--skin", "0.2"]), js)
        assert mixed == js.Numerics.preset("fast", dtype="float64", skin=0.2)
        assert _numerics(_parser().parse_args(command), js) == js.Numerics()


@pytest.mark.slow  # ≈ 49 s of a worker; the default suite ran 874 s and 911 s without this mark
# on the idle host (2026-12-18), against the 15-minute rule; js.sweep keeps its tests by default
def test_tiny_sweep_writes_json_with_every_run_and_the_fit(tmp_path):
    out = tmp_path / "sweep"
    assert main(["sweep", "--theta", "0.2,0.3,0.4", "--length", "10", "--bed-layers", "3",
                 "--spinup", "0.1", "--duration", "0.3", "--save-every", "0.1", "--out",
                 str(out), "--no-progress"]) == 0
    summary = json.loads((out / "sweep.json").read_text())
    assert [r["theta"] for r in summary["runs"]] == [0.2, 0.3, 0.4]
    for run in summary["runs"]:
        assert set(run["bagnold"]) == set(js.BagnoldInterface.__dataclass_fields__)
        assert run["status"] == 0 and np.isfinite(run["bagnold"]["M"])
    fit = summary["threshold"]
    if all(run["alive"] for run in summary["runs"]):  # three live Θ: the line is fitted
        assert np.isfinite(fit["theta_t"]) and fit["slope"] > 0
        assert fit["errors_from"] == "residuals"
    else:  # the error names the rejected members
        assert "rejected" in fit["error"] and "transport died" in fit["error"]
    assert summary["particle_steps_per_second"] > 0 and summary["devices"] >= 1
    assert (out / "sweep.png").stat().st_size > 10_000


@pytest.mark.parametrize("argv, option", [
    (["sweep", "--theta", "abc"], "--theta"),
    (["sweep", "--theta", "0.1", "--seeds", "0"], "--seeds"),
    (["sweep", "--theta", "0.1", "--stiffness", "-1"], "stiffness"),
])
def test_invalid_sweep_options_exit_nonzero_naming_the_option(argv, option, capsys, tmp_path):
    try:
        code = main(argv + ["--out", str(tmp_path / "x")])
    except SystemExit as exit_:  # argparse's own type errors
        code = exit_.code
    assert code != 0
    err = capsys.readouterr().err.strip().splitlines()
    assert err and option in err[-1]


def test_regime_numerics_raise_the_flight_skin_and_keep_the_bed_skin(capsys):
    """`jaxsed run` on turbulent saltation: the fastest grains' skin is raised to the flight skin,
    the grains at rest keep the default (said on stdout), and --bed-skin / --skin set them."""
    import jaxsed as js
    from jaxsed.cli import _parser, _regime_numerics

    scene = js.presets.get("turbulent-saltation", theta=0.06)
    raised = _regime_numerics(_parser().parse_args(["run"]), js, scene)
    assert (raised.skin, raised.bed_skin) == (js.presets.FLIGHT_SKIN, 0.15)
    assert "grains at rest keep 0.15 (--bed-skin B sets it)" in capsys.readouterr().out
    given = _regime_numerics(_parser().parse_args(["run", "--bed-skin", "0.1"]), js, scene)
    assert (given.skin, given.bed_skin) == (js.presets.FLIGHT_SKIN, 0.1)
    wide = _regime_numerics(_parser().parse_args(["run", "--skin", "1.5"]), js, scene)
    assert (wide.skin, wide.bed_skin) == (1.5, None)  # a skin given: one for all
