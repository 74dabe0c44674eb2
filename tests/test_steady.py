"""The steady-state detector, the error bars and transport death (jaxsed.steady, simulate's
`dead_after`): synthetic series with known answers, then runs that must fail the detector."""

import dataclasses
import math

import numpy as np
import pytest

import jaxsed as js
from jaxsed.driver import DEAD_KINETIC_ENERGY
from jaxsed.state import ErrorCode
from jaxsed.steady import (SteadyCriteria, Window, batch_stderr, combine, correlation_time,
                           jackknife_pseudovalues, steady_verdict)

THETA = 0.1
CRITERIA = SteadyCriteria(window=5.0, windows=6)


def windows(Q, M=None, momentum=None, stress=THETA, width=5.0):
    """Windows of `width` with the given means (arrays of one value per window)."""
    n = len(Q)
    M = np.full(n, 0.02) if M is None else M
    momentum = np.full(n, 300.0) if momentum is None else momentum
    stress = np.full(n, stress) if np.ndim(stress) == 0 else stress
    return [Window(t0=i * width, t1=(i + 1) * width, Q=float(Q[i]), M=float(M[i]),
                   fluid_momentum=float(momentum[i]), bottom_impulse=float(stress[i]) * width,
                   sums=None) for i in range(n)]


def test_noisy_flat_series_is_steady():
    rng = np.random.default_rng(0)
    verdict = steady_verdict(windows(0.05 + 0.003 * rng.standard_normal(6)), THETA, CRITERIA)
    assert verdict.reached, verdict.reason
    assert verdict.time == 0.0
    assert verdict.bottom_stress_ratio == pytest.approx(1.0)


@pytest.mark.parametrize("name", ["Q", "M", "momentum"])
def test_a_trend_beyond_the_noise_is_not_steady(name):
    """A 20 % ramp over the span with 1 % noise: the slope is tens of its standard errors."""
    rng = np.random.default_rng(1)
    ramp = 1.0 + np.linspace(0.0, 0.2, 6) + 0.01 * rng.standard_normal(6)
    series = {"Q": 0.05 * ramp} if name == "Q" else {"Q": np.full(6, 0.05)}
    if name == "M":
        series["M"] = 0.02 * ramp
    if name == "momentum":
        series["momentum"] = 300.0 * ramp
    verdict = steady_verdict(windows(**series), THETA, CRITERIA)
    assert not verdict.reached
    assert {"momentum": "fluid_momentum"}.get(name, name) in verdict.reason


def test_the_bottom_stress_must_reach_theta():
    verdict = steady_verdict(windows(np.full(6, 0.05), stress=0.97 * THETA), THETA, CRITERIA)
    assert not verdict.reached and "bottom stress" in verdict.reason
    assert verdict.bottom_stress_ratio == pytest.approx(0.97)
    assert steady_verdict(windows(np.full(6, 0.05), stress=0.985 * THETA), THETA,
                          CRITERIA).reached


def test_too_few_windows_and_death_are_not_steady():
    assert not steady_verdict(windows(np.full(5, 0.05)), THETA, CRITERIA).reached
    dead = steady_verdict(windows(np.full(6, 0.05)), THETA, CRITERIA, died_at=12.0)
    assert not dead.reached and "died" in dead.reason


def layered_windows(masses, jumps, n=6):
    """Windows over a bed (φ = 0.6 up to z = 10) with a transport layer of grain volume
    `masses[i]` above it; window i's own interface sits at 10 d, or 5 d deep in the bed where
    `jumps[i]` (its own M then counts 3 d of bed)."""
    z = np.arange(0.025, 20.0, 0.05)
    dz = np.full_like(z, 0.05)
    out = []
    for i, (mass, jump) in enumerate(zip(masses, jumps)):
        layer = np.exp(-(z - 10.0) / 0.5) * (z > 10.0)
        phi = np.where(z < 10.0, 0.6, mass * layer / np.sum(layer * dz))
        z_r = 5.0 if jump else 10.0
        w = Window(t0=5.0 * i, t1=5.0 * (i + 1), Q=0.05, M=0.0, fluid_momentum=300.0,
                   bottom_impulse=THETA * 5.0, sums=None, z_r=z_r, phi=phi, grid=(z, dz))
        out.append(dataclasses.replace(w, M=w.mass_above(z_r)))
    return out


