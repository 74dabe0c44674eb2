"""`js.sweep`: a batch of runs (Θ × e × seeds) as one vmapped program (API.md Sec. 4).

Every member has the same particle count and the same static shapes: one neighbour-table size,
one fluid grid and one set of profile bins for the whole batch (the largest any member needs),
and one time step (the smallest any member needs: Δt depends on e). On an accelerator, or
over several devices, the batch runs as `vmap(simulate.chunk)` — one compiled program — split
over the devices along the batch axis with `jax.sharding` (the batch is padded to a multiple of
the device count with copies of its last member, which are dropped afterwards). On one CPU the
members' chunks run one after the other through the same single-run program (`vectorize`):
there the vmapped program was 2–3× slower (benchmarks/RESULTS.md).

Between two chunks the driver reads the members' error codes once. A capacity overflow in any
member grows the buffers of all members and re-runs the chunk; any other error freezes that
member only (the stepping loop stops per member) and is reported in `SweepResult.status`. A
member whose transport dies (mean Q of its last samples below `dead_below`) is flagged in
`SweepResult.alive`.

Across machines, run one process per host under `jax.distributed` (`jax.distributed.initialize`
before the sweep, the same call on every host): each process takes a contiguous block of the
members and runs it on its local devices; the processes agree on the shared shapes and the
time step first (`agree_max`), so a member's result does not depend on which process ran it,
and the results are gathered on every process at the end (tests/test_sweep.py runs two local
processes on CPU with gloo collectives). A capacity overflow during the run is repaired per
process, which may then give its members larger (equivalent) buffers than the others.
"""

from __future__ import annotations

import dataclasses
import itertools
import logging
import math
import sys
import time
from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from . import native
from .bed import default_kick_speed, fluid_grid_for, kick, settled_bed, with_fluid
from .coupling import extend_column
from .diagnostics import BagnoldInterface, Profiles, ProfileSums, bagnold, new_sums, profiles
from .fields import bed_surface
from .fluid import FluidGrid
from .neighbors import new_contacts
from .repair import grown_buffers, grown_top, run_repaired
from .scene import Numerics, Scene
from .driver import SAMPLE_FIELDS, chunk, run_chunk
from .state import ErrorCode, SimState, describe_error
from .step import scene_arrays, time_step

__all__ = ["sweep", "SweepResult", "batch_states", "member", "run_batch", "equal_shapes"]

log = logging.getLogger("jaxsed")

@dataclasses.dataclass
class SweepResult:
    """What `sweep` returns: every array has a leading batch axis of one entry per member."""

    params: dict[str, np.ndarray]
    """theta, e and seed of each member (the members are the product theta × e × seed, seed
    fastest)."""
    bagnold: BagnoldInterface
    """The Bagnold interface of each member (NaN where the member failed)."""
    profiles: Profiles
    """Time-averaged profiles of each member on 0.05 d bins."""
    samples: dict[str, np.ndarray]
    """[B, n_samples] time series, as `Solution.samples` (without bottom_stress)."""
    status: np.ndarray
    """[B] ErrorCode bits of each member; 0 = completed."""
    alive: np.ndarray
    """[B] False where the transport died: mean Q of the last samples below `dead_below`."""
    scene: Scene
    """The base scene (each member is scene.replace(theta=…, e=…))."""
    numerics: Numerics
    """The numerics of the run, with the common Δt."""
    state: SimState
    """The final states, batched (`member(res.state, i)` takes one out)."""
    sums: ProfileSums
    """The batched float64 profile sums."""
    dt: float
    n_steps: int
    wall_time: float
    particle_steps_per_second: float
    """Σ over members of particles × steps, per second of wall time."""
    devices: int
    """Devices the batch was split over."""
    vectorized: bool
    """True: one vmapped program; False: the members' chunks one after the other."""

    @property
    def size(self) -> int:
        return int(self.status.shape[0])

    def problems(self) -> list[str]:
        """One line per member that failed or whose transport died."""
        lines = []
        for i in range(self.size):
            label = ", ".join(f"{k}={self.params[k][i]:g}" for k in ("theta", "e", "seed"))
            if self.status[i]:
                lines.append(f"member {i} ({label}): {describe_error(int(self.status[i]))}")
            elif not self.alive[i]:
                lines.append(f"member {i} ({label}): transport died")
        return lines


