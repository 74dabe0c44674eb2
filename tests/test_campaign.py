"""The campaign runner (jaxsed.campaign, `jaxsed campaign`): a spec's points run to their files,
a killed campaign resumes (skipping the finished point, resuming the started one from its
checkpoint) to the same results as an uninterrupted one, and the seeds pool in results.json."""

import dataclasses
import json
import math
import subprocess

import jax
import numpy as np
import pytest

import jaxsed as js
from jaxsed import campaign, steady
from jaxsed.cli import main

SPEC = {"name": "tiny", "length": 10.0, "seeds": 1, "dtype": "float32", "average": 2.0,
        "max_spinup": 3.0, "window": 1.0, "windows": 3,
        "condition": [{"preset": "turbulent-bedload", "theta": [0.3, 0.4]}]}


def _physics(result):
    """A point's result without what depends on when and how fast it ran."""
    return {k: v for k, v in result.items() if k != "run_info"}


def test_spec_errors_name_the_problem():
    with pytest.raises(ValueError, match="unknown key"):
        campaign.load_spec({**SPEC, "lenght": 10.0})
    with pytest.raises(ValueError, match="theta must be a list"):
        campaign.load_spec({**SPEC, "condition": [{"preset": "turbulent-bedload",
                                                     "theta": 0.3}]})
    with pytest.raises(ValueError, match="Scene.Ga"):  # a Scene field out of range names itself
        campaign.load_spec({**SPEC, "condition": [{"theta": [0.3], "Ga": -1.0}]})


def _git(folder, *args):
    return subprocess.run(["git", "-C", str(folder), *args], capture_output=True, text=True,
                          check=True).stdout


def _repo(folder, init=True):
    """A git repository at `folder` (made unless `init` is False: a clone) with an author."""
    if init:
        _git(folder, "init", "-q")
    _git(folder, "config", "user.email", "test@example.org")
    _git(folder, "config", "user.name", "test")


def _die_after_saves(monkeypatch, n):
    """Have the campaign's checkpoint writes raise KeyboardInterrupt (a kill) right after the
    n-th lands; returns the folders written, in order, and the undo."""
    saves = []
    real_save = steady.save_progress

    def save_then_die(folder, progress, *args, **kwargs):
        real_save(folder, progress, *args, **kwargs)
        saves.append(folder)
        if len(saves) == n:
            raise KeyboardInterrupt

    monkeypatch.setattr(campaign, "save_progress", save_then_die)
    return saves, lambda: monkeypatch.setattr(campaign, "save_progress", real_save)


def test_a_killed_campaign_resumes_to_the_uninterrupted_results(tmp_path, monkeypatch):
    spec_file = tmp_path / "spec.json"
    spec_file.write_text(json.dumps(SPEC))
    # the uninterrupted run commits each point's files as they land (--commit), nothing else
    _repo(tmp_path)
    _git(tmp_path, "add", str(spec_file))  # staged, and staged it stays
    assert main(["campaign", str(spec_file), "--out", str(tmp_path / "whole"),
                 "--jobs", "1", "--commit"]) == 0
    log = _git(tmp_path, "log", "--format=%s", "--name-only").split()
    assert sum(line == "campaign:" for line in log) == 2, log
    for p in campaign.points(campaign.load_spec(spec_file)):
        for suffix in (".json", ".npz"):  # the npz: the run's series, its profiles if averaged
            assert (tmp_path / "whole" / "points" / (p.key + suffix)).exists(), p.key
            assert f"whole/points/{p.key}{suffix}" in log, log
    assert _git(tmp_path, "diff", "--cached", "--name-only").split() == ["spec.json"]

    # killed once point 1 is done (3 windows) and point 2 has checkpointed twice
    _, undo = _die_after_saves(monkeypatch, 5)
    spec = campaign.load_spec(spec_file)
    with pytest.raises(KeyboardInterrupt):
        campaign.run_campaign(spec, tmp_path / "killed")
    first, second = campaign.points(spec)
    done = tmp_path / "killed" / "points" / (first.key + ".json")
    assert done.exists() and not (tmp_path / "killed" / "points" / (second.key + ".json")).exists()
    stamp = done.stat().st_mtime_ns
    where = campaign.status(spec, tmp_path / "killed")
    assert [r["state"] for r in where] == ["done", "started"]
    assert where[1]["t"] == pytest.approx(2.0, abs=0.01) and where[1]["averaged"] == 0.0
    assert [r["longest"] for r in where] == [5.0, 5.0]  # max_spinup 3 + average 2
    first_result = json.loads(done.read_text())  # its run's end: spin-up, then what it averaged
    assert where[0]["t"] == pytest.approx(first_result["steady"]["spinup_time"]
                                          + first_result["averaged_time"]) and where[0]["t"] > 0
    assert main(["campaign", str(spec_file), "--out", str(tmp_path / "killed"), "--status"]) == 0
    before = steady.load_progress(campaign._paths(tmp_path / "killed", second)[2])
    assert before.cpu > 0 and before.setup_wall > 0 and before.setup_cpu > 0
    undo()
    lines = []
    results = campaign.run_campaign(spec, tmp_path / "killed", say=lines.append)
    assert done.stat().st_mtime_ns == stamp  # skipped, not rerun
    assert any("resumed at t = 2" in line for line in lines), lines
    whole = [json.loads((tmp_path / "whole" / "points" / (p.key + ".json")).read_text())
             for p in (first, second)]
    assert [_physics(r) for r in results] == [_physics(r) for r in whole]
    # the series of Q over the whole run, the resumed one's too: what τ_Q was measured on
    for p, r in zip((first, second), whole):
        with np.load(tmp_path / "killed" / "points" / (p.key + ".npz")) as killed, \
                np.load(tmp_path / "whole" / "points" / (p.key + ".npz")) as uninterrupted:
            for field in ("series_t", "series_Q", "series_phase"):
                np.testing.assert_array_equal(killed[field], uninterrupted[field])
            t, q, phase = (uninterrupted[f] for f in ("series_t", "series_Q", "series_phase"))
        end = r["steady"]["spinup_time"] + r["averaged_time"]  # the run's end (`_run_end`)
        assert np.all(np.diff(t) > 0) and t[-1] == pytest.approx(end, abs=0.01), (t[-1], end)
        assert set(phase.tolist()) <= {0.0, 1.0} and phase[0] == 0.0
        assert np.all(np.isfinite(q)) and q.max() > 0
    assert results[1]["run_info"]["resumed_at"] == pytest.approx(2.0, abs=0.01)
    # the run's largest overlap, over its spin-up and average: the same across the kill
    for r in whole:
        assert 0.0 < r["largest_overlap"] < r["numerics"]["max_overlap"], r["largest_overlap"]
    # CPU time and the bed's building are timed, and carried across the kill by the checkpoints
    for info in [r["run_info"] for r in results + whole]:
        assert info["cpu_s"] > 0 and info["build_s"] > 0 and info["build_cpu_s"] > 0, info
    resumed = results[1]["run_info"]  # the killed process's share is in it, its bed's as built
    assert resumed["cpu_s"] > before.cpu
    assert (resumed["build_s"], resumed["build_cpu_s"]) == (before.setup_wall, before.setup_cpu)
    pooled = json.loads((tmp_path / "whole" / "results.json").read_text())
    rows = pooled["conditions"][0]["points"]
    assert [r["theta"] for r in rows] == [0.3, 0.4] and rows[0]["seeds"] == [0]
    assert pooled["cpu_time_s"] == pytest.approx(sum(
        r["run_info"]["cpu_s"] + r["run_info"]["build_cpu_s"] for r in whole))
    assert pooled["cpu_timed_runs"] == 2
    assert [r["largest_overlap"] for r in rows] == [w["largest_overlap"] for w in whole]