def test_m_is_tested_above_one_height_so_a_jumping_interface_is_not_a_trend():
    """A window's own z_r may drop into the bed (its own M jumps 0.03 ↔ 3): M above the span's
    median interface is the transported mass, and only its trend counts."""
    rng = np.random.default_rng(1)
    masses = 0.03 + 0.002 * rng.standard_normal(6)
    ws = layered_windows(masses, [False, False, True, True, False, False])
    assert max(w.M for w in ws) > 2.5  # their own M jumps with the interface
    assert steady_verdict(ws, THETA, CRITERIA).reached
    # the same jumps late in the span: the windows' own M alone would read a trend
    late = layered_windows(masses, [False, False, False, False, True, True])
    own = [dataclasses.replace(w, phi=None) for w in late]
    assert "M drifts" in steady_verdict(own, THETA, CRITERIA).reason
    assert steady_verdict(late, THETA, CRITERIA).reached
    # a real growth of the transported mass still fails
    growing = layered_windows(np.linspace(0.02, 0.06, 6), [False] * 6)
    assert "M drifts" in steady_verdict(growing, THETA, CRITERIA).reason


def test_the_lower_bound_ranks_a_resolved_peak_above_a_spike_of_one_batch():
    """The shear power of a transport layer (bin 10) is the same in every batch; a cloud's spike
    (bin 30) is a few grains of one batch: taller in the whole average, gone when that batch is
    left out. The lower bound puts the interface at the first (turbulent saltation, Θ = 0.3:
    1.02 ± 0.12 at the bed against 1.36 ± 0.53 in the cloud, docs/model-notes.md 24)."""
    from jaxsed.diagnostics import lower_bound

    rng = np.random.default_rng(2)
    whole = np.zeros(40)
    whole[8:13] = [0.5, 0.8, 1.0, 0.8, 0.5]
    whole[30] = 1.36
    loo = whole[None, :] * (1.0 + 0.02 * rng.standard_normal((5, 40)))
    loo[:, 30] = [1.41, 1.41, 1.69, 1.32, 0.88]  # the values of that run, one batch out each
    rank = lower_bound(whole, loo)
    assert int(np.argmax(whole)) == 30 and int(np.argmax(rank)) == 10
    assert rank[30] > 0  # the spike is not noise around zero: it is outranked, not dropped
    assert lower_bound(whole, loo[:1]) is None  # one batch: no error to rank by
    # a bin of negative or no shear power ranks last, however noisy the positive ones are
    noisy = whole.copy()
    noisy[20] = -0.01
    spread = loo.copy()
    spread[:, 8:13] = [[0.1] * 5, [2.0] * 5, [0.1] * 5, [2.0] * 5, [0.5] * 5]
    rank = lower_bound(noisy, spread)
    assert np.all(rank[8:13] < -0.01) and np.isneginf(rank[20]) and np.isneginf(rank[0])
    assert lower_bound(-whole, loo) is None  # nothing positive: the shear power itself ranks


def test_correlation_time_of_an_ar1_series():
    """x_k = ρ x_{k−1} + noise: τ_int = Δ (1 + ρ) / (2 (1 − ρ)) (= 4.5 Δ at ρ = 0.8)."""
    rng = np.random.default_rng(2)
    rho, n = 0.8, 200_000
    noise = rng.standard_normal(n)
    x = np.empty(n)
    x[0] = 0.0
    for k in range(1, n):
        x[k] = rho * x[k - 1] + noise[k]
    assert correlation_time(x, 0.5) == pytest.approx(0.5 * (1 + rho) / (2 * (1 - rho)), rel=0.05)
    assert correlation_time(rng.standard_normal(10_000), 1.0) == pytest.approx(0.5, abs=0.05)


def test_batch_stderr_is_that_of_independent_means():
    rng = np.random.default_rng(3)
    errors = [batch_stderr(rng.normal(1.0, 0.2, 8)) for _ in range(4000)]
    assert np.mean(errors) == pytest.approx(0.2 / math.sqrt(8), rel=0.05)
    assert math.isnan(batch_stderr([1.0]))


