"""The seed paper's claims checked against a campaign, and its figures drawn from the campaign.

Reads what `jaxsed.campaign.collect` writes (``DIR/results.json``, the per-seed point files and
profiles under ``DIR/points/``) and gives (a) `verdicts`: each quantitative statement of
PD18-PRF Secs. III–IV beside the campaign's values and whether they agree, and (b)
`draw_figures`: the paper's Figs. 2, 3, 4, 5(a) and 8 and M against Θ − Θ_t, ours. Only steady
points whose transport lived enter. A claim agrees (✓) when every value it concerns lies within
two standard errors of the stated range, disagrees (✗) otherwise, and is "–" where the campaign
has no point it concerns yet (e.g. no Θ_t fitted); a domain check (one stage of a condition on
another L) is judged with its ladder's Θ_t (`threshold_source`). The ranges are the paper's
words made numbers; each is stated in the claim's text, with the figure it comes from.

    python docs/reproduction/figures.py docs/reproduction/paper
"""

from __future__ import annotations

import dataclasses
import json
import math
import warnings
from pathlib import Path

import numpy as np

__all__ = ["Verdict", "load", "verdicts", "verdict_table", "point_table", "draw_figures",
           "impact_number", "property3_ratio", "measured_threshold", "threshold_source"]

REFERENCE = {(2.65, 0.1): "viscous bedload", (2.65, 20.0): "turbulent bedload",
             (2000.0, 5.0): "turbulent saltation"}
"""The paper's three reference regimes (s, Ga) (its Figs. 2 and 4)."""
SIGMAS = 2.0
"""A value agrees with a range when it lies within this many standard errors of it."""


@dataclasses.dataclass(frozen=True)
class Verdict:
    """One claim of the paper for one condition (or for the whole campaign)."""

    claim: str
    condition: str
    value: str
    """Our value(s), with their errors."""
    holds: bool | None
    """True ✓, False ✗, None: no point of the campaign concerns it yet."""

    @property
    def mark(self) -> str:
        return {True: "✓", False: "✗", None: "–"}[self.holds]


def load(out) -> dict:
    """results.json of campaign directory `out`."""
    return json.loads((Path(out) / "results.json").read_text())


def impact_number(cond: dict) -> float:
    """√s Ga (≈ the impact number Im = √(s + 1/2) Ga of the paper)."""
    return math.sqrt(cond["s"]) * cond["Ga"]


MEASURED_THRESHOLDS = (
    # (s from, s to, Ga from, Ga to, Θ_t low, Θ_t high, what was measured)
    (1.0, 10.0, 0.0, 1.0, 0.10, 0.20, "laminar bedload experiments, ≈ 0.12, at most ≈ 0.2"),
    (1.0, 10.0, 20.0, math.inf, 0.02, 0.05,
     "turbulent bedload in water, Soulsby–Whitehouse 0.038 at Ga = 20"),
    (100.0, math.inf, 20.0, 40.0, 0.005, 0.008,
     "aeolian impact threshold A² ≈ 0.0064, Bagnold's A ≈ 0.08"),
)
"""The measured cessation thresholds PD18-JGR reports the model's Θ_t to agree with, as
MODEL.md 8.4 gives them (classical values [L]; PD18-JGR's own tables were not accessible): the
(s, Ga) ranges they were measured in. None is known here for viscous saltation (Mars-like s, Ga),
for aeolian Ga below 20, or for 1 < Ga < 20 in liquids."""


def measured_threshold(s: float, Ga: float) -> tuple[float, float, str] | None:
    """(low, high, source) of the measured cessation threshold for (s, Ga)
    (MEASURED_THRESHOLDS), None where none was measured."""
    for s0, s1, g0, g1, low, high, source in MEASURED_THRESHOLDS:
        if s0 <= s <= s1 and g0 <= Ga <= g1:
            return low, high, source
    return None


def _threshold_claim(cond: dict) -> Verdict:
    claim = ("Θ_t agrees with the measured cessation threshold (PD18-JGR; the classical values "
             "of MODEL.md 8.4)")
    measured = measured_threshold(cond["s"], cond["Ga"])
    if measured is None:
        return Verdict(claim, cond["condition"], "none measured at this (s, Ga)", None)
    low, high, source = measured
    theta_t = cond.get("theta_t")
    if theta_t is None:
        return Verdict(claim, cond["condition"], f"no Θ_t fit (measured {low:g}–{high:g})", None)
    err = cond.get("theta_t_err") or 0.0
    return Verdict(claim, cond["condition"],
                   f"{theta_t:.3g} ± {err:.2g} against {low:g}–{high:g}: {source}",
                   _within([theta_t], [err], low, high))


