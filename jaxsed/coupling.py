"""Two-way coupling of the grains and the fluid column (MODEL.md Sec. 4 and 5.1, 5.5).

Grains feel, at their centre height z_n, the frozen fluid of the last update:

    drag      F_d = c_n u_r,  u_r = u_x(z_n) x̂ − v_n,
              c_n = (π/8) ρ_f d_n² (sqrt(C_∞|u_r|) + sqrt(R_d ν/d_n))²
    F_A       = ∫_sphere ∂τ_f/∂z dV x̂   (4.2 over the grain's volume, not at its centre)
    added mass: (m_n + C_m ρ_f V_n) dv/dt = … + C_m ρ_f V_n ∂u_x/∂t (z_n) x̂   (4.4; the mass is in
              StepConstants.inv_mass)

with u_x linearly interpolated between the wall (u = 0), the cell centres and the top face, and
τ_f linear in each cell. Every `Numerics.fluid_every` steps the fluid is advanced by one
implicit step (5.5) of Δt_f = fluid_every · Δt with the drag density of the grains at that instant
(glued grains included), implicit in the change of u:

    F_k = β_k (u_k^(n+1) − u_k^n) + Σ_n c_n (u^n(z_n) − v_x,n) V_nk/V_n / (AΔz),
    β_k = Σ_n c_n V_nk/V_n / (AΔz)

MODEL.md 5.1's βV = Σ c_n v_x,n V_nk/V_n/(AΔz) (F_k = β_k u_k − βV_k) would evaluate the drag with
the cell velocity u_k instead of u(z_n): near the bed surface, where u is convex, the fluid then
loses ≈ 30 % more than the grains receive (measured; docs/model-notes.md).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from . import native
from .fields import grid_fields
from .fluid import (KAPPA, FluidGrid, drag_factor, implicit_step, mixing_length,
                    particle_free_profile, velocity_gradient)
from .state import FluidColumn, Particles

__all__ = ["FluidForcing", "fluid_forces", "inertia_factor", "update_fluid", "new_column",
           "extend_column", "fluid_profile", "velocity_at"]

EPS_SPEED = 1e-12
"""ε of |u_r| = sqrt(u_r² + ε²): keeps the gradient of the drag finite at u_r = 0 (MODEL.md 4.3)."""


class FluidForcing(eqx.Module):
    """Fluid constants of one chunk (resolved from the Scene inside jit)."""

    nu: jax.Array
    """Kinematic viscosity ν = sqrt(s)/Ga."""
    rho_f: jax.Array
    """Fluid density 1/s."""
    theta: jax.Array
    """Imposed shear stress τ = Θ at the top of the column."""
    added_mass: jax.Array | None
    """C_m ρ_f = 1/(2s) (added mass per unit grain volume), None when switched off."""
    dt_fluid: jax.Array
    """Δt_f = fluid_every · Δt."""
    inertia: float = eqx.field(static=True)
    """Factor on the fluid's inertia ρ_f ∂u/∂t (Numerics.fluid_inertia; 1 = the model)."""
    every: int = eqx.field(static=True)
    length: float = eqx.field(static=True)
    exponent: float = eqx.field(static=True)
    """a of the (1 − φ)^a factor of the fluid stress (5.2)."""
    turbulence: bool = eqx.field(static=True)
    kernel: str = eqx.field(static=True, default="xla")
    """Who evaluates the forces on the grains: "xla" or "native" (`jaxsed.native`)."""
    added_mass_reaction: bool = eqx.field(static=True, default=False)
    """The fluid pays the added-mass force (Scene.added_mass_reaction; with `added_mass` only)."""
    archimedes_at_centre: bool = eqx.field(static=True, default=False)
    """F_A at the grain's centre (Scene.archimedes_at_centre), not over its volume."""
    drag_at_cells: bool = eqx.field(static=True, default=False)
    """The drag sink at the cells' velocities (Scene.drag_at_cells, MODEL.md 5.1 as written)."""
    inertia_above_grains: bool = eqx.field(static=True, default=False)
    """`inertia` only above the highest cell with a grain (Numerics.fluid_inertia_above_grains)."""


