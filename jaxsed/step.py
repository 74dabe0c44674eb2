"""One DEM step (velocity Verlet) and the jitted chunk loop that runs many of them.

MODEL.md Sec. 6. Kick–drift–kick: v½ = v + a Δt/2; x ← x + v½ Δt; forces at x and at the
half-step-predicted velocity v½ + a Δt/2 (dashpot, friction, and later drag); v ← v½ + a_new Δt/2.

The loop is two nested `while_loop`s: the inner one steps while the Verlet list is valid, the outer
one rebuilds it. Leaving the inner loop for a rebuild is cheaper on CPU than a `cond` in every step
(../shared/PERF.md), and the loop stops at the first error so the state shows where it went wrong.

Forces that are not contacts come from `body_forces` (gravity and buoyancy now; the fluid coupling
adds drag and the ∂τ_f/∂z force there) and the effective mass from `make_constants`.
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp

from .contact_law import DURAN_DAMPING, MEAN_MASS, damping_ratio, force_duration
from .contacts import ContactParams, contact_forces
from .neighbors import needs_rebuild, rebuild
from .scene import Numerics, Scene
from .state import ErrorCode, Particles, SimState

__all__ = ["StepConstants", "make_constants", "time_step", "accelerations", "run_steps",
           "kinetic_energy"]


class StepConstants(eqx.Module):
    """Per-run constants resolved once per chunk (not in the step)."""

    dt: jax.Array
    radius: jax.Array
    mass: jax.Array
    """Dry mass π d³/6 (the buoyant weight in units ρ_p g̃ d³)."""
    inv_mass: jax.Array
    """1/m_eff for mobile particles (added mass included when switched on), 0 for glued ones."""
    inv_inertia: jax.Array
    contact: ContactParams
    max_overlap: float = eqx.field(static=True)
    gravity: bool = eqx.field(static=True)
    damping: float | None = eqx.field(static=True)
    """Background damping rate (settling only): F −= damping · m v. None = off, not traced."""


def scene_arrays(scene: Scene, dtype) -> Scene:
    """The scene with every float leaf as an array of the run's dtype (jit sees values, not
    constants, so a new Θ or e does not recompile, and float32 runs stay float32)."""
    return jax.tree.map(lambda leaf: jnp.asarray(leaf, dtype), scene)


def time_step(scene: Scene, numerics: Numerics, min_diameter: float) -> float:
    """Δt = t_c,min / dt_fraction (or Numerics.dt): t_c,min is the force-contact duration of the
    two smallest grains (MODEL.md 6) — π sqrt(m_red/k_n) for e → 1, shorter for strongly damped
    clamped contacts (0.30 of it at e = 0.01, where the dashpot sets the time scale)."""
    if numerics.dt is not None:
        return float(numerics.dt)
    k_n = numerics.stiffness * MEAN_MASS
    m_red = 0.5 * MEAN_MASS * min_diameter**3
    if scene.duran_constant_damping:
        zeta = DURAN_DAMPING / (2.0 * math.sqrt(k_n * m_red))
    else:
        zeta = float(damping_ratio(float(scene.e), scene.clamp_normal))
    t_c = min(math.pi, float(force_duration(zeta, scene.clamp_normal))) * math.sqrt(m_red / k_n)
    return t_c / numerics.dt_fraction


def make_constants(scene: Scene, numerics: Numerics, p: Particles, dt,
                   damping: float | None = None) -> StepConstants:
    """Resolve masses, inertias and contact parameters for one chunk (inside jit)."""
    dtype = p.z.dtype
    radius = 0.5 * p.diameter
    mass = p.mass
    inv_mass = jnp.where(p.fixed, 0.0, 1.0 / mass)
    inv_inertia = jnp.where(p.fixed | (not scene.rotation), 0.0, 10.0 / (mass * p.diameter**2))
    k_n = jnp.asarray(numerics.stiffness * MEAN_MASS, dtype)
    contact = ContactParams(
        k_n=k_n,
        zeta=damping_ratio(scene.e, scene.clamp_normal).astype(dtype),
        gamma_const=jnp.asarray(DURAN_DAMPING, dtype) if scene.duran_constant_damping else None,
        k_t=scene.k_t_ratio * k_n, mu_c=scene.mu_c, gamma_t_ratio=scene.gamma_t_ratio,
        sqrt_k_m_wall=jnp.where(p.fixed, 0.0, jnp.sqrt(k_n * mass)),
        tangential=scene.tangential, clamp_normal=scene.clamp_normal, rotation=scene.rotation)
    return StepConstants(dt=jnp.asarray(dt, dtype), radius=radius, mass=mass, inv_mass=inv_mass,
                         inv_inertia=inv_inertia, contact=contact,
                         max_overlap=numerics.max_overlap, gravity=scene.gravity,
                         damping=damping)


def body_forces(k: StepConstants, vx, vz):
    """Non-contact forces: buoyant weight −m g̃ ẑ (MODEL.md 4.1), and settling damping if on."""
    fx = jnp.zeros_like(vx)
    fz = -k.mass if k.gravity else jnp.zeros_like(vz)
    if k.damping is not None:
        fx = fx - k.damping * k.mass * vx
        fz = fz - k.damping * k.mass * vz
    return fx, fz


def accelerations(k: StepConstants, p: Particles, c):
    """(a_x, a_z, α, contact result) of all forces at p's positions and velocities."""
    res = contact_forces(k.contact, p, c, k.radius, k.dt)
    bx, bz = body_forces(k, p.vx, p.vz)
    return (res.fx + bx) * k.inv_mass, (res.fz + bz) * k.inv_mass, res.torque * k.inv_inertia, res