def _usable(cond: dict) -> list[dict]:
    return [p for p in cond["points"] if p["steady"] and all(d is None for d in p["died_at"])]


def _err(p: dict, field: str) -> float:
    e = p.get(field + "_err")
    return 0.0 if e is None or not math.isfinite(e) else float(e)


def property3_ratio(p: dict, theta_t: float, theta_t_err: float) -> tuple[float, float]:
    """−(τ − τ_t) / P_zx(z_r) = (Θ − Θ_t) / (Θ − τ_f(z_r)) and its standard error (Θ_t's and
    τ_f(z_r)'s errors, independent)."""
    shear = p["theta"] - p["tau_f_r"]  # −P_zx(z_r)
    ratio = (p["theta"] - theta_t) / shear
    err = math.hypot(theta_t_err / shear, ratio * _err(p, "tau_f_r") / shear)
    return ratio, err


def _stage(cond: dict, p: dict) -> float | None:
    t = cond.get("theta_t")
    return None if t is None or not t > 0 else p["theta"] / t


def _within(values, errors, low, high, strict=False) -> bool:
    """Every value within SIGMAS errors of [low, high]; `strict`: every value inside it by
    more than SIGMAS errors (a claim that a quantity departs from a value)."""
    sign = -1.0 if strict else 1.0
    return all(v + sign * SIGMAS * e >= low and v - sign * SIGMAS * e <= high
               for v, e in zip(values, errors))


def _span(values, errors) -> str:
    if len(values) == 1:
        return f"{values[0]:.3g} ± {errors[0]:.2g}"
    i, j = int(np.argmin(values)), int(np.argmax(values))
    return (f"{values[i]:.3g} ± {errors[i]:.2g} … {values[j]:.3g} ± {errors[j]:.2g} "
            f"({len(values)} Θ)")


def _range_claim(claim, cond, points, value, error, low, high, strict=False) -> Verdict:
    if not points:
        return Verdict(claim, cond["condition"], "no point", None)
    values, errors = [value(p) for p in points], [error(p) for p in points]
    return Verdict(claim, cond["condition"], _span(values, errors),
                   _within(values, errors, low, high, strict))


def _high_stage(cond):
    return [p for p in _usable(cond) if (_stage(cond, p) or 0) >= 2.0]


def verdicts(results: dict) -> list[Verdict]:
    """Every claim against every condition it concerns (module docstring). A condition without
    a Θ_t fit of its own and one stage takes that of the condition with the same s, Ga and e
    that has one (`threshold_source`: a domain check, one stage on another L, takes its
    ladder's), and is given none of the claims on a ladder (Θ_t, μ_b's Θ-independence, M's
    slope; nor the claims its point does not reach): they are its ladder's."""
    out = []
    for cond in results["conditions"]:
        source = threshold_source(results, cond)
        if source is not None:
            cond = dict(cond, theta_t=source["theta_t"], theta_t_err=source["theta_t_err"],
                        condition=f"{cond['condition']} (Θ_t of {source['condition']})")
        out += _condition_verdicts(cond, ladder=source is None)
    return out + _restitution_claims(results) + _domain_claims(results)


def _stages(cond: dict) -> int:
    return len({p["theta"] for p in cond["points"]})


def threshold_source(results: dict, cond: dict) -> dict | None:
    """The condition whose Θ_t a one-stage `cond` without a fit of its own borrows: of the
    conditions with its s, Ga and e that have a fit, the one with the most points (None where
    there is none, or `cond` has its own fit or several stages)."""
    if cond.get("theta_t") is not None or _stages(cond) > 1:
        return None
    scene = (cond["s"], cond["Ga"], cond["e"])
    fitted = [c for c in results["conditions"] if c is not cond and c.get("theta_t") is not None
              and (c["s"], c["Ga"], c["e"]) == scene]
    return max(fitted, key=lambda c: len(c["points"]), default=None)


DOMAIN_FIELDS = ("M", "Q", "mu_b", "Q_r_over_Q", "tau_f_r")
"""The fields `_domain_claims` compares between two domain lengths."""


