"""Momentum budget of grains + fluid, term by term (issue 3; a measurement, not a test).

    python benchmarks/momentum_budget.py [--added-mass [--reaction]] [--duration 20]
                                         [--fluid-every 10]

Turbulent bedload (s = 2.65, Ga = 20, Θ = 0.1, L = 40 d, the bed of tests/test_coupling.py),
5 units of spin-up, then chunks of `fluid_every` steps, so that each chunk holds one fluid update
at its start. Printed, in % of τ L Δt over the window:
- the residual: change of Σ m v_x + L ∫ ρ_f u dz, minus (τ L Δt − bottom impulse); m the
  effective mass m (1 + C_m ρ_f) with added mass (the entrained fluid travels with its grain,
  MODEL.md 5.1), the dry mass when the fluid pays the added-mass force (`--reaction`,
  Scene.added_mass_reaction);
- the model's own term ρ_f L ∫ φ̂ ∂_t u dz, summed update by update (the 1-D fluid has no
  vertical flux; with added mass unpaid the grains also feel C_m ρ_f V ∂_t u: × (1 + C_m));
- F_A summed over the grains at each update, as jaxsed takes it (over the grain's volume) and at
  the grain centres (MODEL.md 4.2 read literally), against the ∫ φ ∂τ_f/∂z the fluid implies.
docs/model-notes.md Sec. 9 has the figures.
"""

import argparse

import jax
import jax.numpy as jnp
import numpy as np

import jaxsed as js
from jaxsed.bed import with_fluid
from jaxsed.coupling import stress_force
from jaxsed.fields import bed_surface, grid_fields
from jaxsed.driver import run_checked
from jaxsed.step import scene_arrays, time_step

LENGTH = 40.0


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--added-mass", action="store_true")
    parser.add_argument("--reaction", action="store_true",
                        help="with --added-mass: the fluid pays it (Scene.added_mass_reaction)")
    parser.add_argument("--duration", type=float, default=20.0)
    parser.add_argument("--fluid-every", type=int, default=10)
    args = parser.parse_args()
    every = args.fluid_every
    numerics = js.Numerics(fluid_every=every)
    dry = js.init(js.Scene(fluid=False, length=LENGTH), js.Numerics(), seed=0)
    scene = js.Scene(s=2.65, Ga=20.0, theta=0.1, length=LENGTH, added_mass=args.added_mass,
                     added_mass_reaction=args.reaction)
    state = with_fluid(scene, numerics, dry, bed_surface(dry, LENGTH), relax=True)
    state = js.simulate(scene, state, 5.0, numerics, average=0, progress=False).state
    arr = scene_arrays(scene, numerics.dtype)
    dt = time_step(scene, numerics, float(jnp.min(state.particles.diameter)))
    rho_f = 1.0 / float(scene.s)
    c_m = 0.5 if args.added_mass and not args.reaction else 0.0  # the unpaid added mass

    def momentum(st):
        p = st.particles
        grains = np.sum(np.where(np.asarray(p.fixed), 0.0,
                                 (1.0 + c_m * rho_f) * np.asarray(p.mass) * np.asarray(p.vx)))
        fluid = rho_f * np.sum(np.asarray(st.fluid.u) * np.diff(st.fluid.grid.faces))
        return grains + LENGTH * fluid

    @jax.jit
    def terms(before, after):
        """(ρ_f L ∫ φ̂ Δu, Σ F_A over the volume, Σ F_A at the centres, L ∫ φ ∂τ_f/∂z)."""
        p, column = before.particles, after.fluid
        faces = jnp.asarray(column.grid.faces)
        volume = jnp.pi / 6 * p.diameter**3
        phi = grid_fields(column.grid, p.z, 0.5 * p.diameter, volume[None], LENGTH)[0]
        dtau = jnp.diff(column.tau) / jnp.diff(faces)
        du = column.u - before.fluid.u
        return (rho_f * LENGTH * jnp.sum(jnp.minimum(phi, 0.8) * du * jnp.diff(faces)),
                jnp.sum(stress_force(column.grid, column.tau, p.z, 0.5 * p.diameter)),
                jnp.sum(volume * dtau[column.grid.cell_of(p.z)]),
                LENGTH * jnp.sum(phi * dtau * jnp.diff(faces)))

    since = int(state.fluid.since_update)
    if since < every:
        state, *_ = run_checked(arr, numerics, state, every - since, dt)
    start, acc = state, np.zeros(4)
    for _ in range(int(round(args.duration / (dt * every)))):
        new, _, _, code = run_checked(arr, numerics, state, every, dt)
        if code or new.fluid.grid.n_cells != state.fluid.grid.n_cells:
            raise SystemExit(f"error code {code} or a grown grid: rerun with another window")
        acc += np.asarray(terms(state, new), float) * np.array([1.0, dt * every, dt * every,
                                                                 dt * every])
        state = new
    elapsed = float(state.t - start.t)
    drive = float(scene.theta) * LENGTH * elapsed
    bottom = float(state.bottom_impulse - start.bottom_impulse)
    residual = momentum(state) - momentum(start) - (drive - bottom)
    pct = lambda x: f"{100 * x / drive:+.2f} %"  # noqa: E731
    paid = "paid by the fluid" if args.reaction else "unpaid"
    print(f"added mass {paid if args.added_mass else 'off'}, fluid every {every}, "
          f"{elapsed:.1f} time units: residual {pct(residual)} of τ L Δt; model's own term "
          f"(1 + C_m) ρ_f L ∫ φ̂ ∂u/∂t dz (C_m = {c_m}) {pct((1 + c_m) * acc[0])}; "
          f"F_A over the volumes "
          f"{pct(acc[1])}, at the centres {pct(acc[2])}, L ∫ φ ∂τ_f/∂z {pct(acc[3])}")


if __name__ == "__main__":
    main()