def _node_heights(grid: FluidGrid) -> np.ndarray:
    """Heights [M+2] of the interpolation nodes: the wall, the cell centres, the top face."""
    return np.concatenate([[0.0], grid.centres, [grid.top]])


def _node_values(grid: FluidGrid, values):
    """Values at the nodes: 0 at the wall (no slip), the cell values, linear extrapolation to
    the top face."""
    centres = grid.centres
    reach = float((grid.top - centres[-1]) / (centres[-1] - centres[-2]))  # python float: weak
    top = values[-1] + reach * (values[-1] - values[-2])
    return jnp.concatenate([jnp.zeros((1,), values.dtype), values, top[None]])


def _segments(grid: FluidGrid, z):
    """(cell, lower node, weight) of heights z for linear interpolation between the nodes."""
    cell = grid.cell_of(z)
    lower = cell + (z >= jnp.asarray(grid.centres, z.dtype)[cell]).astype(jnp.int32)
    heights = jnp.asarray(_node_heights(grid), z.dtype)
    h0 = heights[lower]
    return cell, lower, (z - h0) / (heights[lower + 1] - h0)


def _interpolate(grid: FluidGrid, values, lower, weight):
    nodes = _node_values(grid, values)
    return nodes[lower] + weight * (nodes[lower + 1] - nodes[lower])


def velocity_at(column: FluidColumn, z):
    """u_x at heights z, linearly interpolated as the grains feel it (wall, centres, top)."""
    _, lower, weight = _segments(column.grid, z)
    return _interpolate(column.grid, column.u, lower, weight)


def _slip_and_drag(ff: FluidForcing, column: FluidColumn, z, vx, vz, diameter):
    """(cell, lower node, weight, u_x − v_x, c_n) of grains at heights z moving at (vx, vz)."""
    cell, lower, weight = _segments(column.grid, z)
    slip = _interpolate(column.grid, column.u, lower, weight) - vx
    c = drag_factor(jnp.sqrt(slip * slip + vz * vz + EPS_SPEED**2), diameter, ff.nu, ff.rho_f)
    return cell, lower, weight, slip, c


def _stress_prefix(grid: FluidGrid, tau):
    """(faces, τ̃ at the faces, slope per cell, prefix integrals of τ̃ and of z τ̃ at the faces)
    of `stress_force`, all float64."""
    f64 = jnp.float64
    faces = jnp.asarray(grid.faces, f64)
    t = tau.astype(f64) - tau[-1].astype(f64)
    dz = jnp.asarray(np.diff(grid.faces), f64)
    slope = jnp.diff(t) / dz
    lo, t_lo = faces[:-1], t[:-1]
    zero = jnp.zeros((1,), f64)
    p0 = jnp.concatenate([zero, jnp.cumsum(t_lo * dz + 0.5 * slope * dz**2)])
    p1 = jnp.concatenate([zero, jnp.cumsum(lo * t_lo * dz + 0.5 * (lo * slope + t_lo) * dz**2
                                           + slope * dz**3 / 3.0)])
    return faces, t, slope, p0, p1


def stress_force(grid: FluidGrid, tau, z, radius):
    """F_A of (4.2) taken over the grain's volume: ∫_sphere ∂τ_f/∂z dV = 2π ∫_{z−R}^{z+R}
    (z' − z) τ_f(z') dz' (by parts; τ_f linear in each cell between its face values, so exactly
    Σ_k V_nk ∂τ_f/∂z|_k). The fluid's momentum equation (5.1) sees the grains through φ by
    sphere–slab overlap; with F_A at the centre instead, the mixture gained 1.6 % of τ L per
    unit time (docs/model-notes.md Sec. 9). Prefix integrals of τ̃ = τ_f − τ_f(top) and z τ̃
    at the faces, in float64 whatever the run's precision: the end-point values are ≈ z τ, and
    their difference ≈ R³ ∂τ/∂z."""
    f64 = jnp.float64
    faces, t, slope, p0, p1 = _stress_prefix(grid, tau)

    def moments(y):  # (∫_0^y τ̃, ∫_0^y z' τ̃)
        k = grid.cell_of(y)
        f, tk, gk, xi = faces[k], t[k], slope[k], y - faces[k]
        return (p0[k] + tk * xi + 0.5 * gk * xi**2,
                p1[k] + f * tk * xi + 0.5 * (f * gk + tk) * xi**2 + gk * xi**3 / 3.0)

    z64, r64 = z.astype(f64), radius.astype(f64)
    a0, a1 = moments(jnp.maximum(z64 - r64, 0.0))
    b0, b1 = moments(z64 + r64)
    return (2.0 * jnp.pi * ((b1 - a1) - z64 * (b0 - a0))).astype(z.dtype)


