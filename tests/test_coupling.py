"""Grains in the fluid column (MODEL.md 4, 5): settling, added mass, the log profile over a static
bed, the pure column, and the grid that grows when a grain reaches its top."""

import math

import numpy as np
import pytest

import jaxsed as js
from jaxsed.bed import with_fluid
from jaxsed.fields import bed_surface, grid_fields
from jaxsed.fluid import KAPPA

from conftest import BED_LENGTH

# MODEL.md 4.3: terminal settling speed W = w_s / sqrt((s − 1) g d)
SETTLING = {0.1: 0.00552, 1: 0.05207, 10: 0.3454, 100: 0.9557}


@pytest.mark.parametrize("Ga, W", SETTLING.items())
def test_a_sphere_settles_at_the_terminal_velocity(Ga, W):
    """From rest in still fluid, through the whole coupled step (drag at the predicted velocity,
    added mass, automatic Δt with its 0.1 τ_p bound)."""
    s = 2.65
    w_s = W * np.sqrt(s)
    response = (1.0 + 0.5 / s) * w_s  # time to reach w_s under the buoyant weight alone
    duration = 15.0 * response
    scene = js.Scene(s=s, Ga=Ga, theta=0.0, length=10.0)
    state = js.init_particles(scene, x=[5.0], z=[w_s * duration + 5.0])
    sol = js.simulate(scene, state, duration, average=0)
    assert -float(sol.state.particles.vz[0]) / np.sqrt(s) == pytest.approx(W, rel=5e-3)


@pytest.mark.parametrize("added_mass", [True, False])
@pytest.mark.parametrize("s", [1.1, 2000.0])
def test_added_mass_sets_the_early_acceleration(s, added_mass):
    """Released from rest, a = g̃/(1 + 1/(2s)) with added mass (0.69 g̃ at s = 1.1), g̃ without;
    drag is negligible over the first 0.01 time units at Ga = 100 (τ_p ≈ 8)."""
    scene = js.Scene(s=s, Ga=100.0, theta=0.0, length=10.0, added_mass=added_mass)
    state = js.init_particles(scene, x=[5.0], z=[20.0])
    expected = 1.0 / (1.0 + 0.5 / s) if added_mass else 1.0
    assert -float(state.particles.az[0]) == pytest.approx(expected, rel=1e-6)
    sol = js.simulate(scene, state, 0.01, average=0)
    t = float(sol.state.t)
    assert -float(sol.state.particles.vz[0]) / t == pytest.approx(expected, rel=0.01)
    assert 20.0 - float(sol.state.particles.z[0]) == pytest.approx(0.5 * expected * t**2,
                                                                   rel=0.01)


@pytest.mark.parametrize("reaction", [True, False])
def test_the_fluid_pays_the_added_mass_force(reaction):
    """A grain thrown at v_x = 1 through still fluid (s = 1.1: C_m ρ_f V = 0.45 m; no gravity, no
    wall contact) gives its momentum to the column. With Scene.added_mass_reaction the fluid pays
    the added-mass force C_m ρ_f V (∂_t u − dv/dt) too, and Σ m v_x + L ∫ ρ_f (1 − φ̂) u dz is
    conserved (measured: within 0.05 % of what the grain lost). Without it (MODEL.md 5.1) that
    sum gains C_m ρ_f V (−Δv_x + Δu(z_n)) (measured within 0.9 %): the grain's entrained fluid is
    decelerated with it and the fluid's acceleration pushes it for free (docs/model-notes.md 21)."""
    scene = js.Scene(s=1.1, Ga=20.0, theta=0.0, length=5.0, gravity=False,
                     added_mass_reaction=reaction)
    state = js.init_particles(scene, x=[2.5], z=[3.0], vx=[1.0])

    def momentum(st):
        p, column = st.particles, st.fluid
        phi = np.minimum(grid_fields(column.grid, p.z, 0.5 * p.diameter, p.mass[None],
                                     scene.length)[0], 0.8)
        fluid = np.sum((1.0 - phi) * column.u * np.diff(column.grid.faces)) / scene.s
        return float(np.sum(p.mass * p.vx) + fluid * scene.length)

    def u_at_grain(st):
        return float(np.interp(st.particles.z[0], *js.fluid_profile(st)))

    end = js.simulate(scene, state, 2.0, average=0).state
    mass = float(state.particles.mass[0])
    lost = mass * float(state.particles.vx[0] - end.particles.vx[0])
    assert lost > 0.5 * mass  # most of its momentum is given away
    gain = momentum(end) + float(end.bottom_impulse - state.bottom_impulse) - momentum(state)
    unpaid = 0.0 if reaction else 0.5 / scene.s * (lost + mass * (u_at_grain(end)
                                                               - u_at_grain(state)))
    print(f"lost {lost:.4f}, gain {gain:.5f}, unpaid added mass {unpaid:.5f}")
    # without the reaction the grain feels ∂_t u of the last fluid update: 1 % is that lag
    assert gain == pytest.approx(unpaid, abs=(0.005 if reaction else 0.02) * lost)