def test_an_overlap_stop_stiffens_the_point_and_resumes_it_from_its_checkpoint(
        tmp_path, monkeypatch):
    """A point whose run stops on an overlap beyond Numerics.max_overlap is not lost: it
    resumes from its last checkpoint at twice the stiffness (campaign.STIFFENING), says so, and
    its result records the raise; killed after it, the rerun resumes at the stiffer k_n from
    the checkpoint (not the spec's, which the checkpoint would refuse) to the same result.
    Here the tiny bed's largest overlap, 0.0189 d at t = 2.5 (k_n = 5000), passes a bound of
    0.015 d after its checkpoint at t = 2; at 10 000 it stays below."""
    spec = campaign.load_spec(SPEC)
    base = campaign.points(spec)[0]
    point = dataclasses.replace(base, numerics=base.numerics.replace(max_overlap=0.015))
    lines = []
    whole = campaign.run_point(point, tmp_path / "whole", say=lines.append)
    stops = [line for line in lines if "on an overlap beyond 0.015 d" in line]
    assert len(stops) == 1 and "resuming at t = 2 with the stiffness ×2, k_n = 1e+04" in stops[0]
    assert whole["numerics"]["stiffness"] == 2 * base.numerics.stiffness
    [raised] = whole["stiffened"]
    assert raised["t"] == pytest.approx(2.0, abs=0.01) and 2.0 < raised["stopped_at"] < 3.0
    assert raised["stiffness"] == 10000.0
    assert whole["largest_overlap"] < 0.015
    assert whole["run_info"]["wall_s"] > 0

    # killed at the first checkpoint after the raise; the rerun takes the checkpoint's k_n
    _, undo = _die_after_saves(monkeypatch, 3)
    with pytest.raises(KeyboardInterrupt):
        campaign.run_point(point, tmp_path / "killed", say=lambda line: None)
    undo()
    assert campaign.status(spec, tmp_path / "killed")[0]["state"] == "started"
    lines = []
    again = campaign.run_point(point, tmp_path / "killed", say=lines.append)
    assert any("resumed at t = 3 (k_n = 1e+04, stiffened 1 time(s))" in line
               for line in lines), lines
    assert not any("on an overlap" in line for line in lines), lines
    assert _physics(again) == _physics(whole)