def centre_stress_force(grid: FluidGrid, tau, z, volume):
    """F_A of (4.2) as MODEL.md writes it: V_n ∂τ_f/∂z at the grain's centre, τ_f linear in
    each cell between its face values (Scene.archimedes_at_centre)."""
    slope = jnp.diff(tau) / jnp.diff(jnp.asarray(grid.faces, tau.dtype))
    return (volume * slope[grid.cell_of(z)]).astype(z.dtype)


def _fluid_forces_xla(ff: FluidForcing, column: FluidColumn, z, vx, vz, diameter, volume):
    grid = column.grid
    _, lower, weight, slip, c = _slip_and_drag(ff, column, z, vx, vz, diameter)
    fx = c * slip + (centre_stress_force(grid, column.tau, z, volume) if ff.archimedes_at_centre
                     else stress_force(grid, column.tau, z, 0.5 * diameter))
    if ff.added_mass is not None:
        fx = fx + ff.added_mass * volume * _interpolate(grid, column.du_dt, lower, weight)
    return fx, -c * vz


@jax.custom_jvp
def _fluid_forces_native(ff: FluidForcing, column: FluidColumn, z, vx, vz, diameter, volume):
    """`_fluid_forces_xla` as the CPU custom call of `jaxsed/native/fluid_forces.cc` (same
    formulas; the [M] node values and prefix integrals computed here, the per-grain look-ups
    there). Derivatives: the XLA formulation's (custom JVP)."""
    native.load()
    grid, dtype = column.grid, z.dtype
    faces, t, slope, p0, p1 = _stress_prefix(grid, column.tau)
    table, lookup = native.cell_lookup(grid)
    zero = jnp.zeros((), dtype)
    scalars = jnp.stack([jnp.asarray(v, dtype) for v in (
        ff.nu, ff.rho_f, zero if ff.added_mass is None else ff.added_mass, EPS_SPEED**2)])
    du_dt = column.du_dt if ff.added_mass is not None else jnp.zeros_like(column.u)
    vector = jax.ShapeDtypeStruct(z.shape, dtype)
    call = jax.ffi.ffi_call(native.FLUID_FORCES[jnp.dtype(dtype).name], (vector, vector),
                            vmap_method="sequential")
    return call(z, vx, vz, diameter, volume,
                jnp.asarray(_node_heights(grid), dtype), jnp.asarray(grid.centres, dtype),
                jnp.asarray(grid.faces[1:], dtype), _node_values(grid, column.u),
                _node_values(grid, du_dt), table, faces, faces[1:], t, slope, p0, p1, scalars,
                added_mass=ff.added_mass is not None, **lookup)


@_fluid_forces_native.defjvp
def _fluid_forces_native_jvp(primals, tangents):
    return jax.jvp(_fluid_forces_xla, primals, tangents)


def fluid_forces(ff: FluidForcing, column: FluidColumn, z, vx, vz, diameter, volume):
    """(F_x, F_z) of the fluid on each grain at height z moving at (vx, vz): drag, F_A (over
    the grain's volume, `stress_force`) and the fluid-acceleration part of the added-mass
    force; by XLA or by the native kernel (`FluidForcing.kernel`; XLA for F_A at the centre)."""
    native_ok = ff.kernel == "native" and not ff.archimedes_at_centre
    forces = _fluid_forces_native if native_ok else _fluid_forces_xla
    return forces(ff, column, z, vx, vz, diameter, volume)


