"""Steady transport: spin a run up until it is statistically steady, prove it, then average the
Bagnold fields with error bars (`js.run_to_steady`).

A run is steady (docs/model-notes.md 18) when, over the last `SteadyCriteria.windows` windows of
`SteadyCriteria.window` time units each,

(a) the mean stress reaching the bottom (bottom impulse over the span / (L · span)) is Θ within
    `stress_tol` — the column carries the imposed stress down to the bed;
(b) the window means of Q, of the transported mass M and of the fluid's momentum ∫ ρ_f u dz show
    no linear trend beyond their noise: the fitted slope times the span is within the Student-t
    95 % bound of its standard error (from the residuals), and within `drift_tol` of the
    quantity's mean, for each of them. Each window's M is the grain volume of its own profile
    above one height shared by the span: the median of the windows' own interfaces (the
    continuous "centroid" z_r of each window's sums). A window's own z_r can drop several
    diameters into the bed, where its noisy P_zz γ̇ outweighs a weak transport layer's
    (viscous bedload near threshold: window M 0.04 ↔ 4), and M above it jumps with it although
    the mass does not change (docs/model-notes.md 23);
(c) transport is alive (no `simulate(dead_after=…)` death).

Spin-up uses a light fluid (Numerics.fluid_inertia × `spinup_inertia`: the column reaches a new
steady state ~1/spinup_inertia times sooner, model notes 12), and so does the averaged phase by
default (`average_inertia`): a quasi-steady column, which carries Θ to the bed at every window,
where the model's inertia keeps the column lagging the transport of a short domain for hundreds of
time units after any change (`average_inertia=1` averages with it). On a 40 d bed the two relaxed
states differ (model notes 18, to be settled at paper scale). The averaged phase runs in windows
whose sums are kept apart; after it, the integrated autocorrelation time τ_Q of the Q samples is
measured and consecutive windows are merged into batches of at least BATCH_CORRELATION_TIMES · τ_Q;
the standard error of each Bagnold field is the jackknife's over those batches (each batch left
out in turn: `jackknife_pseudovalues`), which for a field linear in the sums is the batch means'
standard deviation / sqrt(batches), and which is not thrown by one short batch where a
statistic needs the whole average (a dilute cloud's z_r: docs/model-notes.md 22). The whole
average's z_r, and each leave-one-out one, lies at the bin whose shear power less two of those
errors is highest (`diagnostics.lower_bound`): a maximum resting on one batch — a spike of a
saltation cloud — is outranked by the one the data resolve (docs/model-notes.md 24).
"""

from __future__ import annotations

import dataclasses
import logging
import math
from pathlib import Path

import jax
import numpy as np

from .diagnostics import (BagnoldInterface, ProfileSums, bagnold, extend_sums, kept_sums,
                          lower_bound, on_common_bins, profiles, shear_power)
from .scene import LIGHT_FLUID, Numerics, Scene
from .driver import Solution, TransportWatch, simulate, transport_speed
from .state import SimState

__all__ = ["SteadyCriteria", "SteadyVerdict", "SteadyRun", "SteadyProgress", "run_to_steady",
           "steady_steps", "drive", "WindowRequest",
           "steady_verdict", "save_progress", "load_progress",
           "combine", "correlation_time", "batch_stderr", "jackknife_pseudovalues", "merge_sums",
           "BATCH_CORRELATION_TIMES"]

log = logging.getLogger("jaxsed")

BATCH_CORRELATION_TIMES = 4.0
"""A batch of the error bars spans at least this many integrated correlation times of Q."""

_T975 = (12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228)
"""Two-sided 95 % Student-t quantiles for 1 … 10 degrees of freedom."""


def _t975(dof: int) -> float:
    if dof < 1:
        return math.inf
    return _T975[dof - 1] if dof <= len(_T975) else 1.96 + 2.4 / dof