def _drift(p: Particles, dt, vx, vz):
    """x ← x + v Δt in (column, offset) coordinates, re-normalising the offset into its column."""
    x_local = p.x_local + vx * dt
    shift = jnp.floor(x_local / p.cell_width)
    x_local = x_local - shift * p.cell_width
    cell = (p.cell + shift.astype(p.cell.dtype)) % p.n_cells
    return cell, x_local, p.z + vz * dt


def _check(state: SimState, k: StepConstants, p: Particles, overlap, t):
    """OR the error bits raised by this step into the state; remember the first culprit."""
    codes = (jnp.where(~(jnp.isfinite(p.z) & jnp.isfinite(p.x_local) & jnp.isfinite(p.vx)
                         & jnp.isfinite(p.vz)), ErrorCode.NON_FINITE, 0)
             | jnp.where(overlap > k.max_overlap, ErrorCode.OVERLAP, 0)
             | jnp.where((p.z < 0.0) & ~p.fixed, ErrorCode.BELOW_WALL, 0)).astype(jnp.int32)
    raised = jax.lax.reduce(codes, jnp.int32(0), jax.lax.bitwise_or, (0,))
    first = (state.error == 0) & (raised != 0)
    return (state.error | raised,
            jnp.where(first, jnp.argmax(codes != 0).astype(jnp.int32), state.error_particle),
            jnp.where(first, t, state.error_time))


def step(k: StepConstants, state: SimState) -> SimState:
    """Advance one velocity-Verlet step."""
    p, c, dt = state.particles, state.contacts, k.dt
    half = 0.5 * dt
    vx = vx_half = p.vx + half * p.ax
    vz = vz_half = p.vz + half * p.az
    omega = p.omega + half * p.alpha
    cell, x_local, z = _drift(p, dt, vx, vz)
    # velocity-dependent forces see the velocity predicted at the new time, v½ + a_old Δt/2:
    # second order in Δt (the half-step velocity alone biases e by O(Δt), 4 % at e = 0.3)
    moved = eqx.tree_at(lambda q: (q.cell, q.x_local, q.z, q.vx, q.vz, q.omega), p,
                        (cell, x_local, z, vx + half * p.ax, vz + half * p.az,
                         omega + half * p.alpha))
    ax, az, alpha, res = accelerations(k, moved, c)
    vx = vx + half * ax
    vz = vz + half * az
    omega = omega + half * alpha
    t = state.t + dt.astype(state.t.dtype)

    particles = eqx.tree_at(lambda q: (q.vx, q.vz, q.omega, q.ax, q.az, q.alpha), moved,
                            (vx, vz, omega, ax, az, alpha))
    error, culprit, when = _check(state, k, particles, res.overlap, t)
    travel = c.travel + dt * jnp.sqrt(jnp.max(vx_half * vx_half + vz_half * vz_half))
    contacts = eqx.tree_at(lambda q: (q.xi, q.xi_wall, q.travel), c, (res.xi, res.xi_wall, travel))
    return eqx.tree_at(
        lambda s: (s.particles, s.contacts, s.t, s.error, s.error_particle, s.error_time,
                   s.max_overlap),
        state, (particles, contacts, t, error, culprit, when,
                jnp.maximum(state.max_overlap, jnp.max(res.overlap, initial=0.0))))


def _rebuild(state: SimState) -> SimState:
    contacts, error = rebuild(state.particles, state.contacts)
    return eqx.tree_at(lambda s: (s.contacts, s.error), state, (contacts, state.error | error))


def run_steps(k: StepConstants, state: SimState, n_steps) -> SimState:
    """Run `n_steps` steps (a traced integer), rebuilding the neighbour table when due.

    Stops early at the first error; `state.t` then tells how far it got.
    """
    if state.particles.count == 0:
        return eqx.tree_at(lambda s: s.t, state, state.t + n_steps * k.dt.astype(state.t.dtype))

    def healthy(s, i):
        return (i < n_steps) & (s.error == 0)

    def inner(carry):
        s, i = carry
        return step(k, s), i + 1

    def outer(carry):
        s, i = carry
        s = jax.lax.cond(needs_rebuild(s.contacts), _rebuild, lambda q: q, s)
        return jax.lax.while_loop(
            lambda cr: healthy(*cr) & ~needs_rebuild(cr[0].contacts),
            inner, (s, i))

    state, _ = jax.lax.while_loop(lambda cr: healthy(*cr), outer, (state, jnp.zeros((), jnp.int32)))
    return state


def kinetic_energy(p: Particles):
    """Translational + rotational kinetic energy of the mobile particles (dry masses)."""
    rot = 0.1 * p.diameter**2 * p.omega**2
    return 0.5 * jnp.sum(jnp.where(p.fixed, 0.0, p.mass * (p.vx**2 + p.vz**2 + rot)))
