"""The 1-D RANS fluid column: grid, mixing length, particle-free profile, implicit relaxation.

MODEL.md Sec. 5. Pure functions on cell-centred velocities u_k of a grid of faces z_0 = 0 < … <
z_M (uniform near the bed, geometrically stretched above). The coupling to the particles
(drag densities β, βV, φ, and the forces on the grains) is `jaxsed.coupling`.

    ρ_f ∂u/∂t = ∂τ_f/∂z − F/(1 − φ),    τ_f = ρ_f (1 − φ)^a (ν + ℓ² |∂u/∂z|) ∂u/∂z        (5.1, 5.2)
    dℓ/dz = κ [1 − exp(−sqrt(|u| ℓ / (R_c ν)))],   κ = 0.4, R_c = 7, ℓ(0) = 1e-12         (5.4)
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["FluidGrid", "stretched_faces", "mixing_length", "particle_free_profile",
           "implicit_step", "drag_factor", "velocity_gradient", "C_INF", "R_D", "KAPPA", "R_C",
           "L_SEED"]

KAPPA = 0.4
"""von Kármán constant of the mixing length (MODEL.md 5.3)."""
R_C = 7.0
"""Damping Reynolds number of the improved mixing length (MODEL.md 5.3)."""
L_SEED = 1e-12
"""Seed of the upward ℓ integration (ℓ ≡ 0 is a spurious fixed point of (5.4))."""


@dataclasses.dataclass(frozen=True)
class FluidGrid:
    """The fluid grid (MODEL.md 5.4): `n_uniform` cells of height `dz` from the wall, then
    `n_stretched` cells each `stretch` × the one below. Static (hashable): a pytree field of the
    fluid state that sets its shapes; the face heights are constants of the compiled step.

        z_k = k dz (k ≤ n_u),   z_(n_u + j) = n_u dz + dz q (q^j − 1)/(q − 1)   (q = stretch)
    """

    dz: float
    n_uniform: int
    n_stretched: int
    stretch: float = 1.05

    @classmethod
    def covering(cls, dz: float, uniform_top: float, top: float,
                 stretch: float = 1.05) -> "FluidGrid":
        """The smallest grid uniform up to ≥ `uniform_top` whose last face is ≥ `top`."""
        if not (dz > 0 and uniform_top >= 0 and top > uniform_top and 1.0 <= stretch <= 1.2):
            raise ValueError(f"invalid fluid grid: dz={dz}, uniform_top={uniform_top}, top={top},"
                             f" stretch={stretch} (need dz > 0, top > uniform_top, "
                             "1 <= stretch <= 1.2)")
        n_uniform = int(math.ceil(uniform_top / dz - 1e-9))
        grid = cls(float(dz), n_uniform, 1, float(stretch))
        return grid.reaching(top)

    def reaching(self, top: float) -> "FluidGrid":
        """This grid with as many stretched cells as needed for its last face to reach `top`."""
        above = max(top - self.n_uniform * self.dz, self.dz)
        q = self.stretch
        if q == 1.0:
            n = math.ceil(above / self.dz - 1e-9)
        else:
            n = math.ceil(math.log1p(above * (q - 1.0) / (self.dz * q)) / math.log(q) - 1e-9)
        return dataclasses.replace(self, n_stretched=max(int(n), 1))

    @property
    def n_cells(self) -> int:
        return self.n_uniform + self.n_stretched

    @property
    def faces(self) -> np.ndarray:
        """Face heights [n_cells + 1] (numpy float64)."""
        j = np.arange(self.n_stretched + 1, dtype=np.float64)
        q = self.stretch
        above = j * self.dz if q == 1.0 else self.dz * q * (q**j - 1.0) / (q - 1.0)
        return np.concatenate([np.arange(self.n_uniform) * self.dz,
                               self.n_uniform * self.dz + above])

    @property
    def centres(self) -> np.ndarray:
        f = self.faces
        return 0.5 * (f[1:] + f[:-1])

    @property
    def top(self) -> float:
        return float(self.faces[-1])

    @functools.cached_property
    def _fine_cells(self) -> np.ndarray:
        """int32 [⌈top/dz⌉ + 1]: the cell holding m dz. No cell is thinner than dz, so the
        interval [m dz, (m + 1) dz) holds at most one face."""
        heights = np.arange(int(math.ceil(self.top / self.dz)) + 1) * self.dz
        cells = np.searchsorted(self.faces, heights, side="right") - 1
        return np.clip(cells, 0, self.n_cells - 1).astype(np.int32)

    def cell_of(self, z):
        """int32 index of the cell holding height z (clipped to the grid; at a face rounding may
        give the neighbour cell, harmless for the continuous interpolants). Above the uniform
        part, a table look-up at resolution dz and one face comparison: the closed form needs a
        log1p per height, which cost 3× the look-up in a coupled float32 step."""
        fine = jnp.floor(z / self.dz)
        if self.stretch == 1.0:
            return jnp.clip(fine, 0, self.n_cells - 1).astype(jnp.int32)
        table = self._fine_cells
        k = jnp.asarray(table)[jnp.clip(fine, 0, table.size - 1).astype(jnp.int32)]
        upper = jnp.asarray(self.faces[1:], z.dtype)
        return jnp.minimum(k + (z >= upper[k]).astype(jnp.int32), self.n_cells - 1)


def stretched_faces(dz: float, uniform_top: float, top: float, stretch: float = 1.05):
    """Faces [M+1] (numpy float64) of `FluidGrid.covering(dz, uniform_top, top, stretch)`."""
    return FluidGrid.covering(dz, uniform_top, top, stretch).faces


def _mixing_slope(ell, u, nu):
    return KAPPA * (1.0 - jnp.exp(-jnp.sqrt(jnp.abs(u) * ell / (R_C * nu))))


@jax.jit  # called eagerly too (extend_column): one compiled scan per shape, not one per call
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


def velocity_gradient(tau, ell, nu, rho_f):
    """∂u/∂z solving τ = ρ_f (ν + ℓ²|u'|) u' in the stable form of MODEL.md 5.5."""
    return 2.0 * tau / (rho_f * (nu + jnp.sqrt(nu**2 + 4.0 * ell**2 * jnp.abs(tau) / rho_f)))


@functools.partial(jax.jit, static_argnames="turbulence")  # eager callers: compiled once per shape
def particle_free_profile(faces, tau, nu, rho_f, turbulence: bool = True):
    """Steady u at the faces over a smooth wall with τ_f = τ everywhere (MODEL.md 5.5, 5.6a):
    (u, ℓ) integrated together upward with the classical RK4 on the grid."""
    faces = jnp.asarray(faces)

    def rhs(y):
        u, ell = y[0], y[1]
        ell_eff = ell if turbulence else 0.0 * ell
        return jnp.stack([velocity_gradient(tau, ell_eff, nu, rho_f), _mixing_slope(ell, u, nu)])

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
                  exponent: float = 1.0, turbulence: bool = True, added_mass=None):
    """One implicit relaxation step of (5.1) for cell-centred u [M] (MODEL.md 5.5); returns the
    new u and τ_f [M+1] at the faces (wall face first, τ at the top face).

    The diffusive fluxes and the drag −(β u − βV)/(1 − φ̂) are implicit in u. The turbulent flux
    ρ_f ℓ²|u'|u' is linearised about the current u (Newton: 2 ν_t u'_new − ν_t u'_old, with
    ν_t = ℓ²|u'| and ℓ from (5.4) on the current u): a lagged ν_t alone (Picard) makes the steady
    iteration u'_new = τ/(ρ_f ℓ² u'_old) oscillate with factor −1 in the log layer, whereas this
    converges in a few updates at any Δt and is the true linearisation for small steps.
    Boundary conditions: u = 0 at the wall face, τ_f = `tau` through the top face. `phi`, `beta`,
    `beta_v` [M] default to 0 (no particles); φ̂ = min(φ, 0.8). With `added_mass` C_m (None:
    off) the fluid also carries the grains' added mass, ρ_f (1 + C_m φ̂/(1 − φ̂)) ∂u/∂t (the
    reaction to the fluid-acceleration part of the added-mass force; docs/model-notes.md 21).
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
    jump = jnp.concatenate([u[:1], jnp.diff(u)])  # u_k − u_(k−1) across faces 0..M−1
    nu_t = zeros
    if turbulence:
        nu_t = mixing_length(faces, u_faces, nu)[:-1] ** 2 * jnp.abs(jump / spacing)
    phi_faces = jnp.concatenate([phi[:1], 0.5 * (phi[1:] + phi[:-1])])
    porosity = rho_f * (1.0 - phi_faces) ** exponent / spacing
    conductance = porosity * (nu + 2.0 * nu_t)  # faces 0..M−1
    explicit = porosity * nu_t * jump  # flux to subtract: τ_f = conductance Δu_new − explicit
    lower = conductance                      # couples cell k to k−1 through face k
    upper = jnp.concatenate([conductance[1:], jnp.zeros((1,), u.dtype)])  # face k+1; top: flux τ
    porous = 1.0 / (1.0 - phi)
    inertia = rho_f * width / dt
    if added_mass is not None:
        inertia = inertia * (1.0 + added_mass * phi * porous)
    diag = inertia + lower + upper + beta * width * porous
    # cell k gains the flux through face k+1 and loses the one through face k
    source = jnp.concatenate([explicit, jnp.zeros((1,), u.dtype)])
    rhs = inertia * u + beta_v * width * porous + source[:-1] - source[1:]
    rhs = rhs.at[-1].add(tau)
    dl = jnp.concatenate([jnp.zeros((1,), u.dtype), -lower[1:]])
    du = jnp.concatenate([-upper[:-1], jnp.zeros((1,), u.dtype)])
    u = jax.lax.linalg.tridiagonal_solve(dl, diag, du, rhs[:, None])[:, 0]
    # τ_f at the faces: the fluxes the solve applied (so ∂τ_f/∂z is the fluid's own stress balance)
    stress = conductance * jnp.concatenate([u[:1], jnp.diff(u)]) - explicit
    return u, jnp.concatenate([stress, jnp.full((1,), tau, u.dtype)])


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
