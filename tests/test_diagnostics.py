"""Diagnostics (MODEL.md 7): exact answers on synthetic states, the static-bed pressure, the
Bagnold interface on a transport run, vmap and gradients."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxsed as js
from jaxsed.bed import kick, with_fluid
from jaxsed.diagnostics import merge_factor, new_sums, sample_state, shear_power, stress_balance
from jaxsed.fields import bed_surface
from jaxsed.fluid import FluidGrid

from conftest import BED_LENGTH

BINS = FluidGrid(dz=0.025, n_uniform=400, n_stretched=1)  # uniform up to z = 10
DRY = js.Scene(fluid=False, gravity=False, length=20.0)
NUM = js.Numerics()


def _snapshot(scene, **particles):
    state = js.init_particles(scene, NUM, **particles)
    return sample_state(scene, NUM, state, new_sums(scene, NUM, state, BINS))


def _bin(z, dz=BINS.dz):
    return int(z // dz)


def test_kinetic_stress_of_a_gas_with_prescribed_velocities_is_exact():
    """Three separated grains in one bin: φ, ⟨v⟩ and P^t = ρ_p φ ⟨c c⟩ by hand; no contacts."""
    vx, vz = np.array([1.0, 3.0, -0.5]), np.array([0.5, -0.5, 2.0])
    sums = _snapshot(DRY, x=[1.0, 5.0, 9.0], z=[2.01, 2.01, 2.01], vx=vx, vz=vz)
    prof = js.profiles(sums, DRY, dz=None)
    k = _bin(2.01)
    phi = 3 * (np.pi / 6) / (DRY.length * BINS.dz)
    cx, cz = vx - vx.mean(), vz - vz.mean()
    np.testing.assert_allclose(prof.phi[k], phi, rtol=1e-12)
    np.testing.assert_allclose([prof.vx[k], prof.vz[k]], [vx.mean(), vz.mean()], rtol=1e-12)
    np.testing.assert_allclose([prof.Pt_xx[k], prof.Pt_zz[k], prof.Pt_zx[k]],
                               phi * np.array([np.mean(cx * cx), np.mean(cz * cz),
                                               np.mean(cx * cz)]), rtol=1e-12)
    # the kinetic energy flux (ρ_p φ/2)⟨c_z c_i c_i⟩ (no contact part)
    np.testing.assert_allclose(prof.flux_ii[k], 0.5 * phi * np.mean(cz * (cx**2 + cz**2)),
                               rtol=1e-12)
    assert float(jnp.sum(jnp.abs(prof.Pc_zz))) == 0.0
    others = np.delete(np.arange(prof.phi.shape[0]), k)
    assert float(jnp.max(jnp.abs(prof.phi[others]))) == 0.0


def test_contact_stress_of_two_grains_across_bins_is_the_segment_kernel():
    """Grains at rest at z = 1.01 and 1.91 (overlap 0.1): P^c_zz = f_n/L on the bins the centre
    segment crosses, the end bins in proportion, zero elsewhere; P^c_zx = P^c_xz = 0."""
    z_lo, z_hi = 1.01, 1.91
    sums = _snapshot(DRY, x=[3.0, 3.0], z=[z_lo, z_hi])
    prof = js.profiles(sums, DRY, dz=None)
    f_n = NUM.stiffness * np.pi / 6 * 0.1  # k_n = stiffness · m̄, at rest: no dashpot
    lower = np.asarray(prof.z - 0.5 * prof.dz)
    inside = np.clip(np.minimum(z_hi, lower + BINS.dz) - np.maximum(z_lo, lower), 0, None)
    expected = f_n / DRY.length * inside / BINS.dz
    np.testing.assert_allclose(prof.Pc_zz, expected, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(inside[_bin(z_lo)] / BINS.dz, 0.6, rtol=1e-9)  # partial end bin
    np.testing.assert_allclose(prof.Pc_zx, 0.0, atol=1e-12)
    np.testing.assert_allclose(prof.Pc_xx, 0.0, atol=1e-12)
    # a horizontal contact (same height) counts in the bin of both centres
    sums = _snapshot(DRY, x=[3.0, 3.9], z=[2.01, 2.01])
    prof = js.profiles(sums, DRY, dz=None)
    np.testing.assert_allclose(prof.Pc_xx[_bin(2.01)], f_n * 0.9 / (DRY.length * BINS.dz),
                               rtol=1e-9)


def test_rigid_block_transport_rate():
    """A block of grains all moving at v: Q = ρ_p φ v h summed = Σ m v / L, Q_r ≤ Q."""
    x, z = np.meshgrid(np.arange(20) + 0.5, 1.0 + np.arange(4) * 1.0)
    v = 0.7
    sums = _snapshot(DRY, x=x.ravel(), z=z.ravel(), vx=np.full(x.size, v))
    prof = js.profiles(sums, DRY)
    bag = js.bagnold(prof, DRY)
    mass = x.size * np.pi / 6
    np.testing.assert_allclose(float(bag.Q), mass * v / DRY.length, rtol=1e-12)
    np.testing.assert_allclose(float(jnp.sum(prof.phi * prof.dz)) * v, float(bag.Q), rtol=1e-12)
    assert float(bag.Q_r) <= float(bag.Q) + 1e-15


def test_wall_contact_carries_the_grain_weight_to_the_wall():
    """One grain resting on the wall: P_zz = m g̃/L on [0, z] (the wall is a partner at z = 0)."""
    scene = js.Scene(fluid=False, length=20.0)
    z = 0.5 - np.pi / 6 / (NUM.stiffness * np.pi / 6)  # static overlap m g̃ / k_n
    sums = _snapshot(scene, x=[3.0], z=[z])
    prof = js.profiles(sums, scene, dz=None)
    below = np.asarray(prof.z + 0.5 * prof.dz) <= z
    np.testing.assert_allclose(prof.Pc_zz[below], np.pi / 6 / scene.length, rtol=1e-6)
    assert float(jnp.max(prof.Pc_zz[np.asarray(prof.z - 0.5 * prof.dz) > z])) == 0.0


def test_static_bed_pressure_is_the_weight_above(dry_bed):
    """Settled bed, time-averaged: P_zz(z) = ρ_p g̃ ∫_z^∞ φ dz' within 2 % at every depth above
    the glued layer (where the pressure is at least 10 % of its value at the bottom)."""
    scene = js.Scene(fluid=False, length=BED_LENGTH)
    sol = js.simulate(scene, dry_bed, 2.0, NUM)
    prof = sol.profiles
    z, phi, h = (np.asarray(a) for a in (prof.z, prof.phi, prof.dz))
    weight = np.cumsum((phi * h)[::-1])[::-1] - 0.5 * phi * h
    P = np.asarray(prof.P_zz)
    depth = (z > 1.5) & (weight > 0.1 * weight[z > 1.5].max())
    assert depth.sum() > 150
    np.testing.assert_allclose(P[depth], weight[depth], rtol=0.02)
    # a static bed: no shear stress, no mean motion
    assert float(jnp.max(jnp.abs(prof.P_zx[depth]))) < 1e-3 * weight.max()
    assert float(sol.sums.escaped) == 0.0


def test_bin_size_must_divide():
    sums = new_sums(DRY, NUM, js.init_particles(DRY, NUM, x=[1.0], z=[1.0]), BINS)
    assert merge_factor(sums, 0.1) == 4
    with pytest.raises(ValueError, match="dz = 0.06"):
        js.profiles(sums, DRY, dz=0.06)
    with pytest.raises(ValueError, match="average"):
        js.simulate(DRY, js.init_particles(DRY, NUM, x=[1.0], z=[1.0]), 0.1, NUM, average=-1.0)


@pytest.fixture(scope="module")
def transport(dry_bed):
    """Turbulent bedload (Θ = 0.2, well above the threshold: at Θ = 0.1 this short bed's
    transport can die) on L = 40 d: 5 time units of spin-up after a kick, then 15 averaged,
    both with the quasi-steady column of `run_to_steady`, sampled every 20 steps (at the default
    100 the sampling noise of the contact stress is 8–10 % of P_zz(z_r) over 15 units; at 20,
    1 %). Returns (scene, solution)."""
    scene = js.presets.get("turbulent-bedload", theta=0.2, length=BED_LENGTH)
    state = with_fluid(scene, NUM, dry_bed, bed_surface(dry_bed, scene.length), relax=True)
    state = kick(state, fraction=0.05, speed=1.0, seed=0)
    # the quasi-steady column (model notes 18)
    light = NUM.replace(fluid_inertia=0.01, profile_every=20)
    sol = js.simulate(scene, state, 5.0, light, average=0)
    return scene, js.simulate(scene, sol.state, 15.0, light, save_every=5.0)


def test_transport_profiles_balance_the_weight(transport):
    """P_zz(z) = −∫_z^∞ ρ_p φ ⟨a_z⟩ dz' (a = non-contact accelerations) within 0.5 % of the bed
    pressure at every height above the glued layer, and within 3 % of max(P_zz(z), P_zz(z_r)) in the
    transport layer, from z_r − 1 d up (P_zz(z_r) ≈ M g̃ ≈ 0.17; measured 1.3 %); the horizontal
    balance there within 5 % of τ (measured 3.3 %: 15 time units of a still-developing flow, the
    slow test holds the steady run); and the Bagnold interface sits in the transport layer with
    P_zz(z_r) ≈ M g̃."""
    scene, sol = transport
    prof, bag = sol.profiles, js.bagnold(sol.profiles, scene)
    z, phi, h = (np.asarray(a) for a in (prof.z, prof.phi, prof.dz))
    P_r = float(jnp.interp(bag.z_r, prof.z, prof.P_zz))
    layer = z > float(bag.z_r) - 1.0
    P_zz = np.maximum(np.asarray(prof.P_zz), P_r)
    for component, accel, bound in (("P_zz", prof.az, 0.03 * P_zz[layer]),
                                    ("P_zx", prof.ax, 0.05 * float(scene.theta))):
        density = phi * np.asarray(accel) * h
        below = -(np.cumsum(density[::-1])[::-1] - 0.5 * density)
        error = np.abs(np.asarray(getattr(prof, component)) - below)
        print(component, "largest error / bound in the layer", np.max(error[layer] / bound))
        assert np.all(error[layer] < bound), component
        if component == "P_zz":
            assert error[z > 1.0].max() < 0.005 * below.max(), error.max()
    assert float(bag.Q) > 0.05 and 0.5 < float(bag.Q_r_over_Q) <= 1.0
    assert 0.3 < float(bag.mu_b) < 1.2
    np.testing.assert_allclose(P_r, float(bag.M), rtol=0.1)


def test_interface_height_does_not_depend_on_the_bin_size(transport):
    """z_r from bins of 0.025, 0.05 and 0.1 d agree within half a coarse bin (0.05 d), for
    both interface rules. Measured: vertex 12.431 / 12.441 / 12.460, centroid 12.570 / 12.580 /
    12.582; with the vertex parabola through 5 bins whatever their size (before 2026-12-18)
    12.401 / 12.441 / 12.511."""
    scene, sol = transport
    for interface in ("vertex", "centroid"):
        z_r = [float(js.bagnold(js.profiles(sol.sums, scene, dz), scene, interface=interface).z_r)
               for dz in (0.025, 0.05, 0.1)]
        print(interface, z_r)
        assert max(z_r) - min(z_r) < 0.05, (interface, z_r)


def test_bed_top_is_where_the_grain_averaged_phi_falls_below_the_bed_value():
    """A bed at φ = 0.58 up to 10 d under a layer at 0.01: its top is the last bin centre
    whose 1 d mean φ exceeds 0.3 — the mean crosses 0.3 at 10.009 d, so the bin below, 9.975."""
    from types import SimpleNamespace

    from jaxsed.diagnostics import bed_top

    z = np.arange(0.025, 20.0, 0.05)
    phi = np.where(z < 10.0, 0.58, 0.01)
    top = bed_top(SimpleNamespace(z=z, dz=np.full_like(z, 0.05), phi=phi))
    assert top == pytest.approx(9.975), top
    assert np.isnan(bed_top(SimpleNamespace(z=z, dz=np.full_like(z, 0.05), phi=0.1 * phi)))


def test_the_interface_is_never_at_the_bed_bottom(transport, monkeypatch):
    """A creep of the first mobile layer over the glued row, times the bottom's P_zz, outweighs
    the transport layer's shear power: z_r stays at the bed surface (BOTTOM_CLEARANCE), where
    without the clearance it falls to the bottom (viscous bedload at Θ = 0.16: z_r = 0.87 d,
    M the whole bed)."""
    from jaxsed import diagnostics

    scene, sol = transport
    prof = sol.profiles
    surface = js.bagnold(prof, scene)
    # the first mobile layer (centres 1.0–1.5 d, over the glued row at 0.5 d) sheared at 0.4,
    # the bed above carried along
    creeping = eqx.tree_at(lambda q: q.vx, prof, prof.vx + 0.4 * jnp.clip(prof.z - 1.0, 0.0, 0.5))
    power, _ = diagnostics.shear_power(creeping)
    assert float(jnp.max(jnp.where(prof.z < 2.0, power, 0.0))) > 2.0 * float(
        jnp.interp(surface.z_r, prof.z, power))  # the bottom's creep does outweigh the surface
    for interface in ("vertex", "centroid"):
        at_surface = js.bagnold(prof, scene, interface=interface)
        held = js.bagnold(creeping, scene, interface=interface)
        assert float(held.z_r) == pytest.approx(float(at_surface.z_r), abs=1e-9), interface
        assert float(held.M) == pytest.approx(float(at_surface.M), rel=1e-9)
    monkeypatch.setattr(diagnostics, "BOTTOM_CLEARANCE", 0.0)
    assert float(diagnostics._interface_height(creeping, 0.5)) < 2.0  # eager: reads the patch


def test_centroid_interface_is_the_vertex_one_moved_continuously(transport):
    """The "centroid" z_r (js.sensitivity's) lies within 0.25 d of the "vertex" one on the
    transport run, and along a large random change of the sums it moves continuously: its
    derivative equals the central difference, and no step of 1 % of the change moves it by more
    than 0.05 d."""
    scene, sol = transport
    prof = sol.profiles
    vertex = float(js.bagnold(prof, scene).z_r)
    centroid = float(js.bagnold(prof, scene, interface="centroid").z_r)
    assert abs(centroid - vertex) < 0.25, (vertex, centroid)
    rng = np.random.default_rng(1)
    direction = jnp.asarray(rng.normal(size=sol.sums.particle.shape)) * sol.sums.particle * 0.3

    def z_r(eps):
        sums = eqx.tree_at(lambda s: s.particle, sol.sums, sol.sums.particle + eps * direction)
        return js.bagnold(js.profiles(sums, scene), scene, interface="centroid").z_r

    path = np.asarray([float(z_r(jnp.asarray(e))) for e in np.linspace(0.0, 1.0, 101)])
    assert np.max(np.abs(np.diff(path))) < 0.05, np.max(np.abs(np.diff(path)))
    step = 1e-6
    fd = (float(z_r(jnp.asarray(0.5 + step))) - float(z_r(jnp.asarray(0.5 - step)))) / (2 * step)
    assert float(jax.grad(z_r)(jnp.asarray(0.5))) == pytest.approx(fd, rel=1e-4, abs=1e-9)
    with pytest.raises(ValueError, match="interface"):
        js.bagnold(prof, scene, interface="peak")


def test_vmap_over_a_batch_equals_a_loop(transport):
    scene, sol = transport
    other = eqx.tree_at(lambda s: s.particle, sol.sums, sol.sums.particle * 1.1)
    batch = jax.tree.map(lambda a, b: jnp.stack([a, b]), sol.sums, other)
    thetas = jnp.asarray([0.1, 0.12])
    scenes = eqx.tree_at(lambda s: s.theta, scene, thetas)
    batched = eqx.filter_vmap(lambda s, sc: js.bagnold(js.profiles(s, sc), sc),
                              in_axes=(0, eqx.if_array(0)))(batch, scenes)
    for i, sums in enumerate((sol.sums, other)):
        single = js.bagnold(js.profiles(sums, scene.replace(theta=float(thetas[i]))),
                            scene.replace(theta=float(thetas[i])))
        for name in single.__dataclass_fields__:
            np.testing.assert_allclose(getattr(batched, name)[i], getattr(single, name),
                                       rtol=1e-12, atol=1e-15, err_msg=name)
    assert float(batched.Q[1]) != float(batched.Q[0])


def test_gradients_match_finite_differences(transport):
    """d(M, μ_b, J_r)/d(sums) along a random direction and dJ_r/dGa, τ_f(z_r)/dΘ, float64."""
    scene, sol = transport
    rng = np.random.default_rng(0)
    direction = jnp.asarray(rng.normal(size=sol.sums.particle.shape)) * sol.sums.particle * 1e-2

    def diagnostics(eps, ga, theta):
        sums = eqx.tree_at(lambda s: s.particle, sol.sums, sol.sums.particle + eps * direction)
        sc = eqx.tree_at(lambda s: (s.Ga, s.theta), scene, (ga, theta))
        bag = js.bagnold(js.profiles(sums, sc), sc)
        return jnp.stack([bag.M, bag.mu_b, bag.J_r, bag.tau_f_r])

    args = (jnp.asarray(0.0), jnp.asarray(float(scene.Ga)), jnp.asarray(float(scene.theta)))
    jac = jax.jacobian(diagnostics, argnums=(0, 1, 2))(*args)
    assert all(bool(jnp.all(jnp.isfinite(j))) for j in jac)
    for arg, j in enumerate(jac):
        step = 1e-6 * max(1.0, abs(float(args[arg])))
        plus, minus = list(args), list(args)
        plus[arg], minus[arg] = args[arg] + step, args[arg] - step
        fd = (diagnostics(*plus) - diagnostics(*minus)) / (2 * step)
        np.testing.assert_allclose(j, fd, rtol=1e-4, atol=1e-9)
    assert float(jnp.abs(jac[0][0])) > 0  # the direction moves M: the test compares something


def test_shear_power_peaks_at_the_bed_surface(transport):
    """The maximum of P_zz γ̇ lies within 1.5 d of the bed surface (φ = φ_b/2), not inside the
    bed where P_zz is large (the raw γ̇ put it 10 d deep there, docs/model-notes.md 14), with
    φ(z_r) in the bedload range and the shear power positive there."""
    scene, sol = transport
    prof = sol.profiles
    bag = js.bagnold(prof, scene)
    surface = bed_surface(sol.state, scene.length)
    assert abs(float(bag.z_r) - surface) < 1.5, (float(bag.z_r), surface)
    assert 0.001 < float(bag.phi_r) < 0.6
    power, _ = shear_power(prof)
    assert float(jnp.interp(bag.z_r, prof.z, power)) > 0.5 * float(jnp.max(power))


@pytest.mark.slow
def test_steady_transport_satisfies_the_momentum_balances(dry_bed):
    """Turbulent bedload (Θ = 0.15, L = 40 d), 20 time units of spin-up, 60 averaged, with the
    fluid inertia scaled by 0.01 (Numerics.fluid_inertia) so that the column is in equilibrium
    with the fluctuating transport; with the model's inertia the 50 d column lags by hundreds of
    time units (docs/model-notes.md). Checks (MODEL.md 7.2, 8.3): P_zi(z) = −∫_z^∞ ρ_p φ⟨a_i⟩
    within 5 %, τ_f(z) − P_zx(z) = τ within 5 % at every height above the glued layer (τ_f from
    the fluid solution) and its fluid half within 2 % with the entrained fluid's kinetic stress
    ("effective", docs/model-notes.md 21, 22), P_zz(z_r) = M g̃ within 8 %, and both
    fluctuation-energy balances integrated over the column within 5 % of the production."""
    scene = js.presets.get("turbulent-bedload", theta=0.15, length=BED_LENGTH)
    numerics = js.Numerics(fluid_inertia=0.01)
    state = with_fluid(scene, numerics, dry_bed, bed_surface(dry_bed, scene.length), relax=True)
    state = kick(state, fraction=0.05, speed=1.0, seed=0)
    state = js.simulate(scene, state, 20.0, numerics, average=0).state
    sol = js.simulate(scene, state, 60.0, numerics, save_every=10.0)
    prof, bag = sol.profiles, js.bagnold(sol.profiles, scene)
    z, phi, h = (np.asarray(a) for a in (prof.z, prof.phi, prof.dz))
    above_glue = z > 1.0
    for component, accel in (("P_zx", prof.ax), ("P_zz", prof.az)):
        density = phi * np.asarray(accel) * h
        expected = -(np.cumsum(density[::-1])[::-1] - 0.5 * density)
        P = np.asarray(getattr(prof, component))
        err = np.abs(P - expected)[above_glue & (phi > 0.01)]
        print(component, "largest error", err.max(), "of", np.abs(P).max())
        assert err.max() < 0.05 * np.abs(P).max(), component
    # the fluid spreads a grain's drag over its volume, the particle stresses use its centre:
    # the two sides agree pointwise only after averaging over a grain diameter, and even then
    # by O(d²) × the force's gradient ("exchange", ≈ 3 % at the bed surface on 80 d); the
    # grains' own half closes to their momentum change (≈ 1 % on 80 d, docs/model-notes.md 18)
    balance = {k: np.asarray(v) for k, v in stress_balance(prof, scene).items()}
    inside = (z > 1.5) & (z < z.max() - 1)
    print({k: (v[inside].min(), v[inside].max()) for k, v in balance.items() if k != "z"},
          "Q", float(bag.Q))
    np.testing.assert_allclose(balance["total"][inside], 1.0, atol=0.05)
    # with the entrained fluid's kinetic stress (the published model's own balance, note 21),
    # split in its halves (effective = 1 + grains − exchange − entrained): the grains' half is
    # their momentum change over the average, noise of a 40 d bed over 60 units that wanders
    # with the window (largest |grains| 0.020 / 0.013 / 0.009 at z = 11.1 / 9.2 / 11.8 d in
    # three consecutive 60-unit windows, 2026-12-20); the fluid's half, what remains, is the
    # coupling's own consistency and holds to 2 % at every height (0.989 the lowest printed)
    assert np.abs(balance["grains"][inside]).max() < 0.025
    np.testing.assert_allclose((balance["effective"] - balance["grains"])[inside], 1.0,
                               atol=0.02)
    # MODEL.md 8.3's "P_zz(z_r) ≈ M g̃": P_zz(z_r)/M = 1.058 / 1.024 / 1.053 in three
    # consecutive 60-unit windows (2026-12-20; the fluid's vertical forces and the box kernel
    # at the interface's φ gradient); a missing stress part or a doubled φ is off by ≫ 10 %
    P_r = float(jnp.interp(bag.z_r, prof.z, prof.P_zz))
    np.testing.assert_allclose(P_r, float(bag.M), rtol=0.08)
    # fluctuation energy (MODEL.md 7.4) integrated over the column, where the fluxes vanish:
    # production = drag + collisional dissipation (measured 1.8 % and 3.4 % apart)
    column = lambda f: float(jnp.sum(f * prof.dz))
    production = column(prof.production_ii)
    assert abs(production - column(prof.drag_ii) - column(prof.coll_ii)) < 0.05 * production
    assert abs(column(prof.production_xz + prof.drag_xz + prof.coll_xz)) < 0.05 * column(
        prof.production_xz)