def test_criteria_are_validated():
    with pytest.raises(ValueError, match="windows"):
        SteadyCriteria(windows=2)
    with pytest.raises(ValueError, match="stress_tol"):
        SteadyCriteria(stress_tol=0.0)


@pytest.fixture(scope="module")
def static_bed():
    # float64: a resting float32 bed of 10 d rocks by |Q| ≈ 1e-3–3e-3 (its grains hop between
    # neighbouring float32 heights, docs/model-notes.md 18), at the death floor DEAD_Q = 1e-3
    scene = js.Scene(s=2.65, Ga=20.0, theta=0.01, e=0.9, length=10.0)
    numerics = js.Numerics(dtype="float64")
    return scene, numerics, js.init(scene, numerics, seed=0)


def test_simulate_reports_and_stops_at_transport_death(static_bed):
    """Θ = 0.01, far below the threshold: the bed creeps under Θ switched on, then comes to
    rest; with `dead_after` the run stops `dead_after` after the last live sample, says when
    that was, and averages nothing after it."""
    scene, numerics, state = static_bed
    sol = js.simulate(scene, state, 40.0, numerics, save_every=0.5, dead_after=2.0)
    assert sol.status & ErrorCode.TRANSPORT_DIED and sol.died_at is not None
    t = sol.samples["t"]
    assert float(t[-1]) - sol.died_at == pytest.approx(2.0, abs=0.01)
    assert float(t[-1]) < 39.0  # stopped early
    dead = sol.samples["dead"] == 1
    assert dead[-1] and not dead[t <= sol.died_at].any()
    assert np.all(sol.samples["kinetic_energy"][dead] < DEAD_KINETIC_ENERGY)
    # averaged up to the death: the steps of the global sampling grid in the live chunks
    start, live = round(float(state.t) / sol.dt), round(sol.died_at / 0.5) * round(0.5 / sol.dt)
    every = numerics.profile_every
    assert sol.died_at > 0
    assert float(sol.sums.n_samples) == (start + live) // every - start // every
    alive = js.simulate(scene, state, 3.0, numerics, save_every=0.5)
    assert alive.died_at is None and not alive.status


def test_run_to_steady_says_not_steady_on_a_dead_bed(static_bed):
    scene, numerics, state = static_bed
    # the model's fluid inertia: a light column barely damps the resting bed's rocking (Q
    # ±1e-2 decaying over ≈ 100 units, above the death floor), the model's damps it in ≈ 20
    run = js.run_to_steady(scene, state, numerics, average=10.0, spinup_inertia=1.0,
                           criteria=SteadyCriteria(window=2.0, windows=3, max_time=40.0,
                                                   dead_after=2.0))
    assert not run.steady and run.died_at is not None
    assert "died" in run.verdict.reason
    assert run.bagnold is None and run.averaged_time == 0.0
    with pytest.raises(ValueError, match="not steady"):  # a draft is not pooled over seeds
        combine([run], scene)


def test_run_to_steady_says_not_steady_while_spinning_up():
    """Θ switched on over a static bed well above threshold, a spin-up limit shorter than the
    transient: the fluid column has not yet carried Θ to the bed, so the bottom stress is low
    (or the transport still grows) and the detector must say 'not steady'."""
    scene = js.Scene(s=2.65, Ga=20.0, theta=0.3, e=0.9, length=10.0)
    numerics = js.Numerics(dtype="float32")
    state = js.init(scene, numerics, seed=0, relax_fluid=False)
    run = js.run_to_steady(scene, state, numerics, average=5.0,
                           criteria=SteadyCriteria(window=1.0, windows=3, max_time=3.0),
                           spinup_inertia=1.0)
    assert not run.steady and not run.verdict.reached
    assert "not steady after a spin-up of 3" in run.verdict.reason
    assert run.bagnold is None