def member(tree, i: int):
    """Member `i` of a batched pytree (a state, sums, profiles...)."""
    return jax.tree.map(lambda a: a[i], tree)


def _stack(trees):
    return jax.tree.map(lambda *leaves: jnp.stack(leaves), *trees)


def equal_shapes(states: list[SimState], numerics: Numerics,
                  at_least: tuple[int, int] = (0, 0)) -> list[SimState]:
    """The states with one neighbour-table size (the largest of any)."""
    window = max([at_least[0]] + [s.contacts.window for s in states])
    capacity = max([at_least[1]] + [s.contacts.capacity for s in states])
    out = []
    for s in states:
        c = s.contacts
        if (c.window, c.capacity) != (window, capacity):
            c = new_contacts(s.particles, c.cell_height, c.skin, 1.0, previous=c,
                             at_least=(window, capacity), kernel=native.resolve(numerics.kernel),
                             bed_skin=c.bed_skin)
            s = eqx.tree_at(lambda q: q.contacts, s, c)
        out.append(s)
    return out


def agree_max(values) -> np.ndarray:
    """Element-wise maxima of `values` over the processes of a `jax.distributed` run (the
    values themselves in a single process): the shapes every process must share."""
    values = np.asarray(values, np.float64)
    if jax.process_count() == 1:
        return values
    from jax.experimental import multihost_utils

    return np.max(np.asarray(multihost_utils.process_allgather(values)), axis=0)


def batch_states(scenes: Sequence[Scene], numerics: Numerics, seeds: Sequence[int],
                 kick_speed: float | None = None, settle_friction: float = 0.0) -> SimState:
    """The batched initial state of `js.init` for each (scene, seed), on shared shapes.

    Beds are settled once per distinct (seed, e, μ_c) — Θ does not enter the settling — on a
    neighbour grid sized for the largest diameter the polydispersity allows, and the fluid of
    each member is relaxed over its bed on one common grid. `kick_speed` (None: 3 for
    s > 100, else none) starts saltation as `jaxsed run` does; `settle_friction` as in
    `js.init`."""
    beds = {}
    for scene, seed in zip(scenes, seeds):
        key = (int(seed), float(scene.e), float(scene.mu_c))
        if key not in beds:
            beds[key] = settled_bed(scene, numerics, int(seed), settle_friction=settle_friction,
                                    grid_diameter=1.0 + scene.polydispersity)
    keys = [(int(seed), float(sc.e), float(sc.mu_c)) for sc, seed in zip(scenes, seeds)]
    states = [beds[k] for k in keys]
    if scenes[0].fluid:
        surfaces = [bed_surface(s, scenes[0].length) for s in states]
        grid = fluid_grid_for(numerics, states, surfaces, agree=agree_max)
        states = [with_fluid(sc, numerics, s, surface, relax=True, grid=grid)
                  for sc, s, surface in zip(scenes, states, surfaces)]
    out = []
    for scene, seed, s in zip(scenes, seeds, states):
        speed = default_kick_speed(scene) if kick_speed is None else kick_speed
        out.append(kick(s, fraction=0.05, speed=speed, seed=int(seed)) if speed > 0 else s)
    needed = agree_max([max(s.contacts.window for s in out), max(s.contacts.capacity
                                                                 for s in out)])
    return _stack(equal_shapes(out, numerics, (int(needed[0]), int(needed[1]))))


def common_bins(scene: Scene, numerics: Numerics, states: Sequence[SimState]) -> FluidGrid:
    """The profile bins that cover the bed of every state (and of every process's states)."""
    grids = [new_sums(scene, numerics, s).bins for s in states]
    uniform, top = agree_max([max(g.n_uniform for g in grids), max(g.top for g in grids)])
    return FluidGrid.covering(numerics.profile_dz, int(uniform) * numerics.profile_dz,
                              float(top))


def _common_bins(scene: Scene, numerics: Numerics, state: SimState) -> ProfileSums:
    """Empty batched sums on the bins that cover every member's bed."""
    bins = common_bins(scene, numerics, [member(state, i) for i in range(state.t.shape[0])])
    one = new_sums(scene, numerics, member(state, 0), bins)
    return jax.tree.map(lambda a: jnp.broadcast_to(a, (state.t.shape[0],) + a.shape), one)