def _drag_fields_xla(ff: FluidForcing, column: FluidColumn, z, vx, vz, diameter, volume):
    """[3, M] (φ, β, Σ_n c_n (u(z_n) − v_x,n) V_nk/V_n/(AΔz)) of the grains for the fluid
    update: `grid_fields` of the rows V_n, c_n and c_n (u(z_n) − v_x,n); with
    `ff.drag_at_cells` a fourth, (βV)_k = Σ_n c_n v_x,n V_nk/V_n/(AΔz) (MODEL.md 5.1)."""
    *_, slip, c = _slip_and_drag(ff, column, z, vx, vz, diameter)
    rows = [volume, c, c * slip] + ([c * vx] if ff.drag_at_cells else [])
    return grid_fields(column.grid, z, 0.5 * diameter, jnp.stack(rows), ff.length)


@jax.custom_jvp
def _drag_fields_native(ff: FluidForcing, column: FluidColumn, z, vx, vz, diameter, volume):
    """`_drag_fields_xla` as one CPU custom call (`jaxsed/native/grid_fields.cc`): the drag
    factors and the three fields in one pass over the grains, no [3, N] rows in memory.
    Derivatives: the XLA formulation's (custom JVP)."""
    native.load()
    grid, dtype = column.grid, z.dtype
    table, lookup = native.cell_lookup(grid)
    scalars = jnp.stack([jnp.asarray(v, dtype) for v in (ff.nu, ff.rho_f, EPS_SPEED**2)])
    call = jax.ffi.ffi_call(native.DRAG_FIELDS[jnp.dtype(dtype).name],
                            jax.ShapeDtypeStruct((3, grid.n_cells), dtype),
                            vmap_method="sequential")
    return call(z, vx, vz, diameter, volume.astype(dtype),
                jnp.asarray(_node_heights(grid), dtype), jnp.asarray(grid.centres, dtype),
                _node_values(grid, column.u), table, jnp.asarray(grid.faces[1:], dtype),
                jnp.asarray(grid.faces, jnp.float64), scalars, length=float(ff.length), **lookup)


@_drag_fields_native.defjvp
def _drag_fields_native_jvp(primals, tangents):
    return jax.jvp(_drag_fields_xla, primals, tangents)


def inertia_factor(ff: FluidForcing, phi, dtype):
    """The factor on ρ_f ∂u/∂t of each fluid cell: `ff.inertia` everywhere, or, with
    `ff.inertia_above_grains`, 1 (the model) at and below the highest cell with φ̂ > 0 and
    `ff.inertia` only in the particle-free column above it."""
    if not ff.inertia_above_grains or phi is None or ff.inertia == 1:
        return ff.inertia
    below_top_grain = jnp.flip(jnp.cumsum(jnp.flip(phi > 0))) > 0
    return jnp.where(below_top_grain, 1.0, ff.inertia).astype(dtype)


def update_fluid(ff: FluidForcing, column: FluidColumn, p: Particles | None, volume,
                 total=None):
    """One implicit fluid step (MODEL.md 5.5) with the grains' drag densities; returns the new
    column and the fluid's shear stress on the wall τ_f(0). `total` sums the grid fields of
    the grains over the devices when they are split (`jaxsed.sharding`)."""
    grid = column.grid
    faces = jnp.asarray(grid.faces, column.u.dtype)
    phi = beta = beta_v = None
    reaction = ff.added_mass is not None and ff.added_mass_reaction
    if p is not None and p.count:
        native_ok = ff.kernel == "native" and not ff.drag_at_cells
        drag_fields = _drag_fields_native if native_ok else _drag_fields_xla
        fields = drag_fields(ff, column, p.z, p.vx, p.vz, p.diameter, volume)
        if reaction:  # A_k = Σ_n V_n a_x,n V_nk/V_n/(AΔz): the grains' acceleration density
            fields = jnp.concatenate([fields, grid_fields(
                grid, p.z, 0.5 * p.diameter, (volume * p.ax)[None], ff.length, ff.kernel)])
        fields = fields if total is None else total(fields)
        phi, beta, drag = fields[0], fields[1], fields[2]
        # F_k = β_k (u_k^new − u_k) + Σ_n c_n (u(z_n) − v_n) V_nk/V_n/(AΔz): implicit in the
        # change of u, and at the current u exactly the drag the grains feel (at their centres),
        # so no momentum is lost between the grains and the fluid
        beta_v = beta * column.u - drag
        if ff.drag_at_cells:  # MODEL.md 5.1 as written: F_k = β_k u_k^new − (βV)_k
            beta_v = fields[3]
        if reaction:
            # the added-mass force C_m ρ_f V_n (∂_t u − a_n) on the grains, paid by the fluid:
            # its ∂_t u part joins the fluid's inertia (implicit_step's added_mass), its a_n part
            # is the source C_m ρ_f A_k (docs/model-notes.md 21)
            beta_v = beta_v + ff.added_mass * fields[-1]
    virtual = ff.added_mass / ff.rho_f if reaction and phi is not None else None  # C_m = 1/2
    factor = inertia_factor(ff, phi, column.u.dtype)
    u, tau = implicit_step(faces, column.u, ff.dt_fluid / factor, ff.theta, ff.nu,
                           ff.rho_f, phi, beta, beta_v, ff.exponent, ff.turbulence, virtual)
    # the light fluid's inertia scales every ρ_f ∂_t u, also the one the added-mass force feels:
    # unscaled, a 100× faster column pumped a resting bed's rocking (docs/model-notes.md 12)
    du_dt = factor * (u - column.u) / ff.dt_fluid
    column = eqx.tree_at(lambda f: (f.u, f.tau, f.du_dt, f.since_update), column,
                         (u, tau, du_dt, jnp.zeros_like(column.since_update)))
    return column, tau[0]


