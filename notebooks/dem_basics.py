# ---
# jupyter:
#   jupytext:
#     formats: py:percent
# ---

# %% [markdown]
# # DEM basics: a binary collision and a settled bed
#
# The dry DEM core of jaxsed in two scenes. Units: d, ρ_p, g̃ (README). Set `SMOKE=1` in the
# environment to shrink everything (CI runs it that way).

# %%
import os

import numpy as np

import jaxsed as js
from jaxsed.fields import volume_fraction
from jaxsed.plot import bed as plot_bed

SMOKE = os.environ.get("SMOKE", "0") == "1"

# %% [markdown]
# ## 1. A head-on collision without gravity
# Two mean spheres approach at relative speed 1; the dashpot is tuned so that the dry binary
# collision has exactly the restitution e (docs/model-notes.md §1).

# %%
numerics = js.Numerics()
for e in (0.9, 0.3):
    scene = js.Scene(fluid=False, gravity=False, length=20.0, e=e, mu_c=0.0)
    pair = js.init_particles(scene, numerics, x=[5.0, 6.01], z=[5.0, 5.0], vx=[0.5, -0.5])
    out = js.simulate(scene, pair, 0.2, numerics).state.particles
    measured = float(out.vx[1] - out.vx[0])
    print(f"e = {e}: measured restitution {measured:.4f}")

# %% [markdown]
# ## 2. A settled bed
# A glued row plus grains deposited and settled to rest (kinetic energy per grain < 1e-6).

# %%
scene = js.Scene(fluid=False, length=12.0 if SMOKE else 60.0, bed_layers=4.0 if SMOKE else 12.7)
state = js.init(scene, numerics, seed=0)
z, phi = (np.asarray(a) for a in volume_fraction(state, scene.length))
print(f"{state.particles.count} grains; mean φ in the interior: "
      f"{phi[(z > 2) & (z < z.max() - 2)].mean():.3f}")

# %%
sol = js.simulate(scene, state, 1.0 if SMOKE else 5.0, numerics, save_every=0.5)
print(f"{sol.particle_steps_per_second:.3g} particle-steps/s, kinetic energy per grain "
      f"{sol.samples['kinetic_energy'][-1]:.2e}")
fig = plot_bed(sol.state, scene.length, sol.samples)
