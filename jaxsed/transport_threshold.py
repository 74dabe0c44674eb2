"""`js.threshold`: the transport threshold Θ_t from a sweep (MODEL.md 7.6, API.md Sec. 4).

In the steady state the transported mass grows linearly above threshold, M = (Θ − Θ_t)/μ_b in
the model's units (τ − τ_t = μ_b P_zz(z_r) and P_zz(z_r) = M g̃), so a straight line through
M(Θ) meets M = 0 at Θ_t and its slope is ≈ 1/μ_b. With several seeds per Θ the line is a
weighted least-squares fit with the seeds' standard error of the mean as the error of each
point, and the uncertainties follow from the fit's covariance (Θ_t by first-order propagation);
with one seed per Θ the errors come from the scatter about the line (≥ 3 distinct Θ needed).

With seeds, every member is one point of the fit and the error of a point is the seed-to-seed
scatter pooled over all Θ (a variance estimated from 3 seeds at each Θ alone made 2σ intervals
hold the truth only 75 % of the time on synthetic data; pooled: tests/test_threshold.py). The
pooling assumes that scatter does not change much with Θ; `chi2_reduced` says whether the line
fits the means within it.
"""

from __future__ import annotations

import dataclasses

import numpy as np

__all__ = ["threshold", "ThresholdFit"]


@dataclasses.dataclass
class ThresholdFit:
    """A straight-line fit M = slope (Θ − theta_t) to the live members of a sweep."""

    theta_t: float
    """Threshold Shields number Θ_t (M = 0)."""
    theta_t_err: float
    """One standard deviation of Θ_t (from the seeds' scatter, or from the residuals)."""
    slope: float
    """dM/dΘ in ρ_p d (≈ 1/μ_b)."""
    slope_err: float
    theta: np.ndarray
    """The distinct Θ used."""
    M: np.ndarray
    """Mean M at each Θ over its seeds."""
    M_err: np.ndarray
    """Standard error of each mean from the pooled seed scatter (NaN with one seed)."""
    used: np.ndarray
    """Indices of the members that entered the fit."""
    rejected: dict[int, str]
    """Member index → why it was left out (failed, transport died, Θ above theta_max, M not
    finite)."""
    errors_from: str
    """"seeds" or "residuals": where the uncertainties come from."""
    chi2_reduced: float
    """Scatter of the means about the line over the seeds' scatter, per degree of freedom:
    ≈ 1 when the line describes M(Θ), ≫ 1 when M bends (Θ too close to Θ_t or too large).
    1 by construction when the errors come from the residuals."""

    @property
    def mu_b_estimate(self) -> float:
        """1/slope: the Bagnold friction coefficient the fit implies."""
        return 1.0 / self.slope

    def to_dict(self) -> dict:
        out = dataclasses.asdict(self)
        out = {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in out.items()}
        out["rejected"] = {str(k): v for k, v in self.rejected.items()}
        out["mu_b_estimate"] = self.mu_b_estimate
        return out


def threshold(res=None, *, theta=None, M=None, alive=None, status=None, steady=None,
              theta_max: float = 0.5) -> ThresholdFit:
    """Θ_t by linear extrapolation of M(Θ) to M = 0, from a `SweepResult` or from arrays.

    Members that failed (status ≠ 0), whose transport died (alive False), that were not steady
    (`steady` False: a campaign's `js.run_to_steady` verdicts), with Θ > `theta_max` (MODEL.md
    7.6: M(Θ) bends away from the line there) or non-finite M are rejected."""
    if res is not None:
        theta, M = res.params["theta"], res.bagnold.M
        alive, status = res.alive, res.status
    if theta is None or M is None:
        raise ValueError("threshold: give a SweepResult or both theta= and M=")
    theta, M = np.asarray(theta, np.float64).ravel(), np.asarray(M, np.float64).ravel()
    if theta.shape != M.shape:
        raise ValueError(f"threshold: theta has {theta.size} values, M has {M.size}")
    alive = np.ones(theta.size, bool) if alive is None else np.asarray(alive, bool).ravel()
    status = np.zeros(theta.size, int) if status is None else np.asarray(status).ravel()
    steady = np.ones(theta.size, bool) if steady is None else np.asarray(steady, bool).ravel()
    rejected = {}
    for i in range(theta.size):
        if status[i]:
            rejected[i] = "failed (unstable run)"
        elif not alive[i]:
            rejected[i] = "transport died"
        elif not steady[i]:
            rejected[i] = "not steady"
        elif not np.isfinite(M[i]):
            rejected[i] = "M not finite"
        elif theta[i] > theta_max:
            rejected[i] = f"theta > theta_max = {theta_max:g}"
    used = np.asarray([i for i in range(theta.size) if i not in rejected], int)
    levels = np.unique(theta[used])
    groups = [M[used][theta[used] == t] for t in levels]
    means = np.asarray([g.mean() for g in groups])
    counts = np.asarray([g.size for g in groups])
    dof = int(np.sum(counts - 1))
    seeds = dof >= 2
    if levels.size < (2 if seeds else 3):
        raise ValueError(f"threshold: {levels.size} usable Θ value(s) "
                         f"({len(rejected)} member(s) rejected: {sorted(set(rejected.values()))});"
                         " need >= 3 (>= 2 with several seeds per Θ)")
    design = np.stack([np.ones_like(levels), levels], axis=1)
    normal = design.T @ (counts[:, None] * design)  # each seed is one point
    cov = np.linalg.inv(normal)
    intercept, slope = cov @ (design.T @ (counts * means))
    resid = means - (intercept + slope * levels)
    misfit = float(np.sum(counts * resid**2))
    if seeds:  # the seed-to-seed variance, pooled over the Θ values
        variance = sum(float(np.sum((g - g.mean()) ** 2)) for g in groups) / dof
    else:
        variance = misfit / (levels.size - 2)
    cov = cov * variance
    errs = np.sqrt(variance / counts) if seeds else np.full(levels.size, np.nan)
    chi2 = misfit / variance / max(levels.size - 2, 1) if variance > 0 else np.nan
    theta_t = -intercept / slope
    grad = np.asarray([-1.0 / slope, intercept / slope**2])
    return ThresholdFit(theta_t=float(theta_t), theta_t_err=float(np.sqrt(grad @ cov @ grad)),
                        slope=float(slope), slope_err=float(np.sqrt(cov[1, 1])), theta=levels,
                        M=means, M_err=errs, used=used, rejected=rejected,
                        errors_from="seeds" if seeds else "residuals", chi2_reduced=float(chi2))