def _on_several_lengths(results: dict) -> dict:
    """{(s, Ga, e, Θ): [(L, (condition, point)), ...] by increasing L} for the steady, live
    points that the campaign has on two or more domain lengths."""
    by_scene: dict = {}
    for cond in results["conditions"]:
        for p in _usable(cond):
            by_scene.setdefault((cond["s"], cond["Ga"], cond["e"], p["theta"]), {})[
                p["length"]] = (cond, p)
    return {key: sorted(by_length.items()) for key, by_length in sorted(by_scene.items())
            if len(by_length) > 1}


def _domain_claims(results: dict) -> list[Verdict]:
    """Issue 27's check of the domain: a point on several lengths (same s, Ga, e, Θ; steady
    and alive on each) gives the same fields on the shortest and the longest within two
    standard errors of their difference; the value lists every length's."""
    out = []
    for (s, ga, e, theta), by_length in _on_several_lengths(results).items():
        points = [p for _, (_, p) in by_length]
        a, b = points[0], points[-1]
        parts, agree = [], True
        for f in DOMAIN_FIELDS:
            diff, err = b[f] - a[f], math.hypot(_err(a, f), _err(b, f))
            agree &= abs(diff) <= SIGMAS * err
            parts.append(f"{f} " + " / ".join(f"{p[f]:.3g}" for p in points))
        lengths = " / ".join(f"{length:g}" for length, _ in by_length)
        out.append(Verdict(f"the domain does not matter: L = {lengths} d (issue 27; ✓ when the "
                           "shortest and the longest agree in every field within two errors)",
                           f"s={s:g}, Ga={ga:g}, e={e:g}, Θ={theta:g}", "; ".join(parts), agree))
    return out


def _field(f):
    return lambda p: p[f]


def _error(f):
    return lambda p: _err(p, f)


