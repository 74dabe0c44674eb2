"""Figures a person would rather look at than read (matplotlib; its backend is left to the user:
on a machine without a display matplotlib falls back to Agg by itself)."""

from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.collections import EllipseCollection

from .diagnostics import window_integral
from .fields import volume_fraction

__all__ = ["bed", "profiles", "sweep"]


def bed(state, length: float, samples: dict | None = None, window: float = 40.0):
    """Three panels: a snapshot of the grains (glued grey, mobile coloured by speed), the volume
    fraction profile φ(z) with the fluid velocity u_x(z) when there is a fluid, and against time
    the transport rate Q (with a fluid) or the kinetic energy per grain (dry)."""
    p = state.particles
    x, z, d = (np.asarray(a, np.float64) for a in (p.x, p.z, p.diameter))
    speed = np.hypot(np.asarray(p.vx), np.asarray(p.vz))
    fixed = np.asarray(p.fixed)
    fig = plt.figure(figsize=(12, 4.2), constrained_layout=True)
    grid = fig.add_gridspec(1, 4)
    ax = fig.add_subplot(grid[0, :2])
    shown = x < min(window, length)
    circles = EllipseCollection(d[shown], d[shown], np.zeros(shown.sum()), units="xy",
                                offsets=np.column_stack([x[shown], z[shown]]),
                                offset_transform=ax.transData,
                                cmap=plt.get_cmap("viridis").with_extremes(bad="0.6"),
                                edgecolors="k", linewidths=0.2)
    circles.set_array(np.where(fixed[shown], np.nan, speed[shown]))
    ax.add_collection(circles)
    ax.set_xlim(0, min(window, length))
    ax.set_ylim(0, max(z.max() + 2, 5))
    ax.set_aspect("equal")
    ax.set_xlabel("x / d")
    ax.set_ylabel("z / d")
    ax.set_title(f"grains (first {min(window, length):g} d of {length:g} d; glued grey)")
    fig.colorbar(circles, ax=ax, label=r"speed / $\sqrt{\tilde g d}$", shrink=0.8)

    ax = fig.add_subplot(grid[0, 2])
    zc, phi = (np.asarray(a) for a in volume_fraction(state, length, dz=0.05))
    ax.plot(phi, zc, lw=1)
    ax.axvline(0.58, color="0.5", ls=":", lw=1, label="quasistatic bed 0.58")
    ax.set_xlabel(r"volume fraction $\phi$")
    ax.set_ylabel("z / d")
    ax.set_xlim(0, 0.8)
    top = max(z.max() + 2, 5)
    ax.set_ylim(0, top)
    ax.set_title(r"$\phi(z)$, $\Delta z$ = 0.05 d")
    if state.fluid is not None:
        fluid = ax.twiny()
        centres = state.fluid.grid.centres
        shown = centres < top
        fluid.plot(np.asarray(state.fluid.u)[shown], centres[shown], color="C3", lw=1)
        fluid.set_xlabel(r"fluid $u_x$ / $\sqrt{\tilde g d}$", color="C3")
        fluid.tick_params(axis="x", colors="C3")
    ax.legend(loc="upper right", fontsize=8)

    ax = fig.add_subplot(grid[0, 3])
    has_samples = samples is not None and len(samples["t"])
    if state.fluid is not None:
        if has_samples:
            ax.plot(samples["t"], samples["Q"], marker=".")
        ax.set_ylabel(r"transport rate Q / $\rho_p d \sqrt{\tilde g d}$")
        ax.set_title("transport rate")
    else:
        if has_samples:
            ax.semilogy(samples["t"], np.maximum(samples["kinetic_energy"], 1e-16), marker=".")
        ax.set_ylabel(r"kinetic energy per grain / $\bar m \tilde g d$")
        ax.set_title("kinetic energy")
    ax.set_xlabel(r"t / $\sqrt{d/\tilde g}$")
    return fig