def test_a_light_fluid_does_not_pump_a_resting_bed(static_bed):
    """Θ = 0.01 over a resting bed, fluid inertia × 0.1: the bed's rocking (Q ≈ ±1e-2) must
    decay. When the added-mass force felt the light column's ∂_t u unscaled (10× the model's
    for the same imbalance), the kinetic energy grew from 6.6e-6 to 2e-5 per grain instead."""
    scene, numerics, state = static_bed
    sol = js.simulate(scene, state, 30.0, numerics.replace(fluid_inertia=0.1), save_every=0.5,
                      average=0)
    t, energy = np.asarray(sol.samples["t"]), np.asarray(sol.samples["kinetic_energy"])
    assert energy[t > 20].max() < 0.7 * energy[t <= 10].max(), (energy[t <= 10].max(),
                                                                 energy[t > 20].max())


def test_the_average_slides_past_a_drift_the_spin_up_could_not_see(static_bed, monkeypatch):
    """Scripted windows (simulate replaced; real profile sums): Q flat and noisy for the spin-up
    test's 6 windows, then rising by 40 % over the next 10, then flat. The first averaged phase
    fails its own trend test, slides forward, and the run ends steady over flat windows only."""
    import equinox as eqx

    from jaxsed import steady

    scene, numerics, state = static_bed
    scene = scene.replace(theta=0.2)
    real = js.simulate(scene, state, 0.2, numerics, save_every=0.1, progress=False)
    rng = np.random.default_rng(3)
    calls = []

    def scripted(scene_, state_, length, nums, **_):
        k = len(calls)
        calls.append(k)
        q = 1.0 + 0.4 * min(max(k - 6, 0), 10) / 10 + 0.01 * rng.normal()
        t0, b0 = float(state_.t), float(state_.bottom_impulse)
        b1 = b0 + float(scene.theta) * scene.length * length
        new = eqx.tree_at(lambda s: (s.t, s.bottom_impulse), state_,
                          (state_.t + length, state_.bottom_impulse * 0 + b1))
        samples = {"t": np.array([t0 + length]), "Q": np.array([q]),
                   "kinetic_energy": np.array([1.0]), "fluid_momentum": np.array([100.0]),
                   "bottom_impulse": np.array([b1])}
        return dataclasses.replace(real, state=new, samples=samples, n_steps=1, died_at=None)

    monkeypatch.setattr(steady, "simulate", scripted)
    run = js.run_to_steady(scene, state, numerics, average=10.0,
                           criteria=SteadyCriteria(window=1.0, max_time=60.0))
    assert run.slides >= 1 and run.steady, run.reason
    assert run.windows[0].t0 >= 16.0 - 1e-9  # only windows after the drift are averaged
    assert "slid" in run.reason
    phase = run.samples["phase"]
    assert phase.sum() == len(run.windows)  # the slid windows count as spin-up
    calls.clear()
    fixed = js.run_to_steady(scene, state, numerics, average=10.0,
                             criteria=SteadyCriteria(window=1.0, max_time=60.0, slide=False))
    assert not fixed.steady and "Q drifts" in fixed.reason  # without sliding: a draft


def test_jackknife_pseudovalues_are_the_batch_means_of_a_linear_statistic():
    rng = np.random.default_rng(1)
    x = rng.normal(2.0, 1.0, (6, 10))  # 6 equal batches
    loo = [[np.delete(x, i, 0).mean()] for i in range(6)]
    pseudo = jackknife_pseudovalues([x.mean()], loo)[:, 0]
    assert np.allclose(pseudo, x.mean(axis=1), rtol=1e-12)


def test_jackknife_error_holds_where_the_batches_own_values_blow_up():
    """θ = 1/mean of N(1, 1) data in 8 batches of 5: a batch's own 1/mean is heavy-tailed (a
    batch mean near 0), the whole one is not; the jackknife error tracks the whole estimate's
    true scatter (mean ratio 0.93 at 4000 trials), the batch values' error does not."""
    rng = np.random.default_rng(0)
    whole, jack, own = [], [], []
    for _ in range(1000):
        x = rng.normal(1.0, 1.0, (8, 5))
        whole.append(1.0 / x.mean())
        loo = [[1.0 / np.delete(x, i, 0).mean()] for i in range(8)]
        jack.append(batch_stderr(jackknife_pseudovalues([whole[-1]], loo)[:, 0]))
        own.append(batch_stderr(1.0 / x.mean(axis=1)))
    truth = np.std(whole)
    assert 0.8 < np.mean(jack) / truth < 1.1
    assert np.percentile(jack, 90) / truth < 2.0
    assert np.percentile(own, 90) / truth > 3.0


