"""The driver: energy conservation, vmap equals a loop, one compilation, clear errors."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxsed as js
from jaxsed.contact_law import MEAN_MASS
from jaxsed.driver import run_chunk
from jaxsed.state import ErrorCode
from jaxsed.step import scene_arrays, time_step


def _gas(n=500, length=50.0, seed=0, e=1.0, mu_c=0.0):
    """Non-overlapping polydisperse grains with random velocities above a reflecting wall."""
    rng = np.random.default_rng(seed)
    cols = int(length // 1.5)
    i = np.arange(n)
    x = (i % cols) * (length / cols) + rng.uniform(-0.1, 0.1, n)
    z = 1.0 + (i // cols) * 1.5 + rng.uniform(-0.1, 0.1, n)
    scene = js.Scene(fluid=False, length=length, e=e, mu_c=mu_c)
    numerics = js.Numerics()
    state = js.init_particles(scene, numerics, x=x, z=z, vx=rng.normal(0, 1, n),
                              vz=rng.normal(0, 1, n), omega=rng.normal(0, 1, n),
                              diameter=rng.uniform(0.8, 1.2, n))
    return scene, numerics, state


def total_energy(state, length, k_n=5000.0 * MEAN_MASS):
    """Kinetic + potential (buoyant weight) + elastic energy of pair and wall overlaps."""
    p = state.particles
    x, z, d = (np.asarray(a, np.float64) for a in (p.x, p.z, p.diameter))
    m = np.pi / 6 * d**3
    kinetic = 0.5 * np.sum(m * (np.asarray(p.vx) ** 2 + np.asarray(p.vz) ** 2)
                           + 0.1 * m * d**2 * np.asarray(p.omega) ** 2)
    dx = x[None, :] - x[:, None]
    dx -= length * np.round(dx / length)
    overlap = 0.5 * (d[:, None] + d[None, :]) - np.hypot(dx, z[None, :] - z[:, None])
    np.fill_diagonal(overlap, 0.0)
    elastic = 0.25 * k_n * np.sum(np.maximum(overlap, 0) ** 2)  # each pair twice
    elastic += 0.5 * k_n * np.sum(np.maximum(0.5 * d - z, 0) ** 2)
    return kinetic + np.sum(m * z) + elastic


def test_energy_is_conserved_by_an_elastic_frictionless_gas():
    """e = 1, μ_c = 0: relative drift < 1e-4 over 10⁴ steps (float64)."""
    scene, numerics, state = _gas()
    dt = time_step(scene, numerics, float(jnp.min(state.particles.diameter)))
    e0 = total_energy(state, scene.length)
    sol = js.simulate(scene, state, 10_000 * dt, numerics, save_every=2_000 * dt)
    assert sol.n_steps == 10_000
    assert sol.samples["n_contacts"].max() > 0 and sol.samples["n_rebuilds"][-1] > 10
    assert abs(total_energy(sol.state, scene.length) / e0 - 1.0) < 1e-4


def test_vmap_over_e_equals_a_loop():
    scene, numerics, state = _gas(n=120, length=20.0, e=0.5, mu_c=0.5)
    arr = scene_arrays(scene, numerics.dtype)
    dt = jnp.asarray(time_step(scene, numerics, 0.8), numerics.dtype)
    es = jnp.asarray([0.3, 0.6, 0.9])
    n = jnp.asarray(1500, jnp.int32)
    batched, *_ = jax.vmap(lambda e: run_chunk(eqx.tree_at(lambda s: s.e, arr, e), numerics,
                                              state, n, dt))(es)
    for b, e in enumerate(es):
        single, *_ = run_chunk(eqx.tree_at(lambda s: s.e, arr, e), numerics, state, n, dt)
        for field in ("x", "z", "vx", "vz", "omega"):
            np.testing.assert_allclose(getattr(batched.particles, field)[b],
                                       getattr(single.particles, field), rtol=0, atol=1e-10)
    # the runs differ: the test compares something
    assert not np.allclose(batched.particles.vx[0], batched.particles.vx[2])


def test_the_chunk_compiles_once_for_new_durations_and_parameters():
    scene, numerics, state = _gas(n=50, length=20.0)
    js.simulate(scene, state, 0.05, numerics)
    before = eqx.debug.get_num_traces(run_chunk)
    js.simulate(scene.replace(e=0.5, mu_c=0.3, theta=0.2), state, 0.11, numerics,
                save_every=0.02)
    js.simulate(scene.replace(e=0.7), state, 0.03, numerics)
    assert eqx.debug.get_num_traces(run_chunk) == before


def test_instability_raises_with_time_particle_and_advice():
    scene = js.Scene(fluid=False, gravity=False, length=20.0)
    numerics = js.Numerics()
    state = js.init_particles(scene, numerics, x=[5.0, 6.2, 12.0], z=[5.0, 5.0, 5.0],
                              vx=[40.0, -40.0, 0.0])
    with pytest.raises(js.SimulationError, match=r"t = .*particle [01].*stiffness") as info:
        js.simulate(scene, state, 0.1, numerics)
    assert info.value.code & js.ErrorCode.OVERLAP and 0.0 < info.value.time < 0.1
    sol = js.simulate(scene, state, 0.1, numerics, throw=False)
    assert isinstance(sol.status, js.ErrorCode) and sol.status & js.ErrorCode.OVERLAP
    assert sol.message == js.describe_error(sol.status)
    assert "raise Numerics.stiffness" in sol.message
    assert float(sol.state.t) < 0.1  # stopped where it went wrong


def test_non_finite_is_reported():
    scene, _, state = _gas(n=50, length=20.0)
    with pytest.raises(js.SimulationError, match="non-finite|overlap|bottom wall"):
        js.simulate(scene, state, 1.0, js.Numerics(dt=0.05))


def test_the_error_names_the_first_culprit():
    """Grains 11 and 7 (one row, same height) are shot into the wall in the same step: the error
    names grain 7, the time and the bit."""
    scene, numerics, state = _gas(n=50, length=20.0)
    p = state.particles
    z, vz = np.asarray(p.z).copy(), np.asarray(p.vz).copy()
    z[[7, 11]], vz[[7, 11]] = 1.0, -1e4
    state = eqx.tree_at(lambda s: (s.particles.z, s.particles.vz), state,
                        (jnp.asarray(z, p.z.dtype), jnp.asarray(vz, p.vz.dtype)))
    with pytest.raises(js.SimulationError) as caught:
        js.simulate(scene, state, 1.0, numerics)
    assert caught.value.particle == 7
    assert caught.value.code & ErrorCode.BELOW_WALL
    assert 0.0 < caught.value.time < 0.01


def test_wrong_inputs_to_simulate():
    scene, numerics, state = _gas(n=10, length=20.0)
    with pytest.raises(ValueError, match="duration"):
        js.simulate(scene, state, -1.0, numerics)
    with pytest.raises(ValueError, match="dtype"):
        js.simulate(scene, state, 1.0, js.Numerics(dtype="float32"))
    with pytest.raises(ValueError, match="no fluid column"):
        js.simulate(scene.replace(fluid=True), state, 1.0, numerics)


def test_no_particles():
    scene = js.Scene(fluid=False, length=20.0)
    state = js.init_particles(scene, js.Numerics())
    sol = js.simulate(scene, state, 1.0)
    assert float(sol.state.t) == pytest.approx(1.0, rel=1e-3)


@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_both_precisions_run_and_stay_in_their_dtype(dtype):
    scene, _, state64 = _gas(n=100, length=20.0, e=0.9, mu_c=0.5)
    numerics = js.Numerics(dtype=dtype)
    p = state64.particles
    state = js.init_particles(scene, numerics, x=p.x, z=p.z, vx=p.vx, vz=p.vz, omega=p.omega,
                              diameter=p.diameter)
    sol = js.simulate(scene, state, 0.5, numerics, save_every=0.25)
    assert sol.state.particles.vx.dtype == jnp.dtype(dtype)
    assert sol.state.t.dtype == jnp.float64
    assert sol.status == 0
    assert sol.sums.particle.dtype == jnp.float64  # averages accumulate in float64 regardless
    assert sol.profiles.phi.dtype == jnp.float64 and float(sol.sums.n_samples) > 5