@dataclasses.dataclass(frozen=True)
class SteadyCriteria:
    """When `run_to_steady` calls a run steady (module docstring) and how long it may try."""

    window: float = 5.0
    """Time units per window (one Q, M, momentum mean each; also the batch granularity)."""
    windows: int = 6
    """Windows the trend test and the stress criterion span (≥ 3)."""
    stress_tol: float = 0.02
    """Allowed |⟨bottom stress⟩/Θ − 1| over the span."""
    drift_tol: float = 0.5
    """Allowed |slope · span| / |mean| of Q, M and the fluid momentum, whatever the noise: a
    sanity cap beside the noise test (0.2 failed steady 40 d beds, whose window means of M
    scatter by ±25 %)."""
    max_time: float = 400.0
    """Spin-up time after which `run_to_steady` gives up and reports 'not steady'."""
    dead_after: float = 5.0
    """Time with the bed at rest after which transport counts as dead (a few hop times)."""
    slide: bool = True
    """When the averaged phase fails the criteria over its own span (a drift slower than the
    spin-up's test could see), count its first half as spin-up and average on, until it holds
    or the spin-up reaches `max_time`."""

    def __post_init__(self):
        checks = (("window", self.window > 0, "window > 0"),
                  ("windows", isinstance(self.windows, int) and self.windows >= 3,
                   "an integer >= 3"),
                  ("stress_tol", 0 < self.stress_tol < 1, "0 < stress_tol < 1"),
                  ("drift_tol", self.drift_tol > 0, "drift_tol > 0"),
                  ("max_time", self.max_time >= 0, "max_time >= 0"),
                  ("dead_after", self.dead_after > 0, "dead_after > 0"))
        for name, ok, allowed in checks:
            if not ok:
                raise ValueError(f"SteadyCriteria.{name} = {getattr(self, name)!r} is invalid: "
                                 f"allowed is {allowed}")

    @property
    def span(self) -> float:
        return self.window * self.windows


@dataclasses.dataclass
class Window:
    """One window of a run: its time span, the means the criteria test, and its profile sums."""

    t0: float
    t1: float
    Q: float
    M: float
    fluid_momentum: float
    bottom_impulse: float
    """Impulse reaching the bottom during the window (per bed length: divide by the duration)."""
    sums: ProfileSums | None
    """The window's profile sums, at the run's precision (`diagnostics.kept_sums`; `merge_sums`
    adds windows in float64)."""
    z_r: float = math.nan
    """The window's own interface (the "centroid" z_r of its sums; NaN without profiles)."""
    phi: np.ndarray | None = None
    """The window's volume fraction profile on `grid` (the mass above any height, `mass_above`)."""
    grid: tuple | None = None
    """(bin centres, bin heights) of `phi`."""

    @property
    def bottom_stress(self) -> float:
        return self.bottom_impulse / (self.t1 - self.t0)

    def mass_above(self, z: float) -> float:
        """Grain volume per bed area above `z`, ∫_z^∞ φ dz (the Bagnold M for z_r = z)."""
        centres, heights = self.grid
        return float(np.sum(self.phi * np.clip(centres + 0.5 * heights - z, 0.0, heights)))


def span_masses(windows: list[Window]) -> np.ndarray:
    """Each window's M above the span's one height, the median of the windows' own interfaces
    (module docstring, (b)); their own M where some window has no profile kept."""
    if any(w.phi is None or not math.isfinite(w.z_r) for w in windows):
        return np.asarray([w.M for w in windows], float)
    level = float(np.median([w.z_r for w in windows]))
    return np.asarray([w.mass_above(level) for w in windows], float)


@dataclasses.dataclass
class SteadyVerdict:
    """Whether a run is steady, and the values of every criterion (module docstring)."""

    reached: bool
    time: float | None
    """Start of the span over which the criteria first held (None: not reached)."""
    checked_at: float
    """End of the last span tested."""
    bottom_stress_ratio: float
    """⟨bottom stress⟩ / Θ over the last span tested."""
    trends: dict
    """{Q, M, fluid_momentum: {mean, drift (slope · span), drift_bound (95 % noise bound), lag1
    (the residuals' lag-1 autocorrelation behind the bound)}}."""
    died_at: float | None
    reason: str
    """'steady', or what failed."""

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def _trend(t: np.ndarray, y: np.ndarray, span: float) -> dict:
    """Least-squares slope of y(t) × span and its 95 % bound from the residuals, the standard
    error inflated by sqrt((1 + r₁)/(1 − r₁)) for the residuals' lag-1 autocorrelation r₁ ≥ 0
    (AR(1) windows: consecutive window means of a short bed are correlated, and independent
    residuals would understate the slope's error)."""
    t = t - t.mean()
    slope = float(np.dot(t, y - y.mean()) / np.dot(t, t))
    resid = y - y.mean() - slope * t
    dof = len(y) - 2
    stderr = math.sqrt(float(np.dot(resid, resid)) / max(dof, 1) / float(np.dot(t, t)))
    power = float(np.dot(resid, resid))
    r1 = float(np.dot(resid[:-1], resid[1:])) / power if power > 0 else 0.0
    r1 = min(max(r1, 0.0), 0.9)
    stderr *= math.sqrt((1.0 + r1) / (1.0 - r1))
    return dict(mean=float(y.mean()), drift=slope * span, drift_bound=_t975(dof) * stderr * span,
                lag1=r1)


