"""The settled bed (MODEL.md 2.1–2.2) and float32 precision along a 1181 d domain."""

import numpy as np
import pytest

import jaxsed as js
from jaxsed.bed import SETTLED_KINETIC_ENERGY, glued_row, tile
from jaxsed.fields import volume_fraction
from jaxsed.step import kinetic_energy


@pytest.fixture(scope="module")
def bed():
    scene = js.Scene(fluid=False, length=40.0)
    numerics = js.Numerics()
    return scene, numerics, js.init(scene, numerics, seed=0)


def test_glued_row_leaves_no_gap_a_grain_can_slip_through():
    rng = np.random.default_rng(0)
    for length in (10.0, 40.0, 1181.0):
        x, d = glued_row(length, 0.2, rng)
        gaps = np.diff(np.concatenate([x, [x[0] + length]])) - 0.5 * (d + np.roll(d, -1))
        assert gaps.min() >= -1e-12 and gaps.max() < 0.2
        assert d.min() >= 0.8 and d.max() <= 1.2


def test_bed_is_settled_with_the_requested_size(bed):
    scene, numerics, state = bed
    p = state.particles
    assert p.count == 508  # MODEL.md 2.1: 15 000 grains on 1181 d, i.e. 12.7 per d, on 40 d
    sol = js.simulate(scene, state, 1.0, numerics, average=0)
    assert sol.samples["kinetic_energy"][-1] < SETTLED_KINETIC_ENERGY
    assert float(np.max(np.abs(np.asarray(sol.state.particles.z) - np.asarray(p.z)))) < 1e-3
    assert np.all(np.asarray(p.z)[~np.asarray(p.fixed)] > 0.5)


def test_bed_interior_volume_fraction(bed):
    """φ ≈ 0.55–0.6 inside the bed (quasistatic bed of PD18-PRF: 0.58)."""
    scene, _, state = bed
    z, phi = volume_fraction(state, scene.length, dz=0.05)
    z, phi = np.asarray(z), np.asarray(phi)
    surface = np.max(np.asarray(state.particles.z))
    interior = (z > 2.0) & (z < surface - 2.0)
    assert 0.55 <= phi[interior].mean() <= 0.60
    assert np.all(phi[interior] < 0.9)


def test_tiled_bed_is_the_periodic_continuation(bed):
    scene, numerics, state = bed
    long_scene = scene.replace(length=3 * scene.length)
    long = tile(long_scene, numerics, state, 3)
    assert long.particles.count == 3 * state.particles.count
    springs = np.sort(np.asarray(state.contacts.xi)[np.asarray(state.contacts.xi) != 0])
    tiled = np.sort(np.asarray(long.contacts.xi)[np.asarray(long.contacts.xi) != 0])
    assert springs.size > 100
    np.testing.assert_array_equal(tiled, np.sort(np.tile(springs, 3)))  # history carried over
    sol = js.simulate(long_scene, long, 1.0, numerics, average=0)
    assert sol.samples["kinetic_energy"][-1] < SETTLED_KINETIC_ENERGY


def test_float32_bed_at_rest_stays_at_rest_along_1181_d():
    """After 2000 steps the rms velocity at x > 1000 d is within 1.5× of that at x < 200 d
    (absolute float32 coordinates give ≈ 6× — ../shared/PERF.md)."""
    copies = 11
    scene = js.Scene(fluid=False, length=1181.0 / copies)
    numerics = js.Numerics(dtype="float32")
    small = js.init(scene, numerics, seed=2)
    long_scene = scene.replace(length=1181.0)
    state = tile(long_scene, numerics, small, copies)
    sol = js.simulate(long_scene, state, 2000 * js.simulate(long_scene, state, 0.0, numerics).dt,
                      numerics, average=0)
    assert sol.n_steps == 2000
    p = sol.state.particles
    x, speed2 = np.asarray(p.x), np.asarray(p.vx) ** 2 + np.asarray(p.vz) ** 2
    mobile = ~np.asarray(p.fixed)
    far = np.sqrt(speed2[mobile & (x > 1000)].mean())
    near = np.sqrt(speed2[mobile & (x < 200)].mean())
    assert far < 1.5 * near and near < 1.5 * far
    assert far < 1e-2


def test_stiff_float32_bed_settles():
    """At k_n = 5e4 (the turbulent-saltation stiffness at Θ ≈ 0.09) this bed deposited in
    float32 never settled (kinetic energy 2.1e-6 per grain after t = 400: at rest a grain hops
    between neighbouring float32 heights); `js.init` deposits in float64 and casts."""
    scene = js.Scene(s=2000.0, Ga=5.0, theta=0.05, length=12.0)
    p = js.init(scene, js.Numerics(dtype="float32", stiffness=5e4), seed=1).particles
    assert p.z.dtype == np.float32
    mobile = ~np.asarray(p.fixed)
    assert float(kinetic_energy(p)) / (mobile.sum() * np.pi / 6.0) < SETTLED_KINETIC_ENERGY


@pytest.mark.parametrize("dtype", ["float32", "float64"])
@pytest.mark.parametrize("e", [0.01, 0.05])
@pytest.mark.parametrize("s, Ga", [(2.65, 20.0), (1.1, 0.1), (2000.0, 5.0)])
def test_init_builds_strongly_damped_beds(s, Ga, e, dtype):
    """`js.init` itself at e = 0.01 and 0.05 (not a bed of another e switched afterwards): with
    γ_t = γ_n the explicit tangential dashpot was unstable in the packing and no e = 0.01 bed
    settled (docs/model-notes.md 1, 3). The bed is at rest, dense and under its relaxed fluid."""
    scene = js.Scene(s=s, Ga=Ga, e=e, theta=0.1, length=12.0)
    numerics = js.Numerics(dtype=dtype)
    state = js.init(scene, numerics, seed=1)
    p = state.particles
    mobile = ~np.asarray(p.fixed)
    energy = float(kinetic_energy(p)) / (mobile.sum() * np.pi / 6.0)
    assert energy < SETTLED_KINETIC_ENERGY
    assert p.z.dtype == np.dtype(dtype)
    z, phi = volume_fraction(state, scene.length, dz=0.05)
    z, phi = np.asarray(z), np.asarray(phi)
    interior = (z > 2.0) & (z < 0.75 * float(np.max(np.asarray(p.z))))
    assert 0.54 < phi[interior].mean() < 0.61
    assert float(np.max(np.asarray(state.fluid.u))) > 0  # the column over the bed is flowing
