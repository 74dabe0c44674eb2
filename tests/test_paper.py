"""The paper's claims against a campaign's results, and the figures drawn from them."""

import json

import numpy as np
import pytest

from jaxsed import paper


def _point(theta, **fields):
    base = dict(theta=theta, length=300.0, seeds=[0], steady=True, died_at=[None], averaged=200.0,
                batches=[5], Q_r_over_Q=0.9, mu_b=0.7, mu_t_b=0.7, mu_c_b=0.7, phi_r=0.05,
                Pt_over_P_r=0.1, M=(theta - 0.05) / 0.7, Q=0.5, z_r=10.0)
    base.update(fields)
    base.setdefault("tau_f_r", 0.05)
    out = dict(base)
    for f in list(base):
        if f not in ("theta", "length", "seeds", "steady", "died_at", "averaged", "batches"):
            out[f + "_err"] = 0.005
    return out


def _results(points, s=2.65, Ga=20.0, e=0.9, name="bedload"):
    return dict(conditions=[dict(condition=name, s=s, Ga=Ga, e=e, theta_t=0.05, theta_t_err=0.002,
                                 threshold=dict(theta_t=0.05, theta_t_err=0.002, slope=1 / 0.7,
                                                slope_err=0.05),
                                 points=points)])


def _verdict(results, start):
    (v,) = [v for v in paper.verdicts(results) if v.claim.startswith(start)]
    return v


def test_property3_ratio_and_its_error():
    p = _point(0.2, tau_f_r=0.06)
    ratio, err = paper.property3_ratio(p, 0.05, 0.002)
    assert ratio == pytest.approx((0.2 - 0.05) / (0.2 - 0.06))
    assert err == pytest.approx(np.hypot(0.002 / 0.14, ratio * 0.005 / 0.14))


def test_a_value_beyond_two_errors_of_the_range_fails_and_one_within_holds():
    ok = _results([_point(0.1), _point(0.15, mu_b=0.91)])  # 0.91 − 2 × 0.005 ≤ 0.9
    assert _verdict(ok, "μ_b between").holds is True
    bad = _results([_point(0.1), _point(0.15, mu_b=0.95)])
    assert _verdict(bad, "μ_b between").holds is False


def test_property3_at_high_stages_only_and_not_steady_points_left_out():
    points = [_point(0.07, tau_f_r=0.069),  # Θ/Θ_t = 1.4: not a high stage (its ratio is 20)
              _point(0.15), _point(0.3),  # τ_f(z_r) = Θ_t: the ratio is exactly 1
              _point(0.4, steady=False, tau_f_r=0.35)]
    v = _verdict(_results(points), "−(τ − τ_t)/P_zx(z_r) ≈ 1")
    assert v.holds is True and "(2 Θ)" in v.value


def test_viscous_bedload_claims_and_missing_threshold():
    points = [_point(0.6, phi_r=0.45, mu_t_b=0.3, tau_f_r=0.3),
              _point(0.9, phi_r=0.5, mu_t_b=0.35, tau_f_r=0.45)]
    res = _results(points, Ga=0.1)
    assert _verdict(res, "φ(z_r) ≳ 0.4").holds is True
    assert _verdict(res, "μ^t_b/μ_b away from 1").holds is True
    # τ_f(z_r) = 0.3, 0.45 ≫ Θ_t: (Θ − Θ_t)/(Θ − τ_f) = 1.83, 1.89, beyond 1 by ≫ 2 errors
    assert _verdict(res, "τ_f(z_r) > τ_t beyond").holds is True
    res["conditions"][0]["points"][0]["tau_f_r"] = 0.05  # τ_f = Θ_t: the ratio is 1
    assert _verdict(res, "τ_f(z_r) > τ_t beyond").holds is False
    res["conditions"][0]["theta_t"] = None
    assert _verdict(res, "τ_f(z_r) ≈ τ_t").holds is None


def test_restitution_claim_compares_the_two_thresholds():
    a = _results([_point(0.1)])["conditions"][0]
    b = dict(_results([_point(0.1)], e=0.01, name="lubricated")["conditions"][0], theta_t=0.07)
    (v,) = [v for v in paper.verdicts(dict(conditions=[a, b])) if v.claim.startswith("e barely")]
    assert v.holds is False  # 0.02 apart, error 0.0028