def test_pure_column_relaxes_to_the_laminar_profile():
    """No grains, no turbulence: js.simulate drives the column from rest to u = τ z/(ρ_f ν)
    (viscous limit) within 1e-3 near the wall, and τ_f = Θ at every face."""
    scene = js.Scene(s=2.65, Ga=0.1, theta=0.2, turbulence=False, length=10.0)
    numerics = js.Numerics(fluid_height=20.0, fluid_dz=0.1)
    state = js.init_particles(scene, numerics, fluid_surface=None)
    assert state.fluid.grid.top == pytest.approx(20.0, abs=2.0)
    assert float(np.max(np.asarray(state.fluid.u))) < 1e-2  # at rest (one update after t = 0)
    sol = js.simulate(scene, state, 400.0, numerics, average=0)
    z, u = js.fluid_profile(sol.state)
    laminar = 0.2 * z / (scene.rho_f * scene.nu)
    near = z < 5.0
    np.testing.assert_allclose(u[near], laminar[near], rtol=1e-3)
    np.testing.assert_allclose(np.asarray(sol.state.fluid.tau), 0.2, rtol=1e-3)


def test_the_fluid_grid_grows_when_a_grain_reaches_its_top():
    """A grain shot upward past the top: FLUID_TOP is repaired by a taller grid (old cells kept,
    the profile continued as a constant-stress layer) and the chunk is re-run; the result is
    that of a grid tall enough from the start."""
    scene = js.Scene(s=2000.0, Ga=5.0, theta=0.01, length=10.0)
    numerics = js.Numerics(fluid_height=10.0)
    state = js.init_particles(scene, numerics, x=[5.0], z=[1.0], vz=[12.0], fluid_surface=0.0)
    old = state.fluid.grid
    z_old, u_old = js.fluid_profile(state)
    sol = js.simulate(scene, state, 1.0, numerics, save_every=0.5, average=0)
    assert sol.status == 0
    new = sol.state.fluid.grid
    assert new.n_cells > old.n_cells and new.top > float(sol.state.particles.z[0]) + 9.0
    np.testing.assert_array_equal(new.faces[: old.n_cells + 1], old.faces)
    z, u = js.fluid_profile(sol.state)
    assert np.all(np.diff(u) > 0)  # the continued profile rises monotonically above the old top
    # the repair gives the run of a grid tall enough from the start (same faces below): the
    # grain within 1e-4 d and 0.1 % of its speed (measured 2e-5, 0.09 % of v_x), the fluid
    # within 3 % of its top speed (measured 1.9 %, where the continued layer meets the old top)
    tall = js.Numerics(fluid_height=40.0)
    state = js.init_particles(scene, tall, x=[5.0], z=[1.0], vz=[12.0], fluid_surface=0.0)
    ref = js.simulate(scene, state, 1.0, tall, save_every=0.5, average=0).state
    assert ref.fluid.grid.n_cells == state.fluid.grid.n_cells  # never grown
    np.testing.assert_array_equal(ref.fluid.grid.faces[: new.n_cells + 1], new.faces)
    mine, theirs = sol.state.particles, ref.particles
    assert float(mine.z[0]) == pytest.approx(float(theirs.z[0]), abs=1e-4)
    speed = float(np.hypot(theirs.vx[0], theirs.vz[0]))
    for name in ("vx", "vz"):
        assert float(getattr(mine, name)[0]) == pytest.approx(float(getattr(theirs, name)[0]),
                                                              abs=1e-3 * speed)
    z_ref, u_ref = js.fluid_profile(ref)
    assert np.max(np.abs(np.interp(z, z_ref, u_ref) - u)) < 0.03 * u.max()


