"""js.threshold on synthetic M(Θ) with a known line and noise: the fit recovers Θ_t and the
slope within its stated uncertainty, and that uncertainty is honest (coverage over many draws)."""

import numpy as np
import pytest

import jaxsed as js

THETA_T, SLOPE, NOISE = 0.03, 1.6, 0.01
LADDER = np.asarray([0.04, 0.06, 0.09, 0.12, 0.15, 0.2])


def synthetic(rng, seeds=4, noise=NOISE):
    theta = np.repeat(LADDER, seeds)
    return theta, SLOPE * (theta - THETA_T) + rng.normal(0.0, noise, theta.size)


def test_threshold_recovers_the_line_within_its_uncertainty():
    theta, M = synthetic(np.random.default_rng(0))
    fit = js.threshold(theta=theta, M=M)
    assert fit.errors_from == "seeds"
    assert abs(fit.theta_t - THETA_T) < 3 * fit.theta_t_err
    assert abs(fit.slope - SLOPE) < 3 * fit.slope_err
    assert 0.001 < fit.theta_t_err < 0.01  # the noise is felt, and bounded
    # the friction the line implies: 1/SLOPE within 3 σ (σ propagated from the slope's)
    assert abs(fit.mu_b_estimate - 1 / SLOPE) < 3 * fit.slope_err / fit.slope**2


@pytest.mark.parametrize("seeds", [1, 4])
def test_stated_uncertainty_covers_the_truth_as_often_as_it_should(seeds):
    rng = np.random.default_rng(1)
    inside_t, inside_s, draws = 0, 0, 400
    for _ in range(draws):
        theta, M = synthetic(rng, seeds)
        fit = js.threshold(theta=theta, M=M)
        inside_t += abs(fit.theta_t - THETA_T) < 2 * fit.theta_t_err
        inside_s += abs(fit.slope - SLOPE) < 2 * fit.slope_err
    # a 2σ interval holds ≈ 95 % (fewer with 4 seeds, whose σ is itself estimated from 4 values)
    assert 0.85 < inside_t / draws < 0.995
    assert 0.85 < inside_s / draws < 0.995


def test_dead_failed_and_high_theta_members_are_rejected_with_their_reason():
    theta, M = synthetic(np.random.default_rng(2), seeds=2)
    theta = np.concatenate([theta, [0.01, 0.6, 0.1]])
    M = np.concatenate([M, [0.0, 0.9, 5.0]])
    alive = np.concatenate([np.ones(theta.size - 3, bool), [False, True, True]])
    status = np.zeros(theta.size, int)
    status[-1] = js.ErrorCode.NON_FINITE
    fit = js.threshold(theta=theta, M=M, alive=alive, status=status)
    n = theta.size
    assert fit.rejected == {n - 3: "transport died", n - 2: "theta > theta_max = 0.5",
                            n - 1: "failed (unstable run)"}
    assert fit.used.tolist() == list(range(n - 3))
    assert abs(fit.theta_t - THETA_T) < 3 * fit.theta_t_err
    assert set(fit.to_dict()) >= {"theta_t", "theta_t_err", "slope", "used", "rejected"}


def test_too_few_points_is_a_clear_error():
    with pytest.raises(ValueError, match="usable"):
        js.threshold(theta=[0.1, 0.2], M=[0.1, 0.2])
    with pytest.raises(ValueError, match="theta"):
        js.threshold(theta=[0.1, 0.2], M=[0.1])


def test_members_that_were_not_steady_are_rejected():
    """A campaign's verdicts: a member that never reached its steady state is not a point."""
    theta = [0.1, 0.1, 0.2, 0.2, 0.3, 0.3]
    M = [0.05, 0.06, 0.15, 0.16, 0.25, 9.0]
    fit = js.threshold(theta=theta, M=M, steady=[True] * 5 + [False])
    assert fit.rejected == {5: "not steady"}
    assert fit.theta_t == pytest.approx(0.05, abs=0.01)