def profiles(prof, bag, below: float = 4.0, above: float | None = None):
    """The seed paper's Fig. 1 layout against z − z_r (z_r dashed): Q_{>z}/Q, μ = −P_zx/P_zz and
    −P_zx/τ, then φ, ⟨v_x⟩ with the fluid u_x, and the stress balance (τ_f − P_zx)/τ with τ_f
    from the fluid solution. `below`/`above` (d) frame the plot around z_r (above: up to where
    φ falls below 1e-4)."""
    z, phi, h = (np.asarray(a, np.float64) for a in (prof.z, prof.phi, prof.dz))
    z_r = float(bag.z_r)
    tau = float(bag.tau_f_r) - float(np.interp(z_r, z, np.asarray(prof.P_zx)))  # = Θ
    flux = phi * np.asarray(prof.vx) * h
    q_above = np.cumsum(flux[::-1])[::-1] - 0.5 * flux
    Q = float(bag.Q)
    if above is None:
        holding = z[phi > 1e-4]
        above = max(float(holding.max()) - z_r, 2.0) if holding.size else 10.0
    shown = (z > z_r - below) & (z < z_r + above)
    rel = z[shown] - z_r
    fig, axes = plt.subplots(2, 3, figsize=(12, 7.5), sharey=True, constrained_layout=True)

    def panel(ax, values, xlabel, title, **kwargs):
        ax.plot(np.asarray(values)[shown], rel, lw=1.2, **kwargs)
        ax.axhline(0.0, color="k", ls="--", lw=0.8)
        ax.set_xlabel(xlabel)
        ax.set_title(title, fontsize=10)

    panel(axes[0, 0], q_above / Q if Q else 0 * z, r"$Q_{>z}/Q$", "transport above z")
    axes[0, 0].set_xlim(-0.05, 1.1)
    axes[0, 0].set_ylabel(r"$(z - z_r)$ / d")
    mu = np.where(np.asarray(prof.P_zz) > 1e-6, np.asarray(prof.mu), np.nan)
    panel(axes[0, 1], mu, r"$\mu = -P_{zx}/P_{zz}$",
          rf"friction: $\mu_b$ = {float(bag.mu_b):.3f} at $z_r$")
    axes[0, 1].set_xlim(0, 1.5)
    panel(axes[0, 2], -np.asarray(prof.P_zx) / tau, r"$-P_{zx}/\tau$", "particle shear stress")
    panel(axes[1, 0], phi, r"volume fraction $\phi$",
          rf"$\phi(z_r)$ = {float(bag.phi_r):.3f}", color="0.7", label="bins (grain centres)")
    mean = np.asarray(window_integral(prof, prof.phi, 1.0))  # over 1 d: the mean
    axes[1, 0].plot(mean[shown], rel, lw=1.5, color="C0", label="mean over 1 d")
    axes[1, 0].legend(fontsize=8)
    axes[1, 0].set_ylabel(r"$(z - z_r)$ / d")
    panel(axes[1, 1], np.where(phi > 1e-6, np.asarray(prof.vx), np.nan),
          r"velocity / $\sqrt{\tilde g d}$", "grains and fluid",
          label=r"grains $\langle v_x \rangle$")
    axes[1, 1].plot(np.asarray(prof.ux)[shown], rel, lw=1.2, color="C3", label=r"fluid $u_x$")
    axes[1, 1].legend(fontsize=8)
    total = (np.asarray(prof.tau_f_fluid) - np.asarray(prof.P_zx)) / tau
    panel(axes[1, 2], total, r"$(\tau_f - P_{zx})/\tau$", "momentum balance (1 when steady)")
    axes[1, 2].plot(np.asarray(prof.tau_f_fluid)[shown] / tau, rel, lw=1, color="C3",
                    label=r"$\tau_f/\tau$ (fluid)")
    axes[1, 2].legend(fontsize=8)
    fig.suptitle(rf"time-averaged profiles ({int(prof.n_samples)} samples); $z_r$ = {z_r:.2f} d, "
                 rf"Q = {Q:.4g}, $Q_r/Q$ = {float(bag.Q_r_over_Q):.3f}, M = {float(bag.M):.4g}")
    return fig