def dressed(dry_bed, scene, numerics=None):
    """The shared dry bed with a fluid column relaxed over it (what js.init does)."""
    numerics = js.Numerics() if numerics is None else numerics
    return with_fluid(scene, numerics, dry_bed, bed_surface(dry_bed, scene.length), relax=True)


@pytest.fixture(scope="module")
def static_bed(dry_bed):
    """Turbulent flow over a bed below threshold (s = 2.65, Ga = 100, Θ = 0.02; Re* = 14)."""
    scene = js.Scene(s=2.65, Ga=100.0, theta=0.02, length=BED_LENGTH)
    numerics = js.Numerics(fluid_height=800.0)  # the fit reaches z⁺ = 1e4, 700 d
    return scene, js.simulate(scene, dressed(dry_bed, scene, numerics), 5.0, numerics, average=0)


def test_static_bed_stays_put_and_the_profile_is_logarithmic(static_bed):
    """MODEL.md 5.6(b): u = (u*/κ) ln((z − z_d)/z₀) above the bed; fitted κ within 3 % of 0.4.
    The fit starts at z⁺ = 300 (the smooth-wall table of 5.6a leaves the log law by < 0.5 %
    there) and ends at z⁺ = 10⁴."""
    from scipy.optimize import curve_fit

    scene, sol = static_bed
    assert abs(sol.samples["Q"][-1]) < 0.01  # less than one grain moving at 1 sqrt(g̃ d)
    z, u = js.fluid_profile(sol.state)
    wall_unit = float(scene.nu) / float(scene.u_star)
    surface = bed_surface(sol.state, scene.length)
    fit = (z - surface > 300 * wall_unit) & (z - surface < 1e4 * wall_unit)

    def log_law(z, slope, z_d, log_z0):
        return slope * (np.log(np.maximum(z - z_d, 1e-9)) - log_z0)

    (slope, z_d, log_z0), _ = curve_fit(log_law, z[fit], u[fit], p0=(1.0, surface - 1.0, -3.0))
    kappa = float(scene.u_star) / slope
    print(f"fitted kappa {kappa:.4f}, z_d = surface {z_d - surface:+.3f}, "
          f"z0 = {np.exp(log_z0):.4f}")
    assert kappa == pytest.approx(KAPPA, rel=0.03)
    assert np.max(np.abs(log_law(z[fit], slope, z_d, log_z0) - u[fit])) < 0.01 * u[fit].max()


