"""The particle-free fluid column against the law of the wall (MODEL.md 5.6a)."""

import numpy as np
import pytest

import jax
import jax.numpy as jnp

from jaxsed.fluid import implicit_step, particle_free_profile, stretched_faces

# MODEL.md 5.6(a): u⁺(z⁺) of (5.2) + (5.4) with κ = 0.4, R_c = 7
TABLE = {1: 1.000, 2: 2.000, 5: 4.950, 10: 8.564, 20: 11.577, 30: 12.982, 50: 14.546,
         100: 16.478, 300: 19.350, 1000: 22.402, 10_000: 28.175}


def wall_units_faces():
    return stretched_faces(0.01, 2.0, 2.0e4, stretch=1.02)


def test_particle_free_profile_reproduces_the_law_of_the_wall():
    faces = wall_units_faces()
    u = np.asarray(particle_free_profile(jnp.asarray(faces), 1.0, 1.0, 1.0))
    for z_plus, u_plus in TABLE.items():
        assert np.interp(z_plus, faces, u) == pytest.approx(u_plus, rel=0.01), z_plus
    # log law with B = 5.15 far from the wall
    assert np.interp(1e4, faces, u) - np.log(1e4) / 0.4 == pytest.approx(5.15, abs=0.05)


def test_laminar_column_is_linear():
    """No turbulence: the implicit step reaches u = τ z/(ρ_f ν) (viscous limit)."""
    faces = jnp.asarray(stretched_faces(0.05, 5.0, 60.0))
    centres = 0.5 * (faces[1:] + faces[:-1])
    tau, nu, rho_f = 0.1, 16.3, 1 / 2.65
    u = jnp.zeros_like(centres)
    for _ in range(3):
        u, stress = implicit_step(faces, u, 1e6, tau, nu, rho_f, turbulence=False)
    np.testing.assert_allclose(u, tau * centres / (rho_f * nu), rtol=1e-8)
    np.testing.assert_allclose(stress, tau, rtol=1e-8)  # steady: τ_f = τ at every face


def test_implicit_relaxation_converges_to_the_particle_free_profile():
    faces = jnp.asarray(wall_units_faces())
    centres = 0.5 * (faces[1:] + faces[:-1])
    step = jax.jit(lambda u: implicit_step(faces, u, 1e5, 1.0, 1.0, 1.0)[0])
    u = jnp.asarray(np.interp(centres, faces, particle_free_profile(faces, 1.0, 1.0, 1.0))) * 0.8
    for _ in range(300):
        u = step(u)
    expected = np.interp(centres, faces, particle_free_profile(faces, 1.0, 1.0, 1.0))
    near = (centres > 1.0) & (centres < 1e4)
    np.testing.assert_allclose(np.asarray(u)[near], expected[near], rtol=0.01)


# MODEL.md 4.3: terminal settling speed W = w_s / sqrt((s − 1) g d)
SETTLING = {0.1: 0.00552, 0.5: 0.02687, 1: 0.05207, 2: 0.09816, 5: 0.2107, 10: 0.3454,
            20: 0.5180, 50: 0.7721, 100: 0.9557}


@pytest.mark.parametrize("Ga, W", SETTLING.items())
@pytest.mark.parametrize("s", [1.1, 2.65, 2000.0])
def test_drag_law_gives_the_terminal_settling_speed(s, Ga, W):
    """Buoyant weight (π/6) d³ g̃ = c_n(w) w at w = W sqrt(s) (simulation units), any s."""
    from scipy.optimize import brentq

    from jaxsed.fluid import drag_factor

    nu, rho_f = np.sqrt(s) / Ga, 1.0 / s
    balance = lambda w: float(drag_factor(w, 1.0, nu, rho_f)) * w - np.pi / 6  # noqa: E731
    w = brentq(balance, 1e-9, 1e3, xtol=1e-14)
    assert w / np.sqrt(s) == pytest.approx(W, rel=2e-3)


def test_drag_limits():
    """Stokes 3π ρ_f ν d u at small speed; C_d → 0.5 at large Reynolds number."""
    from jaxsed.fluid import drag_factor

    nu, rho_f = 0.5, 0.3
    assert float(drag_factor(1e-12, 1.0, nu, rho_f)) == pytest.approx(3 * np.pi * rho_f * nu,
                                                                       rel=1e-5)
    speed = 1e8
    c_d = float(drag_factor(speed, 1.0, nu, rho_f)) * speed / (np.pi / 8 * rho_f * speed**2)
    assert c_d == pytest.approx(0.5, rel=1e-3)


@pytest.mark.parametrize("exponent, expected", [(1.0, 0.42 / np.sqrt(18 * 0.58)),
                                                (0.0, np.sqrt(0.42 / (18 * 0.58)))])
def test_viscous_penetration_into_a_static_bed(exponent, expected):
    """MODEL.md 5.6(c): under Stokes drag a static bed of φ_b = 0.58 lets the flow in over
    λ_b = (1 − φ_b)/sqrt(18 φ_b) ≈ 0.13 d for a = 1, sqrt((1 − φ_b)/(18 φ_b)) ≈ 0.20 d for a = 0.
    Checks the porous terms of the implicit step: drag β u/(1 − φ) and the (1 − φ)^a stress."""
    faces = jnp.asarray(stretched_faces(0.01, 12.0, 40.0))
    centres = 0.5 * (faces[1:] + faces[:-1])
    s, Ga = 2.65, 0.5
    nu, rho_f = np.sqrt(s) / Ga, 1.0 / s
    bed = centres < 10.0
    phi = jnp.where(bed, 0.58, 0.0)
    beta = jnp.where(bed, 18.0 * 0.58 * rho_f * nu, 0.0)  # Stokes drag per unit volume, d = 1
    u = jnp.zeros_like(centres)
    for _ in range(4):
        u, _ = implicit_step(faces, u, 1e8, 0.1, nu, rho_f, phi=phi, beta=beta, exponent=exponent,
                             turbulence=False)
    window = (centres > 8.5) & (centres < 9.7)
    slope = np.polyfit(np.asarray(centres)[window], np.log(np.asarray(u)[window]), 1)[0]
    assert 1.0 / slope == pytest.approx(expected, rel=0.02)


@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_cell_of_finds_the_cell_holding_each_height(dtype):
    """`FluidGrid.cell_of` (table look-up above the uniform part) against a search of the faces,
    on stretched and uniform grids, below the wall and above the top (clipped); heights within
    float32 rounding of a face may land in the neighbour cell."""
    import jax.numpy as jnp

    from jaxsed.fluid import FluidGrid

    rng = np.random.default_rng(5)
    for grid in (FluidGrid.covering(0.05, 15.0, 400.0), FluidGrid.covering(0.1, 3.0, 2000.0, 1.2),
                 FluidGrid.covering(0.05, 15.0, 40.0, 1.0)):
        faces = grid.faces
        z = np.concatenate([rng.uniform(-1.0, grid.top + 5.0, 20000),
                            faces + 0.01 * grid.dz, faces[1:] - 0.01 * grid.dz])
        expected = np.clip(np.searchsorted(faces, z, side="right") - 1, 0, grid.n_cells - 1)
        got = np.asarray(grid.cell_of(jnp.asarray(z, dtype)))
        near_face = np.min(np.abs(z[:, None] - faces[None, :]), axis=1) < 1e-5 * (1 + np.abs(z))
        assert np.all(got[~near_face] == expected[~near_face])
        assert np.all(np.abs(got - expected) <= 1)