def steady_verdict(windows: list[Window], theta: float, criteria: SteadyCriteria,
                   died_at: float | None = None) -> SteadyVerdict:
    """The verdict on the last `criteria.windows` of `windows` (module docstring)."""
    checked = windows[-1].t1 if windows else math.nan
    if died_at is not None:
        return SteadyVerdict(False, None, checked, math.nan, {}, died_at,
                             f"transport died at t = {died_at:.4g}")
    if len(windows) < criteria.windows:
        return SteadyVerdict(False, None, checked, math.nan, {}, None,
                             f"{len(windows)} of {criteria.windows} windows run")
    last = windows[-criteria.windows:]
    span = last[-1].t1 - last[0].t0
    ratio = sum(w.bottom_impulse for w in last) / span / theta if theta > 0 else math.nan
    mid = np.asarray([0.5 * (w.t0 + w.t1) for w in last])
    series = dict(Q=np.asarray([w.Q for w in last], float), M=span_masses(last),
                  fluid_momentum=np.asarray([w.fluid_momentum for w in last], float))
    trends = {name: _trend(mid, y, span) for name, y in series.items()}
    failed = []
    if not abs(ratio - 1.0) <= criteria.stress_tol:
        failed.append(f"bottom stress {ratio:.4f} Θ (allowed 1 ± {criteria.stress_tol:g})")
    for name, tr in trends.items():
        if not abs(tr["drift"]) <= tr["drift_bound"]:
            failed.append(f"{name} drifts by {tr['drift']:.3g} over {span:g} (noise bound "
                          f"{tr['drift_bound']:.3g})")
        elif not abs(tr["drift"]) <= criteria.drift_tol * abs(tr["mean"]):
            failed.append(f"{name} drifts by {tr['drift']:.3g} over {span:g} "
                          f"(> {criteria.drift_tol:g} × its mean {tr['mean']:.3g})")
    reached = not failed
    return SteadyVerdict(reached, last[0].t0 if reached else None, checked, ratio, trends, None,
                         "steady" if reached else "; ".join(failed))


def merge_sums(parts) -> ProfileSums | None:
    """The sums of consecutive windows as one (ProfileSums are plain sums; windows whose bins
    grew with the fluid column are brought to the tallest first, `on_common_bins`)."""
    parts = [jax.tree.map(lambda a: a.astype(np.float64), p) for p in parts
             if p is not None]  # float64 again: a float32 run's windows are kept in float32
    if not parts:
        return None
    parts = on_common_bins(parts)
    total = parts[0]
    for part in parts[1:]:
        total = jax.tree.map(lambda a, b: a + b, total, part)
    return total