def test_an_ignited_point_starts_from_the_transport_grown_at_the_higher_theta(tmp_path,
                                                                            monkeypatch):
    """`ignite = {theta, time}`: a point below Θ_i first runs `time` units at Θ_i from its
    kicked bed (saltation near threshold does not grow from a kick: turbulent saltation at
    Θ = 0.015 died at t = 15.5 from one), then its own run from there; a point at or above Θ_i
    starts as before. Bad values and an ignition stiffer than the points' stiffness are
    refused, naming the key."""
    spec = campaign.load_spec({**SPEC, "ignite": {"theta": 0.4, "time": 1.0}})
    low, high = campaign.points(spec)
    assert (low.theta, low.ignite, high.ignite) == (0.3, (0.4, 1.0), None)
    ignitions = []
    real_simulate = campaign.simulate

    def spy(scene, state, duration, numerics, **kwargs):  # what the ignition runs
        ignitions.append((float(scene.theta), duration, numerics.fluid_inertia))
        return real_simulate(scene, state, duration, numerics, **kwargs)

    monkeypatch.setattr(campaign, "simulate", spy)
    lines = []
    result = campaign.run_point(low, tmp_path, say=lines.append)
    assert any("ignited at Θ = 0.4 for 1 units" in line for line in lines), lines
    # at Θ_i, not the point's Θ, with the spin-up's light fluid
    assert ignitions == [(0.4, 1.0, low.numerics.light_fluid().fluid_inertia)], ignitions
    assert result["schedule"]["ignite"] == {"theta": 0.4, "time": 1.0}
    # its windows start where the ignition left the clock; without it, at the bed's t = 0
    plain = campaign.run_point(campaign.points(campaign.load_spec(SPEC))[0], tmp_path / "plain",
                               say=lambda line: None)
    assert plain["schedule"]["ignite"] is None
    checked = [r["steady"]["criteria"]["checked_at"] for r in (result, plain)]
    assert checked[0] == pytest.approx(checked[1] + 1.0, abs=0.01), checked
    assert len(ignitions) == 1  # the plain point ran no ignition
    for bad in ({"theta": 0.4}, {"theta": -1.0, "time": 1.0}, 0.4):
        with pytest.raises(ValueError, match="ignite = .* is invalid"):
            campaign.load_spec({**SPEC, "ignite": bad})
    with pytest.raises(ValueError, match="ignite at Θ = 0.3 needs a stiffness"):
        campaign.load_spec({**SPEC, "condition": [{"preset": "turbulent-saltation",
                                                   "theta": [0.015], "ignite": {
                                                       "theta": 0.3, "time": 5.0}}]})


def test_a_point_commit_waits_out_another_commit_and_says_when_it_cannot(tmp_path, monkeypatch):
    """commit_point, as a shard finishing beside another's commit sees it: a held index.lock is
    waited out (the files land once it goes), a folder named relative to the working directory
    commits as well (git runs in the folder), and a folder outside any repository is said and
    skipped with the files kept."""
    import threading

    repo = tmp_path / "repo"
    (repo / "out" / "points").mkdir(parents=True)
    _repo(repo)
    result = {"key": "c/theta0.3-L10-seed0", "steady": {"reached": True, "died_at": None},
              "run_info": {"wall_s": 12.0}}
    point = repo / "out" / "points" / "c" / "theta0.3-L10-seed0.json"
    point.parent.mkdir()
    point.write_text("{}")
    lock = repo / ".git" / "index.lock"
    lock.write_text("")  # another process is committing: git alone would refuse at once
    threading.Timer(2.5, lock.unlink).start()
    said = []
    monkeypatch.chdir(tmp_path)
    assert campaign.commit_point("repo/out", result, say=said.append), said
    assert _git(repo, "log", "--format=%s").strip() == (
        "campaign: c/theta0.3-L10-seed0 (steady, 12 s)")
    assert _git(repo, "ls-files").split() == ["out/points/c/theta0.3-L10-seed0.json"]
    assert said == []

    outside = tmp_path / "outside"
    (outside / "points" / "c").mkdir(parents=True)
    (outside / "points" / "c" / "theta0.3-L10-seed0.json").write_text("{}")
    monkeypatch.setenv("GIT_CEILING_DIRECTORIES", str(tmp_path))  # no repository above it
    assert not campaign.commit_point(outside, result, say=said.append)
    assert len(said) == 1 and "not committed" in said[0] and "not a git repository" in said[0]
    assert (outside / "points" / "c" / "theta0.3-L10-seed0.json").exists()


def test_a_killed_batched_campaign_resumes_to_the_uninterrupted_results(tmp_path, monkeypatch):
    """--batch: the two points run as one run_to_steady_batch (beds built together), each
    checkpointing per window; killed after member 0's second checkpoint and member 1's first,
    the rerun resumes both from their own checkpoints to the uninterrupted batch's files."""
    spec_file = tmp_path / "spec.json"
    spec_file.write_text(json.dumps(SPEC))
    assert main(["campaign", str(spec_file), "--out", str(tmp_path / "whole"), "--batch"]) == 0
    spec = campaign.load_spec(spec_file)
    with pytest.raises(ValueError, match="allowed is jobs = 1"):
        campaign.run_campaign(spec, tmp_path / "x", jobs=2, batch=True)
    saves, undo = _die_after_saves(monkeypatch, 3)
    with pytest.raises(KeyboardInterrupt):
        campaign.run_campaign(spec, tmp_path / "killed", batch=True)
    assert len(set(saves)) == 2  # both members checkpointed
    undo()
    lines = []
    results = campaign.run_campaign(spec, tmp_path / "killed", batch=True, say=lines.append)
    assert sum("resumed at t = " in line for line in lines) == 2, lines
    whole = [json.loads((tmp_path / "whole" / "points" / (p.key + ".json")).read_text())
             for p in campaign.points(spec)]
    assert [_physics(r) for r in results] == [_physics(r) for r in whole]
    assert whole[0]["run_info"]["batch_members"] == 2