def _condition_verdicts(cond: dict, ladder: bool = True) -> list[Verdict]:
    """The claims on one condition; `ladder` False (a domain check): only those its points
    check one by one and reach."""
    out = [_threshold_claim(cond)] if ladder else []
    im, name, usable = impact_number(cond), cond["condition"], _usable(cond)
    out.append(_range_claim("Q_r/Q between 0.8 and 1.0 (Property 1; Figs. 3a, 4a)", cond,
                            usable, _field("Q_r_over_Q"), _error("Q_r_over_Q"), 0.8, 1.0))
    out.append(_range_claim("μ_b between 0.5 and 0.9 (Property 2; Fig. 3b)", cond, usable,
                            _field("mu_b"), _error("mu_b"), 0.5, 0.9))
    high = _high_stage(cond)
    if ladder:
        out.append(_independence_claim(cond, high))
    t, te = cond.get("theta_t"), cond.get("theta_t_err") or 0.0
    if im >= 10:
        claim = "−(τ − τ_t)/P_zx(z_r) ≈ 1 (0.8–1.2) at Θ ≥ 2 Θ_t for √s Ga ≳ 10 (Fig. 3c)"
        out.append(_range_claim(claim, cond, high, lambda p: property3_ratio(p, t, te)[0],
                                lambda p: property3_ratio(p, t, te)[1], 0.8, 1.2))
    else:
        # the paper: τ_f(z_r) rises ∝ Θ_t τ beyond Θ ≈ 0.5, so −P_zx(z_r)/τ tends to a
        # limit below 1 and −(τ − τ_t)/P_zx(z_r) = (Θ − Θ_t)/(Θ − τ_f(z_r)) exceeds 1
        claim = ("τ_f(z_r) > τ_t beyond Θ ≈ 0.5, so −(τ − τ_t)/P_zx(z_r) > 1 there, for "
                 "√s Ga ≲ 10 (Figs. 3c, 4c, 4d)")
        big = [p for p in usable if p["theta"] > 0.5] if t else []
        out.append(_range_claim(claim, cond, big, lambda p: property3_ratio(p, t, te)[0],
                                lambda p: property3_ratio(p, t, te)[1], 1.0, math.inf,
                                strict=True))
    low = [p for p in usable if (_stage(cond, p) or math.inf) <= 2.0]
    if t:
        out.append(_range_claim("τ_f(z_r) ≈ τ_t (0.75–1.25 τ_t) at Θ ≤ 2 Θ_t (Fig. 4d)",
                                cond, low, lambda p: p["tau_f_r"] / t,
                                lambda p: math.hypot(_err(p, "tau_f_r"),
                                                     p["tau_f_r"] * te / t) / t, 0.75, 1.25))
    else:
        out.append(Verdict("τ_f(z_r) ≈ τ_t (0.75–1.25 τ_t) at Θ ≤ 2 Θ_t (Fig. 4d)", name,
                           "no Θ_t", None))
    if im <= 1:
        out.append(_range_claim("φ(z_r) ≳ 0.4 (liquidlike) at Θ ≥ 2 Θ_t for √s Ga ≤ 1 "
                                "(Fig. 5a)", cond, high, _field("phi_r"), _error("phi_r"),
                                0.4, 1.0))
        claim = ("μ^t_b/μ_b away from 1 (outside 0.7–1.3) at Θ ≥ 2 Θ_t for √s Ga ≤ 1 "
                 "(Fig. 8a)")
        if high:
            ratios = [p["mu_t_b"] / p["mu_b"] for p in high]
            errors = [_err(p, "mu_t_b") / p["mu_b"] for p in high]
            outside = all(_within([r], [e], -math.inf, 0.7, strict=True)
                          or _within([r], [e], 1.3, math.inf, strict=True)
                          for r, e in zip(ratios, errors))
            out.append(Verdict(claim, name, _span(ratios, errors), outside))
        else:
            out.append(Verdict(claim, name, "no point", None))
    else:
        out.append(_range_claim("φ(z_r) < 0.4 (gaslike) for √s Ga > 1 (Fig. 5a)", cond,
                                usable, _field("phi_r"), _error("phi_r"), 0.0, 0.4))
        out.append(_range_claim("μ^t_b/μ_b close to 1 (0.7–1.3) for √s Ga > 1 (Fig. 8a)",
                                cond, high or usable, lambda p: p["mu_t_b"] / p["mu_b"],
                                lambda p: _err(p, "mu_t_b") / p["mu_b"], 0.7, 1.3))
    out.append(_range_claim("μ^c_b/μ_b close to 1 (0.7–1.3) for all conditions (Fig. 8b)",
                            cond, high or usable, lambda p: p["mu_c_b"] / p["mu_b"],
                            lambda p: _err(p, "mu_c_b") / p["mu_b"], 0.7, 1.3))
    if cond["s"] > 100:
        out.append(_range_claim("P^t_zz/P_zz(z_r) ≈ 1 (≥ 0.7) in saltation (Fig. 8c)", cond,
                                high or usable, _field("Pt_over_P_r"), _error("Pt_over_P_r"),
                                0.7, math.inf))
    else:
        out.append(_range_claim("P^t_zz/P_zz(z_r) ≪ 1 (≤ 0.3) in bedload (Fig. 8c)", cond,
                                high or usable, _field("Pt_over_P_r"), _error("Pt_over_P_r"),
                                0.0, 0.3))
    if not ladder:  # what its point does not reach, its ladder's points do
        return [v for v in out if v.holds is not None]
    return out + [_slope_claim(cond, usable)]


def _independence_claim(cond: dict, high: list[dict]) -> Verdict:
    claim = ("μ_b nearly independent of Θ: within ±0.1 of its mean over Θ ≥ 2 Θ_t "
             "(Fig. 3b's bars)")
    if len(high) < 2:
        return Verdict(claim, cond["condition"], "< 2 points at Θ ≥ 2 Θ_t", None)
    mean = float(np.mean([p["mu_b"] for p in high]))
    return _range_claim(claim, cond, high, _field("mu_b"), _error("mu_b"), mean - 0.1, mean + 0.1)


def _slope_claim(cond: dict, usable: list[dict]) -> Verdict:
    claim = "M = (Θ − Θ_t)/μ_b: the fit's slope × μ_b ≈ 1 (0.8–1.2)"
    fit = cond.get("threshold") or {}
    if "slope" not in fit or not usable:
        return Verdict(claim, cond["condition"], "no Θ_t fit", None)
    fitted = [p for p in usable if p["theta"] <= 0.5]
    mu = float(np.mean([p["mu_b"] for p in fitted or usable]))
    ratio, err = fit["slope"] * mu, fit["slope_err"] * mu
    return Verdict(claim, cond["condition"], f"{ratio:.3g} ± {err:.2g} (slope {fit['slope']:.3g}, "
                   f"μ_b {mu:.3g})", _within([ratio], [err], 0.8, 1.2))


