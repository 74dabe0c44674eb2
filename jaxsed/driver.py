"""`js.simulate`: the host driver that runs jitted chunks, samples, checks errors, grows buffers.

One chunk = the steps between two samples. After each chunk the driver reads the error code once
(one device sync per chunk). Capacity overflows are repaired (`jaxsed.repair`): the chunk is re-run
from its start with larger buffers (contact history carried), so a run that overflowed gives the
same result as one that never did. Any other error raises `SimulationError` naming the time, the
particle and what to change — or, with ``throw=False``, is returned in ``Solution.status``.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import sys
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from . import native, sharding
from .contacts import contact_forces
from .coupling import extend_column
from .diagnostics import Profiles, ProfileSums, accumulate, new_sums, profiles
from .neighbors import new_contacts
from .repair import grown_buffers, grown_top, run_repaired
from .scene import Numerics, Scene
from .state import ErrorCode, SimState, SimulationError, describe_error
from .step import kinetic_energy, make_constants, run_steps, scene_arrays, time_step

__all__ = ["simulate", "Solution", "SimulationError", "TransportWatch", "run_chunk", "chunk",
           "solution",
           "DEAD_KINETIC_ENERGY", "DEAD_Q", "transport_speed"]

log = logging.getLogger("jaxsed")

SAMPLE_FIELDS = ("t", "Q", "kinetic_energy", "max_overlap", "n_contacts", "n_rebuilds",
                 "bottom_impulse", "fluid_momentum")

DEAD_KINETIC_ENERGY = 1e-5
"""Kinetic energy per mobile grain (m̄ g̃ d) below which transport counts as stopped: a grain
hopping at ≈ √(g̃ d) carries ≈ 1 m̄ g̃ d, so one mover among 10⁴ grains is above it
(docs/model-notes.md 18)."""
DEAD_Q = 1e-3
"""|Q| (ρ_p d √(g̃ d)) below which transport counts as stopped (with DEAD_KINETIC_ENERGY).
Both floors are for grains that move at ≈ √(g̃ d); `transport_speed` scales them to a scene
whose grains cannot (viscous bedload)."""


def transport_speed(scene: Scene) -> float:
    """The speed scale (√(g̃ d)) of a scene's moving grains, by which TransportWatch scales its
    floors (DEAD_Q × it, DEAD_KINETIC_ENERGY × its square): min(1, v_s), v_s = √s Ga / 18 the
    Stokes settling speed — 0.009 for sand in oil (s = 2.65, Ga = 0.1), whose creeping bed
    carries Q ≈ 0.003 at Θ = 0.25 and was declared dead at Θ ≤ 0.2 against the unscaled floor
    (docs/model-notes.md 22); 1 wherever grains reach √(g̃ d) (Ga ≳ 11 at s = 2.65)."""
    return min(1.0, math.sqrt(float(scene.s)) * float(scene.Ga) / 18.0)


@dataclasses.dataclass
class Solution:
    """What `simulate` returns."""

    state: SimState
    """Final state (continue from it)."""
    samples: dict[str, np.ndarray]
    """Time series, one entry per save: t, Q (ρ_p d sqrt(g̃ d)), kinetic_energy (per mobile particle,
    in m̄ g̃ d), max_overlap (largest since the previous sample, in d), n_contacts, n_rebuilds,
    bottom_impulse (SimState.bottom_impulse), fluid_momentum (∫ ρ_f u_x dz over the column,
    per unit bed area; 0 without fluid), bottom_stress (the bottom impulse's rate per bed length
    over the interval since the previous sample, in ρ_p g̃ d: Θ in a steady state) and dead
    (1 from the time transport died on, see `died_at`)."""
    status: ErrorCode
    """ErrorCode bits of the final state; 0 = completed (`message` spells them out)."""
    n_steps: int
    dt: float
    wall_time: float
    """Seconds spent in the run, compilation included."""
    particle_steps_per_second: float
    died_at: float | None = None
    """Time at which transport died (`simulate(dead_after=…)`): the kinetic energy per grain
    fell below DEAD_KINETIC_ENERGY and |Q| below DEAD_Q for good. The run stopped
    `dead_after` later, its status has ErrorCode.TRANSPORT_DIED, and nothing after `died_at`
    was averaged. None: alive, or not watched."""
    profiles: Profiles | None = None
    """Time-averaged `Profiles` on 0.05 d bins (None when nothing was averaged)."""
    sums: ProfileSums | None = None
    """The raw float64 sums behind `profiles` (`js.profiles(sums, scene, dz)` re-bins them; pass
    them to `simulate(…, sums=)` to extend the average)."""

    @property
    def message(self) -> str:
        """What `status` means, in words ("no error" for a completed run)."""
        return describe_error(self.status)


def chunk(scene: Scene, numerics: Numerics, state: SimState, n_steps, dt,
          damping: float | None = None, sums: ProfileSums | None = None, sampling=True):
    """Run `n_steps` steps and return (state, sample, sums). `scene` holds arrays (see
    scene_arrays). With `sums` and `sampling` (a traced bool: one program serves the averaged
    and the unaveraged chunks of a run), the profiles are sampled every
    `numerics.profile_every` steps (on the global step grid: `_steps`) and added to them. With
    `numerics.devices` > 1 the chunk runs on that many devices (`jaxsed.sharding`)."""
    if numerics.devices > 1 and state.particles.count:
        def body(state, scene, n_steps, dt, sums, sampling):
            def whole(s):  # the whole state and its constants, on every device
                s = sharding.gather_state(s)
                return make_constants(scene, numerics, s.particles, dt, damping), s

            k = make_constants(scene, numerics, state.particles, dt, damping,
                               shards=numerics.devices)
            state, sums = _steps(k, numerics, state, n_steps, sums, sampling, whole)
            k_all, everything = whole(state)
            return state, (sums, _sample(k_all, scene, everything))

        state, (sums, sample) = sharding.split(body, numerics.devices, state, scene, n_steps,
                                               dt, sums, jnp.asarray(sampling))
        return state, sample, sums
    k = make_constants(scene, numerics, state.particles, dt, damping)
    state, sums = _steps(k, numerics, state, n_steps, sums, sampling)
    return state, _sample(k, scene, state), sums


def _steps(k, numerics: Numerics, state: SimState, n_steps, sums, sampling, whole=None):
    """The steps of `chunk` and its profile samples; `whole` gives (constants, state) of all
    the grains for a sample when the rows are split over devices."""
    state = eqx.tree_at(lambda s: s.max_overlap, state, jnp.zeros_like(state.max_overlap))
    if sums is None:
        return run_steps(k, state, n_steps), None

    def sample(acc, s):
        return accumulate(acc, k, s) if whole is None else accumulate(acc, *whole(s))

    # samples fall on the steps whose global index round(t/Δt) is a multiple of profile_every,
    # whatever the chunks: a run split anywhere (a restart, another save_every) samples the
    # same states as the whole run
    every = numerics.profile_every
    step_index = jnp.round(state.t / k.dt.astype(state.t.dtype)).astype(jnp.int64)
    first = (every - step_index % every).astype(jnp.int32)  # steps to the first sample

    def sampled(carry):
        s, acc, done, due = carry
        m = jnp.minimum(due, n_steps - done)
        s = run_steps(k, s, m)
        on_grid = (m == due) & sampling
        acc = jax.lax.cond(on_grid, lambda a: sample(a, s), lambda a: a, acc)
        return s, acc, done + m, jnp.where(m == due, every, due - m).astype(jnp.int32)

    state, sums, *_ = jax.lax.while_loop(
        lambda carry: (carry[2] < n_steps) & (carry[0].error == 0), sampled,
        (state, sums, jnp.zeros((), jnp.int32), first))
    return state, sums


run_chunk = eqx.filter_jit(eqx.debug.assert_max_traces(chunk, max_traces=None))
"""`chunk`, compiled (one program per shape, scene switches and numerics)."""


def _sample(k, scene: Scene, state: SimState) -> dict:
    p = state.particles
    mobile = ~p.fixed
    n_mobile = jnp.maximum(jnp.sum(mobile), 1)
    if p.count:
        n_contacts = contact_forces(k.contact, p, state.contacts, k.radius, k.dt).n_contacts
    else:
        n_contacts = jnp.zeros((), jnp.int32)
    if state.fluid is None:
        fluid_momentum = jnp.zeros((), jnp.float64)
    else:
        h = jnp.asarray(np.diff(state.fluid.grid.faces), jnp.float64)
        fluid_momentum = scene.rho_f * jnp.sum(state.fluid.u.astype(jnp.float64) * h)
    return dict(t=state.t, Q=jnp.sum(jnp.where(mobile, p.mass * p.vx, 0.0)) / scene.length,
                kinetic_energy=kinetic_energy(p) / (n_mobile * jnp.pi / 6.0),
                max_overlap=state.max_overlap, n_contacts=n_contacts,
                n_rebuilds=state.contacts.n_rebuilds, bottom_impulse=state.bottom_impulse,
                fluid_momentum=fluid_momentum)


def _check_state(state: SimState, numerics: Numerics):
    dtype = state.particles.z.dtype
    if dtype != jnp.dtype(numerics.dtype):
        raise ValueError(f"Numerics.dtype = {numerics.dtype!r} does not match the state's dtype "
                         f"{dtype}; build the state with the same Numerics")


def grow_fluid(scene: Scene, state: SimState, numerics: Numerics, failed: SimState) -> SimState:
    """`state` with a fluid grid reaching `fluid_height` above the highest grain of `failed`
    (where FLUID_TOP was raised); the old cells are kept as they are."""
    top = grown_top([failed.particles], numerics.fluid_height)
    column = extend_column(state.fluid, top, scene.theta, scene.nu, scene.rho_f, scene.turbulence)
    log.info("jaxsed: fluid grid grown from top %.4g (%d cells) to %.4g (%d cells); chunk re-run",
             state.fluid.grid.top, state.fluid.grid.n_cells, column.grid.top, column.grid.n_cells)
    return eqx.tree_at(lambda s: s.fluid, state, column)


def with_bed_skin(state: SimState, numerics: Numerics) -> SimState:
    """`state` with its neighbour table rebuilt for `numerics.bed_skin` where it was built for
    another (an execution choice: a checkpoint resumes under any value), springs and window
    kept, the slots sized anew; else `state` itself."""
    c = state.contacts
    wanted = c.skin if numerics.bed_skin is None else min(numerics.bed_skin, c.skin)
    if wanted == c.bed_skin or not state.particles.count:
        return state
    contacts = new_contacts(state.particles, c.cell_height, c.skin, numerics.capacity_safety,
                            previous=c, at_least=(c.window, 0),
                            kernel=native.resolve(numerics.kernel), bed_skin=wanted)
    log.info("jaxsed: neighbour table rebuilt for bed skin %g (was %g)", wanted, c.bed_skin)
    return eqx.tree_at(lambda s: s.contacts, state, contacts)


def grow_capacity(state: SimState, numerics: Numerics, code: int,
                  failed: SimState | None = None) -> SimState:
    """`state` with neighbour buffers large enough for the configuration `failed` where the
    overflow `code` was raised (history kept), with the margins of `jaxsed.repair`."""
    c = state.contacts
    kernel = native.resolve(numerics.kernel)
    at_least = grown_buffers(c, code, [] if failed is None else [failed.particles], kernel)
    contacts = new_contacts(state.particles, c.cell_height, c.skin, numerics.capacity_safety,
                            previous=c, at_least=at_least, kernel=kernel, bed_skin=c.bed_skin)
    log.info("jaxsed: neighbour buffers grown from (window %d, slots %d) to (%d, %d); chunk re-run",
             c.window, c.capacity, contacts.window, contacts.capacity)
    return eqx.tree_at(lambda s: s.contacts, state, contacts)


def run_checked(scene_arr: Scene, numerics: Numerics, state: SimState, n: int, dt: float,
                damping: float | None = None, sums: ProfileSums | None = None,
                sampling: bool = True):
    """One chunk with overflow repair (`jaxsed.repair`); returns (state, sample, sums, error
    code of the result). A chunk split over devices gets its state replicated on them and hands
    it back on one device, so that everything outside the chunk sees ordinary arrays."""
    def run(state):
        inputs = (state, sums)
        if numerics.devices > 1:
            inputs = sharding.on_mesh(inputs, numerics.devices)
        out = run_chunk(scene_arr, numerics, inputs[0], jnp.asarray(n, jnp.int32),
                        jnp.asarray(dt, numerics.dtype), damping, inputs[1],
                        jnp.asarray(sampling))
        return sharding.on_one_device(out) if numerics.devices > 1 else out

    def repair(state, failed, code):
        code = int(code)
        if code & ErrorCode.FLUID_TOP:
            state = grow_fluid(scene_arr, state, numerics, failed)
        if code & (ErrorCode.NEIGHBOR_OVERFLOW | ErrorCode.WINDOW_OVERFLOW):
            state = grow_capacity(state, numerics, code, failed=failed)
        return state

    return run_repaired(run, state, repair)


def simulate(scene: Scene, state: SimState, duration: float, numerics: Numerics | None = None,
             save_every: float | None = None, progress: bool | None = None,
             throw: bool = True, average: float | None = None,
             sums: ProfileSums | None = None,
             dead_after: "float | TransportWatch | None" = None) -> Solution:
    """Integrate `state` for `duration` (in sqrt(d/g̃)), sampling every `save_every`.

    The profiles are time-averaged over the last `average` time units (None = the whole run,
    0 = none; sampled every `Numerics.profile_every` steps) and returned in `Solution.profiles`
    (bins of 0.05 d) and, as raw sums, in `Solution.sums`; pass `sums` to continue an average.
    Raises `SimulationError` on instability unless ``throw=False``; grows the neighbour buffers
    and re-runs the chunk by itself on overflow. `progress` None shows a bar on a terminal.

    With `dead_after` (a time, e.g. a few hop times) the run watches for transport death: when
    every sample over `dead_after` has kinetic energy per grain < DEAD_KINETIC_ENERGY and
    |Q| < DEAD_Q (both scaled by `transport_speed(scene)`), it stops with
    ErrorCode.TRANSPORT_DIED in `status` (not raised), `Solution.died_at` set to the last live
    sample's time, and the profiles averaged up to then.
    A `TransportWatch` instead of a time carries the watch over consecutive calls.
    """
    numerics = Numerics() if numerics is None else numerics
    _check_state(state, numerics)
    state = with_bed_skin(state, numerics)
    if not (math.isfinite(duration) and duration >= 0):
        raise ValueError(f"duration = {duration!r} is invalid: allowed is duration >= 0")
    if save_every is not None and not (math.isfinite(save_every) and save_every > 0):
        raise ValueError(f"save_every = {save_every!r} is invalid: allowed is save_every > 0")
    if average is not None and not (math.isfinite(average) and average >= 0):
        raise ValueError(f"average = {average!r} is invalid: allowed is None or average >= 0")
    if dead_after is not None and not isinstance(dead_after, TransportWatch):
        dead_after = TransportWatch(dead_after, transport_speed(scene))
    if scene.fluid and state.fluid is None:
        raise ValueError("Scene.fluid = True but the state has no fluid column: build the state "
                         "with js.init / js.init_particles from a scene with fluid=True")
    p = state.particles
    dt = time_step(scene, numerics, float(jnp.min(p.diameter)) if p.count else 1.0)
    n_total = int(round(duration / dt))
    per_chunk = n_total if save_every is None else max(1, int(round(save_every / dt)))
    per_chunk = max(per_chunk, 1)
    scene_arr = scene_arrays(scene, numerics.dtype)
    n_chunks = math.ceil(n_total / per_chunk) if n_total else 0
    show = (sys.stderr.isatty() and n_chunks > 1) if progress is None else progress
    bar = tqdm(total=n_total * dt, unit="t", disable=not show, desc="jaxsed",
               bar_format="{l_bar}{bar}| t={n:.1f}/{total:.1f} [{elapsed}<{remaining}{postfix}]")
    averaged = n_total if average is None else min(n_total, int(round(average / dt)))
    if p.count == 0 or (averaged == 0 and sums is None):
        averaged = 0
    elif sums is None:
        sums = new_sums(scene, numerics, state)
    average_from = n_total - averaged  # a chunk boundary falls here
    samples, code, done = [], 0, 0
    t0, impulse0 = jax.device_get((state.t, state.bottom_impulse))
    watch = dead_after if p.count else None
    if watch is not None:
        watch.start(float(t0), sums)
    start = time.perf_counter()
    with bar:
        while done < n_total:
            n = min(per_chunk, n_total - done)
            if done < average_from:
                n = min(n, average_from - done)
            tic = time.perf_counter()
            before = sums
            state, sample, sums, code = run_checked(scene_arr, numerics, state, n, dt,
                                                    sums=sums, sampling=done >= average_from)
            samples.append(jax.device_get(sample))
            if code:
                break
            done += n
            if watch is not None and watch.dead(samples[-1], before):
                sums = watch.sums
                break
            bar.update(n * dt)
            bar.set_postfix_str(f"{p.count * n / (time.perf_counter() - tic):.3g} particle-steps/s")
    wall = time.perf_counter() - start
    if code and throw:
        raise SimulationError.from_state(state)
    return solution(scene_arr, state, samples, float(t0), float(impulse0), code, done, dt, wall,
                    None if watch is None else watch.died_at, sums)


def solution(scene: Scene, state: SimState, samples: list[dict], t0: float, impulse0: float,
             code: int, n_steps: int, dt: float, wall: float, died_at: float | None,
             sums: ProfileSums | None) -> Solution:
    """The `Solution` of a run from its chunks' samples (a dict per chunk), its start time and
    bottom impulse, its error code and `died_at` (the bottom stress, the dead flags and the
    averaged profiles are derived here; `simulate` and `js.simulate_batch` share it)."""
    stacked = {name: np.asarray([s[name] for s in samples]) for name in SAMPLE_FIELDS}
    previous = np.concatenate([[impulse0], stacked["bottom_impulse"][:-1]])
    elapsed = np.diff(np.concatenate([[t0], stacked["t"]]))
    stacked["bottom_stress"] = (stacked["bottom_impulse"] - previous) / np.where(
        elapsed > 0, elapsed, np.nan) / scene.length
    stacked["dead"] = (np.zeros_like(stacked["t"]) if died_at is None
                       else (stacked["t"] > died_at).astype(np.float64))
    if died_at is not None:
        code |= ErrorCode.TRANSPORT_DIED
        log.info("jaxsed: transport died at t = %.4g (stopped at t = %.4g)", died_at,
                 float(stacked["t"][-1]))
    prof = None
    if sums is not None and float(sums.n_samples) > 0:
        try:  # MODEL.md 7.1's 0.05 d when the base bins divide it, else the base bins
            prof = profiles(sums, scene, 0.05)
        except ValueError:
            prof = profiles(sums, scene, None)
    count = state.particles.count
    return Solution(state=state, samples=stacked, status=ErrorCode(code), n_steps=n_steps, dt=dt,
                    wall_time=wall, particle_steps_per_second=count * n_steps / max(wall, 1e-12),
                    died_at=died_at, profiles=prof, sums=sums)


class TransportWatch:
    """Host-side watch for transport death over the samples of a run (`simulate(dead_after=)`):
    remembers the last live sample's time and the profile sums before the chunk that followed
    it, so that a death excludes its dead span from the average. One watch passed to
    consecutive `simulate` calls sees a death that spans them; a call that began inside the
    quiet span gets back the sums it was given (nothing of it is averaged)."""

    def __init__(self, dead_after: float, speed: float = 1.0):
        """`speed`: the scene's `transport_speed`, which scales the floors."""
        if not (math.isfinite(dead_after) and dead_after > 0):
            raise ValueError(f"dead_after = {dead_after!r} is invalid: allowed is None or a "
                             f"time > 0")
        if not (math.isfinite(speed) and 0 < speed <= 1):
            raise ValueError(f"speed = {speed!r} is invalid: allowed is 0 < speed <= 1")
        self.dead_after, self.last_live, self.sums, self.died_at = dead_after, None, None, None
        self.quiet = False
        self.q_floor, self.energy_floor = DEAD_Q * speed, DEAD_KINETIC_ENERGY * speed ** 2

    def start(self, t0: float, sums):
        """A call begins at t0 with `sums` (the first call's start counts as live)."""
        if self.last_live is None:
            self.last_live = t0
        if self.quiet:  # the quiet span began in an earlier call
            self.sums = sums

    def dead(self, sample: dict, sums_before) -> bool:
        """Feed the sample that ends a chunk (with the sums before the chunk); True once dead."""
        t = float(sample["t"])
        still = (float(sample["kinetic_energy"]) < self.energy_floor
                 and abs(float(sample["Q"])) < self.q_floor)
        if not still:
            self.quiet = False
            self.last_live = t
            return False
        if not self.quiet:
            self.quiet, self.sums = True, sums_before
        if t - self.last_live >= self.dead_after:
            self.died_at = self.last_live
            return True
        return False