def test_collect_places_z_r_against_the_bed_top_of_the_saved_profiles(tmp_path):
    """results.json's z_r_above_bed is the point's z_r minus `diagnostics.bed_top` of the
    profiles saved beside it: on the paper campaign's turbulent-bedload point at Θ = 0.2 the
    interface lies a quarter grain above the bed's top."""
    import shutil
    from pathlib import Path

    from jaxsed.diagnostics import bed_top

    source = (Path(__file__).resolve().parents[1] / "docs/reproduction/paper/points"
              / "turbulent-bedload-e0.9")
    name = "theta0.2-L300-seed0"
    folder = tmp_path / "points" / "turbulent-bedload-e0.9"
    folder.mkdir(parents=True)
    for suffix in (".json", ".npz"):
        shutil.copy(source / (name + suffix), folder / (name + suffix))
    row = campaign.collect(tmp_path, write=False)["conditions"][0]["points"][0]
    saved = np.load(source / (name + ".npz"))
    top = bed_top(dataclasses.make_dataclass("P", ["z", "dz", "phi"])(
        saved["z"], saved["dz"], saved["phi"]))
    z_r = json.loads((source / (name + ".json")).read_text())["bagnold"]["z_r"]
    assert row["z_r_above_bed"] == pytest.approx(z_r - top)
    assert 0.1 < row["z_r_above_bed"] < 0.4