def _restitution_claims(results: dict) -> list[Verdict]:
    """"The influence of e on bedload transport properties is very small": conditions that
    differ only in e, their Θ_t within two standard errors of each other."""
    out = []
    by_sga: dict = {}
    for cond in results["conditions"]:
        by_sga.setdefault((cond["s"], cond["Ga"]), []).append(cond)
    for (s, ga), conds in by_sga.items():
        conds = [c for c in conds if c.get("theta_t") is not None]
        if len({c["e"] for c in conds}) < 2 or s > 10:
            continue
        a, b = conds[0], conds[1]
        diff = a["theta_t"] - b["theta_t"]
        err = math.hypot(a["theta_t_err"] or 0.0, b["theta_t_err"] or 0.0)
        out.append(Verdict("e barely affects bedload: Θ_t at e = 0.9 and 0.01 equal (Sec. III)",
                           f"s={s:g}, Ga={ga:g}",
                           f"Θ_t {a['theta_t']:.3g} (e={a['e']:g}) − {b['theta_t']:.3g} "
                           f"(e={b['e']:g}) = {diff:.2g} ± {err:.2g}",
                           abs(diff) <= SIGMAS * err))
    return out


def _cell(p: dict, field: str) -> str:
    value, err = p.get(field), p.get(field + "_err")
    if value is None or not math.isfinite(value):
        return "–"
    return f"{value:.3g}" if err is None or not math.isfinite(err) else f"{value:.3g} ± {err:.2g}"


def _outcome(p: dict) -> str:
    died = [d for d in p["died_at"] if d is not None]
    if died:
        return "died at t = " + ", ".join(f"{d:.3g}" for d in died)
    return "steady" if p["steady"] else "not steady"


def point_table(results: dict) -> str:
    """Every point of every condition (seeds pooled) as Markdown: each seed's batches (what
    its error bars rest on: one batch gives none, two a rough one), the outcome, the fields the
    claims use, and z_r − the bed's top (`diagnostics.bed_top`: within a grain in bedload,
    many diameters up where a saltation interface went into the cloud)."""
    fields = ("M", "Q", "mu_b", "Q_r_over_Q", "phi_r", "tau_f_r", "Pt_over_P_r", "z_r_above_bed")
    lines = []
    for cond in results["conditions"]:
        lines += [f"**{cond['condition']}** (s = {cond['s']:g}, Ga = {cond['Ga']:g}, "
                  f"e = {cond['e']:g}, √s Ga = {impact_number(cond):.3g})", "",
                  "| Θ | L | seeds | averaged | batches | outcome | " + " | ".join(fields)
                  + " |", "|" + "---|" * (6 + len(fields))]
        for p in cond["points"]:
            live = p["steady"] or not any(d is not None for d in p["died_at"])
            cells = [_cell(p, f) if live else "–" for f in fields]
            lines.append(f"| {p['theta']:g} | {p['length']:g} | "
                         f"{','.join(str(s) for s in p['seeds'])} | {p['averaged']:.0f} | "
                         f"{','.join(str(b) for b in p['batches'])} | {_outcome(p)} | "
                         + " | ".join(cells) + " |")
        lines.append("")
    return "\n".join(lines)


def verdict_table(results: dict) -> str:
    """The verdicts as a Markdown table, with each condition's Θ_t first and every point
    after."""
    lines = ["| condition | √s Ga | Θ_t (M → 0) | measured cessation threshold (MODEL.md 8.4) "
             "| steady points |", "|---|---|---|---|---|"]
    for cond in results["conditions"]:
        source = threshold_source(results, cond) or cond
        t = source.get("theta_t")
        theta_t = "no fit" if t is None else f"{t:.3g} ± {source['theta_t_err']:.2g}"
        if source is not cond:
            theta_t += f" (of {source['condition']})"
        measured = measured_threshold(cond["s"], cond["Ga"])
        known = "none" if measured is None else f"{measured[0]:g}–{measured[1]:g} ({measured[2]})"
        lines.append(f"| {cond['condition']} | {impact_number(cond):.3g} | {theta_t} | {known} | "
                     f"{len(_usable(cond))} of {len(cond['points'])} |")
    lines += ["", "| claim | condition | ours | verdict |", "|---|---|---|---|"]
    lines += [f"| {v.claim} | {v.condition} | {v.value} | {v.mark} |" for v in verdicts(results)]
    hours = results.get("point_time_s", 0.0) / 3600.0
    timed = results.get("cpu_timed_runs", 0)
    cpu = (f"; CPU time of the {timed} runs timed, their beds' building included: "
           f"{results['cpu_time_s'] / 3600.0:.1f} h" if timed else "")
    return ("\n".join(lines) + f"\n\n## Points ({hours:.1f} h of point time in all{cpu})\n\n"
            + point_table(results))


