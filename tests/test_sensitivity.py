"""js.sensitivity: reverse-mode gradients through the simulation equal central finite
differences over a short horizon (float64), for Q and M with respect to Θ and e."""

import numpy as np
import pytest

import jaxsed as js
from jaxsed.gradients import _evaluate, diagnostic_and_gradient

SCENE = js.presets.get("turbulent-bedload", length=10.0, theta=0.3)
NUMERICS = js.Numerics(dtype="float64", profile_every=10)
HORIZON = 0.03  # ≈ 70 steps: 7 profile samples, 7 fluid updates, rebuilds


@pytest.fixture(scope="module")
def moving_bed():
    state = js.init(SCENE, NUMERICS, seed=0)
    return js.simulate(SCENE, state, 1.0, NUMERICS, average=0, progress=False).state


@pytest.mark.parametrize("of", ["Q", pytest.param("M", marks=pytest.mark.slow)])  # M: +50 s
def test_gradient_equals_central_differences(moving_bed, of):
    value, grad = diagnostic_and_gradient(SCENE, NUMERICS, moving_bed, HORIZON,
                                          wrt=("theta", "e"), of=of)
    assert np.isfinite(value)
    for name, step in (("theta", 1e-6), ("e", 1e-6)):
        plus, *_ = _evaluate(SCENE, NUMERICS, [moving_bed], HORIZON, ("theta", "e"), of, False,
                             {name: step})
        minus, *_ = _evaluate(SCENE, NUMERICS, [moving_bed], HORIZON, ("theta", "e"), of, False,
                              {name: -step})
        fd = float(plus[0] - minus[0]) / (2 * step)
        assert abs(fd) > 1e-7, f"d{of}/d{name} vanishes: the check would be empty"
        assert grad[name] == pytest.approx(fd, rel=0.01), (of, name, grad[name], fd)


@pytest.mark.slow  # ≈ 60 s: two spin-ups and a gradient program
def test_seeds_share_one_program_and_the_horizon_is_checked():
    """js.sensitivity end to end: the seeds' states share their shapes, so one gradient
    program serves every seed, and one value program both finite differences; the short
    horizon agrees."""
    from jaxsed.gradients import _grad, _value

    _grad._cached.clear_cache()
    _value._cached.clear_cache()
    sens = js.sensitivity(SCENE, NUMERICS, wrt=("theta",), of="Q", horizons=[0.01],
                          seeds=(0, 1), spinup=0.2)
    assert _grad._cached._cache_size() == 1 and _value._cached._cache_size() == 1
    assert sens.trusted and sens.horizon == 0.01 and len(sens.table) == 1
    assert sens.table[0]["conclusive"] and sens.interface == "centroid"
    row = sens.table[0]
    assert row["grad_theta"] == pytest.approx(row["fd_theta"], rel=0.02), row


def test_the_trusted_horizon_is_the_longest_conclusive_agreement():
    """Agreement inside the noise (|FD| ≤ 2 σ) is no evidence: such horizons are skipped, the
    first disagreement ends the search, and no conclusive horizon means untrusted."""
    from jaxsed.gradients import trusted_row

    def row(h, agree, conclusive):
        return dict(horizon=h, agree=agree, conclusive=conclusive)

    table = [row(0.05, True, False), row(0.2, True, True), row(0.5, True, False),
             row(1.0, True, True), row(2.0, False, True), row(5.0, True, True)]
    assert trusted_row(table) == (table[3], True)
    assert trusted_row(table[:3]) == (table[1], True)
    assert trusted_row([row(0.05, True, False), row(1.0, False, True)]) == (
        dict(horizon=0.05, agree=True, conclusive=False), False)


def test_an_unstable_rollout_raises_the_simulation_error_with_particle_and_time():
    """The same head-on impact as test_simulate's: `sensitivity`'s rollout stops as `simulate`
    does, with the same exception type, the culprit and the time, and no promise of a repair."""
    scene = js.Scene(fluid=False, gravity=False, length=20.0)
    state = js.init_particles(scene, NUMERICS, x=[5.0, 6.2, 12.0], z=[5.0, 5.0, 5.0],
                              vx=[40.0, -40.0, 0.0])
    with pytest.raises(js.SimulationError, match="repairs nothing") as info:
        _evaluate(scene, NUMERICS, [state], 0.1, ("e",), "Q", gradient=False)
    assert info.value.code == js.ErrorCode.OVERLAP and info.value.particle in (0, 1)
    assert 0.0 < info.value.time < 0.1


def test_bad_arguments_are_named():
    with pytest.raises(ValueError, match="wrt"):
        js.sensitivity(SCENE, NUMERICS, wrt=("nonsense",), states=[None])
    with pytest.raises(ValueError, match="of"):
        js.sensitivity(SCENE, NUMERICS, of="nonsense", states=[None])
    with pytest.raises(ValueError, match="horizons"):
        js.sensitivity(SCENE, NUMERICS, horizons=[-1.0], states=[None])
    with pytest.raises(ValueError, match="interface"):
        js.sensitivity(SCENE, NUMERICS, interface="peak", states=[None])


def test_the_differentiable_rollout_is_the_trajectory_simulate_computes(moving_bed):
    import equinox as eqx
    import jax
    import jax.numpy as jnp

    from jaxsed.diagnostics import new_sums
    from jaxsed.gradients import rollout
    from jaxsed.driver import run_chunk
    from jaxsed.step import scene_arrays, time_step

    arr = scene_arrays(SCENE, NUMERICS.dtype)
    dt = jnp.asarray(time_step(SCENE, NUMERICS, float(jnp.min(moving_bed.particles.diameter))))
    n = 300  # fluid updates and neighbour rebuilds fall inside
    sums = new_sums(SCENE, NUMERICS, moving_bed)
    scanned, *_ = eqx.filter_jit(rollout)(arr, NUMERICS, moving_bed, dt, n, sums)
    looped, *_ = run_chunk(arr, NUMERICS, moving_bed, jnp.asarray(n, jnp.int32), dt)
    assert int(looped.contacts.n_rebuilds) > int(moving_bed.contacts.n_rebuilds)
    # the two programs sum in different orders: float64 rounding (the grid fields' cubic
    # coefficients cancel to ≈ 1e-11 relative) grows over 300 steps to 1.7e-12 and 1.5e-10 in
    # two runs (measured; 1e-12 held before the cumulative-cubic grid fields)
    for a, b in zip(jax.tree.leaves(scanned.particles), jax.tree.leaves(looped.particles)):
        np.testing.assert_allclose(np.asarray(a, float), np.asarray(b, float), rtol=0,
                                   atol=1e-8)
    np.testing.assert_allclose(scanned.fluid.u, looped.fluid.u, rtol=0, atol=1e-8)
