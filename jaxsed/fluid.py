"""The 1-D RANS fluid column: grid, mixing length, particle-free profile, implicit relaxation.

MODEL.md Sec. 5. Pure functions on cell-centred velocities u_k of a grid of faces z_0 = 0 < … <
z_M (uniform near the bed, geometrically stretched above). Not yet coupled to the particles: the
coupling (drag densities β, βV, φ from the particles, MODEL.md 5.1) and its tests are issue 3.

    ρ_f ∂u/∂t = ∂τ_f/∂z − F/(1 − φ),    τ_f = ρ_f (1 − φ)^a (ν + ℓ² |∂u/∂z|) ∂u/∂z        (5.1, 5.2)
    dℓ/dz = κ [1 − exp(−sqrt(|u| ℓ / (R_c ν)))],   κ = 0.4, R_c = 7, ℓ(0) = 1e-12         (5.4)
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["stretched_faces", "mixing_length", "particle_free_profile", "implicit_step",
           "drag_factor", "C_INF", "R_D",
           "KAPPA", "R_C", "L_SEED"]

KAPPA = 0.4
"""von Kármán constant of the mixing length (MODEL.md 5.3)."""
R_C = 7.0
"""Damping Reynolds number of the improved mixing length (MODEL.md 5.3)."""
L_SEED = 1e-12
"""Seed of the upward ℓ integration (ℓ ≡ 0 is a spurious fixed point of (5.4))."""


def stretched_faces(dz: float, uniform_top: float, top: float, stretch: float = 1.05):
    """Faces [M+1] (numpy float64): Δz = `dz` up to `uniform_top`, then each cell `stretch` × the
    one below until `top` (MODEL.md 5.4)."""
    if not (dz > 0 and uniform_top >= 0 and top > uniform_top and 1.0 <= stretch <= 1.2):
        raise ValueError(f"invalid fluid grid: dz={dz}, uniform_top={uniform_top}, top={top}, "
                         f"stretch={stretch} (need dz > 0, top > uniform_top, 1 <= stretch <= 1.2)")
    n_uniform = int(math.ceil(uniform_top / dz))
    faces = list(np.arange(n_uniform + 1) * dz)
    width = dz
    while faces[-1] < top:
        width *= stretch
        faces.append(faces[-1] + width)
    return np.asarray(faces)


def _mixing_slope(ell, u, nu):
    return KAPPA * (1.0 - jnp.exp(-jnp.sqrt(jnp.abs(u) * ell / (R_C * nu))))


def mixing_length(faces, u_faces, nu):
    """ℓ at the faces from (5.4) integrated upward with Heun's method, u given at the faces."""
    widths = jnp.diff(faces)

    def up(ell, inputs):
        width, u0, u1 = inputs
        k1 = _mixing_slope(ell, u0, nu)
        k2 = _mixing_slope(ell + width * k1, u1, nu)
        ell = ell + 0.5 * width * (k1 + k2)
        return ell, ell

    seed = jnp.full((), L_SEED, dtype=u_faces.dtype)
    _, rest = jax.lax.scan(up, seed, (widths, u_faces[:-1], u_faces[1:]))
    return jnp.concatenate([seed[None], rest])


def _gradient(tau, ell, nu, rho_f):
    """∂u/∂z solving τ = ρ_f (ν + ℓ²|u'|) u' in the stable form of MODEL.md 5.5."""
    return 2.0 * tau / (rho_f * (nu + jnp.sqrt(nu**2 + 4.0 * ell**2 * jnp.abs(tau) / rho_f)))


def particle_free_profile(faces, tau, nu, rho_f, turbulence: bool = True):
    """Steady u at the faces over a smooth wall with τ_f = τ everywhere (MODEL.md 5.5, 5.6a):
    (u, ℓ) integrated together upward with the classical RK4 on the grid."""
    faces = jnp.asarray(faces)

    def rhs(y):
        u, ell = y[0], y[1]
        ell_eff = ell if turbulence else 0.0 * ell
        return jnp.stack([_gradient(tau, ell_eff, nu, rho_f), _mixing_slope(ell, u, nu)])

    def up(y, width):
        k1 = rhs(y)
        k2 = rhs(y + 0.5 * width * k1)
        k3 = rhs(y + 0.5 * width * k2)
        k4 = rhs(y + width * k3)
        y = y + width / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
        return y, y

    y0 = jnp.stack([jnp.zeros((), faces.dtype), jnp.full((), L_SEED, faces.dtype)])
    _, ys = jax.lax.scan(up, y0, jnp.diff(faces))
    return jnp.concatenate([jnp.zeros((1,), faces.dtype), ys[:, 0]])