def new_column(grid: FluidGrid, dtype, theta, nu, rho_f, surface: float | None,
               turbulence: bool) -> FluidColumn:
    """A fluid column on `grid`: at rest (`surface` None), or u = 0 below `surface` and the
    particle-free steady profile of τ = Θ over a smooth wall at `surface` above it (MODEL.md 2.2).
    τ_f is left at 0: update the column once before stepping (`bed.with_fluid` does)."""
    centres = grid.centres
    u = np.zeros_like(centres)
    if surface is not None and float(theta) > 0:
        above = np.concatenate([[0.0], centres[centres > surface] - surface])
        profile = np.asarray(particle_free_profile(jnp.asarray(above), float(theta), float(nu),
                                                   float(rho_f), turbulence))
        u[centres > surface] = profile[1:]
    m = grid.n_cells
    return FluidColumn(u=jnp.asarray(u, dtype), tau=jnp.zeros(m + 1, dtype),
                       du_dt=jnp.zeros(m, dtype), since_update=jnp.zeros((), jnp.int32),
                       grid=grid)


def extend_column(column: FluidColumn, top: float, theta, nu, rho_f,
                  turbulence: bool) -> FluidColumn:
    """The column on a taller grid (more stretched cells, the old cells unchanged). The new cells
    continue the profile above the old top as a constant-stress layer (τ_f = Θ, no grains):
    du/dz from (5.2) with ℓ growing at κ from its value at the old top."""
    grid = column.grid.reaching(top)
    old, new = column.grid.centres, grid.centres[column.grid.n_cells:]
    u_old = np.asarray(column.u, np.float64)
    faces = column.grid.faces
    u_faces = np.concatenate([[0.0], 0.5 * (u_old[1:] + u_old[:-1]), [u_old[-1]]])
    ell_top = float(mixing_length(jnp.asarray(faces), jnp.asarray(u_faces), float(nu))[-1])
    z = np.concatenate([old[-1:], new])
    ell = ell_top + KAPPA * (z - faces[-1]) if turbulence else 0.0 * z
    grad = np.asarray(velocity_gradient(float(theta), jnp.asarray(ell), float(nu), float(rho_f)))
    u_new = u_old[-1] + np.cumsum(0.5 * (grad[1:] + grad[:-1]) * np.diff(z))
    dtype = column.u.dtype
    return FluidColumn(u=jnp.asarray(np.concatenate([u_old, u_new]), dtype),
                       tau=jnp.concatenate([column.tau, jnp.full(new.size, theta, dtype)]),
                       du_dt=jnp.concatenate([column.du_dt, jnp.zeros(new.size, dtype)]),
                       since_update=column.since_update, grid=grid)


def fluid_profile(state):
    """(z, u_x) of the state's fluid column at the cell centres (numpy arrays)."""
    if state.fluid is None:
        raise ValueError("the state has no fluid column (Scene.fluid = False)")
    return state.fluid.grid.centres, np.asarray(state.fluid.u)