def test_draw_figures_and_table_from_a_campaign_directory(tmp_path):
    res = _results([_point(0.1), _point(0.2), _point(0.3)])
    (tmp_path / "results.json").write_text(json.dumps(res))
    folder = tmp_path / "points" / "bedload"
    folder.mkdir(parents=True)
    z = np.arange(0.0, 30.0, 0.02)
    for theta in (0.1, 0.2, 0.3):
        stem = folder / f"theta{theta:g}-L300-seed0"
        stem.with_name(stem.name + ".json").write_text(json.dumps({"bagnold": {"z_r": 10.0}}))
        bump = np.exp(-((z - 10.0) ** 2))
        np.savez(stem.with_name(stem.name + ".npz"), z=z, P_zz=1 - bump, gamma_dot=bump,
                 production_ii=bump, coll_ii=bump + 0.1)
    written = paper.draw_figures(tmp_path)
    assert sorted(p.name for p in written) == sorted(
        ["fig2_profiles.png", "fig3_interface.png", "fig4_trends.png", "fig5a_phi_r.png",
         "fig8_friction.png", "M_excess.png"])
    assert all(p.stat().st_size > 10_000 for p in written)
    table = paper.verdict_table(res)
    assert "| bedload | 32.6 | 0.05 ± 0.002 | 0.02–0.05 (turbulent bedload" in table
    assert "| 0.2 | 300 | 0 | 200 | 5 | steady | 0.214 ± 0.005 |" in table  # M = (Θ − 0.05)/0.7


def test_theta_t_is_set_beside_the_measured_cessation_threshold():
    """Θ_t = 0.05 ± 0.002 at Ga = 20 lies in water's measured 0.02–0.05; 0.07 ± 0.005 does not
    (0.06 at two errors); Mars-like viscous saltation has no measurement to compare with."""
    results = _results([_point(0.2)])
    assert _verdict(results, "Θ_t agrees").holds is True
    results["conditions"][0]["theta_t"] = 0.07
    results["conditions"][0]["theta_t_err"] = 0.005
    v = _verdict(results, "Θ_t agrees")
    assert v.holds is False and "0.07 ± 0.005 against 0.02–0.05" in v.value
    assert _verdict(_results([_point(0.2)], s=2000.0, Ga=0.5), "Θ_t agrees").holds is None
    assert paper.measured_threshold(2.65, 0.1)[:2] == (0.1, 0.2)
    assert paper.measured_threshold(2.65, 5.0) is None


def test_domain_claim_compares_the_same_point_on_two_lengths():
    short = _results([_point(0.2)])["conditions"][0]
    long = dict(_results([dict(_point(0.2, M=0.3), length=1181.0)],
                         name="long")["conditions"][0], theta_t=None)
    (v,) = [v for v in paper.verdicts(dict(conditions=[short, long]))
            if v.claim.startswith("the domain")]
    assert v.holds is False and "M 0.214 / 0.3" in v.value  # 0.086 apart, error 0.007
    long["points"][0]["M"] = 0.215
    (v,) = [v for v in paper.verdicts(dict(conditions=[short, long]))
            if v.claim.startswith("the domain")]
    assert v.holds is True
    # a third length between them is listed; the verdict stays the extremes'
    mid = dict(_results([dict(_point(0.2, M=0.5), length=600.0)], name="mid")["conditions"][0])
    (v,) = [v for v in paper.verdicts(dict(conditions=[short, mid, long]))
            if v.claim.startswith("the domain")]
    assert v.holds is True and "L = 300 / 600 / 1181 d" in v.claim
    assert "M 0.214 / 0.5 / 0.215" in v.value