_batch_chunk = eqx.filter_jit(eqx.filter_vmap(
    chunk, in_axes=(0, None, 0, None, None, None, 0, None)))
"""`simulate.chunk` over a batch of (scene, state, sums): one compiled program."""


def _grow(scene: Scene, numerics: Numerics, state: SimState, failed: SimState,
          codes: np.ndarray) -> SimState:
    """`state` with the buffers and the fluid grid every member of `failed` needs."""
    b = codes.shape[0]
    members = [member(state, i) for i in range(b)]
    failed_particles = [member(failed, i).particles for i in range(b)]
    if np.any(codes & ErrorCode.FLUID_TOP):
        top = grown_top(failed_particles, numerics.fluid_height)
        members = [eqx.tree_at(lambda q: q.fluid, m, extend_column(
            m.fluid, top, float(scene.theta[i]), float(scene.nu[i]), float(scene.rho_f[i]),
            scene.turbulence)) for i, m in enumerate(members)]
        log.info("jaxsed sweep: fluid grid grown to top %.4g; chunk re-run", top)
    window, capacity = grown_buffers(members[0].contacts, codes, failed_particles,
                                     native.resolve(numerics.kernel))
    if np.any(codes & (ErrorCode.NEIGHBOR_OVERFLOW | ErrorCode.WINDOW_OVERFLOW)):
        log.info("jaxsed sweep: neighbour buffers grown to (window %d, slots %d); chunk re-run",
                 window, capacity)
    return _stack(equal_shapes(members, numerics, (window, capacity)))


def _shard(tree, sharding):
    return tree if sharding is None else jax.device_put(tree, sharding)


def _member_chunks(scene_b, numerics, state, n, dt, damping, sums, sampling):
    """The chunk of every member, one after the other (the same compiled single-run program)."""
    outs = [run_chunk(member(scene_b, i), numerics, member(state, i), n, dt, damping,
                      member(sums, i), sampling) for i in range(state.t.shape[0])]
    return tuple(_stack(parts) for parts in zip(*outs))


def run_batch(scene_b: Scene, numerics: Numerics, state: SimState, n: int, dt: float,
              sums: ProfileSums, sampling: bool, sharding=None, vectorize: bool = True):
    """One chunk of the batch with overflow repair (`jaxsed.repair`): (state, sample, sums,
    codes [B]). `vectorize` False runs the members one after the other instead of as one
    vmapped program."""
    chunk_of = _batch_chunk if vectorize else _member_chunks

    def run(state):
        return chunk_of(scene_b, numerics, _shard(state, sharding), jnp.asarray(n, jnp.int32),
                        jnp.asarray(dt, numerics.dtype), None, _shard(sums, sharding),
                        jnp.asarray(sampling))

    return run_repaired(run, state, lambda state, failed, codes: _grow(
        scene_b, numerics, state, failed, codes))


def _sharding(devices):
    """A batch-axis sharding over `devices` (None for one device)."""
    if devices is None:
        devices = jax.devices()
    devices = list(devices)
    if len(devices) <= 1:
        return None, 1
    mesh = jax.sharding.Mesh(np.asarray(devices), ("batch",))
    return jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("batch")), len(devices)


def _values(name: str, values, default) -> np.ndarray:
    out = np.atleast_1d(np.asarray(default if values is None else values, np.float64))
    if out.ndim != 1 or out.size == 0 or not np.all(np.isfinite(out)):
        raise ValueError(f"sweep: {name} = {values!r} is invalid: allowed is a non-empty list "
                         "of finite numbers")
    return out


