"""Stability at the extremes (MODEL.md 9.2): s ∈ {1.1, 2000} × Ga ∈ {0.1, 100} × e ∈ {0.01, 0.9},
Θ = 3 × a rough threshold, L = 40 d, float32 and float64, each corner from its own bed (`js.init`
at its s, Ga, e and the numerics `jaxsed run` gives it) and started as `jaxsed run` starts it.
A failing corner is a bug to fix."""

import functools

import numpy as np
import pytest

import jaxsed as js
from jaxsed.bed import cast, default_kick_speed, kick
from jaxsed.fields import grid_fields
from jaxsed.presets import numerics_for, rough_threshold
from jaxsed.state import describe_error

from conftest import BED_LENGTH

CORNERS = [(s, Ga, e) for s in (1.1, 2000.0) for Ga in (0.1, 100.0) for e in (0.01, 0.9)]
BUDGET_TOLERANCE = 0.015
"""Momentum budget of a corner's first 10 units, in τ L Δt (measured ≤ 0.7 %, float64)."""


@functools.cache
def corner_bed(s, Ga, e):
    """(scene, numerics, float64 state) of a corner: its own bed, kicked as `jaxsed run` kicks
    (saltation scenes only), built once per corner for both precisions."""
    scene = js.Scene(s=s, Ga=Ga, e=e, theta=3.0 * rough_threshold(s, Ga), length=BED_LENGTH)
    numerics = numerics_for(scene, js.Numerics())
    state = js.init(scene, numerics, seed=0)
    speed = default_kick_speed(scene)
    if speed > 0:
        state = kick(state, fraction=0.05, speed=speed, seed=0)
    return scene, numerics, state


def momentum(scene, state):
    """Σ m (1 + C_m ρ_f) v_x of the mobile grains (the entrained fluid travels with its grain,
    docs/model-notes.md 21) + L ∫ ρ_f u dz, and φ̂ = min(φ, 0.8) on the fluid cells."""
    p, column = state.particles, state.fluid
    mobile = ~np.asarray(p.fixed)
    grains = np.sum(((1.0 + 0.5 / scene.s) * np.asarray(p.mass) * np.asarray(p.vx))[mobile])
    h = np.diff(column.grid.faces)
    phi = np.minimum(np.asarray(grid_fields(column.grid, p.z, 0.5 * p.diameter, p.mass[None],
                                            scene.length)[0], float), 0.8)
    return grains + scene.length * np.sum(np.asarray(column.u, float) * h) / scene.s, phi


def run_corner(s, Ga, e, dtype, duration):
    scene, numerics, bed = corner_bed(s, Ga, e)
    numerics = numerics.replace(dtype=dtype)
    state = cast(bed, numerics)
    sol = js.simulate(scene, state, duration, numerics, save_every=1.0, throw=False, average=0)
    where = f"t = {float(sol.state.error_time):.4g}, particle {int(sol.state.error_particle)}"
    assert sol.status == 0, f"{dtype}: {describe_error(sol.status)} ({where})"
    assert float(sol.state.t) == pytest.approx(duration, abs=2 * sol.dt)
    p = sol.state.particles
    for name in ("z", "x_local", "vx", "vz", "omega"):
        assert np.all(np.isfinite(np.asarray(getattr(p, name)))), name
    assert np.all(np.isfinite(np.asarray(sol.state.fluid.u)))
    assert sol.samples["max_overlap"].max() < numerics.max_overlap
    return scene, state, sol


def check_budget(scene, start, sol):
    """The horizontal momentum changes by τ L Δt − the bottom impulse, less the 1-D fluid's own
    (1 + C_m) ρ_f L ∫ φ̂ ∂_t u (no vertical flux; ∂_t u also unpaid on the grains), estimated as
    (1 + C_m) ρ_f L ∫ φ̂ Δu dz with φ̂ the mean of start and end: up to 5 % of τ L Δt in the
    s = 1.1, Ga = 100 corners' spin-up, 0.1 % elsewhere."""
    drive = float(scene.theta) * scene.length * float(sol.state.t - start.t)
    bottom = float(sol.state.bottom_impulse - start.bottom_impulse)
    (before, phi0), (after, phi1) = momentum(scene, start), momentum(scene, sol.state)
    n = start.fluid.grid.n_cells
    du = np.asarray(sol.state.fluid.u, float)[:n] - np.asarray(start.fluid.u, float)
    own = ((1.0 + 0.5 / scene.s) / scene.s * scene.length
           * np.sum(0.5 * (phi0 + phi1[:n]) * du * np.diff(start.fluid.grid.faces)))
    residual = after - before - (drive - bottom) - own
    assert abs(residual) < BUDGET_TOLERANCE * drive, (start.particles.z.dtype, residual / drive,
                                                      own / drive)


@pytest.mark.parametrize("s, Ga, e", CORNERS)
def test_corner_runs_clean(s, Ga, e):
    """Both precisions in one test: the corner's bed is built once (under pytest-xdist two
    tests of one corner could land on two workers and build it twice)."""
    for dtype in ("float64", "float32"):
        scene, start, sol = run_corner(s, Ga, e, dtype, 10.0)
        check_budget(scene, start, sol)


@pytest.mark.slow
@pytest.mark.parametrize("dtype", ["float64", "float32"])
@pytest.mark.parametrize("s, Ga, e", CORNERS)
def test_corner_runs_clean_for_100_time_units(s, Ga, e, dtype):
    run_corner(s, Ga, e, dtype, 100.0)