# ---- figures ---------------------------------------------------------------------------------

def _style(cond: dict) -> dict:
    marker = "o" if cond["e"] >= 0.5 else "s"
    return dict(marker=marker, mfc="none" if cond["e"] < 0.5 else None, ls="none",
                label=f"{cond['condition']} (√s Ga = {impact_number(cond):.3g})")


def _bars_against_impact(ax, results, value, ylabel):
    """Fig. 3/8 style: each condition's mean over Θ ≥ 2 Θ_t, the bar its range over Θ."""
    for cond in results["conditions"]:
        pts = _high_stage(cond)
        if not pts:
            continue
        vals = np.array([value(cond, p) for p in pts])
        mid = float(np.mean(vals))
        bar = [[max(mid - vals.min(), 0.0)], [max(vals.max() - mid, 0.0)]]
        ax.errorbar([impact_number(cond)], [mid], yerr=bar,
                    capsize=3, **_style(cond))
    ax.set_xscale("log")
    ax.set_xlabel("√s Ga")
    ax.set_ylabel(ylabel)


def _against_stage(ax, results, value, error, ylabel, reference_only=True, x=None):
    for cond in results["conditions"]:
        if reference_only and (cond["s"], cond["Ga"]) not in REFERENCE:
            continue
        pts = [p for p in _usable(cond) if _stage(cond, p) is not None]
        if not pts:
            continue
        xs = [(_stage(cond, p) if x is None else x(cond, p)) for p in pts]
        ax.errorbar(xs, [value(cond, p) for p in pts], yerr=[error(cond, p) for p in pts],
                    capsize=2, **{**_style(cond), "ls": "-"})
    ax.set_xlabel("Θ/Θ_t" if x is None else "Θ")
    ax.set_ylabel(ylabel)


def _p3(cond, p):
    return property3_ratio(p, cond["theta_t"], cond.get("theta_t_err") or 0.0)


def _smooth(f: np.ndarray, bins: int = 5) -> np.ndarray:
    """Running mean over `bins` profile bins (0.1 d at the campaign's 0.02 d), for display."""
    return np.convolve(f, np.ones(bins) / bins, mode="same")


def _on(grid, z, f):
    """f(z) interpolated on `grid`, NaN outside z."""
    return np.interp(grid, z, f, left=np.nan, right=np.nan)


def _seed_stem(out: Path, cond: dict, p: dict, seed: int) -> Path:
    """Where seed `seed` of pooled point `p` keeps its files (+ .json, .npz; campaign.py)."""
    return out / "points" / cond["condition"] / f"theta{p['theta']:g}-L{p['length']:g}-seed{seed}"


def _profiles(out: Path, cond: dict, p: dict, grid: np.ndarray):
    """The point's profiles averaged over its seeds on `grid` (z − z_r), NaN outside each."""
    production, ratio = [], []
    for seed in p["seeds"]:
        stem = _seed_stem(out, cond, p, seed)
        npz, result = stem.with_name(stem.name + ".npz"), stem.with_name(stem.name + ".json")
        if not npz.exists():
            continue
        z_r = json.loads(result.read_text())["bagnold"]["z_r"]
        prof = np.load(npz)
        dz = prof["z"] - z_r
        production.append(_on(grid, dz, _smooth(prof["P_zz"] * prof["gamma_dot"])))
        made, lost = _smooth(prof["production_ii"]), _smooth(prof["coll_ii"])
        with np.errstate(divide="ignore", invalid="ignore"):
            ratio.append(_on(grid, dz, np.where(lost > 0, made / lost, np.nan)))
    if not production:
        return None
    with warnings.catch_warnings():  # heights no seed reaches stay NaN
        warnings.simplefilter("ignore", RuntimeWarning)
        return np.nanmean(production, axis=0), np.nanmean(ratio, axis=0)


