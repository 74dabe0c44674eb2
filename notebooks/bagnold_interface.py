# ---
# jupyter:
#   jupytext:
#     formats: py:percent
# ---

# %% [markdown]
# # The Bagnold interface in the paper's three reference regimes
#
# Pähtz & Durán's result: wherever transport is not suspended, there is an elevation z_r — the
# maximum of the shear work P_zz γ̇ — where the granular friction μ_b = −P_zx/P_zz takes a value
# nearly independent of the transport stage, most of the transport happens above it
# (Q_r/Q ≈ 0.8–1) and the bed is dilute there (φ(z_r) ≤ 0.45 in bedload, ≤ 0.14 in saltation).
# This notebook runs the three regimes of the seed paper at two transport stages each — as one
# `js.sweep` per regime — and puts the measured μ_b, Q_r/Q and φ(z_r) beside the paper's ranges.
# Physics constants are the model's (MODEL.md); nothing is tuned to the ranges.
#
# `SMOKE=1` shrinks it to a test of the plumbing (CI); the full size (L = 100 d, ≈ 1 270 grains
# per run) takes ≈ 30 min on a 2-core laptop and writes docs/figures/bagnold_*.

# %%
import json
import os
import tempfile
from pathlib import Path

import matplotlib.pyplot as plt

import jaxsed as js

SMOKE = os.environ.get("SMOKE", "0") == "1"
REGIMES = {  # name: (preset, Θ of the two stages, kick speed for saltation)
    "viscous bedload": ("viscous-bedload", (0.3, 0.6)),
    "turbulent bedload": ("turbulent-bedload", (0.09, 0.18)),
    "turbulent saltation": ("turbulent-saltation", (0.02, 0.04)),
}
PAPER = dict(mu_b=(0.5, 0.9), Q_r_over_Q=(0.8, 1.0), phi_r_bedload=0.45, phi_r_saltation=0.14)
if SMOKE:  # the shapes of tests/test_cli.py's tiny sweep: the suite compiles them once
    GEOMETRY, SPINUP, DURATION, AVERAGE, SAVE = dict(length=10.0, bed_layers=3), 0.1, 0.3, None, 0.1
    REGIMES = {"turbulent bedload": ("turbulent-bedload", (0.2, 0.3, 0.4))}
    OUT = Path(tempfile.mkdtemp())
else:
    GEOMETRY, SPINUP, DURATION, AVERAGE, SAVE = dict(length=100.0), 10.0, 40.0, 30.0, 1.0
    OUT = Path(__file__).resolve().parent.parent / "docs" / "figures"
OUT.mkdir(parents=True, exist_ok=True)
numerics = js.Numerics()

# %% [markdown]
# ## Runs
# Each regime: the bed settles once, the fluid relaxes over it at each Θ, a spin-up with a light
# fluid (model notes 12), then the averaged run with the model's inertia. Saltation does not
# start from rest (MODEL.md 2.2): 5 % of the surface grains are kicked upward at 3 sqrt(g̃ d).

# %%
results = {}
for label, (preset, stages) in REGIMES.items():
    scene = js.presets.get(preset, **GEOMETRY)
    res = js.sweep(scene, numerics, theta=stages, seeds=[0], spinup=SPINUP, duration=DURATION,
                   average=AVERAGE, save_every=SAVE)
    results[label] = res
    print(f"{label}: s={float(scene.s):g}, Ga={float(scene.Ga):g}, {res.size} runs in "
          f"{res.wall_time:.0f} s; " + ("; ".join(res.problems()) or "no problems"))

# %% [markdown]
# ## Profiles relative to z_r (the paper's Fig. 1 layout)

# %%
for label, res in results.items():
    for i in range(res.size):
        prof = js.batch.member(res.profiles, i)
        bag = js.batch.member(res.bagnold, i)
        fig = js.plot.profiles(prof, bag)
        fig.suptitle(f"{label}, Θ = {res.params['theta'][i]:g}: " + fig.get_suptitle())
        name = f"bagnold_{label.replace(' ', '_')}_theta{res.params['theta'][i]:g}.png"
        fig.savefig(OUT / name, dpi=110)
        plt.close(fig)

# %% [markdown]
# ## The table: measured against the paper's ranges

# %%
rows = []
for label, res in results.items():
    saltation = "saltation" in label
    phi_max = PAPER["phi_r_saltation" if saltation else "phi_r_bedload"]
    for i in range(res.size):
        b = {f: float(getattr(res.bagnold, f)[i]) for f in ("mu_b", "Q_r_over_Q", "phi_r",
                                                              "z_r", "M", "Q")}
        rows.append(dict(regime=label, theta=float(res.params["theta"][i]),
                         status=int(res.status[i]), alive=bool(res.alive[i]), **b,
                         mu_b_in=PAPER["mu_b"][0] <= b["mu_b"] <= PAPER["mu_b"][1],
                         Q_r_in=PAPER["Q_r_over_Q"][0] <= b["Q_r_over_Q"] <= 1.0,
                         phi_r_in=b["phi_r"] <= phi_max, phi_r_max=phi_max))
lines = ["| regime | Θ | μ_b (0.5–0.9) | Q_r/Q (0.8–1.0) | φ(z_r) (≤ 0.45 / 0.14) | z_r | M | Q |",
         "|---|---|---|---|---|---|---|---|"]
mark = lambda ok: "" if ok else " ✗"  # noqa: E731
for r in rows:
    lines.append(f"| {r['regime']} | {r['theta']:g} | {r['mu_b']:.3f}{mark(r['mu_b_in'])} | "
                 f"{r['Q_r_over_Q']:.3f}{mark(r['Q_r_in'])} | {r['phi_r']:.3f}"
                 f"{mark(r['phi_r_in'])} | {r['z_r']:.2f} | {r['M']:.3g} | {r['Q']:.3g} |")
table = "\n".join(lines)
print(table)
(OUT / "bagnold_interface.md").write_text(
    f"Measured by notebooks/bagnold_interface.py (L = {GEOMETRY['length']:g} d, spin-up "
    f"{SPINUP:g}, run {DURATION:g}, averaged over the last {AVERAGE or DURATION:g} time units, "
    "one seed). "
    "✗: outside the paper's range.\n\n" + table + "\n")
(OUT / "bagnold_interface.json").write_text(json.dumps(rows, indent=1))