def test_domain_length_figure_draws_the_same_point_on_three_lengths(tmp_path):
    """Pooled values with their errors and each seed's own against L; no figure without a
    point on two lengths."""
    conditions = []
    for name, length, seeds in (("short", 300.0, [0, 1]), ("mid", 600.0, [0]),
                                ("long", 1181.0, [0])):
        point = dict(_point(0.2, vx_bar=2.0, Q=0.35 + length * 3e-5), length=length, seeds=seeds)
        conditions.append(dict(_results([point], name=name)["conditions"][0]))
        folder = tmp_path / "points" / name
        folder.mkdir(parents=True)
        for seed in seeds:
            bagnold = {f: point[f] + 0.01 * seed for f in ("Q", "M", "vx_bar", "mu_b")}
            (folder / f"theta0.2-L{length:g}-seed{seed}.json").write_text(
                json.dumps({"bagnold": bagnold}))
    (tmp_path / "results.json").write_text(json.dumps(dict(conditions=conditions)))
    written = {p.name: p for p in paper.draw_figures(tmp_path)}
    assert written["domain_length.png"].stat().st_size > 10_000
    (tmp_path / "results.json").write_text(json.dumps(dict(conditions=conditions[:1])))
    one_length = {p.name for p in paper.draw_figures(tmp_path, tmp_path / "one")}
    assert "domain_length.png" not in one_length and "fig3_interface.png" in one_length


def test_a_one_stage_domain_check_takes_its_ladders_threshold_and_no_ladder_claims():
    """A condition with one Θ and no fit (a domain check on another L) is judged with the Θ_t
    of the condition with its s, Ga and e that has one; the claims only a ladder checks (Θ_t
    against the measured one, μ_b's Θ-independence, M's slope) and those its point does not
    reach (τ_f(z_r) ≈ τ_t at Θ ≤ 2 Θ_t) are not repeated for it. A ladder without a fit of its
    own borrows nothing."""
    ladder = _results([_point(0.1), _point(0.2), _point(0.3)])["conditions"][0]
    check = dict(_results([dict(_point(0.2, tau_f_r=0.1), length=1181.0)],
                          name="bedload-L1181")["conditions"][0], theta_t=None,
                 theta_t_err=None, threshold={"error": "one stage"})
    results = dict(conditions=[ladder, check])
    assert paper.threshold_source(results, check) is ladder
    theirs = [v for v in paper.verdicts(results) if v.condition.startswith("bedload-L1181")]
    assert {v.condition for v in theirs} == {"bedload-L1181 (Θ_t of bedload)"}
    claims = [v.claim for v in theirs]
    assert not any(c.startswith(("Θ_t agrees", "μ_b nearly", "M = ")) for c in claims)
    (p3,) = [v for v in theirs if v.claim.startswith("−(τ − τ_t)/P_zx(z_r) ≈ 1")]
    assert p3.value.startswith("1.5 ±") and p3.holds is False  # (0.2 − 0.05)/(0.2 − 0.1)
    assert len(theirs) == 7 and all(v.holds is not None for v in theirs)
    assert "| bedload-L1181 | 32.6 | 0.05 ± 0.002 (of bedload) |" in paper.verdict_table(results)
    unfitted = dict(ladder, condition="other", theta_t=None, theta_t_err=None)
    assert paper.threshold_source(dict(conditions=[ladder, unfitted]), unfitted) is None


def test_the_paper_campaigns_results_lie_where_the_api_says():
    """shared/API.md §7: the paper's campaign is at docs/reproduction/results.json (a link to
    the campaign folder's own, which `figures.py` rewrites), in the documented shape."""
    from pathlib import Path

    results = json.loads((Path(__file__).parents[1] / "docs" / "reproduction"
                          / "results.json").read_text())
    keys = {"theta", "length", "seeds", "averaged", "steady", "mu_b", "mu_b_err", "Q", "Q_err",
            "M", "M_err", "Q_r_over_Q", "Q_r_over_Q_err", "phi_r", "tau_f_r", "P_zx_r", "vx_bar",
            "vx_bar_err", "z_r", "mu_t_b", "mu_c_b", "Pt_over_P_r"}
    assert len(results["conditions"]) >= 6
    for condition in results["conditions"]:
        assert {"s", "Ga", "e", "theta_t", "theta_t_err", "points"} <= set(condition)
        for point in condition["points"]:
            assert keys <= set(point), keys - set(point)


def test_the_point_table_says_how_many_batches_each_seeds_errors_rest_on():
    table = paper.point_table(_results([_point(0.2, seeds=[0, 1], batches=[2, 1])]))
    header, _, row = table.splitlines()[2:5]
    assert header.startswith("| Θ | L | seeds | averaged | batches | outcome |")
    assert row.startswith("| 0.2 | 300 | 0,1 | 200 | 2,1 | steady |"), row