def sweep(res, fit=None):
    """The seed paper's Fig. 4 layout against Θ/Θ_t — μ_b, Q_r/Q and −(τ − τ_t)/P_zx(z_r) —
    plus M(Θ) with the threshold line. One marker per member (hollow: rejected by the fit; the
    axes are scaled to the members used, so a rejected member far off is not drawn), the seeds'
    mean per Θ as a line. Without `fit`, Θ is not rescaled."""
    theta = np.asarray(res.params["theta"], np.float64)
    bag = res.bagnold
    theta_t = fit.theta_t if fit is not None else None
    x = theta / theta_t if theta_t else theta
    xlabel = r"$\Theta/\Theta_t$" if theta_t else r"$\Theta$"
    used = np.zeros(theta.size, bool)
    if fit is not None:
        used[fit.used] = True
    else:
        used = (np.asarray(res.status) == 0) & np.asarray(res.alive)
    P_zx = np.asarray(bag.tau_f_r) - theta  # τ_f(z_r) = τ + P_zx(z_r)
    tau_t = theta_t if theta_t else 0.0
    series = [(np.asarray(bag.mu_b), r"$\mu_b$", "Bagnold friction", (0.5, 0.9)),
              (np.asarray(bag.Q_r_over_Q), r"$Q_r/Q$", "transport above $z_r$", (0.8, 1.0)),
              (-(theta - tau_t) / np.where(P_zx != 0, P_zx, np.nan),
               r"$-(\tau-\tau_t)/P_{zx}(z_r)$", "Bagnold's relation", (1.0, 1.0)),
              (np.asarray(bag.M), r"$M/(\rho_p d)$", "transported mass", None)]
    fig, axes = plt.subplots(1, 4, figsize=(15, 3.8), constrained_layout=True)
    for ax, (values, ylabel, title, band) in zip(axes, series):
        ax.scatter(x[used], values[used], s=18, color="C0", label="member")
        if (~used).any():
            ax.scatter(x[~used], values[~used], s=18, facecolors="none", edgecolors="C3",
                       label="rejected")
        levels = np.unique(x[used])
        means = [np.nanmean(values[used][x[used] == v]) for v in levels]
        ax.plot(levels, means, color="C0", lw=1)
        if band is not None:
            ax.axhspan(band[0] - 0.005, band[1] + 0.005, color="0.85", zorder=0,
                       label="paper range")
        shown = values[used][np.isfinite(values[used])]
        if shown.size:  # scaled to the members used: a rejected member's value may be anything
            lo, hi = float(shown.min()), float(shown.max())
            if band is not None:
                lo, hi = min(lo, band[0]), max(hi, band[1])
            pad = 0.1 * (hi - lo) if hi > lo else 0.1 * max(abs(hi), 1e-3)
            ax.set_ylim(lo - pad, hi + pad)
        ax.set_xlabel(xlabel)
        ax.set_ylabel(ylabel)
        ax.set_title(title)
    if fit is not None:
        line = np.linspace(min(fit.theta_t, theta.min()), theta.max(), 50)
        axes[3].plot(line / fit.theta_t, fit.slope * (line - fit.theta_t), "k--", lw=1,
                     label=rf"fit: $\Theta_t$ = {fit.theta_t:.4f} ± {fit.theta_t_err:.4f}")
        axes[3].axhline(0, color="0.6", lw=0.5)
    axes[0].legend(fontsize=7, loc="best")
    axes[3].legend(fontsize=7, loc="best")
    fig.suptitle(f"sweep: s={float(res.scene.s):g}, Ga={float(res.scene.Ga):g}, "
                 f"L={res.scene.length:g} d, {res.size} members")
    return fig
