"""`js.threshold`: the transport threshold Θ_t from a sweep (MODEL.md 7.6, API.md Sec. 4).

In the steady state the transported mass grows linearly above threshold, M = (Θ − Θ_t)/μ_b in
the model's units (τ − τ_t = μ_b P_zz(z_r) and P_zz(z_r) = M g̃), so a straight line through
M(Θ) meets M = 0 at Θ_t and its slope is ≈ 1/μ_b. With several seeds per Θ the line is a
weighted least-squares fit with the seeds' standard error of the mean as the error of each
point, and the uncertainties follow from the fit's covariance (Θ_t by first-order propagation);
with one seed per Θ the errors come from the scatter about the line (≥ 3 distinct Θ needed),
and where each member's own standard error is given (`M_err`: a campaign point's jackknife
error) Θ_t's error is never below what those errors propagate to through the same line (its
covariance (XᵀX)⁻¹ Xᵀ diag(σ²) X (XᵀX)⁻¹): three points that happen to fall on a line leave
one degree of freedom, and a residual scatter of nearly 0 made Θ_t's error nearly 0 (viscous
saltation, 2026-12-21: 0.0003 from Θ = 0.14, 0.2, 0.3, where each M is ± 0.002–0.007). The
line itself stays unweighted, as with seeds: near Θ_t M and its error are small, and a fit
weighted by them would pin the line to the lowest stage, where M(Θ) already bends
(transitional bedload, 2026-12-21: weighted 0.158 ± 0.0006 at χ²_red = 15, unweighted
0.167 ± 0.007).

With seeds, every member is one point of the fit and the error of a point is the seed-to-seed
scatter pooled over all Θ (a variance estimated from 3 seeds at each Θ alone made 2σ intervals
hold the truth only 75 % of the time on synthetic data; pooled: tests/test_threshold.py). The
pooling assumes that scatter does not change much with Θ; `chi2_reduced` says whether the line
fits the means within it. Where it does not (χ²_red > 1: M(Θ) bends within the ladder, or the
points' errors are too small), the errors of Θ_t and of the slope are scaled by √χ²_red (the
Birge ratio, as the PDG scales a poor average): a line that misses its points by more than
their errors cannot place its intercept better than it fits them (viscous saltation,
2026-12-21: four stages 0.14–0.45 at χ²_red = 17.2 gave Θ_t = 0.095 ± 0.0045 unscaled, ±
0.019 scaled; the three lower stages alone 0.114 ± 0.004 at χ²_red 0.7). `error_scale` says
how much.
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
    """Standard error of each mean: from the pooled seed scatter, or from the members' own
    errors where those set the uncertainty (NaN otherwise with one seed)."""
    used: np.ndarray
    """Indices of the members that entered the fit."""
    rejected: dict[int, str]
    """Member index → why it was left out (failed, transport died, Θ above theta_max, M not
    finite)."""
    errors_from: str
    """"seeds", "point errors" or "residuals": where the uncertainties come from."""
    chi2_reduced: float
    """Scatter of the means about the line over the seeds' scatter (or the points' errors),
    per degree of freedom: ≈ 1 when the line describes M(Θ), ≫ 1 when M bends (Θ too close to
    Θ_t or too large). 1 by construction when the errors come from the residuals."""
    error_scale: float = 1.0
    """√χ²_red where it is above 1, else 1: the factor already in theta_t_err and slope_err
    (module docstring)."""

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
              M_err=None, theta_max: float = 0.5) -> ThresholdFit:
    """Θ_t by linear extrapolation of M(Θ) to M = 0, from a `SweepResult` or from arrays.

    `M_err`: each member's own standard error of M (e.g. its batches' jackknife), used where the
    members give no seed scatter (one seed per Θ; module docstring); ignored with seeds.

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
    own = None if M_err is None else np.asarray(
        [np.nan if e is None else e for e in np.ravel(M_err)], np.float64)
    if own is not None and own.shape != theta.shape:
        raise ValueError(f"threshold: theta has {theta.size} values, M_err has {own.size}")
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
    theta_t = -intercept / slope
    grad = np.asarray([-1.0 / slope, intercept / slope**2])
    errs = np.sqrt(variance / counts) if seeds else np.full(levels.size, np.nan)
    chi2 = misfit / variance / max(levels.size - 2, 1) if variance > 0 else np.nan
    source, fitted = "seeds" if seeds else "residuals", cov * variance
    if not seeds and own is not None and np.all(np.isfinite(own[used])):
        # each mean's error from its members' own; the same line's covariance from them
        sigma = np.asarray([np.sqrt(np.sum(own[used][theta[used] == t] ** 2)) / n
                            for t, n in zip(levels, counts)])
        spread = design.T @ (((counts * sigma) ** 2)[:, None] * design)
        propagated = cov @ spread @ cov
        if grad @ propagated @ grad > grad @ fitted @ grad:
            source, fitted, errs = "point errors", propagated, sigma
            chi2 = float(np.sum((resid / sigma) ** 2)) / (levels.size - 2)
    scale = float(np.sqrt(chi2)) if np.isfinite(chi2) and chi2 > 1.0 else 1.0
    fitted = fitted * scale**2
    return ThresholdFit(theta_t=float(theta_t), theta_t_err=float(np.sqrt(grad @ fitted @ grad)),
                        slope=float(slope), slope_err=float(np.sqrt(fitted[1, 1])), theta=levels,
                        M=means, M_err=errs, used=used, rejected=rejected,
                        errors_from=source, chi2_reduced=float(chi2), error_scale=scale)