def correlation_time(values: np.ndarray, spacing: float) -> float:
    """Integrated autocorrelation time of a series sampled every `spacing`: spacing · (1/2 +
    Σ_k ρ_k), the sum cut at the first k where ρ_k < 0 (initial-positive-sequence window)."""
    x = np.asarray(values, float) - np.mean(values)
    n = len(x)
    if n < 4 or not np.any(x):
        return math.nan
    var = float(np.dot(x, x)) / n
    total = 0.5
    for k in range(1, n // 2):
        rho = float(np.dot(x[:-k], x[k:])) / (n - k) / var
        if rho < 0:
            break
        total += rho
    return spacing * total


def batch_stderr(values: np.ndarray) -> float:
    """Standard error of the mean of independent batch means (nan with fewer than 2)."""
    values = np.asarray(values, float)
    if len(values) < 2:
        return math.nan
    return float(np.std(values, ddof=1) / math.sqrt(len(values)))


def jackknife_pseudovalues(whole, leave_one_out) -> np.ndarray:
    """Jackknife pseudo-values ψ_i = n θ̂ − (n − 1) θ̂_(i) of n batches, from the estimate θ̂ of
    all of them (`whole`, shape (F,)) and those without batch i (`leave_one_out`, (n, F)).
    Their mean is the bias-corrected estimate and `batch_stderr` of them the jackknife standard
    error; for a statistic linear in the batches' sums they are the batches' own values. Unlike
    a batch's own value, each θ̂_(i) rests on (n − 1)/n of the average, so a statistic that
    needs the whole average to be stable (the interface of a dilute saltation cloud, where a
    short batch's z_r lands in the cloud) is not thrown by one short batch (tests/test_steady.py
    shows it on synthetic data, docs/model-notes.md 22)."""
    loo = np.asarray(leave_one_out, float)
    n = loo.shape[0]
    return n * np.asarray(whole, float)[None, :] - (n - 1) * loo


@dataclasses.dataclass
class SteadyRun:
    """What `run_to_steady` returns."""

    state: SimState
    """Final state."""
    verdict: SteadyVerdict
    """The spin-up's verdict (reached or why not)."""
    averaged_verdict: SteadyVerdict | None
    """The criteria tested over the averaged phase itself (None when nothing was averaged)."""
    bagnold: BagnoldInterface | None
    """Bagnold fields of the whole averaged phase."""
    bagnold_stderr: dict
    """Jackknife standard error of every Bagnold field over the batches (same keys as
    `bagnold`)."""
    batches: int
    batch_length: float
    batch_values: dict
    """{field: [each batch's jackknife pseudo-value]} behind `bagnold_stderr`
    (`jackknife_pseudovalues`; a batch's own value for a field linear in the sums); `combine`
    and campaign.collect pool them over seeds."""
    correlation_time: float
    """Integrated autocorrelation time of Q over the averaged phase."""
    windows: list
    """The averaged phase's `Window`s (their own profile sums: merge_sums of any run of them
    gives that span's average)."""
    samples: dict[str, np.ndarray]
    """Time series of the whole run (`Solution.samples` fields, plus phase: 0 spin-up,
    1 averaged)."""
    sums: ProfileSums | None
    spinup_time: float
    averaged_time: float
    died_at: float | None
    wall_time: float
    particle_steps_per_second: float
    slides: int = 0
    """Times the averaged phase slid forward (`SteadyCriteria.slide`)."""
    cpu_time: float = math.nan
    """Process CPU time of the run (s, every thread's; NaN where part of it was not timed)."""
    setup_wall: float = 0.0
    """`SteadyProgress.setup_wall`: the start's making (a bed), not in `wall_time`."""
    setup_cpu: float = 0.0
    """`SteadyProgress.setup_cpu`, not in `cpu_time`."""

    @property
    def steady(self) -> bool:
        """Reached by the spin-up, held over the whole averaged phase, and alive."""
        return bool(self.verdict.reached and self.died_at is None and (
            self.averaged_verdict is None or self.averaged_verdict.reached))

    @property
    def reason(self) -> str:
        """Why the run is or is not steady, in one line."""
        if not self.verdict.reached:
            return self.verdict.reason
        if self.died_at is not None:
            return f"transport died at t = {self.died_at:.4g} while averaging"
        held = self.averaged_verdict
        slid = (f"; the average slid {self.slides} time(s) past a drift, to t = "
                f"{self.windows[0].t0:.4g}" if self.slides and self.windows else "")
        if held is None or held.reached:
            return (f"steady from t = {self.verdict.time:.4g}, and over the averaged phase "
                    f"(bottom stress {held.bottom_stress_ratio:.4f} Θ){slid}" if held is not None
                    else f"steady from t = {self.verdict.time:.4g}")
        return (f"steady from t = {self.verdict.time:.4g} by the spin-up's test, but not over "
                f"the averaged phase: {held.reason}{slid}")

    def profiles(self, scene: Scene, dz: float | None = 0.05):
        return None if self.sums is None else profiles(self.sums, scene, dz)

    def summary(self) -> dict:
        """JSON-ready: {"steady": {...}, "bagnold": {...}, "bagnold_stderr": {...}, ...}."""
        fields = list(BagnoldInterface.__dataclass_fields__)
        return dict(
            steady=dict(reached=self.steady, spinup_reached=self.verdict.reached,
                        time=self.verdict.time, spinup_time=self.spinup_time,
                        reason=self.reason, criteria=self.verdict.to_dict(),
                        averaged=(None if self.averaged_verdict is None
                                  else self.averaged_verdict.to_dict()),
                        died_at=self.died_at),
            bagnold=(None if self.bagnold is None
                     else {f: float(getattr(self.bagnold, f)) for f in fields}),
            bagnold_stderr=self.bagnold_stderr, batches=self.batches,
            batch_length=self.batch_length, correlation_time_Q=self.correlation_time,
            averaged_time=self.averaged_time, slides=self.slides,
            averaged_from=self.windows[0].t0 if self.windows else None)


def _window(scene: Scene, sol: Solution, t0: float, impulse0: float, dtype: str) -> Window:
    s = sol.samples
    M = z_r = math.nan
    phi = grid = None
    if sol.profiles is not None:
        # the continuous interface: the vertex one jumps between a dense bed's near-equal
        # peaks of P_zz γ̇ (viscous bedload at Θ = 1: window M 0.40 ↔ 0.83), a false trend
        bag = bagnold(sol.profiles, scene, interface="centroid")
        M, z_r = float(bag.M), float(bag.z_r)
        prof = jax.device_get(sol.profiles)
        # six decimals: short in a checkpoint's JSON, and the same number back from it
        phi, grid = np.round(np.asarray(prof.phi, float), 6), (np.asarray(prof.z, float),
                                                               np.asarray(prof.dz, float))
    return Window(t0=t0, t1=float(s["t"][-1]), Q=float(np.mean(s["Q"])), M=M,
                  fluid_momentum=float(np.mean(s["fluid_momentum"])),
                  bottom_impulse=(float(s["bottom_impulse"][-1]) - impulse0) / scene.length,
                  sums=kept_sums(sol.sums, dtype), z_r=z_r, phi=phi, grid=grid)


@dataclasses.dataclass
class SteadyProgress:
    """Where a `run_to_steady` stands between two windows: all it needs to go on
    (`run_to_steady(..., resume=progress)` continues exactly as if never stopped;
    `save_progress` / `load_progress` keep it on disk)."""

    state: SimState
    spin: list
    """The spin-up's `Window`s (their sums are not kept: only the averaged phase's are used)."""
    averaged: list
    """The averaged phase's `Window`s, with their profile sums."""
    series: list
    """The sample dicts of every window so far (with "phase")."""
    elapsed: float = 0.0
    """Spin-up time run so far."""
    steps: int = 0
    """Particle-steps so far."""
    wall: float = 0.0
    """Wall time so far (s)."""
    died_at: float | None = None
    watch: tuple = (None, False)
    """(last live sample's time, inside a quiet span) of the death watch."""
    slides: int = 0
    """Times the averaged phase failed its own test and its first half joined the spin-up."""
    reached_windows: int | None = None
    """Spin-up windows when the spin-up's test first held (None: not yet)."""
    cpu: float = 0.0
    """Process CPU time so far (s, every thread's; NaN where part of the run was not timed:
    a checkpoint written before 2026-12-21)."""
    setup_wall: float = 0.0
    """Wall time spent making the start before the first window (s; a campaign's bed
    building: `campaign.run_point`), not in `wall`; NaN where it was not timed."""
    setup_cpu: float = 0.0
    """Process CPU time of that setup (s), not in `cpu`."""


@dataclasses.dataclass
class WindowRequest:
    """The window a steady run needs next (`steady_steps` yields it, its driver answers with
    the `Solution`): `length` time units of `scene` from `state` with `numerics`, sampled every
    `save_every`, the profiles averaged over all of it, transport death watched by `watch`."""

    scene: Scene
    state: SimState
    numerics: Numerics
    length: float
    save_every: float
    watch: TransportWatch


def run_to_steady(scene: Scene, state: SimState, numerics: Numerics | None = None, *,
                  average: float = 50.0, criteria: SteadyCriteria | None = None,
                  spinup_inertia: float = LIGHT_FLUID, average_inertia: float = LIGHT_FLUID,
                  save_every: float = 0.5,
                  progress: bool | None = None, on_window=None,
                  resume: SteadyProgress | None = None, on_progress=None) -> SteadyRun:
    """Spin `state` up (light fluid) until `steady_verdict` holds or `criteria.max_time` has
    passed, then (when steady) average for `average` time units (fluid inertia × `average_inertia`),
    in windows
    whose sums give the batch-mean error bars (module docstring). Transport death stops the run
    at once (`SteadyRun.died_at`). `on_window(phase, window, verdict)` is called after every
    window (a progress line); `on_progress(SteadyProgress)` after every window too (a
    checkpoint: `save_progress`), and `resume` continues from one (`state` is then ignored).
    Does not raise when not steady: read `.steady` and `.verdict.reason`. Many runs in step as
    one vmapped program: `js.run_to_steady_batch`."""
    steps = steady_steps(scene, state, numerics, average=average, criteria=criteria,
                         spinup_inertia=spinup_inertia, average_inertia=average_inertia,
                         save_every=save_every, on_window=on_window, resume=resume,
                         on_progress=on_progress)
    return drive(steps, lambda r: simulate(r.scene, r.state, r.length, r.numerics,
                                           save_every=r.save_every, progress=progress,
                                           average=r.length, dead_after=r.watch))


def drive(steps, advance):
    """Run the generator `steady_steps` to its end, answering each `WindowRequest` with
    `advance(request)` (a `Solution`); returns its `SteadyRun`."""
    try:
        request = next(steps)
        while True:
            request = steps.send(advance(request))
    except StopIteration as stop:
        return stop.value


def steady_steps(scene: Scene, state: SimState, numerics: Numerics | None = None, *,
                 average: float = 50.0, criteria: SteadyCriteria | None = None,
                 spinup_inertia: float = LIGHT_FLUID, average_inertia: float = LIGHT_FLUID,
                 save_every: float = 0.5, on_window=None,
                 resume: SteadyProgress | None = None, on_progress=None):
    """`run_to_steady` as a generator: it yields a `WindowRequest` per window, is sent back the
    window's `Solution` (an exception thrown into it ends it), and returns the `SteadyRun`.
    Whoever runs the windows decides how: one `simulate` each (`run_to_steady`), or many runs'
    windows as one vmapped batch (`js.run_to_steady_batch`). The arguments are validated at
    once, before the first window."""
    numerics = Numerics() if numerics is None else numerics
    criteria = SteadyCriteria() if criteria is None else criteria
    if not (math.isfinite(average) and average >= 0):
        raise ValueError(f"average = {average!r} is invalid: allowed is a time >= 0")
    for name, value in (("spinup_inertia", spinup_inertia), ("average_inertia", average_inertia)):
        if not 0 < value <= 1:
            raise ValueError(f"{name} = {value!r} is invalid: allowed is 0 < {name} <= 1")
    if not scene.fluid or float(scene.theta) <= 0:
        raise ValueError("run_to_steady: needs a fluid-driven scene (Scene.fluid and theta > 0)")
    if not (math.isfinite(save_every) and save_every > 0):
        raise ValueError(f"save_every = {save_every!r} is invalid: allowed is save_every > 0")
    light, averaging = numerics.light_fluid(spinup_inertia), numerics.light_fluid(average_inertia)
    p = SteadyProgress(state, [], [], []) if resume is None else resume
    return _steady_loop(scene, p, average, criteria, light, averaging, save_every, on_window,
                        on_progress)


def _steady_loop(scene, p, average, criteria, light, averaging, save_every, on_window,
                 on_progress):
    import time

    tic = time.perf_counter() - p.wall
    cpu_tic = time.process_time() - p.cpu  # NaN stays NaN: a part of the run was not timed
    watch = TransportWatch(criteria.dead_after, transport_speed(scene))
    watch.last_live, watch.quiet = p.watch
    theta = float(scene.theta)

    def run(nums, length, phase):
        t0, impulse0 = (float(v) for v in jax.device_get((p.state.t, p.state.bottom_impulse)))
        sol = yield WindowRequest(scene, p.state, nums, length, save_every, watch)
        p.state = sol.state
        p.steps += sol.n_steps * p.state.particles.count
        p.series.append({**sol.samples, "phase": np.full(len(sol.samples["t"]), phase, float)})
        return _window(scene, sol, t0, impulse0, nums.dtype), sol.died_at

    def checkpoint():
        p.wall = time.perf_counter() - tic
        p.cpu = time.process_time() - cpu_tic
        p.watch = (watch.last_live, watch.quiet)
        if on_progress is not None:
            on_progress(p)

    spin_windows = math.ceil(criteria.max_time / criteria.window - 1e-9)
    verdict = steady_verdict(p.spin[:p.reached_windows], theta, criteria, p.died_at)
    while len(p.spin) < spin_windows and p.died_at is None and not verdict.reached:
        window, p.died_at = yield from run(
            light, min(criteria.window, criteria.max_time - p.elapsed), 0)
        p.spin.append(dataclasses.replace(window, sums=None))
        _forget_profiles(p.spin[:-criteria.windows])
        p.elapsed = min(p.elapsed + criteria.window, criteria.max_time)
        verdict = steady_verdict(p.spin, theta, criteria, p.died_at)
        if on_window is not None:
            on_window("spinup", window, verdict)
        checkpoint()
    if verdict.reached and p.reached_windows is None:
        p.reached_windows = len(p.spin)
    if not verdict.reached and p.died_at is None:
        verdict.reason = f"not steady after a spin-up of {p.elapsed:g}: {verdict.reason}"
    log.info("jaxsed: spin-up %s", verdict.reason)
    if verdict.reached and average > 0:
        count = max(1, round(average / criteria.window))
        while p.died_at is None:
            while len(p.averaged) < count and p.died_at is None:
                window, p.died_at = yield from run(averaging, average / count, 1)
                p.averaged.append(window)
                if on_window is not None:
                    on_window("average", window, None)
                if p.died_at is not None:  # the windows that saw dead time are not averaged
                    p.averaged = [w for w in p.averaged if w.t1 <= p.died_at]
                checkpoint()
            if p.died_at is not None or not criteria.slide:
                break
            held = _held(p.averaged, theta, criteria)
            if held.reached or p.elapsed >= criteria.max_time:
                break
            # still drifting: the averaged phase's first half was transient; it joins the
            # spin-up and the average goes on from the second half
            moved = p.averaged[:max(1, len(p.averaged) // 2)]
            p.averaged = p.averaged[len(moved):]
            first = len(p.series) - len(p.averaged) - len(moved)
            for k in range(first, first + len(moved)):
                p.series[k] = {**p.series[k], "phase": np.zeros_like(p.series[k]["phase"])}
            p.spin += [dataclasses.replace(w, sums=None) for w in moved]
            _forget_profiles(p.spin[:-criteria.windows])
            p.elapsed += sum(w.t1 - w.t0 for w in moved)
            p.slides += 1
            if on_window is not None:
                on_window("slide", moved[-1], held)
            checkpoint()
    samples = ({k: np.concatenate([np.asarray(s[k]) for s in p.series]) for k in p.series[0]}
               if p.series else {})
    run = _summarise(scene, p.state, verdict, p.averaged, criteria, samples, p.elapsed,
                     p.died_at, time.perf_counter() - tic, p.steps)
    return dataclasses.replace(run, slides=p.slides, cpu_time=time.process_time() - cpu_tic,
                               setup_wall=p.setup_wall, setup_cpu=p.setup_cpu)


def _forget_profiles(windows: list[Window]) -> None:
    """Drop the φ profiles of spin-up windows no trend test will span again (checkpoints stay
    small: a profile is ≈ 500 numbers)."""
    for w in windows:
        w.phi = w.grid = None


def _held(averaged, theta, criteria, died_at=None) -> SteadyVerdict:
    """The criteria over the whole averaged phase (every window of it in the trend test)."""
    return steady_verdict(averaged, theta, dataclasses.replace(
        criteria, windows=max(3, len(averaged))), died_at)


def _summarise(scene, state, verdict, averaged, criteria, samples, spun, died_at, wall, steps):
    fields = list(BagnoldInterface.__dataclass_fields__)
    nan_errors = {f: math.nan for f in fields}
    if not averaged:
        return SteadyRun(state, verdict, None, None, nan_errors, 0, 0.0, {f: [] for f in fields},
                         math.nan, [], samples, None, spun, 0.0, died_at, wall,
                         steps / max(wall, 1e-12))
    theta = float(scene.theta)
    held = _held(averaged, theta, criteria, died_at)
    main = samples["phase"] == 1
    t_avg = samples["t"][main]
    spacing = float(np.median(np.diff(t_avg))) if len(t_avg) > 1 else math.nan
    tau = correlation_time(samples["Q"][main], spacing)
    per_batch = max(1, math.ceil(BATCH_CORRELATION_TIMES * tau / criteria.window)
                    if math.isfinite(tau) else 1)
    groups = [averaged[i:i + per_batch] for i in range(0, len(averaged), per_batch)]
    if len(groups) > 1 and len(groups[-1]) < per_batch:  # a short tail joins the batch before
        groups[-2:] = [groups[-2] + groups[-1]]
    total = merge_sums(w.sums for w in averaged)
    total_profiles = profiles(total, scene)

    def row(bag):
        return [float(getattr(bag, f)) for f in fields]

    if len(groups) > 1:
        # the merged sums are plain float64 sums: all but batch i is the total minus batch i's
        without = [profiles(jax.tree.map(lambda a, b: a - b, total, extend_sums(
            merge_sums(w.sums for w in group), total.bins)), scene) for group in groups]
        # z_r at the shear power's highest lower bound over the batches (model notes 24)
        rank = lower_bound(shear_power(total_profiles)[0],
                           [shear_power(prof)[0] for prof in without])
        whole = bagnold(total_profiles, scene, rank=rank)
        loo = [row(bagnold(prof, scene, rank=rank)) for prof in without]
        values = jackknife_pseudovalues(row(whole), loo)
    else:
        whole = bagnold(total_profiles, scene)
        values = np.asarray([row(whole)])
    errors = {f: batch_stderr(values[:, i]) for i, f in enumerate(fields)}
    length = averaged[-1].t1 - averaged[0].t0
    return SteadyRun(state, verdict, held, whole, errors, len(groups),
                     per_batch * criteria.window,
                     {f: [float(v) for v in values[:, i]] for i, f in enumerate(fields)}, tau,
                     averaged, samples, total, spun, length, died_at, wall,
                     steps / max(wall, 1e-12))


def combine(runs: list[SteadyRun], scene: Scene):
    """Several seeds' runs of one scene as one result: (BagnoldInterface of all their averaged
    sums merged, {field: standard error}) with the batches of every run pooled (the seeds are
    independent, and so are the batches within each). Runs that were not steady or averaged
    nothing are refused: a draft is not pooled into a result."""
    bad = [i for i, r in enumerate(runs) if not r.steady or r.sums is None]
    if bad:
        raise ValueError(f"combine: runs {bad} are not steady or averaged nothing "
                         f"({[runs[i].reason for i in bad]})")
    fields = list(BagnoldInterface.__dataclass_fields__)
    whole = bagnold(profiles(merge_sums(r.sums for r in runs), scene), scene)
    errors = {f: batch_stderr([v for r in runs for v in r.batch_values[f]]) for f in fields}
    return whole, errors


def _finite_or_none(value: float) -> float | None:
    """A time for a checkpoint's JSON: None where it is NaN (not timed)."""
    return float(value) if math.isfinite(value) else None


_WINDOW_SCALARS = ("t0", "t1", "Q", "M", "fluid_momentum", "bottom_impulse", "z_r")


def save_progress(folder, progress: SteadyProgress, scene: Scene, numerics: Numerics,
                  keep: int = 2, extra: dict | None = None) -> None:
    """Checkpoint `progress` into `folder` (numbered by the windows run, the last `keep` kept;
    atomic: orbax writes a temporary folder and renames it), for `load_progress`; `extra`
    (JSON-able: a caller's own bookkeeping) is saved beside it in the checkpoint's "extra"."""
    from .checkpoint import Manager

    grids: list = []  # the distinct grids of the windows' φ (they grow with the fluid column)

    def grid_index(grid):
        if grid is None:
            return None
        for k, known in enumerate(grids):
            if all(a.shape == b.shape and np.array_equal(a, b) for a, b in zip(known, grid)):
                return k
        grids.append(grid)
        return len(grids) - 1

    def scalars(w):
        return {name: getattr(w, name) for name in _WINDOW_SCALARS} | dict(
            phi=None if w.phi is None else w.phi.tolist(), grid=grid_index(w.grid))

    meta = dict(spin=[scalars(w) for w in progress.spin],
                averaged=[scalars(w) for w in progress.averaged],
                series=[{k: np.asarray(v).tolist() for k, v in s.items()}
                        for s in progress.series],
                elapsed=progress.elapsed, steps=progress.steps, wall=progress.wall,
                **{k: _finite_or_none(getattr(progress, k))
                   for k in ("cpu", "setup_wall", "setup_cpu")},
                died_at=progress.died_at, watch=list(progress.watch), slides=progress.slides,
                reached_windows=progress.reached_windows,
                grids=[[g.tolist() for g in grid] for grid in grids])
    manager = Manager(folder, keep=keep)
    try:
        # numbered in order of saving (a death drops averaged windows, a slide adds none)
        manager.save((manager.latest() or 0) + 1, progress.state, scene,
                     numerics, sums=[w.sums for w in progress.averaged] or None,
                     extra={**(extra or {}), "steady_progress": meta})
    finally:
        manager.close()


def load_progress(folder, scene: Scene | None = None,
                  numerics: Numerics | None = None) -> SteadyProgress | None:
    """The latest `SteadyProgress` saved in `folder` by `save_progress` (None when there is
    none); with `scene` / `numerics`, a checkpoint of other ones is refused (CheckpointMismatch)."""
    from .checkpoint import Manager

    if not Path(folder).exists():
        return None
    manager = Manager(folder)
    try:
        if manager.latest() is None:
            return None
        ckpt = manager.restore(scene=scene, numerics=numerics)
    finally:
        manager.close()
    meta = ckpt.extra["steady_progress"]
    sums = list(ckpt.sums) if ckpt.sums is not None else []
    grids = [tuple(np.asarray(g) for g in grid) for grid in meta.get("grids", [])]
    # a checkpoint written before each window kept its own grid had one for all (2026-12-20)
    shared = None if meta.get("grid") is None else tuple(np.asarray(g) for g in meta["grid"])

    def window(w, sums):
        phi = None if w.get("phi") is None else np.asarray(w["phi"])
        grid = grids[w["grid"]] if w.get("grid") is not None else shared
        if phi is not None and (grid is None or len(grid[0]) != len(phi)):
            phi = grid = None  # its grid is lost: the trend test takes the windows' own M
        # a checkpoint written before windows kept z_r and φ: its windows' own M is used
        return Window(**{k: w[k] for k in _WINDOW_SCALARS if k in w}, sums=sums, phi=phi,
                      grid=grid)

    spin = [window(w, None) for w in meta["spin"]]
    averaged = [window(w, s) for w, s in zip(meta["averaged"], sums)]
    series = [{k: np.asarray(v) for k, v in s.items()} for s in meta["series"]]
    timed = {k: math.nan if meta.get(k) is None else float(meta[k])  # None: not timed
             for k in ("cpu", "setup_wall", "setup_cpu")}
    return SteadyProgress(ckpt.state, spin, averaged, series, meta["elapsed"], meta["steps"],
                          meta["wall"], died_at=meta["died_at"], watch=tuple(meta["watch"]),
                          slides=meta.get("slides", 0),
                          reached_windows=meta.get("reached_windows"), **timed)