def implicit_step(faces, u, dt, tau, nu, rho_f, phi=None, beta=None, beta_v=None,
                  exponent: float = 1.0, turbulence: bool = True):
    """One implicit relaxation step of (5.1) for cell-centred u [M] (MODEL.md 5.5).

    The diffusive fluxes and the drag −(β u − βV)/(1 − φ̂) are implicit in u, the eddy viscosity
    ν_t = ℓ²|∂u/∂z| is taken from the current u (one Picard sweep). Boundary conditions: u = 0 at
    the wall face, τ_f = `tau` through the top face. `phi`, `beta`, `beta_v` [M] default to 0
    (no particles); φ̂ = min(φ, 0.8).
    """
    faces = jnp.asarray(faces, u.dtype)
    width = jnp.diff(faces)
    centres = 0.5 * (faces[1:] + faces[:-1])
    zeros = jnp.zeros_like(u)
    phi = zeros if phi is None else jnp.minimum(phi, 0.8)
    beta = zeros if beta is None else beta
    beta_v = zeros if beta_v is None else beta_v

    # u at the faces: 0 at the wall, mean of neighbours inside, extrapolated at the top
    u_faces = jnp.concatenate([jnp.zeros((1,), u.dtype), 0.5 * (u[1:] + u[:-1]),
                               u[-1:] + 0.5 * (u[-1:] - u[-2:-1])])
    spacing = jnp.concatenate([centres[:1], jnp.diff(centres)])  # wall face, interior faces
    grad = jnp.concatenate([u[:1], jnp.diff(u)]) / spacing
    nu_t = zeros
    if turbulence:
        nu_t = mixing_length(faces, u_faces, nu)[:-1] ** 2 * jnp.abs(grad)
    phi_faces = jnp.concatenate([phi[:1], 0.5 * (phi[1:] + phi[:-1])])
    conductance = rho_f * (1.0 - phi_faces) ** exponent * (nu + nu_t) / spacing  # faces 0..M−1
    lower = conductance                      # couples cell k to k−1 through face k
    upper = jnp.concatenate([conductance[1:], jnp.zeros((1,), u.dtype)])  # face k+1; top: flux τ
    porous = 1.0 / (1.0 - phi)
    diag = rho_f * width / dt + lower + upper + beta * width * porous
    rhs = rho_f * width / dt * u + beta_v * width * porous
    rhs = rhs.at[-1].add(tau)
    dl = jnp.concatenate([jnp.zeros((1,), u.dtype), -lower[1:]])
    du = jnp.concatenate([-upper[:-1], jnp.zeros((1,), u.dtype)])
    return jax.lax.linalg.tridiagonal_solve(dl, diag, du, rhs[:, None])[:, 0]


C_INF = 0.5
"""Drag coefficient at large particle Reynolds number (MODEL.md 4.3)."""
R_D = 24.0
"""Stokes constant of the drag law, C_d → R_d / Re (MODEL.md 4.3)."""


def drag_factor(speed, diameter, nu, rho_f):
    """c_n ≥ 0 of the drag F_d = c_n u_r (MODEL.md 4.3), regular at u_r = 0:

        c_n = (π/8) ρ_f d_n² ( sqrt(C_∞ |u_r|) + sqrt(R_d ν / d_n) )²

    `speed` is |u_r|; pass sqrt(|u_r|² + ε²) for finite gradients at u_r = 0."""
    return (jnp.pi / 8.0) * rho_f * diameter**2 * (jnp.sqrt(C_INF * speed)
                                                   + jnp.sqrt(R_D * nu / diameter)) ** 2
