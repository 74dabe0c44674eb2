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


def test_one_seed_with_point_errors_is_not_trusted_below_them():
    """Three points that fall on a line by chance: the residuals alone give Θ_t an error of
    nearly 0; with each member's own error (M_err) it is what those errors propagate to through
    the same (unweighted) line; where the scatter is larger, the scatter's error stays."""
    theta = np.asarray([0.14, 0.2, 0.3])
    M = SLOPE * (theta - THETA_T) + np.asarray([1e-5, -2e-5, 1e-5])
    sigma = np.asarray([0.004, 0.002, 0.007])
    bare = js.threshold(theta=theta, M=M)
    fit = js.threshold(theta=theta, M=M, M_err=sigma)
    assert bare.errors_from == "residuals" and bare.theta_t_err < 1e-4
    assert fit.errors_from == "point errors" and fit.chi2_reduced < 1
    assert fit.theta_t == bare.theta_t  # the line is the same
    # the OLS line's covariance from the points' errors, by hand: Θ_t = −a/b, σ² = g C gᵀ
    X = np.stack([np.ones(3), theta], axis=1)
    A = np.linalg.inv(X.T @ X) @ X.T
    C = A @ np.diag(sigma**2) @ A.T
    g = np.asarray([-1 / SLOPE, -THETA_T / SLOPE])  # (−1/b, a/b²) with a = −b Θ_t
    assert fit.theta_t == pytest.approx(THETA_T, abs=1e-4)
    assert fit.theta_t_err == pytest.approx(np.sqrt(g @ C @ g), rel=1e-3)
    assert fit.slope_err == pytest.approx(np.sqrt(C[1, 1]), rel=1e-3)
    assert fit.M_err == pytest.approx(sigma)
    # errors far below the scatter: the scatter's error, as without them
    theta6, M6 = synthetic(np.random.default_rng(3), seeds=1)
    scattered = js.threshold(theta=theta6, M=M6, M_err=np.full(theta6.size, NOISE / 100))
    alone = js.threshold(theta=theta6, M=M6)
    assert scattered.errors_from == "residuals"
    assert scattered.theta_t_err == alone.theta_t_err and scattered.theta_t == alone.theta_t
    # with seeds the seeds' scatter is used, whatever M_err says
    theta4, M4 = synthetic(np.random.default_rng(4), seeds=2)
    assert js.threshold(theta=theta4, M=M4, M_err=np.full(theta4.size, 1.0)).errors_from == "seeds"
    with pytest.raises(ValueError, match="M_err has 2"):
        js.threshold(theta=theta, M=M, M_err=[0.1, 0.1])


def test_point_error_coverage_is_honest_for_one_seed():
    """With one seed per Θ and each member's true error given, 2σ holds at least ≈ 95 %."""
    rng = np.random.default_rng(5)
    inside, draws = 0, 400
    for _ in range(draws):
        theta, M = synthetic(rng, seeds=1)
        fit = js.threshold(theta=theta, M=M, M_err=np.full(theta.size, NOISE))
        inside += abs(fit.theta_t - THETA_T) < 2 * fit.theta_t_err
    assert 0.94 < inside / draws <= 1.0


def test_a_bent_ladder_widens_the_errors_by_the_misfit():
    """Means that bend away from a line by more than the seeds' scatter (χ²_red ≫ 1) scale Θ_t's
    and the slope's errors by √χ²_red; a ladder on its line keeps them (scale 1)."""
    rng = np.random.default_rng(7)
    theta = np.repeat(LADDER, 3)
    straight = SLOPE * (theta - THETA_T) + rng.normal(0.0, 0.002, theta.size)
    bent = straight - 8.0 * np.maximum(theta - 0.1, 0.0) ** 2  # M bends at the top
    fits = [js.threshold(theta=theta, M=m) for m in (straight, bent)]
    assert fits[0].chi2_reduced < 3 and fits[0].error_scale == pytest.approx(
        max(1.0, np.sqrt(fits[0].chi2_reduced)))
    assert fits[1].chi2_reduced > 10
    assert fits[1].error_scale == pytest.approx(np.sqrt(fits[1].chi2_reduced))
    # the unscaled error would not reach the truth, the scaled one does
    assert abs(fits[1].theta_t - THETA_T) > 2 * fits[1].theta_t_err / fits[1].error_scale
    assert abs(fits[1].theta_t - THETA_T) < 3 * fits[1].theta_t_err
