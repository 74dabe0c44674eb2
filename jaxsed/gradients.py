"""`js.sensitivity`: d(diagnostic)/d(parameter) by `jax.grad` through the simulation.

The run over the horizon is a `lax.scan` of single steps (the rebuild of the neighbour table and
the fluid update are `cond`s before each step, in the order `step.run_steps` does them, so the
trajectory is the one `simulate` computes) nested in an outer scan whose body is
`jax.checkpoint`ed: reverse mode keeps one state per outer segment and recomputes the inner
steps, so memory grows as sqrt(horizon) instead of linearly. Δt is held at the value of the
nominal scene (it depends on e); the diagnostic is a `BagnoldInterface` field of the profiles
sampled every `Numerics.profile_every` steps over the horizon. M alone is taken with φ by
sphere–slab overlap (MODEL.md 5.1) instead of by centre (7.1): the centre-binned φ does not move
until a centre crosses a bin face, so its M has a zero gradient almost everywhere (measured: 0.0
exactly, while the overlap M moves with every grain).

Θ is the stress imposed at the top of the fluid column (MODEL.md 5.5): changed there alone, it
reaches the bed only by diffusing down the column (the spin-up time, ≈ 4 H/u*: hundreds of time
units), far beyond any horizon a gradient survives, and d/dΘ over a short horizon is exactly 0
(measured: a central difference of ±1e-6 left Q unchanged to the last bit over 0.2 time units).
The derivative asked for is the response of the *developed* flow, so a change of Θ also rescales
the fluid velocity of the starting state with the shear velocity, u → u sqrt(Θ'/Θ) (the
particle-free log law scales so; inside the transport layer it is the first-order guess). The
finite differences of the check perturb the same way.

A granular flow is chaotic: the gradient of one trajectory grows like exp(λ t) and, past a few
collision times, no longer says how the *ensemble mean* of the diagnostic responds. With
`horizons`, `sensitivity` measures this: for each horizon it compares the seeds' mean gradient
with a central finite difference of the seeds' mean diagnostic (common seeds, step `fd_step`),
and returns the longest horizon up to which they agree within `tolerance` — the gradient is
stated with the horizon it can be trusted to (docs/model-notes.md).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .batch import equal_shapes, batch_states, common_bins, member, sweep
from .diagnostics import (BagnoldInterface, accumulate, bagnold, check_interface, new_sums,
                          profiles)
from .fields import grid_fields
from .scene import Numerics, Scene
from .state import SimState, SimulationError
from .step import maintain, make_constants, scene_arrays, step, time_step

__all__ = ["sensitivity", "Sensitivity", "diagnostic_and_gradient", "rollout"]

MIN_SAMPLES = 20
"""Profile samples over a horizon at least (Numerics.profile_every is lowered to get them)."""

PARAMETERS = ("theta", "e", "s", "Ga", "mu_c")
"""Scene fields a gradient may be taken with respect to."""


def rollout(scene: Scene, numerics: Numerics, state: SimState, dt, n_steps: int,
            sums, segment: int | None = None):
    """`n_steps` steps from `state` as nested scans (checkpointed outer body), sampling the
    profiles into `sums` every `numerics.profile_every` steps; returns (state, sums, Σ over the
    samples of φ on the bins of `sums` by sphere–slab overlap — smooth in the heights, unlike
    the centre-binned φ of the sums). Differentiable in reverse mode (no while loops)."""
    k = make_constants(scene, numerics, state.particles, dt)
    every = numerics.profile_every
    segment = segment or max(1, int(math.isqrt(n_steps)))
    n_outer = -(-n_steps // segment)  # the last segment's steps past n_steps do nothing

    def sample(acc, s):
        p = s.particles
        z = p.z.astype(jnp.float64)
        volume = grid_fields(sums.bins, z, 0.5 * p.diameter.astype(jnp.float64),
                             k.mass.astype(jnp.float64)[None], sums.length)[0]
        return accumulate(acc[0], k, s), acc[1] + volume

    def advance(carry):
        s, acc, i = carry
        s = step(k, maintain(k, s, differentiable=True))
        acc = jax.lax.cond((i + 1) % every == 0, lambda a: sample(a, s), lambda a: a, acc)
        return s, acc, i + 1

    def one(carry, _):
        # one copy of the step in the program (a separate scan for the n_steps % segment
        # left-over steps doubled the gradient program: 86 s of XLA compilation)
        return jax.lax.cond(carry[2] < n_steps, advance, lambda c: c, carry), None

    @jax.checkpoint
    def outer(carry, _):
        return jax.lax.scan(one, carry, None, length=segment)[0], None

    carry = (state, (sums, jnp.zeros(sums.bins.n_cells, jnp.float64)), jnp.zeros((), jnp.int32))
    carry, _ = jax.lax.scan(outer, carry, None, length=n_outer)
    return carry[0], carry[1][0], carry[1][1]


def _with(scene_arr: Scene, params: dict) -> Scene:
    names = tuple(params)
    return eqx.tree_at(lambda s: tuple(getattr(s, n) for n in names), scene_arr,
                       tuple(params[n] for n in names))


def _objective(params: dict, scene_arr: Scene, numerics: Numerics, state: SimState, dt,
               n_steps: int, sums, of: str, interface: str):
    """(the `of` field of the Bagnold interface over the horizon, (the final error code, its
    particle, its time))."""
    scene = _with(scene_arr, params)
    if "theta" in params and state.fluid is not None:
        # Θ acts at the top of the column and would reach the bed only after the column's
        # spin-up time: the fluid starts rescaled with u* ∝ sqrt(Θ) instead (module docstring)
        scale = jnp.sqrt(params["theta"] / jax.lax.stop_gradient(scene_arr.theta))
        state = eqx.tree_at(lambda s: s.fluid.u, state, state.fluid.u * scale)
    final, acc, volume = rollout(scene, numerics, state, dt, n_steps, sums)
    prof = profiles(acc, scene, None)
    bag = bagnold(prof, scene, interface=interface)
    if of == "M":  # centre-binned φ is piecewise constant in the heights: its gradient is 0
        above = jnp.clip(prof.z + 0.5 * prof.dz - bag.z_r, 0.0, prof.dz)
        value = jnp.sum(volume / jnp.maximum(acc.n_samples, 1.0) * above)
    else:
        value = getattr(bag, of)
    return value, (final.error, final.error_particle, final.error_time)


_grad = eqx.filter_jit(jax.value_and_grad(_objective, has_aux=True))
_value = eqx.filter_jit(_objective)  # the finite differences: the forward pass alone


def _check_of(of: str):
    if of not in BagnoldInterface.__dataclass_fields__:
        raise ValueError(f"sensitivity: of = {of!r} is not a BagnoldInterface field: choose one "
                         f"of {list(BagnoldInterface.__dataclass_fields__)}")


def _check_wrt(wrt) -> tuple[str, ...]:
    wrt = (wrt,) if isinstance(wrt, str) else tuple(wrt)
    bad = [w for w in wrt if w not in PARAMETERS]
    if not wrt or bad:
        raise ValueError(f"sensitivity: wrt = {wrt!r}: allowed are names from {PARAMETERS}")
    return wrt


def diagnostic_and_gradient(scene: Scene, numerics: Numerics, state: SimState, horizon: float,
                            wrt=("theta",), of: str = "Q", interface: str = "centroid"):
    """(value, {name: d value/d name}) of the `of` field of the Bagnold interface (z_r placed
    by `interface`, see `sensitivity`) of the profiles sampled over `horizon` from `state`, one
    trajectory. Raises SimulationError when the trajectory goes unstable within the horizon."""
    wrt, numerics = _check_wrt(wrt), Numerics() if numerics is None else numerics
    _check_of(of)
    check_interface(interface, "sensitivity")
    value, grad, _ = _evaluate(scene, numerics, [state], horizon, wrt, of, gradient=True,
                               interface=interface)
    return float(value[0]), {n: float(grad[n][0]) for n in wrt}


def _evaluate(scene, numerics, states, horizon, wrt, of, gradient, deltas=None,
              interface="centroid"):
    """Value (and gradient) per state; `deltas` {name: Δ} shifts the parameters."""
    p0 = states[0].particles
    dt = time_step(scene, numerics, float(jnp.min(p0.diameter)))
    n_steps = max(1, int(round(horizon / dt)))
    # at least MIN_SAMPLES profile samples over the horizon
    numerics = numerics.replace(profile_every=max(1, min(numerics.profile_every,
                                                         n_steps // MIN_SAMPLES)))
    scene_arr = scene_arrays(scene, numerics.dtype)
    shift = {} if deltas is None else deltas
    params = {n: jnp.asarray(getattr(scene_arr, n)) + shift.get(n, 0.0) for n in wrt}
    values, grads = [], {n: [] for n in wrt}
    bins = common_bins(scene, numerics, states)  # one program for every state: common bins
    for state in states:
        sums = new_sums(scene, numerics, state, bins)
        args = (params, scene_arr, numerics, state, jnp.asarray(dt, numerics.dtype), n_steps,
                sums, of, interface)
        # one compiled program for every seed: the gradient's, or the value's for the FD
        if gradient:
            (value, error), g = _grad(*args)
            for n in wrt:
                grads[n].append(float(g[n]))
        else:
            value, error = _value(*args)
        code, particle, when = jax.device_get(error)
        if int(code):
            raise SimulationError(int(code), int(particle), float(when),
                                  f" (sensitivity over the horizon {horizon:g}: its rollout has "
                                  "fixed buffers and repairs nothing)")
        values.append(float(value))
    return np.asarray(values), {n: np.asarray(v) for n, v in grads.items()}, n_steps


@dataclasses.dataclass
class Sensitivity:
    """What `sensitivity` returns."""

    of: str
    wrt: tuple[str, ...]
    gradient: dict[str, float]
    """Seeds' mean of d(of)/d(parameter) at `horizon`."""
    gradient_err: dict[str, float]
    """Standard error of that mean over the seeds."""
    value: float
    """Seeds' mean of the diagnostic at `horizon`."""
    horizon: float
    """The horizon of `gradient`: the longest measured horizon up to which the gradient agreed
    with the finite difference (the requested one without `horizons`)."""
    trusted: bool
    """Whether `horizon` passed a conclusive finite-difference check (False without
    `horizons`, or when no measured horizon was conclusive)."""
    table: list[dict]
    """One row per measured horizon: horizon, steps, value, the mean gradient and its error,
    the finite difference and its error, the error of the per-seed differences, the gradient's
    mean norm |g|, agree and conclusive."""
    interface: str = "centroid"
    """How z_r was placed (`jaxsed.diagnostics.INTERFACES`)."""