def test_init_builds_a_bed_under_a_relaxed_column():
    """js.init with a fluid: u ≈ 0 deep in the bed, τ_f = Θ above it and ≈ 0 deep inside.

    Deep in the bed |u| stays below 0.5 % of u*, not 0: a grain's drag, evaluated at its centre,
    is spread over its volume (MODEL.md 4.3, 5.1), so its lower half is charged with the faster
    fluid of its centre and the slow pore fluid below is pushed slightly backwards (≈ −1e-3)."""
    scene = js.Scene(s=2.65, Ga=20.0, theta=0.05, length=12.0)
    state = js.init(scene, js.Numerics())
    z, u = js.fluid_profile(state)
    surface = bed_surface(state, scene.length)
    assert np.all(np.abs(u[z < surface - 3.0]) < 0.005 * float(scene.u_star))
    tau = np.asarray(state.fluid.tau)
    faces = state.fluid.grid.faces
    np.testing.assert_allclose(tau[faces > surface + 2.0], 0.05, rtol=1e-3)
    assert np.all(np.abs(tau[faces < surface - 3.0]) < 1e-3)
    assert np.all(np.diff(u[z > surface]) > 0)


@pytest.mark.parametrize("dtype", ["float64", "float32"])
def test_stress_force_is_the_volume_integral_of_the_stress_gradient(dtype):
    """F_A = Σ_k V_nk ∂τ_f/∂z|_k (τ_f linear in each cell) for grains anywhere on a stretched
    grid, polydisperse, in the uniform part and high in the stretched part; a linear τ_f gives
    V ∂τ_f/∂z."""
    import jax.numpy as jnp

    from jaxsed.coupling import stress_force
    from jaxsed.fluid import FluidGrid

    from helpers import slab_overlap

    grid = FluidGrid.covering(0.05, 15.0, 400.0)
    faces = grid.faces
    rng = np.random.default_rng(3)
    tau = 0.1 * np.tanh((faces - 12.0) / 1.5) + 0.1 + 0.01 * rng.normal(size=faces.size)
    z = np.concatenate([rng.uniform(0.6, 20.0, 30), rng.uniform(20.0, 380.0, 10)])
    radius = rng.uniform(0.4, 0.6, z.size)
    got = np.asarray(stress_force(grid, jnp.asarray(tau, dtype), jnp.asarray(z, dtype),
                                  jnp.asarray(radius, dtype)), float)
    volume = 4 / 3 * np.pi * radius**3
    share = slab_overlap(z, radius, faces) / np.diff(faces)  # V_nk / Δz_k per grain
    tau32 = np.asarray(jnp.asarray(tau, dtype), float)
    expected = share @ (np.diff(tau32))  # Σ_k (V_nk/Δz_k) Δτ_k
    scale = np.max(volume) * np.max(np.abs(np.diff(tau32) / np.diff(faces)))
    tol = 1e-12 if dtype == "float64" else 1e-6
    np.testing.assert_allclose(got, expected, rtol=0, atol=tol * scale)
    # a linear τ_f (not zero above the grains, unlike a real column: the prefix integrals reach
    # ≈ 1e2 and cancel to 1e-3, so the float64 rounding shows at 1e-8)
    linear = 0.003 * faces
    got = np.asarray(stress_force(grid, jnp.asarray(linear, dtype), jnp.asarray(z, dtype),
                                  jnp.asarray(radius, dtype)), float)
    np.testing.assert_allclose(got, volume * 0.003, rtol=1e-7 if dtype == "float64" else 1e-5)


def test_archimedes_at_the_centre_is_the_gradient_in_the_centre_cell():
    """Scene.archimedes_at_centre: F_A = V ∂τ_f/∂z of the cell holding the centre, which for a
    linear τ_f equals the volume integral and across a kink does not (the bed surface)."""
    import jax.numpy as jnp

    from jaxsed.coupling import centre_stress_force, stress_force
    from jaxsed.fluid import FluidGrid

    grid = FluidGrid.covering(0.05, 15.0, 100.0)
    faces = grid.faces
    z, radius = jnp.asarray([3.0, 10.02, 60.0]), jnp.asarray([0.5, 0.5, 0.5])
    volume = 4 / 3 * np.pi * radius**3
    linear = jnp.asarray(0.003 * faces)
    np.testing.assert_allclose(centre_stress_force(grid, linear, z, volume),
                               stress_force(grid, linear, z, radius), rtol=1e-9)
    kink = jnp.asarray(0.1 * np.clip(faces - 10.0, 0.0, 1.0))  # τ_f rises over 10 … 11 d
    centre = np.asarray(centre_stress_force(grid, kink, z, volume))
    np.testing.assert_allclose(centre, [0.0, float(volume[1]) * 0.1, 0.0], atol=1e-12)
    spread = float(stress_force(grid, kink, z, radius)[1])
    assert 0.3 * centre[1] < spread < 0.9 * centre[1]  # half the grain lies below the kink


