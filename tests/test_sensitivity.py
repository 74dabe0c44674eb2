"""js.sensitivity: reverse-mode gradients through the simulation equal central finite
differences over a short horizon (float64), for Q and M with respect to Θ and e."""

import numpy as np
import pytest

import jaxsed as js
from jaxsed.sensitivity import _evaluate, diagnostic_and_gradient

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


def test_bad_arguments_are_named():
    with pytest.raises(ValueError, match="wrt"):
        js.sensitivity(SCENE, NUMERICS, wrt=("nonsense",), states=[None])
    with pytest.raises(ValueError, match="of"):
        js.sensitivity(SCENE, NUMERICS, of="nonsense", states=[None])
    with pytest.raises(ValueError, match="horizons"):
        js.sensitivity(SCENE, NUMERICS, horizons=[-1.0], states=[None])