def test_the_death_floors_follow_the_grains_speed_scale():
    """Sand in oil creeps at Θ = 0.2 with |Q| ≈ 5e-4–4e-3 and a kinetic energy per grain of
    1.5e-6–3.8e-6 in both precisions (40 d, 2026-12-20): transport, below the floors of grains
    that move at √(g̃ d). Scaled by the Stokes speed √s Ga / 18 = 0.009 it stays alive."""
    from jaxsed.driver import TransportWatch, transport_speed

    oil = js.presets.get("viscous-bedload", theta=0.2)
    assert transport_speed(oil) == pytest.approx(math.sqrt(2.65) * 0.1 / 18)
    assert transport_speed(js.presets.get("turbulent-bedload")) == 1.0
    creep = {"t": 10.0, "kinetic_energy": 2e-6, "Q": 5e-4}
    for speed, dead in ((1.0, True), (transport_speed(oil), False)):
        watch = TransportWatch(2.0, speed)
        watch.start(0.0, None)
        assert watch.dead(creep, None) is dead
    with pytest.raises(ValueError, match="speed"):
        TransportWatch(2.0, 0.0)


def test_a_float32_runs_windows_keep_their_sums_in_float32(tmp_path):
    """A closed window's float64 sums are kept at the run's precision (float32: half of a
    parked checkpoint's averaged windows), added up in float64 again, and the average's
    Bagnold fields move by < 1e-6 relative (6e-8 measured on 20 windows of viscous saltation
    at Θ = 0.3, docs/model-notes.md 26); a float64 run's stay float64. Through a checkpoint
    they come back as kept, bit for bit."""
    import jax

    from jaxsed import steady
    from jaxsed.diagnostics import kept_sums

    scene = js.presets.get("turbulent-bedload", theta=0.3, length=10.0)
    numerics = js.Numerics(dtype="float32")
    sol = js.simulate(scene, js.init(scene, numerics, seed=0), 0.5, numerics, save_every=0.25,
                      progress=False)
    state, parts = sol.state, [sol.sums, jax.tree.map(lambda a: 2.0 * a, sol.sums)]
    kept = [kept_sums(p, "float32") for p in parts]
    assert {np.asarray(a).dtype for p in kept for a in jax.tree.leaves(p)} == {np.dtype("float32")}
    assert kept_sums(parts[0], "float64") is parts[0]
    merged, exact = steady.merge_sums(kept), steady.merge_sums(parts)
    assert np.asarray(merged.particle).dtype == np.float64
    whole, rounded = js.bagnold(js.profiles(exact, scene), scene), js.bagnold(
        js.profiles(merged, scene), scene)
    for field in js.BagnoldInterface.__dataclass_fields__:
        a, b = float(getattr(whole, field)), float(getattr(rounded, field))
        assert abs(a - b) <= 1e-6 * abs(a) + 1e-12, (field, a, b)

    windows = [Window(k, k + 1.0, 0.1, 0.2, 3.0, 0.04, sums) for k, sums in enumerate(kept)]
    progress = steady.SteadyProgress(state, [], windows, [dict(sol.samples)], 1.0, 100, 1.0,
                                     None, (0.5, False), cpu=1.5, setup_wall=float("nan"),
                                     setup_cpu=0.25)
    steady.save_progress(tmp_path / "ck", progress, scene, numerics)
    back = steady.load_progress(tmp_path / "ck", scene, numerics)
    # the times come back, an untimed one as NaN (a checkpoint from before they were kept)
    assert (back.wall, back.cpu, back.setup_cpu) == (1.0, 1.5, 0.25)
    assert math.isnan(back.setup_wall)
    for w, k in zip(back.averaged, kept):
        for a, b in zip(jax.tree.leaves(w.sums), jax.tree.leaves(k)):
            assert np.asarray(a).dtype == np.float32
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