def test_momentum_of_grains_and_fluid_balances_the_stress_on_the_bottom(dry_bed):
    """Over a window of transport (turbulent bedload, Θ = 0.1), the horizontal momentum of the
    fluid (∫ ρ_f u dz · L) and of the grains (Σ m v_x) changes at the rate τ L minus the force
    on the glued grains and the wall (SimState.bottom_impulse), within 1 % of τ L Δt.

    Added mass is off here: with it the published model (MODEL.md 4.4, 5.1) conserves the sum
    with the effective masses m (1 + C_m ρ_f) less the unpaid C_m ρ_f V ∂u/∂t, and with
    `added_mass_reaction` the sum with the dry masses (test_the_fluid_pays_the_added_mass_force;
    benchmarks/momentum_budget.py measures both within 0.02 % of τ L Δt). What remains is the
    model's own ρ_f L ∫ φ̂ ∂u/∂t dz (the 1-D fluid has no vertical flux): measured −0.03 % of
    τ L Δt for this window, the whole residual. With F_A at the grain centres (MODEL.md 4.2 read
    literally) the residual was 1.9 %, 1.6 % of it the difference between the centre value and
    the volume integral of ∂τ_f/∂z that the fluid's overlap φ implies (docs/model-notes.md 9)."""
    scene = js.Scene(s=2.65, Ga=20.0, theta=0.1, length=BED_LENGTH, added_mass=False)
    state = js.simulate(scene, dressed(dry_bed, scene), 5.0, average=0).state  # spin-up

    def momentum(state):
        p = state.particles
        grains = np.sum(np.where(np.asarray(p.fixed), 0.0, np.asarray(p.mass * p.vx)))
        fluid = np.sum(np.asarray(state.fluid.u) * np.diff(state.fluid.grid.faces)) / scene.s
        return grains + fluid * scene.length

    end = js.simulate(scene, state, 20.0, average=0).state
    elapsed = float(end.t - state.t)
    driving = 0.1 * scene.length * elapsed
    transmitted = float(end.bottom_impulse - state.bottom_impulse)
    change = momentum(end) - momentum(state)
    print(f"momentum change {change:.4f}, τLΔt − bottom impulse {driving - transmitted:.4f}, "
          f"τLΔt {driving:.3f}")
    assert transmitted == pytest.approx(driving, rel=0.25)  # most of τ reaches the bottom
    assert change == pytest.approx(driving - transmitted, abs=0.01 * driving)


def test_a_column_without_grains_starts_on_the_law_of_the_wall():
    """`init_particles` with Θ > 0 and no `fluid_surface`: the column starts on the
    particle-free profile over the wall and stays on it (from rest it is still laminar near the
    wall after 400 time units: u⁺ = 1.9 at z⁺ = 5); u⁺(z⁺) of MODEL.md 5.6(a) within 1 % after
    20 time units. Condition: the wall layer resolved, Δz⁺ = 0.24 here (fluid_dz = 0.02 d at
    Ga = 12); the discrete viscous sublayer is slow by 0.75 % at Δz⁺ = 0.24 and by 2.8 % at the
    default 0.05 d (Δz⁺ = 0.6), first order in Δz⁺ (docs/model-notes.md 12)."""
    from test_fluid import TABLE

    scene = js.Scene(s=2.65, Ga=12.0, theta=1.0, length=10.0)
    numerics = js.Numerics(fluid_dz=0.02)
    sol = js.simulate(scene, js.init_particles(scene, numerics), 20.0, numerics, average=0)
    z, u = js.fluid_profile(sol.state)
    u_star = math.sqrt(float(scene.theta) / float(scene.rho_f))
    z_plus = np.concatenate([[0.0], z * u_star / float(scene.nu)])
    u_plus = np.concatenate([[0.0], u / u_star])
    for zp in (2, 5, 10, 30, 100, 300):
        assert np.interp(zp, z_plus, u_plus) == pytest.approx(TABLE[zp], rel=0.01), zp
    # the stress reaches the wall at once (0.75 % short: the analytic start is a little off the
    # discrete steady state, which the column approaches over its H/u* time)
    assert np.allclose(np.asarray(sol.state.fluid.tau), 1.0, rtol=0.01)