def test_progress_round_trips_the_averaged_sums(tmp_path):
    """The averaged windows' profile sums come back exactly from a checkpoint."""
    scene = js.presets.get("turbulent-bedload", theta=0.3, length=10.0)
    numerics = js.Numerics(dtype="float32")
    sol = js.simulate(scene, js.init(scene, numerics, seed=0), 0.5, numerics, save_every=0.25,
                      progress=False)
    prof = jax.device_get(sol.profiles)
    window = steady.Window(0.0, 0.5, 0.1, 0.2, 3.0, 0.04, sol.sums, z_r=1.5,
                           phi=np.asarray(prof.phi, float),
                           grid=(np.asarray(prof.z, float), np.asarray(prof.dz, float)))
    progress = steady.SteadyProgress(sol.state, [steady.Window(0.0, 0.5, 0.1, 0.2, 3.0, 0.04,
                                                               None)],
                                     [window], [dict(sol.samples)], 0.5, 100, 1.0, None,
                                     (0.5, False))
    steady.save_progress(tmp_path / "ck", progress, scene, numerics)
    # a death while averaging drops the window it ended in: the next checkpoint must still save
    died = dataclasses.replace(progress, averaged=[], series=progress.series * 2, died_at=0.4)
    steady.save_progress(tmp_path / "ck", died, scene, numerics)
    steady.save_progress(tmp_path / "ck", died, scene, numerics)  # a slide: no window added
    assert steady.load_progress(tmp_path / "ck", scene, numerics).died_at == 0.4
    steady.save_progress(tmp_path / "ck2", progress, scene, numerics)
    back = steady.load_progress(tmp_path / "ck2", scene, numerics)
    assert back.spin[0].Q == 0.1 and back.watch == (0.5, False)
    assert back.spin[0].phi is None and math.isnan(back.spin[0].z_r)
    assert back.averaged[0].z_r == 1.5
    assert back.averaged[0].mass_above(1.5) == pytest.approx(window.mass_above(1.5), rel=1e-5)
    for a, b in zip(jax.tree.leaves(sol.sums), jax.tree.leaves(back.averaged[0].sums)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    np.testing.assert_array_equal(np.asarray(back.state.particles.z),
                                  np.asarray(sol.state.particles.z))


def test_a_failing_point_does_not_stop_the_others(tmp_path, monkeypatch):
    spec = campaign.load_spec(SPEC)
    first, second = campaign.points(spec)
    ran = []

    def fake(point, out, progress=False, say=print, **parking):
        ran.append(point.key)
        if point.key == first.key:
            raise OSError("disk full")
        return {"key": point.key}

    monkeypatch.setattr(campaign, "run_point", fake)
    with pytest.raises(campaign.CampaignError, match="disk full") as info:
        campaign.run_campaign(spec, tmp_path, say=lambda line: None)
    assert ran == [first.key, second.key] and first.key in str(info.value)


def test_windows_on_grown_bins_checkpoint_and_merge(tmp_path):
    """A saltation run's fluid column, and with it its profile bins, grows between windows
    (turbulent saltation on 1 181 d: 545 then 554 bins). Each window's φ keeps its own grid
    through a checkpoint (one grid for all broke the resume: shapes (554,) and (545,)), the
    span's M is taken over both, and their sums merge on the taller bins, the new bins empty."""
    from jaxsed.diagnostics import extend_sums

    scene = js.presets.get("turbulent-bedload", theta=0.3, length=10.0)
    numerics = js.Numerics(dtype="float32")
    sol = js.simulate(scene, js.init(scene, numerics, seed=0), 0.5, numerics, save_every=0.25,
                      progress=False)
    short = sol.sums
    tall = extend_sums(short, dataclasses.replace(short.bins,
                                                  n_stretched=short.bins.n_stretched + 9))
    windows = []
    for k, sums in enumerate((short, tall)):
        prof = jax.device_get(js.profiles(sums, scene, None))
        windows.append(steady.Window(k, k + 1.0, 0.1, 0.2, 3.0, 0.04, sums, z_r=1.5,
                                     phi=np.asarray(prof.phi, float),
                                     grid=(np.asarray(prof.z, float), np.asarray(prof.dz, float))))
    assert len(windows[1].phi) == len(windows[0].phi) + 9
    progress = steady.SteadyProgress(sol.state, windows, list(windows), [dict(sol.samples)],
                                     1.0, 100, 1.0, None, (0.5, False))
    steady.save_progress(tmp_path / "ck", progress, scene, numerics)
    back = steady.load_progress(tmp_path / "ck", scene, numerics)
    assert [len(w.grid[0]) for w in back.spin] == [len(w.phi) for w in windows]
    np.testing.assert_allclose(steady.span_masses(back.spin), steady.span_masses(windows))
    merged = steady.merge_sums(w.sums for w in back.averaged)
    assert merged.bins == tall.bins and float(merged.n_samples) == 2 * float(short.n_samples)
    np.testing.assert_allclose(np.asarray(merged.particle)[:, :short.bins.n_cells],
                               2 * np.asarray(short.particle))
    assert not np.asarray(merged.particle)[:, short.bins.n_cells:].any()
    with pytest.raises(ValueError, match="do not extend"):
        extend_sums(tall, short.bins)


def test_seeds_pool_their_whole_averages_with_the_batches_errors(tmp_path):
    """collect: a field's value is the mean of the seeds' whole-average values (not of their
    batches': a noisy batch z_r must not move it), its error the batches' standard error, or
    the seeds' own where they differ by more than their batches say."""
    fields = list(js.BagnoldInterface.__dataclass_fields__)
    scene = {"s": 2000.0, "Ga": 5.0, "e": 0.9}
    (tmp_path / "points" / "c").mkdir(parents=True)
    for seed, (whole, batches) in enumerate([(13.5, [15.0, 17.5]), (13.3, [13.4, 13.2])]):
        point = dict(condition="c", theta=0.03, length=200.0, seed=seed, scene=scene,
                     steady={"reached": True, "died_at": None}, averaged_time=100.0,
                     batches=len(batches), bagnold={f: whole for f in fields},
                     batch_values={f: batches for f in fields},
                     run_info={"wall_s": 100.0 + seed, "cpu_s": 150.0, "build_cpu_s": 10.0})
        (tmp_path / "points" / "c" / f"theta0.03-L200-seed{seed}.json").write_text(
            json.dumps(point))
    result = campaign.collect(tmp_path, write=False)
    row = result["conditions"][0]["points"][0]
    assert row["z_r"] == pytest.approx(13.4) and row["seeds"] == [0, 1]
    assert row["batches"] == [2, 2]
    assert row["wall_s"] == result["point_time_s"] == 201.0
    assert row["cpu_s"] == result["cpu_time_s"] == 320.0 and result["cpu_timed_runs"] == 2
    untimed = tmp_path / "points" / "c" / "theta0.03-L200-seed0.json"  # from before 2026-12-21
    old = json.loads(untimed.read_text())
    old["run_info"] = {"wall_s": 100.0}
    untimed.write_text(json.dumps(old))
    result = campaign.collect(tmp_path, write=False)
    assert result["conditions"][0]["points"][0]["cpu_s"] is None
    assert result["cpu_time_s"] == 0.0 and result["cpu_timed_runs"] == 0
    assert row["z_r_err"] == pytest.approx(np.std([15.0, 17.5, 13.4, 13.2], ddof=1) / 2)
    # two seeds 2.0 apart whose batches scatter by 0.1: the seeds' error, 1.0, is the larger
    assert campaign._pooled_error([1.0, 3.0], [0.95, 1.05, 2.95, 3.05]) == pytest.approx(1.0)
    assert campaign._pooled_error([1.0], [0.9, 1.1]) == pytest.approx(0.1)


def test_a_point_another_process_runs_is_skipped_not_shared(tmp_path):
    spec = campaign.load_spec(SPEC)
    first, second = campaign.points(spec)
    work = campaign._paths(tmp_path, first)[2]
    with campaign._point_lock(work):
        with pytest.raises(campaign.PointBusy, match="another process"):
            campaign.run_point(first, tmp_path)
        assert [r["state"] for r in campaign.status(spec, tmp_path)] == ["running", "to run"]
        lines = []
        results = campaign.run_campaign(dataclasses.replace(
            spec, conditions=[{**spec.conditions[0], "theta": [first.theta]}]), tmp_path,
            say=lines.append)
    assert results == [] and any("skipped" in line for line in lines)
    with campaign._point_lock(work):  # released: it can be taken again
        pass


def test_status_times_a_condition_none_finished_by_its_started_points_pace(
        tmp_path, monkeypatch, capsys):
    """--status's estimate: a condition with a finished point times its others by it; one with
    none finished by its started points' wall time per time unit, to the longest run each may
    take (spin-up bound + average); one with neither is counted, not timed."""
    spec_file = tmp_path / "spec.json"
    spec_file.write_text(json.dumps(SPEC))
    hour = 3600.0
    rows = [dict(key="a/p1", state="done", t=400.0, wall_s=2 * hour, averaged=200.0,
                 longest=500.0, load=1.0, steady=True,
                 died_at=None),
            dict(key="a/p2", state="to run", t=None, wall_s=0.0, averaged=0.0, longest=500.0,
                 load=1.0),
            dict(key="b/p1", state="started", t=100.0, wall_s=1 * hour, averaged=0.0,
                 longest=500.0, load=1.0),  # 36 s per unit: 5 h at most, 4 h of it left
            dict(key="b/p2", state="to run", t=None, wall_s=0.0, averaged=0.0, longest=500.0,
                 load=1.0),
            dict(key="c/p1", state="to run", t=None, wall_s=0.0, averaged=0.0, longest=500.0,
                 load=1.0)]
    monkeypatch.setattr(campaign, "status", lambda *args, **kwargs: rows)
    assert main(["campaign", str(spec_file), "--out", str(tmp_path), "--status",
                 "--jobs", "1"]) == 0
    last = capsys.readouterr().out.strip().splitlines()[-1]
    assert "1 done, 0 running, 1 started, 3 to run" in last, last
    assert "≈ 2.0 h left at 1 at a time" in last, last
    assert "≤ 9.0 h for 2 point(s)" in last, last
    assert "1 point(s) of conditions with none started" in last, last



def test_status_paces_a_condition_by_its_latest_finished_point(tmp_path, monkeypatch, capsys):
    """Points that finished on older, slower code do not slow the estimate: the pace is the
    latest finished point's (turbulent saltation: 15 675 s for 0.03 before the grain-wise skin,
    4 603 s for 0.06 after), the run length the mean of all finished ones."""
    spec_file = tmp_path / "spec.json"
    spec_file.write_text(json.dumps(SPEC))
    hour = 3600.0
    rows = [dict(key="a/p1", state="done", t=400.0, wall_s=8 * hour, averaged=200.0,
                 longest=500.0, load=1.0, steady=True, died_at=None,
                 finished="2026-12-21T05:19:25"),
            dict(key="a/p2", state="done", t=200.0, wall_s=1 * hour, averaged=200.0,
                 longest=500.0, load=1.0, steady=True, died_at=None,
                 finished="2026-12-22T00:00:15"),  # 18 s per unit
            dict(key="a/p3", state="to run", t=None, wall_s=0.0, averaged=0.0, longest=500.0,
                 load=1.0)]  # 300 units (the mean) at 18 s: 1.5 h
    monkeypatch.setattr(campaign, "status", lambda *args, **kwargs: rows)
    assert main(["campaign", str(spec_file), "--out", str(tmp_path), "--status",
                 "--jobs", "1"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert "≈ 1.5 h left at 1 at a time" in lines[-1], lines[-1]
    assert lines[2].startswith("  a/p3: to run, ≈ 1.5 h left ("), lines[2]  # each point's share
    # two at a time on 2 cores: twice as fast where the latest point kept one core busy (or
    # its CPU time is unknown and no run on its length was timed), by 2 / 1.6 where it kept 1.6
    # busy (a 1 181 d point alone), or where an untimed one's length had a timed run keep 1.6
    # busy (the latest such run, of any condition)
    monkeypatch.setattr(campaign, "default_jobs", lambda: 2)
    for cpu_s, expected in ((None, "≈ 0.8 h"), (1.0 * hour, "≈ 0.8 h"), (1.6 * hour, "≈ 1.2 h")):
        rows[1]["cpu_s"] = cpu_s
        assert main(["campaign", str(spec_file), "--out", str(tmp_path), "--status",
                     "--jobs", "2"]) == 0
        last = capsys.readouterr().out.strip().splitlines()[-1]
        assert f"{expected} left at 2 at a time" in last, (cpu_s, last)
    rows[1]["cpu_s"] = None
    others = [dict(key="z/p1", state="done", t=100.0, wall_s=hour, averaged=100.0, longest=500.0,
                   load=1.0, steady=True, died_at=None, finished=when, cpu_s=cpu, length=length)
              for when, cpu, length in (("2026-12-20T00:00:00", 1.0 * hour, 1181.0),
                                        ("2026-12-21T00:00:00", 1.6 * hour, 1181.0),
                                        ("2026-12-22T00:00:00", 1.0 * hour, 300.0))]
    for row in rows:
        row["length"] = 1181.0
    rows.extend(others)
    assert main(["campaign", str(spec_file), "--out", str(tmp_path), "--status",
                 "--jobs", "2"]) == 0
    last = capsys.readouterr().out.strip().splitlines()[-1]
    assert "≈ 1.2 h left at 2 at a time" in last, last


def test_status_paces_a_point_by_its_conditions_runs_on_its_length(tmp_path, monkeypatch,
                                                                   capsys):
    """Where a condition's finished points run on two lengths (viscous saltation: 800 d below
    Θ = 0.3, 1 181 d above), a point is paced and timed by those on its own length only, the
    others' where none is."""
    spec_file = tmp_path / "spec.json"
    spec_file.write_text(json.dumps(SPEC))
    hour = 3600.0
    rows = [dict(key="a/p1", state="done", t=400.0, wall_s=4 * hour, averaged=200.0,
                 longest=500.0, load=1.0, steady=True, died_at=None, length=1181.0,
                 finished="2026-12-21T00:00:00"),  # 36 s per unit over 400 units
            dict(key="a/p2", state="done", t=200.0, wall_s=0.1 * hour, averaged=200.0,
                 longest=500.0, load=1.0, steady=True, died_at=None, length=800.0,
                 finished="2026-12-22T00:00:00"),  # the latest, fast and short
            dict(key="a/p3", state="to run", t=None, wall_s=0.0, averaged=0.0, longest=500.0,
                 load=1.0, length=1181.0),  # 400 units at 36 s: 4.0 h
            dict(key="a/p4", state="to run", t=None, wall_s=0.0, averaged=0.0, longest=500.0,
                 load=1.0, length=600.0)]  # no run on 600 d: the latest's pace, the mean run:
    # 300 units at 1.8 s: 0.15 h
    monkeypatch.setattr(campaign, "status", lambda *args, **kwargs: rows)
    assert main(["campaign", str(spec_file), "--out", str(tmp_path), "--status",
                 "--jobs", "1"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert lines[2].startswith("  a/p3: to run, ≈ 4.0 h left ("), lines[2]
    assert lines[3].startswith("  a/p4: to run, ≈ 0.1 h left ("), lines[3]
    assert "≈ 4.2 h left at 1 at a time" in lines[-1], lines[-1]


def test_only_picks_points_by_key_pattern_in_the_patterns_order(tmp_path, capsys):
    """`--only` (campaign.select): the points whose keys match, ordered by the first pattern
    each matches (a queue), the spec's order within one; a pattern matching none is an error
    naming it; --status lists the chosen points only."""
    spec = campaign.load_spec({**SPEC, "seeds": 2})
    every = campaign.points(spec)
    keys = [p.key for p in every]
    assert keys == [f"s2.65-Ga20-e0.9/theta{t}-L10-seed{s}" for t in (0.3, 0.4) for s in (0, 1)]
    picked = campaign.select(every, ["*theta0.4-*", "*-seed0", "*theta0.4-L10-seed1"])
    assert [p.key for p in picked] == [keys[2], keys[3], keys[0]]
    assert campaign.select(every, None) == every
    with pytest.raises(ValueError, match="'theta9' matches no point"):
        campaign.select(every, ["*-seed1", "theta9"])
    assert [p.key for p in campaign.select(campaign.shard_points(spec, (1, 2)), ["*0.4*"])] == [
        keys[3]]
    spec_file = tmp_path / "spec.json"
    spec_file.write_text(json.dumps({**SPEC, "seeds": 2}))
    assert main(["campaign", str(spec_file), "--out", str(tmp_path), "--status",
                 "--only", "*-seed1", "--only", "*theta0.3*"]) == 0
    listed = [line.split(":")[0].strip() for line in
              capsys.readouterr().out.strip().splitlines()[:-1]]
    assert listed == [keys[1], keys[3], keys[0]]
    assert main(["campaign", str(spec_file), "--out", str(tmp_path), "--status",
                 "--only", "nothing*"]) == 2
    assert "'nothing*' matches no point" in capsys.readouterr().err
    # a run over the chosen points only: here one, already finished, so nothing runs
    done = campaign._paths(tmp_path, every[1])[0]
    done.parent.mkdir(parents=True)
    done.write_text(json.dumps({"key": keys[1]}))
    lines = []
    assert campaign.run_campaign(spec, tmp_path, only=["*theta0.3-L10-seed1"],
                                 say=lines.append) == [{"key": keys[1]}]
    assert lines[0].endswith("1 points in shard 0/1, 1 done, 0 to run (1 at a time)"), lines


def test_status_scales_a_point_by_its_grains_and_steps(tmp_path, monkeypatch, capsys):
    """A point on a longer domain or at a higher stiffness than its condition's finished ones
    is timed by its load L/Δt (viscous saltation: 800 d, then 1 181 d at 5 to 70 × the
    stiffness): a point of twice the length and twice the steps per time unit, 4 ×."""
    spec = campaign.load_spec(SPEC)
    base = campaign.points(spec)[0]
    longer = dataclasses.replace(
        base, scene=base.scene.replace(length=2 * base.scene.length),
        numerics=base.numerics.replace(stiffness=4 * base.numerics.stiffness))
    assert campaign.point_load(longer) == pytest.approx(4 * campaign.point_load(base), rel=1e-6)
    assert campaign.status(spec, tmp_path)[0]["load"] == campaign.point_load(base)
    spec_file = tmp_path / "spec.json"
    spec_file.write_text(json.dumps(SPEC))
    hour = 3600.0
    rows = [dict(key="v/theta0.2-L800-seed0", state="done", t=400.0, wall_s=0.5 * hour,
                 averaged=200.0, longest=500.0, load=100.0, steady=True, died_at=None),
            dict(key="v/theta0.2-L800-seed1", state="to run", t=None, wall_s=0.0,
                 averaged=0.0, longest=500.0, load=100.0),  # 0.5 h
            dict(key="v/theta0.45-L1181-seed0", state="started", t=100.0, wall_s=0.5 * hour,
                 averaged=0.0, longest=500.0, load=400.0)]  # 2 h, 1.5 h of it left
    monkeypatch.setattr(campaign, "status", lambda *args, **kwargs: rows)
    assert main(["campaign", str(spec_file), "--out", str(tmp_path), "--status",
                 "--jobs", "1"]) == 0
    last = capsys.readouterr().out.strip().splitlines()[-1]
    assert "≈ 2.0 h left at 1 at a time" in last, last

_ORPHAN = """
import os, sys, time, concurrent.futures, multiprocessing
from jaxsed import campaign

if __name__ == "__main__":
    context = multiprocessing.get_context("spawn")
    pool = concurrent.futures.ProcessPoolExecutor(1, mp_context=context,
        initializer=campaign._die_with_parent, initargs=(os.getpid(),))
    pool.submit(time.sleep, 60)
    time.sleep(3)  # the worker is up
    print(" ".join(str(p) for p in pool._processes), flush=True)
    time.sleep(60)
"""


def test_the_workers_of_a_killed_campaign_die_with_it(tmp_path):
    """Killing the campaign process (SIGKILL: no clean-up of its own runs) kills its workers:
    an orphan would go on writing a point's checkpoints beside the rerun's."""
    import os
    import signal
    import subprocess
    import sys
    import time

    script = tmp_path / "parent.py"
    script.write_text(_ORPHAN)
    parent = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True)
    workers = [int(p) for p in parent.stdout.readline().split()]
    assert workers
    os.kill(parent.pid, signal.SIGKILL)
    parent.wait()
    deadline = time.time() + 10
    alive = workers
    while alive and time.time() < deadline:
        time.sleep(0.2)
        alive = [w for w in workers if _running(w)]
    assert not alive


def _running(pid):
    import os

    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    with open(f"/proc/{pid}/stat") as stat:  # a zombie is dead, only not reaped
        return stat.read().split()[2] != "Z"


def test_a_parked_point_resumes_from_a_fresh_clone(tmp_path, monkeypatch, capsys):
    """A started point parked (while it runs, --park-every; after, --park) and committed
    resumes in a fresh clone — no work/ folder — to the uninterrupted result; its finishing
    commit drops the parked file."""
    spec_file = tmp_path / "spec.json"
    spec_file.write_text(json.dumps({**SPEC, "condition": [{**SPEC["condition"][0],
                                                             "theta": [0.3]}]}))
    _repo(tmp_path)
    (tmp_path / ".gitignore").write_text("work/\n")  # as the project's: checkpoints stay out
    _git(tmp_path, "add", "spec.json", ".gitignore")
    _git(tmp_path, "commit", "-q", "-m", "spec")
    spec = campaign.load_spec(spec_file)
    (point,) = campaign.points(spec)
    whole = campaign.run_campaign(spec, tmp_path / "whole")[0]

    _, undo = _die_after_saves(monkeypatch, 2)
    with pytest.raises(KeyboardInterrupt):  # parks (and commits) after the first window
        campaign.run_campaign(spec, tmp_path / "killed", park_every=1e-9, commit_parked=True)
    undo()
    parked = f"killed/parked/{point.key}.tar.xz"
    assert _git(tmp_path, "log", "-1", "--format=%s", "--name-only").split() == [
        "campaign:", "park", point.key, "at", "t", "=", "1", parked]
    assert main(["campaign", str(spec_file), "--out", str(tmp_path / "killed"), "--park",
                 "--commit"]) == 0  # the newest checkpoint, t = 2
    assert "t = 2" in _git(tmp_path, "log", "-1", "--format=%s")
    assert _git(tmp_path, "status", "--porcelain", "--", "killed/parked") == ""

    _git(tmp_path, "clone", "-q", str(tmp_path), str(tmp_path / "clone"))
    out = tmp_path / "clone" / "killed"
    assert not (out / "work").exists()
    assert [r["state"] for r in campaign.status(spec, out)] == ["parked"]
    assert campaign.status(spec, out)[0]["t"] == pytest.approx(2.0, abs=0.01)
    capsys.readouterr()
    assert main(["campaign", str(spec_file), "--out", str(out), "--status"]) == 0
    assert "0 started, 1 parked, 0 to run" in capsys.readouterr().out
    _repo(out, init=False)
    lines = []
    result = campaign.run_campaign(spec, out, say=lines.append,
                                   on_point=lambda r: campaign.commit_point(out, r))[0]
    assert any("unparked" in line for line in lines) and any("resumed at t = 2" in line
                                                             for line in lines), lines
    assert _physics(result) == _physics(whole)
    assert not (out / "parked" / (point.key + ".tar.xz")).exists()
    assert parked not in _git(out, "ls-files").split()  # its removal committed with the point
    assert _git(out, "status", "--porcelain", "--", ".") == ""
