"""Figures a person would rather look at than read (matplotlib, headless-safe)."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.collections import EllipseCollection  # noqa: E402

from .fields import volume_fraction  # noqa: E402

__all__ = ["bed"]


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