def sweep(scene: Scene, numerics: Numerics | None = None, theta=None, e=None,
          seeds: Sequence[int] = (0,), duration: float = 20.0, average: float | None = None,
          spinup: float = 0.0, save_every: float | None = 1.0, devices=None,
          kick_speed: float | None = None, dead_below: float = 1e-3,
          progress: bool | None = None, initial: SimState | None = None,
          vectorize: bool | None = None) -> SweepResult:
    """Run every member of theta × e × seeds (None: the scene's value) for `spinup` (light fluid,
    `Numerics.light_fluid`, not averaged) then `duration`, averaging the profiles over
    its last `average` (None = all of it), as one vmapped program split over `devices` (None =
    all visible devices). Unstable members are reported in `status`, dead ones in `alive`
    (mean Q of the samples in the last 20 % of the run below `dead_below` ρ_p d sqrt(g̃ d)).
    `initial` (from `batch_states`, one entry per member) replaces the beds it would build.
    `vectorize` (None: on an accelerator or over several devices) runs the batch as one vmapped
    program; False runs the members' chunks one after the other with the same shapes — faster
    on a CPU (benchmarks/RESULTS.md: 8 × 2 000 grains, the vmapped batch made 0.36× (float32)
    and 0.46× (float64) the particle-steps per second of the loop on 2 cores)."""
    numerics = Numerics() if numerics is None else numerics
    if numerics.devices != 1:
        raise ValueError(f"sweep: Numerics.devices = {numerics.devices} splits one run over "
                         "devices; a sweep splits its members instead: allowed is "
                         "Numerics.devices = 1 (pass sweep(devices=...))")
    thetas, es = _values("theta", theta, scene.theta), _values("e", e, scene.e)
    seeds = [int(s) for s in seeds]
    if not seeds:
        raise ValueError("sweep: seeds is empty: allowed is a non-empty list of integers")
    for name, value in (("duration", duration), ("spinup", spinup)):
        if not (math.isfinite(value) and value >= 0):
            raise ValueError(f"sweep: {name} = {value!r} is invalid: allowed is >= 0")
    if not duration > 0:
        raise ValueError(f"sweep: duration = {duration!r} is invalid: allowed is > 0")
    if average is not None and not (math.isfinite(average) and 0 < average):
        raise ValueError(f"sweep: average = {average!r} is invalid: allowed is None or > 0")
    everything = list(itertools.product(thetas, es, seeds))
    n_proc, rank = jax.process_count(), jax.process_index()
    if n_proc > 1:  # jax.distributed: this process runs its block on its own devices
        if initial is not None:
            raise ValueError("sweep: initial= is not supported across several processes")
        per = math.ceil(len(everything) / n_proc)
        combos = everything[rank * per:(rank + 1) * per] or everything[-1:]
        combos += [combos[-1]] * (per - len(combos))
        devices = jax.local_devices() if devices is None else devices
    else:
        combos = everything
    scenes = [scene.replace(theta=float(t), e=float(ee)) for t, ee, _ in combos]
    member_seeds = [sd for *_, sd in combos]
    sharding, n_dev = _sharding(devices)
    if vectorize is None:
        vectorize = n_dev > 1 or jax.default_backend() != "cpu"
    if n_dev > 1 and not vectorize:
        raise ValueError("sweep: vectorize=False runs on one device; give devices= one device")
    pad = (-len(combos)) % n_dev
    scenes_run = scenes + [scenes[-1]] * pad
    seeds_run = member_seeds + [member_seeds[-1]] * pad

    tic = time.perf_counter()
    if initial is None:
        state = batch_states(scenes_run, numerics, seeds_run, kick_speed)
    elif initial.t.shape != (len(combos),):
        raise ValueError(f"sweep: initial holds {initial.t.shape} states, the sweep has "
                         f"{len(combos)} members")
    else:
        state = _stack([member(initial, i) for i in range(len(combos))]
                       + [member(initial, len(combos) - 1)] * pad)
    count = member(state, 0).particles.count  # the same in every member (one shape)
    # one Δt for the batch: the smallest of every member's own (its e, its bed's smallest grain)
    dt = -float(agree_max(-min(time_step(sc, numerics, float(jnp.min(
        member(state, i).particles.diameter))) for i, sc in enumerate(scenes_run))))
    numerics = numerics.replace(dt=dt)
    scene_b = _stack([scene_arrays(sc, numerics.dtype) for sc in scenes_run])
    scene_b = _shard(scene_b, sharding)
    sums = _common_bins(scene, numerics, state)
    build = time.perf_counter() - tic
    log.info("jaxsed sweep: %d members built in %.1f s", len(scenes_run), build)

    n_main = int(round(duration / dt))
    n_spin = int(round(spinup / dt))
    averaged = n_main if average is None else min(n_main, int(round(average / dt)))
    per_chunk = n_main if save_every is None else max(1, int(round(save_every / dt)))
    light = numerics.light_fluid() if scene.fluid else numerics
    phases = [(light, n_spin, None), (numerics, n_main - averaged, False),
              (numerics, averaged, True)]
    total = (n_spin + n_main) * dt
    show = sys.stderr.isatty() if progress is None else progress
    samples, codes = [], np.zeros(len(scenes_run), np.int64)
    start = time.perf_counter()
    with tqdm(total=total, unit="t", disable=not show, desc="jaxsed sweep",
              bar_format="{l_bar}{bar}| t={n:.1f}/{total:.1f} [{elapsed}<{remaining}{postfix}]"
              ) as bar:
        for num, steps, sampling in phases:
            done = 0
            while done < steps:
                n = min(per_chunk, steps - done)
                t_chunk = time.perf_counter()
                state, sample, sums, codes = run_batch(scene_b, num, state, n, dt, sums,
                                                       bool(sampling), sharding, vectorize)
                if sampling is not None:
                    samples.append(jax.device_get(sample))
                done += n
                bar.update(n * dt)
                rate = len(scenes_run) * count * n / (time.perf_counter() - t_chunk)
                bar.set_postfix_str(f"{rate:.3g} particle-steps/s")
    wall = time.perf_counter() - start
    keep = len(combos)
    stacked = {name: np.stack([np.asarray(s[name]) for s in samples], axis=1)[:keep]
               for name in SAMPLE_FIELDS} if samples else {}
    state, sums = member_slice(state, keep), member_slice(sums, keep)
    scene_b = member_slice(scene_b, keep)
    prof = _batch_profiles(sums, scene_b)
    bag = _batch_bagnold(prof, scene_b)
    codes = codes[:keep]
    failed = codes != 0
    bag = jax.tree.map(lambda a: np.where(failed, np.nan, np.asarray(a)), bag)
    if stacked:
        last = max(1, int(math.ceil(0.2 * stacked["Q"].shape[1])))
        alive = np.mean(stacked["Q"][:, -last:], axis=1) >= dead_below
    else:
        alive = np.ones(keep, bool)
    params = dict(theta=np.asarray([c[0] for c in combos]), e=np.asarray([c[1] for c in combos]),
                  seed=np.asarray(member_seeds))
    result = SweepResult(
        params=params, bagnold=bag, profiles=prof, samples=stacked, status=codes,
        alive=alive & ~failed, scene=scene, numerics=numerics, state=state, sums=sums, dt=dt,
        n_steps=n_spin + n_main, wall_time=wall,
        particle_steps_per_second=keep * count * (n_spin + n_main) / max(wall, 1e-12),
        devices=n_dev, vectorized=vectorize)
    if n_proc > 1:
        result = _gathered(result, len(everything))
    for line in result.problems():
        log.warning("jaxsed sweep: %s", line)
    return result


