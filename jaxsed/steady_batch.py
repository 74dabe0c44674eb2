"""`js.run_to_steady_batch`: many steady runs in step, their windows run as one vmapped batch.

Each member is a `run_to_steady` (its generator, `steady.steady_steps`: its own spin-up, steady
test, averaged phase, slides and death watch). At every step the driver gathers the window each
unfinished member asks for and runs together those that can share one program — the same
numerics, window length, time step, particle count, fluid grid and scene switches (a campaign's
points of one condition and domain, started together: `batch_states`) — as `simulate_batch`: one
`vmap` of the chunk on an accelerator, split over the devices along the batch axis with
`jax.sharding` (padded with copies of the last member), or on one CPU the members' chunks one
after the other through the single-run program (`vectorize=False`; batch.py's docstring gives
why). A member that is done (steady and averaged, not steady after `max_spinup`, dead) drops out
of the next step; a member that goes unstable gets its `SimulationError` and stops alone.

A member's run is the run `run_to_steady` makes from the same state and numerics (the same
windows, chunks, samples and profile sample steps: tests/test_steady_batch.py checks it member by
member); only the neighbour buffers (the largest any member needs) and the profile bins (one set
covering every member's bed) are shared, which changes no physics.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from .batch import _sharding, _stack, common_bins, equal_shapes, member, run_batch
from .diagnostics import new_sums
from .driver import Solution, solution
from .scene import LIGHT_FLUID, Numerics, Scene
from .state import SimState, SimulationError
from .steady import SteadyCriteria, SteadyProgress, SteadyRun, WindowRequest, steady_steps
from .step import scene_arrays, time_step

__all__ = ["run_to_steady_batch", "simulate_batch"]

log = logging.getLogger("jaxsed")


def _dt(request: WindowRequest) -> float:
    p = request.state.particles
    return time_step(request.scene, request.numerics,
                     float(jnp.min(p.diameter)) if p.count else 1.0)


def _key(request: WindowRequest):
    """What the members of one `simulate_batch` must share."""
    fluid = request.state.fluid
    return (request.numerics, request.length, request.save_every, _dt(request),
            request.state.particles.count,
            None if fluid is None else tuple(np.asarray(fluid.grid.faces).tolist()),
            jax.tree.structure(scene_arrays(request.scene, request.numerics.dtype)))


def simulate_batch(requests: Sequence[WindowRequest], vectorize: bool | None = None,
                   devices=None) -> list[Solution | SimulationError]:
    """Run the windows `requests` (which share `_key`: the same numerics, length, Δt, particle
    count, fluid grid) as one batch and return each one's `Solution`, as `simulate(scene, state,
    length, numerics, save_every=, average=length, dead_after=watch)` would (a member whose
    transport dies stops there, its sums those before the quiet span), or the
    `SimulationError` of a member that went unstable. `vectorize` None: vmapped on an
    accelerator or over several devices, one member after the other on a CPU."""
    requests = list(requests)
    keys = {_key(r) for r in requests}
    if len(keys) != 1:
        raise ValueError("simulate_batch: the requests do not share numerics, window length, "
                         "time step, particle count and fluid grid: batch them apart")
    first = requests[0]
    numerics, length, dt = first.numerics, first.length, _dt(first)
    sharding, n_dev = _sharding(devices)
    if vectorize is None:
        vectorize = n_dev > 1 or jax.default_backend() != "cpu"
    if n_dev > 1 and not vectorize:
        raise ValueError("simulate_batch: vectorize=False runs on one device; give devices= one "
                         "device")
    size = len(requests)
    padded = requests + [requests[-1]] * ((-size) % n_dev)
    states = equal_shapes([r.state for r in padded], numerics)
    bins = common_bins(first.scene, numerics, states)
    state = _stack(states)
    sums = _stack([new_sums(r.scene, numerics, s, bins) for r, s in zip(padded, states)])
    scene_b = _stack([scene_arrays(r.scene, numerics.dtype) for r in padded])
    if sharding is not None:
        scene_b = jax.device_put(scene_b, sharding)
    t0, impulse0 = (np.asarray(a, np.float64) for a in jax.device_get((state.t,
                                                                        state.bottom_impulse)))
    for i, r in enumerate(requests):
        r.watch.start(float(t0[i]), member(sums, i))

    n_total = int(round(length / dt))
    per_chunk = max(1, int(round(first.save_every / dt)))
    samples = [[] for _ in range(size)]
    ended: dict[int, tuple] = {}  # member -> (state, sums, code, steps) where it stopped
    done, start = 0, time.perf_counter()
    while done < n_total and len(ended) < size:
        n = min(per_chunk, n_total - done)
        before = sums
        state, sample, sums, codes = run_batch(scene_b, numerics, state, n, dt, sums, True,
                                               sharding, vectorize)
        sample = jax.device_get(sample)
        done += n
        for i in range(size):
            if i in ended:
                continue
            samples[i].append({k: v[i] for k, v in sample.items()})
            if codes[i]:
                ended[i] = (member(state, i), member(sums, i), int(codes[i]), done - n)
            elif requests[i].watch.dead(samples[i][-1], member(before, i)):
                ended[i] = (member(state, i), requests[i].watch.sums, 0, done)
    wall = time.perf_counter() - start
    out = []
    for i, r in enumerate(requests):
        end_state, end_sums, code, steps = ended.get(i, (member(state, i), member(sums, i), 0,
                                                         done))
        if code:
            out.append(SimulationError.from_state(end_state))
            continue
        out.append(solution(scene_arrays(r.scene, numerics.dtype), end_state, samples[i],
                            float(t0[i]), float(impulse0[i]), 0, steps, dt, wall,
                            r.watch.died_at, end_sums))
    return out


def run_to_steady_batch(scenes: Sequence[Scene], states: Sequence[SimState] | None,
                        numerics: Numerics | None = None, *, average: float = 50.0,
                        criteria: SteadyCriteria | None = None,
                        spinup_inertia: float = LIGHT_FLUID, average_inertia: float = LIGHT_FLUID,
                        save_every: float = 0.5, resumes: Sequence[SteadyProgress | None] = (),
                        on_window=None, on_progress=None, on_done=None,
                        vectorize: bool | None = None,
                        devices=None) -> list[SteadyRun | Exception]:
    """`run_to_steady` of every (scene, state) — or of its `resumes` entry where that is not
    None — with their windows run together (module docstring). `on_window(i, phase, window,
    verdict)` and `on_progress(i, SteadyProgress)` are called for member i as `run_to_steady`
    calls its own, `on_done(i, result)` as soon as member i is done (while the others run on:
    a campaign writes its file then). Returns each member's `SteadyRun`, or the exception that
    stopped it (a `SimulationError`: the others go on). `states` (or a `batch_states` result
    split with `batch.member`) should share their fluid grid for the members to run as one
    batch; members that cannot share one program run as separate groups."""
    scenes = list(scenes)
    states = [None] * len(scenes) if states is None else list(states)
    resumes = list(resumes) + [None] * (len(scenes) - len(resumes))
    if not (len(states) == len(scenes) == len(resumes)):
        raise ValueError(f"run_to_steady_batch: {len(scenes)} scenes, {len(states)} states and "
                         f"{len(resumes)} resumes: allowed is one of each per member")
    if not scenes:
        return []
    for i, (state, resume) in enumerate(zip(states, resumes)):
        if state is None and resume is None:
            raise ValueError(f"run_to_steady_batch: member {i} has neither a state nor a resume")

    def hook(fn, i):
        return None if fn is None else (lambda *args: fn(i, *args))

    steps = [steady_steps(sc, st, numerics, average=average, criteria=criteria,
                          spinup_inertia=spinup_inertia, average_inertia=average_inertia,
                          save_every=save_every, on_window=hook(on_window, i), resume=res,
                          on_progress=hook(on_progress, i))
             for i, (sc, st, res) in enumerate(zip(scenes, states, resumes))]
    results: list = [None] * len(scenes)
    pending: dict[int, WindowRequest] = {}

    def advance(i, answer):
        try:
            if answer is None:
                pending[i] = next(steps[i])
            elif isinstance(answer, Exception):
                pending[i] = steps[i].throw(answer)
            else:
                pending[i] = steps[i].send(answer)
        except StopIteration as stop:
            results[i] = stop.value
        except Exception as error:  # noqa: BLE001 — returned for this member, never swallowed
            log.warning("jaxsed run_to_steady_batch: member %d stopped: %s", i, error)
            results[i] = error
        else:
            return
        if on_done is not None:
            on_done(i, results[i])

    for i in range(len(scenes)):
        advance(i, None)
    while pending:
        groups: dict = {}
        for i, request in pending.items():
            groups.setdefault(_key(request), []).append(i)
        asked, pending = pending, {}
        for members in groups.values():
            answers = simulate_batch([asked[i] for i in members], vectorize, devices)
            for i, answer in zip(members, answers):
                advance(i, answer)
        if len(groups) > 1:
            log.info("jaxsed run_to_steady_batch: %d groups this window (members that cannot "
                     "share one program)", len(groups))
    return results