def test_the_light_fluid_can_be_kept_to_the_column_above_the_grains():
    """Numerics.fluid_inertia_above_grains: the model's inertia (factor 1) in every cell at or
    below the highest one with a grain, the light factor only above it; without grains the whole
    column is light, and without the switch every cell is."""
    from jaxsed.coupling import FluidForcing, inertia_factor

    def forcing(above):
        return FluidForcing(nu=1.0, rho_f=1.0, theta=0.1, added_mass=None, dt_fluid=1.0,
                            inertia=0.01, every=1, length=10.0, exponent=0.0, turbulence=True,
                            inertia_above_grains=above)

    phi = np.array([0.6, 0.55, 0.1, 0.0, 0.02, 0.0, 0.0, 0.0], np.float32)
    np.testing.assert_allclose(np.asarray(inertia_factor(forcing(True), phi, np.float32)),
                               [1, 1, 1, 1, 1, 0.01, 0.01, 0.01], rtol=1e-7)
    assert inertia_factor(forcing(True), None, np.float32) == 0.01
    assert inertia_factor(forcing(False), phi, np.float32) == 0.01


def test_the_drag_sink_can_be_taken_at_the_cells_velocities(dry_bed):
    """Scene.drag_at_cells (MODEL.md 5.1 as written): the fluid's sink is β_k u_k^new − (βV)_k,
    so over grains at rest ((βV) = 0) one update equals the implicit step with no drag source;
    the default books Σ c_n (u(z_n) − v_n) at the current u instead, and differs."""
    import equinox as eqx

    from jaxsed.coupling import _drag_fields_xla, update_fluid
    from jaxsed.fluid import implicit_step
    from jaxsed.step import make_constants, scene_arrays, time_step

    scene = js.Scene(s=2.65, Ga=20.0, theta=0.1, length=BED_LENGTH)
    numerics = js.Numerics()
    state = dressed(dry_bed, scene, numerics)
    p = eqx.tree_at(lambda q: (q.vx, q.vz), state.particles,
                    (0.0 * state.particles.vx, 0.0 * state.particles.vz))
    dt = time_step(scene, numerics, float(np.min(np.asarray(p.diameter))))

    def update(at_cells):
        k = make_constants(scene_arrays(scene.replace(drag_at_cells=at_cells), "float64"),
                           numerics, p, dt)
        return k.fluid, update_fluid(k.fluid, state.fluid, p, k.mass)[0].u

    ff, cells = update(True)
    _, centres = update(False)
    phi, beta = _drag_fields_xla(ff, state.fluid, p.z, p.vx, p.vz, p.diameter, p.mass)[:2]
    faces = np.asarray(state.fluid.grid.faces)
    expected, _ = implicit_step(faces, state.fluid.u, ff.dt_fluid, ff.theta, ff.nu, ff.rho_f,
                                phi, beta, 0.0 * beta, ff.exponent, ff.turbulence)
    np.testing.assert_allclose(cells, expected, rtol=1e-12, atol=1e-14)
    assert float(np.max(np.abs(np.asarray(cells - centres)))) > 1e-8