def _gathered(local: SweepResult, size: int) -> SweepResult:
    """The results of every process of a `jax.distributed` sweep, in member order (the state
    and the sums stay those of this process's members: they are large and per device)."""
    from jax.experimental import multihost_utils

    def gather(tree):
        def one(a):
            a = np.asarray(multihost_utils.process_allgather(np.asarray(a)))
            return a.reshape((-1,) + a.shape[2:])[:size]
        return jax.tree.map(one, tree)

    return dataclasses.replace(
        local, params=gather(local.params), bagnold=gather(local.bagnold),
        profiles=gather(local.profiles), samples=gather(local.samples),
        status=gather(local.status), alive=gather(local.alive),
        particle_steps_per_second=float(np.sum(gather(
            np.asarray([local.particle_steps_per_second])))))


def member_slice(tree, stop: int):
    """The first `stop` members of a batched pytree (drops the sharding padding)."""
    return jax.tree.map(lambda a: a[:stop], tree)


def _batch_profiles(sums: ProfileSums, scene_b: Scene) -> Profiles:
    try:  # 0.05 d bins when the base bins divide them (as simulate)
        return _vmapped_profiles(sums, scene_b, 0.05)
    except ValueError:
        return _vmapped_profiles(sums, scene_b, None)


@eqx.filter_jit
def _vmapped_profiles(sums: ProfileSums, scene_b: Scene, dz) -> Profiles:
    return jax.vmap(lambda s, sc: profiles(s, sc, dz))(sums, scene_b)


@eqx.filter_jit
def _batch_bagnold(prof: Profiles, scene_b: Scene) -> BagnoldInterface:
    return jax.vmap(bagnold)(prof, scene_b)