def sensitivity(scene: Scene, numerics: Numerics | None = None, wrt=("theta",), of: str = "Q",
                horizon: float = 0.5, horizons: Sequence[float] | None = None,
                seeds: Sequence[int] = (0, 1, 2), states: Sequence[SimState] | None = None,
                spinup: float = 5.0, fd_step: float = 0.02, tolerance: float = 0.1,
                interface: str = "centroid") -> Sensitivity:
    """d(of)/d(wrt) through the simulation over `horizon` (in sqrt(d/g̃)), averaged over
    `seeds` (one transport state per seed: the beds of `js.sweep` run for `spinup` with the
    model's fluid inertia, or the given `states`). The states share their shapes (neighbour
    table, fluid grid, profile bins), so each horizon compiles one gradient program for all
    of them (and one forward program for the finite differences).

    With `horizons` (increasing), each is measured against a central finite difference of the
    seeds' mean diagnostic with relative step `fd_step` (the same seeds and starting states).
    A horizon agrees when |AD − FD| ≤ tolerance·|FD| + 2 σ_D, σ_D the standard error of the
    per-seed differences AD − FD, and is conclusive when a zero gradient would have failed that
    check, |FD| > tolerance·|FD| + 2 σ_D: an agreement inside the noise says nothing (M's
    1-unit check "agreed" with FD = 3.1 ± 3.1, docs/model-notes.md 15). The result is the
    gradient at the longest conclusive horizon before the first disagreement (`trusted`), else
    at the first horizon with trusted = False.

    `interface` places z_r for the diagnostics that depend on it (M, μ_b, …): "centroid" (the
    default here) is continuous in the profiles, so a finite difference across a parameter
    measures the response and not the jumps of a discrete maximum between bins; "vertex" is
    `js.bagnold`'s default (`jaxsed.diagnostics.INTERFACES`)."""
    numerics = Numerics() if numerics is None else numerics
    wrt = _check_wrt(wrt)
    _check_of(of)
    check_interface(interface, "sensitivity")
    measured = sorted({float(h) for h in (horizons if horizons is not None else [horizon])})
    if not measured or measured[0] <= 0 or not all(map(math.isfinite, measured)):
        raise ValueError(f"sensitivity: horizons must be finite and > 0, got {measured!r}")
    if states is None:  # js.sweep's beds: every seed on the same shapes, one compiled program
        states = batch_states([scene] * len(seeds), numerics, [int(s) for s in seeds])
        if spinup > 0:
            states = sweep(scene, numerics, seeds=seeds, duration=spinup, save_every=None,
                           progress=False, initial=states, vectorize=False).state
        states = [member(states, i) for i in range(len(seeds))]
    states = equal_shapes(list(states), numerics)
    table = []
    for h in measured:
        values, grads, n_steps = _evaluate(scene, numerics, states, h, wrt, of, gradient=True,
                                           interface=interface)
        row = dict(horizon=h, steps=n_steps, value=float(values.mean()))
        agree = conclusive = True
        for n in wrt:
            g = grads[n]
            row[f"grad_{n}"] = float(g.mean())
            row[f"grad_{n}_err"] = _sem(g)
            row[f"grad_{n}_norm"] = float(np.mean(np.abs(g)))
            if horizons is not None:
                delta = fd_step * max(abs(float(getattr(scene, n))), 1e-3)
                plus, _, _ = _evaluate(scene, numerics, states, h, wrt, of, False, {n: delta},
                                       interface)
                minus, _, _ = _evaluate(scene, numerics, states, h, wrt, of, False,
                                        {n: -delta}, interface)
                fd = (plus - minus) / (2 * delta)
                row[f"fd_{n}"] = float(fd.mean())
                row[f"fd_{n}_err"] = _sem(fd)
                # the seeds are common to both: σ of the per-seed differences (0 for one seed)
                row[f"diff_{n}_err"] = _sem(g - fd)
                gap = abs(row[f"grad_{n}"] - row[f"fd_{n}"])
                band = tolerance * abs(row[f"fd_{n}"]) + 2 * np.nan_to_num(row[f"diff_{n}_err"])
                agree &= bool(gap <= band)
                conclusive &= bool(abs(row[f"fd_{n}"]) > band)  # a zero gradient would fail
        row["agree"] = agree if horizons is not None else None
        row["conclusive"] = conclusive if horizons is not None else None
        table.append(row)
    chosen, trusted = (table[-1], False) if horizons is None else trusted_row(table)
    return Sensitivity(of=of, wrt=wrt, gradient={n: chosen[f"grad_{n}"] for n in wrt},
                       gradient_err={n: chosen[f"grad_{n}_err"] for n in wrt},
                       value=chosen["value"], horizon=chosen["horizon"], trusted=trusted,
                       table=table, interface=interface)


def trusted_row(table: list[dict]) -> tuple[dict, bool]:
    """(row, trusted): the longest conclusive horizon before the first disagreement, or the
    first row, untrusted, when there is none."""
    passed = []
    for row in table:
        if not row["agree"]:
            break
        if row["conclusive"]:
            passed.append(row)
    return (passed[-1], True) if passed else (table[0], False)


def _sem(values: np.ndarray) -> float:
    return float(values.std(ddof=1) / math.sqrt(values.size)) if values.size > 1 else float("nan")
