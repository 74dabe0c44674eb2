# ---
# jupyter:
#   jupytext:
#     formats: py:percent
# ---

# %% [markdown]
# # jaxsed quickstart: a scene, a run, its profiles and the Bagnold interface
#
# Turbulent bedload (sand in water: s = 2.65, Ga = 20, Θ = 0.1) on a short periodic bed. Units:
# d, ρ_p and g̃ = (1 − 1/s) g, so Θ is the fluid shear stress and Q is in ρ_p d sqrt(g̃ d)
# (README). Set `SMOKE=1` in the environment to shrink the run (CI runs it that way); the full
# size takes a few minutes on a laptop CPU.

# %%
import os
import tempfile
from pathlib import Path

import numpy as np

import jaxsed as js

SMOKE = os.environ.get("SMOKE", "0") == "1"
LENGTH, SPINUP, DURATION = (12.0, 0.5, 1.0) if SMOKE else (40.0, 10.0, 40.0)

# %% [markdown]
# ## 1. Describe the scene and build the bed
# `js.presets` names the four regimes of the seed paper; every field can be overridden.
# `js.init` deposits and settles the bed, then relaxes the fluid column over it.

# %%
scene = js.presets.get("turbulent-bedload", theta=0.1, length=LENGTH,
                       **({"bed_layers": 3} if SMOKE else {}))
numerics = js.Numerics()  # float64, automatic step: the safe defaults
state = js.init(scene, numerics, seed=0)
print(f"{state.particles.count} grains, fluid grid of {state.fluid.grid.n_cells} cells")

# %% [markdown]
# ## 2. Spin up, then run and average
# The fluid column above the bed takes hundreds of time units to adjust to a moving bed; a
# spin-up with the fluid's inertia scaled by 0.01 reaches the same steady state ~100× sooner
# (docs/model-notes.md §12). The averaged run then uses the model's inertia. Profiles are
# accumulated inside the run (float64 sums, every `Numerics.profile_every` steps).

# %%
spun = js.simulate(scene, state, SPINUP, numerics.replace(fluid_inertia=0.01), average=0)
sol = js.simulate(scene, spun.state, DURATION, numerics, save_every=DURATION / 10)
print(f"{sol.n_steps} steps, {sol.particle_steps_per_second:.3g} particle-steps/s")
print("Q(t):", np.round(sol.samples["Q"], 4))

# %% [markdown]
# ## 3. Profiles and the Bagnold interface
# `sol.profiles` holds φ, ⟨v_x⟩, u_x, the kinetic and contact stresses, μ, I, J, K and the
# fluctuation-energy terms on 0.05 d bins; `js.bagnold` locates z_r (maximum of P_zz γ̇) and
# evaluates μ_b, Q_r/Q, M, φ(z_r), … there. Any integer multiple of the 0.025 d base bins can
# be asked for afterwards.

# %%
prof = sol.profiles
bag = js.bagnold(prof, scene)
for name in ("z_r", "mu_b", "Q", "Q_r_over_Q", "M", "phi_r", "tau_f_r"):
    print(f"{name:11s} {float(getattr(bag, name)): .4g}")
coarse = js.bagnold(js.profiles(sol.sums, scene, dz=0.1), scene)
print(f"z_r from 0.1 d bins: {float(coarse.z_r):.3f} (0.05 d: {float(bag.z_r):.3f})")

# %%
fig = js.plot.profiles(prof, bag)
fig

# %% [markdown]
# ## 4. Save, load and continue
# A checkpoint holds the whole state, the profile sums, the scene and the numerics (atomic
# orbax folders). Restarting is exact: continuing from the checkpoint gives the arrays an
# uninterrupted run gives.

# %%
folder = Path(tempfile.mkdtemp()) / "checkpoint"
js.save_checkpoint(folder, sol.state, scene, numerics, sums=sol.sums)
restored = js.read_checkpoint(folder, scene, numerics)
more = js.simulate(scene, restored.state, DURATION / 4, numerics, sums=restored.sums)
print(f"continued to t = {float(more.state.t):.2f}; the average now has "
      f"{int(more.sums.n_samples)} samples (was {int(sol.sums.n_samples)})")
