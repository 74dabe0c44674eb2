"""Stability at the extremes (MODEL.md 9.2): s ∈ {1.1, 2000} × Ga ∈ {0.1, 100} × e ∈ {0.01, 0.9},
Θ = 3 × a rough threshold, L = 40 d, float32 and float64. A failing corner is a bug to fix."""

import numpy as np
import pytest

import jaxsed as js
from jaxsed.bed import cast, kick, with_fluid
from jaxsed.fields import bed_surface
from jaxsed.presets import rough_threshold
from jaxsed.state import describe_error

from conftest import BED_LENGTH

CORNERS = [(s, Ga, e) for s in (1.1, 2000.0) for Ga in (0.1, 100.0) for e in (0.01, 0.9)]


def run_corner(dry_bed, s, Ga, e, dtype, duration):
    scene = js.Scene(s=s, Ga=Ga, e=e, theta=3.0 * rough_threshold(s, Ga), length=BED_LENGTH)
    numerics = js.Numerics(dtype=dtype)
    bed = cast(dry_bed, numerics)
    state = with_fluid(scene, numerics, bed, bed_surface(bed, BED_LENGTH), relax=True)
    state = kick(state, fraction=0.05, speed=3.0, seed=1)  # start saltation where it needs it
    sol = js.simulate(scene, state, duration, numerics, save_every=1.0, throw=False, average=0)
    where = f"t = {float(sol.state.error_time):.4g}, particle {int(sol.state.error_particle)}"
    assert sol.status == 0, f"{describe_error(sol.status)} ({where})"
    assert float(sol.state.t) == pytest.approx(duration, abs=2 * sol.dt)
    p = sol.state.particles
    for name in ("z", "x_local", "vx", "vz", "omega"):
        assert np.all(np.isfinite(np.asarray(getattr(p, name)))), name
    assert np.all(np.isfinite(np.asarray(sol.state.fluid.u)))
    assert sol.samples["max_overlap"].max() < numerics.max_overlap
    return sol


@pytest.mark.parametrize("dtype", ["float64", "float32"])
@pytest.mark.parametrize("s, Ga, e", CORNERS)
def test_corner_runs_clean(dry_bed, s, Ga, e, dtype):
    run_corner(dry_bed, s, Ga, e, dtype, 10.0)


@pytest.mark.slow
@pytest.mark.parametrize("dtype", ["float64", "float32"])
@pytest.mark.parametrize("s, Ga, e", CORNERS)
def test_corner_runs_clean_for_100_time_units(dry_bed, s, Ga, e, dtype):
    run_corner(dry_bed, s, Ga, e, dtype, 100.0)
