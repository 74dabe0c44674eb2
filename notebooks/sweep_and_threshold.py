# ---
# jupyter:
#   jupytext:
#     formats: py:percent
# ---

# %% [markdown]
# # Sweeps, the transport threshold and how far a gradient can be trusted
#
# Turbulent bedload (s = 2.65, Ga = 20). A ladder of Shields numbers with several seeds runs as
# one vmapped program (`js.sweep`); `js.threshold` extrapolates M(Θ) to M = 0; `js.sensitivity`
# differentiates Q and M through the simulation and measures, horizon by horizon, whether the
# seeds' mean gradient still agrees with a finite difference of the seeds' mean. `SMOKE=1`
# shrinks everything (CI runs it so); the full size writes its figures and numbers to
# docs/figures/ (≈ 30 min on a 2-core laptop; L = 60 d, 762 grains per run).

# %%
import json
import os
import tempfile
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np

import jaxsed as js

SMOKE = os.environ.get("SMOKE", "0") == "1"
if SMOKE:
    # the shapes of tests/test_cli.py's tiny sweep: the suite compiles the batch program once
    LENGTH, LAYERS, THETAS, SEEDS = 10.0, 3, [0.2, 0.3, 0.4], [0]
    SPINUP, DURATION, AVERAGE = 0.1, 0.3, None
    OUT = Path(tempfile.mkdtemp())
else:
    LENGTH, LAYERS, THETAS, SEEDS = 60.0, 12.7, [0.07, 0.09, 0.12, 0.15, 0.2], [0, 1]
    SPINUP, DURATION, AVERAGE = 10.0, 30.0, 20.0
    HORIZONS, GRAD_SEEDS = [0.05, 0.2, 0.5, 1.0, 2.0], [0, 1, 2, 3]
    OUT = Path(__file__).resolve().parent.parent / "docs" / "figures"
OUT.mkdir(parents=True, exist_ok=True)
scene = js.presets.get("turbulent-bedload", length=LENGTH, bed_layers=LAYERS)
numerics = js.Numerics()

# %% [markdown]
# ## 1. The sweep: every (Θ, seed) in one program
# Members share their shapes (neighbour table, fluid grid, profile bins) and one time step.
# Each spins up with a light fluid, then runs with the model's inertia; the profiles are
# averaged over the last `AVERAGE` time units. A member that fails or whose transport dies is
# reported, the others go on.

# %%
res = js.sweep(scene, numerics, theta=THETAS, seeds=SEEDS, spinup=SPINUP, duration=DURATION,
               average=AVERAGE, save_every=1.0 if not SMOKE else 0.1)
print(f"{res.size} members, {res.wall_time:.0f} s, "
      f"{res.particle_steps_per_second:.3g} particle-steps/s")
for i in range(res.size):
    print(f"Θ = {res.params['theta'][i]:.3f} seed {res.params['seed'][i]}: "
          f"M = {res.bagnold.M[i]:.4f}, μ_b = {res.bagnold.mu_b[i]:.3f}, "
          f"Q_r/Q = {res.bagnold.Q_r_over_Q[i]:.3f}, status {res.status[i]}, "
          f"alive {res.alive[i]}")
print("\n".join(res.problems()) or "no problems")

# %% [markdown]
# ## 2. The threshold
# M ≈ (Θ − Θ_t)/μ_b (MODEL.md 7.6): a straight line through the members, with the error of a
# point from the seed-to-seed scatter.

# %%
fit = js.threshold(res)
print(f"Θ_t = {fit.theta_t:.4f} ± {fit.theta_t_err:.4f}, slope = {fit.slope:.3f} ± "
      f"{fit.slope_err:.3f} (1/slope = {fit.mu_b_estimate:.3f}), errors from {fit.errors_from},"
      f" χ²_red = {fit.chi2_reduced:.2f}, rejected: {fit.rejected}")
fig = js.plot.sweep(res, fit)
fig.savefig(OUT / "sweep_turbulent_bedload.png", dpi=120)

# %% [markdown]
# ## 3. Gradients through the simulation, and their horizon
# d Q/dΘ and d M/dΘ by reverse mode through the run. Granular flow is chaotic: the gradient of
# one trajectory grows like exp(λ t) while the response of the mean stays finite. For each
# horizon the seeds' mean gradient is compared with a central difference (±2 %) of the seeds'
# mean diagnostic; `horizon` is the longest one up to which they agree.

# %% (the smoke run stops before this cell: a gradient program takes ≈ 30 s to compile)
def gradient_horizons():
    grad_scene = scene.replace(theta=THETAS[len(THETAS) // 2], length=20.0)  # a 20 d bed
    reports = {}
    for of in ("Q", "M"):
        sens = js.sensitivity(grad_scene, numerics, wrt=("theta",), of=of, horizon=0.02,
                              horizons=HORIZONS, seeds=GRAD_SEEDS, spinup=SPINUP)
        reports[of] = sens
        print(f"d{of}/dΘ = {sens.gradient['theta']:.4g} ± {sens.gradient_err['theta']:.2g} "
              f"trusted up to horizon {sens.horizon:g} ({sens.trusted})")
        for row in sens.table:
            print("   ", {k: (round(v, 5) if isinstance(v, float) else v)
                         for k, v in row.items()})
    return reports


reports = {} if SMOKE else gradient_horizons()

# %%
def plot_horizons(reports):
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8), constrained_layout=True)
    for ax, (of, sens) in zip(axes, reports.items()):
        h = np.asarray([r["horizon"] for r in sens.table])
        ax.errorbar(h, [r["grad_theta"] for r in sens.table],
                    [r["grad_theta_err"] for r in sens.table], fmt="o-", label="AD, seeds' mean")
        ax.errorbar(h, [r["fd_theta"] for r in sens.table],
                    [r["fd_theta_err"] for r in sens.table], fmt="s--",
                    label="finite difference of the mean")
        ax.plot(h, [r["grad_theta_norm"] for r in sens.table], "k:", label="mean |AD| per seed")
        ax.axvline(sens.horizon, color="0.6", lw=0.8, label="trusted horizon")
        ax.set_xscale("log")
        ax.set_yscale("symlog", linthresh=1e-2)
        ax.set_xlabel(r"horizon / $\sqrt{d/\tilde g}$")
        ax.set_ylabel(rf"d{of}/dΘ")
        ax.legend(fontsize=7)
    fig.savefig(OUT / "gradient_horizon.png", dpi=120)


if reports:
    plot_horizons(reports)
    summary = dict(threshold=fit.to_dict(),
                   sensitivity={of: dict(gradient=s.gradient, horizon=s.horizon,
                                         trusted=s.trusted, table=s.table)
                                for of, s in reports.items()},
                   sweep=dict(wall_time=res.wall_time,
                              particle_steps_per_second=res.particle_steps_per_second,
                              theta=res.params["theta"].tolist(),
                              seed=res.params["seed"].tolist(), M=res.bagnold.M.tolist(),
                              mu_b=res.bagnold.mu_b.tolist(),
                              Q_r_over_Q=res.bagnold.Q_r_over_Q.tolist(),
                              status=res.status.tolist(), alive=res.alive.tolist()))
    (OUT / "sweep_and_threshold.json").write_text(json.dumps(summary, indent=1, default=float))