def draw_figures(out, figures=None) -> list[Path]:
    """The paper's figures from campaign directory `out` into `figures` (default `out`):
    fig2_profiles, fig3_interface, fig4_trends, fig5a_phi_r, fig8_friction, M_excess (PNG), and
    domain_length where the campaign has a point on several domain lengths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out)
    figures = out if figures is None else Path(figures)
    figures.mkdir(parents=True, exist_ok=True)
    results = load(out)
    written = []

    def save(fig, name):
        for ax in fig.axes:
            if ax.get_legend_handles_labels()[0]:
                ax.legend(fontsize=6)
        fig.tight_layout()
        path = figures / f"{name}.png"
        fig.savefig(path, dpi=120)
        plt.close(fig)
        written.append(path)

    fig, axes = plt.subplots(1, 3, figsize=(13, 4))
    _bars_against_impact(axes[0], results, lambda c, p: p["Q_r_over_Q"], "Q_r/Q")
    _bars_against_impact(axes[1], results, lambda c, p: p["mu_b"], "μ_b")
    _bars_against_impact(axes[2], results, lambda c, p: _p3(c, p)[0], "−(τ − τ_t)/P_zx(z_r)")
    axes[2].axhline(1.0, color="k", lw=0.5)
    fig.suptitle("Fig. 3: Bagnold interface properties (bars: range over Θ ≥ 2 Θ_t)")
    save(fig, "fig3_interface")

    fig, axes = plt.subplots(2, 2, figsize=(10, 8))
    _against_stage(axes[0, 0], results, lambda c, p: p["Q_r_over_Q"],
                   lambda c, p: _err(p, "Q_r_over_Q"), "Q_r/Q")
    _against_stage(axes[0, 1], results, lambda c, p: p["mu_b"], lambda c, p: _err(p, "mu_b"),
                   "μ_b")
    _against_stage(axes[1, 0], results, lambda c, p: _p3(c, p)[0], lambda c, p: _p3(c, p)[1],
                   "−(τ − τ_t)/P_zx(z_r)")
    _against_stage(axes[1, 1], results, lambda c, p: p["tau_f_r"] / c["theta_t"],
                   lambda c, p: _err(p, "tau_f_r") / c["theta_t"], "τ_f(z_r)/τ_t",
                   x=lambda c, p: p["theta"])
    axes[1, 1].set_xscale("log")
    fig.suptitle("Fig. 4: trends of the reference regimes")
    save(fig, "fig4_trends")

    fig, ax = plt.subplots(figsize=(6, 4.5))
    _against_stage(ax, results, lambda c, p: p["phi_r"], lambda c, p: _err(p, "phi_r"), "φ(z_r)",
                   reference_only=False)
    ax.set_yscale("log")
    ax.set_xscale("log")
    ax.axhline(0.4, color="k", lw=0.5)
    fig.suptitle("Fig. 5(a): volume fraction at the Bagnold interface")
    save(fig, "fig5a_phi_r")

    fig, axes = plt.subplots(1, 3, figsize=(13, 4))
    _bars_against_impact(axes[0], results, lambda c, p: p["mu_t_b"] / p["mu_b"], "μ^t_b/μ_b")
    _bars_against_impact(axes[1], results, lambda c, p: p["mu_c_b"] / p["mu_b"], "μ^c_b/μ_b")
    _bars_against_impact(axes[2], results, lambda c, p: p["Pt_over_P_r"], "P^t_zz/P_zz (z_r)")
    axes[2].set_yscale("log")
    fig.suptitle("Fig. 8: friction and pressure ratios at z_r (bars: range over Θ ≥ 2 Θ_t)")
    save(fig, "fig8_friction")

    fig, ax = plt.subplots(figsize=(6, 4.5))
    for cond in results["conditions"]:
        pts, t = _usable(cond), cond.get("theta_t")
        if not pts or t is None:
            continue
        excess = np.array([p["theta"] - t for p in pts])
        line = ax.errorbar(excess, [p["M"] for p in pts], yerr=[_err(p, "M") for p in pts],
                           capsize=2, **_style(cond))
        mu = float(np.mean([p["mu_b"] for p in pts]))
        grid = np.linspace(0.0, excess.max(), 20)
        ax.plot(grid, grid / mu, color=line[0].get_color(), lw=0.8)
    ax.set_xlabel("Θ − Θ_t")
    ax.set_ylabel("M (ρ_p d)")
    fig.suptitle("M against Θ − Θ_t; lines: slope 1/μ_b")
    save(fig, "M_excess")

    grid = np.linspace(-3.0, 10.0, 261)
    fig, axes = plt.subplots(2, 2, figsize=(10, 8))
    fitted = {(c["s"], c["Ga"], c["e"]) for c in results["conditions"]
              if c.get("theta_t") is not None}
    for cond in results["conditions"]:
        pts = _usable(cond)
        if (cond["s"], cond["Ga"]) not in REFERENCE or not pts:
            continue
        if cond.get("theta_t") is None and (cond["s"], cond["Ga"], cond["e"]) in fitted:
            continue  # a single stage beside its (s, Ga, e)'s ladder (the domain check)
        staged = [p for p in pts if _stage(cond, p) is not None]
        # a regime whose Θ_t is not fitted yet shows its lowest stage, labelled by Θ alone
        low = (min(staged, key=lambda p: abs(_stage(cond, p) - 2.0)) if staged
               else min(pts, key=lambda p: p["theta"]))
        high = max(pts, key=lambda p: p["theta"])
        for col, p in enumerate((low, high) if high is not low else (low,)):
            prof = _profiles(out, cond, p, grid)
            if prof is None:
                continue
            stage = _stage(cond, p)
            label = (f"{cond['condition']}, Θ/Θ_t = {stage:.2g}" if stage is not None
                     else f"{cond['condition']}, Θ = {p['theta']:g} (no Θ_t fit yet)")
            axes[0, col].plot(grid, prof[0], label=label)
            axes[1, col].plot(grid, prof[1], label=label)
    for col, what in enumerate(("low stage (≈ 2 Θ_t)", "highest stage")):
        axes[0, col].set_title(what)
        axes[0, col].set_ylabel("P_zz γ̇")
        axes[1, col].set_ylabel("−P_zx γ̇ / Γ^coll_ii")
        axes[1, col].set_yscale("log")
        axes[1, col].axhline(1.0, color="k", lw=0.5)
        for row in range(2):
            axes[row, col].set_xlabel("z − z_r (d)")
            axes[row, col].axvline(0.0, color="k", lw=0.5)
    fig.suptitle("Fig. 2: fluctuation-energy profiles of the reference regimes")
    save(fig, "fig2_profiles")

    several = _on_several_lengths(results)
    if several:
        fig, axes = plt.subplots(1, 4, figsize=(15, 3.8))
        for (s, ga, e, theta), by_length in several.items():
            label = f"s = {s:g}, Ga = {ga:g}, e = {e:g}, Θ = {theta:g}"
            lengths = [length for length, _ in by_length]
            for ax, field in zip(axes, DOMAIN_PANELS):
                line = ax.errorbar(lengths, [p[field] for _, (_, p) in by_length],
                                   yerr=[_err(p, field) for _, (_, p) in by_length], capsize=3,
                                   marker="o", label=label if ax is axes[0] else None)
                seeds = [(length, value) for length, (cond, p) in by_length
                         for value in _seed_values(out, cond, p, field)]
                ax.plot(*zip(*seeds), ls="none", marker=".", ms=4, alpha=0.6,
                        color=line[0].get_color())
        for ax, field in zip(axes, DOMAIN_PANELS):
            ax.set_xscale("log")
            ax.set_xlabel("L (d)")
            ax.set_ylabel(DOMAIN_PANELS[field])
        fig.suptitle("The same point on several domain lengths (bars: pooled errors; dots: seeds)")
        save(fig, "domain_length")
    return written


DOMAIN_PANELS = {"Q": "Q (ρ_p d √(g̃ d))", "M": "M (ρ_p d)", "vx_bar": "v̄_x (√(g̃ d))",
                 "mu_b": "μ_b"}
"""The fields the domain-length figure draws against L."""


def _seed_values(out: Path, cond: dict, p: dict, field: str) -> list[float]:
    """Each seed's own value of `field` (its point file's Bagnold fields) of pooled point `p`."""
    values = []
    for seed in p["seeds"]:
        stem = _seed_stem(out, cond, p, seed)
        path = stem.with_name(stem.name + ".json")
        bagnold = json.loads(path.read_text()).get("bagnold") if path.exists() else None
        if bagnold:
            values.append(bagnold[field])
    return values
