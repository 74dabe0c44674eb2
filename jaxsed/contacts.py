"""Contact forces: linear spring-dashpot normal force, Coulomb-capped tangential force, torques.

MODEL.md Sec. 3. For a pair (i, j) with unit normal n from i to j, overlap δ = R_i + R_j − |r_ij|
and approach rate δ̇ = −(v_j − v_i)·n:

    f_n = k_n δ + γ_n δ̇            (clamped at 0 when Scene.clamp_normal: no adhesion)
    γ_n = 2 ζ(e) sqrt(k_n m_red),   m_red = m_i m_j/(m_i + m_j)   (m_red = m_i against a glued body)

In the plane the tangent is t = ŷ × n = (n_z, −n_x), and the contact-point slip rate is the scalar
v_t = (v_j − v_i)·t − (R_i ω_i + R_j ω_j). It is the same in the two slots of a pair (t flips
with n), so one scalar spring ξ per slot describes the pair:

    "spring"  (Cundall–Strack): ξ ← ξ + v_t Δt;  f_t = k_t ξ + γ_t v_t capped at μ_c f_n
                                (on slip ξ shrinks to (f_t − γ_t v_t)/k_t)
    "viscous" (Luding):         f_t = γ_t v_t capped at μ_c f_n

with γ_t = gamma_t_ratio · γ_n. The tangential dashpot of the spring law (MODEL.md: γ_t = 0) is
on by default: without it a sticking contact rings undamped (a rolling sphere's ωR/v oscillates
by ±2.4 %), see docs/model-notes.md.

Force on i: −f_n n + f_t t; torque on i: R_i f_t (about +y). The bottom wall z = 0 is an immovable
frictional plane with its own spring per particle.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from . import native
from .neighbors import branch
from .state import Contacts, Particles

__all__ = ["ContactParams", "contact_forces", "pair_forces", "PairForces", "Partners",
           "partners_of"]


class ContactParams(eqx.Module):
    """Contact constants of a run, resolved once per chunk from Scene and Numerics."""

    k_n: jax.Array
    """Normal stiffness (force per overlap)."""
    zeta: jax.Array
    """Damping ratio giving the target restitution e for every pair."""
    gamma_const: jax.Array | None
    """Constant normal damping (D12 switch), or None for per-pair γ_n = 2 ζ sqrt(k_n m_red)."""
    k_t: jax.Array
    mu_c: jax.Array
    gamma_t_ratio: jax.Array
    sqrt_k_m_wall: jax.Array
    """[N] sqrt(k_n m_i) of each grain against the wall (for γ_n), 0 for glued grains."""
    tangential: str = eqx.field(static=True)
    clamp_normal: bool = eqx.field(static=True)
    rotation: bool = eqx.field(static=True)
    kernel: str = eqx.field(static=True, default="xla")
    """Who walks the slots: "xla" or "native" (the CPU custom call; `jaxsed.native`)."""


class ContactResult(eqx.Module):
    fx: jax.Array
    fz: jax.Array
    torque: jax.Array
    xi: jax.Array
    xi_wall: jax.Array
    overlap: jax.Array
    """Largest overlap of each particle (pairs and wall)."""
    n_contacts: jax.Array
    """Number of touching pairs (each counted once) plus wall contacts."""


def _pair_law(cp: ContactParams, dt, delta, delta_dot, v_t, xi, sqrt_k_m_red, touching):
    """Normal and tangential force magnitudes of the touching slots and the updated springs."""
    if cp.gamma_const is None:
        gamma = 2.0 * cp.zeta * sqrt_k_m_red
    else:
        gamma = cp.gamma_const
    # a dashpot switched on between two steps: the kicks apply the force at t_{n+1} over
    # [t_{n+½}, t_{n+3/2}], the contact began at t_{n+1} − δ/δ̇; scale the dashpot to the part of
    # that span after the onset (second-order restitution, docs/model-notes.md 2)
    onset = (delta > 0) & (delta < delta_dot * dt)
    gamma = jnp.where(onset, gamma * (0.5 + delta / jnp.where(onset, delta_dot * dt, 1.0)), gamma)
    f_n = cp.k_n * delta + gamma * delta_dot
    if cp.clamp_normal:
        f_n = jnp.maximum(f_n, 0.0)
    f_n = jnp.where(touching, f_n, 0.0)
    cap = cp.mu_c * f_n
    damping_t = cp.gamma_t_ratio * gamma * v_t
    if cp.tangential == "spring":
        xi = xi + v_t * dt
        trial = cp.k_t * xi + damping_t
        f_t = jnp.clip(trial, -cap, cap)
        # on slip the spring shrinks so that spring + dashpot equal the Coulomb force
        xi = jnp.where(touching, jnp.where(trial == f_t, xi, (f_t - damping_t) / cp.k_t), 0.0)
    else:
        f_t = jnp.clip(damping_t, -cap, cap)
    return f_n, f_t, xi


class PairForces(eqx.Module):
    """Per-slot contact forces for the diagnostics (stress and energy-flux kernels, MODEL.md 7)."""

    fx: jax.Array
    """[K, N] force on particle i from its slot-k partner (0 for empty or untouching slots)."""
    fz: jax.Array
    dx: jax.Array
    """[K, N] branch vector r_partner − r_i (minimum image)."""
    dz: jax.Array
    partner: jax.Array
    """[K, N] int32 partner index (N for an empty slot)."""
    wall_fx: jax.Array
    """[N] force of the bottom wall on each particle (the wall partner sits at (x_i, 0))."""
    wall_fz: jax.Array


@jax.custom_jvp
def _distance(squared):
    """sqrt(squared) with a zero derivative at 0: the empty slots of particle N − 1 gather the
    particle itself (distance 0), where sqrt's derivative is infinite and reverse mode would
    carry NaN into every gradient. A custom JVP leaves the forward program as it was (a
    `where` around the square root changed XLA's fusion and the trajectories by 1e-10 d)."""
    return jnp.sqrt(squared)


@_distance.defjvp
def _distance_jvp(primals, tangents):
    (squared,), (tangent,) = primals, tangents
    root = jnp.sqrt(squared)
    positive = squared > 0.0
    return root, jnp.where(positive, 0.5 / jnp.where(positive, root, 1.0), 0.0) * tangent


class Partners(eqx.Module):
    """What a slot reads of its partner j: position, velocity and surface speed R_j ω_j (None
    without rotation). Rows of the particles themselves, or of all particles when the table
    belongs to one device's block of rows (`jaxsed.sharding`)."""

    cell: jax.Array
    x_local: jax.Array
    z: jax.Array
    vx: jax.Array
    vz: jax.Array
    spin: jax.Array | None


def partners_of(cp: ContactParams, p: Particles, radius) -> Partners:
    """`Partners` of the particles `p` (radii `radius`)."""
    return Partners(cell=p.cell, x_local=p.x_local, z=p.z, vx=p.vx, vz=p.vz,
                    spin=radius * p.omega if cp.rotation else None)


def _slot(cp: ContactParams, p: Particles, c: Contacts, k: int | slice, spin, sqrt_k, dt,
          q: Partners):
    """Slot `k` of every particle of `p` (all slots as [K, N] arrays for k = slice(None)),
    partners read from `q`: (f_n, f_t, n_x, n_z, updated ξ, overlap, touching, dx, dz); the
    force on the particle is −f_n n + f_t t with t = (n_z, −n_x)."""
    j = c.nbr[k]  # an empty slot (index N) gathers a clamped neighbour but has reach 0
    dx, dz = branch(p.cell, p.x_local, p.z, q.cell[j], q.x_local[j], q.z[j], p.cell_width,
                    p.n_cells)
    dist = _distance(dx * dx + dz * dz)
    delta = c.reach[k] - dist
    touching = delta > 0.0
    inv_dist = 1.0 / jnp.where(touching, dist, 1.0)
    nx, nz = dx * inv_dist, dz * inv_dist
    dvx = q.vx[j] - p.vx
    dvz = q.vz[j] - p.vz
    v_t = dvx * nz - dvz * nx
    if cp.rotation:
        v_t = v_t - (spin + q.spin[j])
    f_n, f_t, xi = _pair_law(cp, dt, delta, -(dvx * nx + dvz * nz), v_t, c.xi[k],
                             sqrt_k * c.sqrt_m_red[k], touching)
    return f_n, f_t, nx, nz, xi, delta, touching, dx, dz


def _wall(cp: ContactParams, p: Particles, c: Contacts, radius, spin, dt):
    """Bottom wall: partner at rest below, n = (0, −1), t = (−1, 0). Returns (f_n, f_t, updated
    ξ, overlap, touching); the force on the grain is (−f_t, f_n), its torque R f_t."""
    delta_w = radius - p.z
    touching_w = ~p.fixed & (delta_w > 0.0)
    v_t_w = p.vx - spin if cp.rotation else p.vx
    f_n_w, f_t_w, xi_wall = _pair_law(cp, dt, delta_w, -p.vz, v_t_w, c.xi_wall,
                                      cp.sqrt_k_m_wall, touching_w)
    return f_n_w, f_t_w, xi_wall, delta_w, touching_w


class SlotSums(eqx.Module):
    """Sums over the table's slots of each grain (the wall contact excluded)."""

    fx: jax.Array
    fz: jax.Array
    f_t: jax.Array
    """Σ f_t: the torque on the grain is R_i times it."""
    overlap: jax.Array
    xi: jax.Array
    """[K, N] updated springs."""
    touching: jax.Array
    """int32 number of touching slots (each pair twice)."""


def _slot_sums_xla(cp: ContactParams, p: Particles, c: Contacts, spin, dt, q: Partners):
    """The slot loop in XLA: each slot's arithmetic runs on [N] vectors that stay in cache —
    1.6× faster on CPU than one pass over [N, K] arrays, whose intermediates XLA writes to
    memory (benchmarks/RESULTS.md). The reference formulation, and the derivatives of the
    native kernel."""
    sqrt_k = jnp.sqrt(cp.k_n)
    fx = fz = f_t_sum = overlap = jnp.zeros_like(p.z)
    xi_slots = []
    touching_slots = jnp.zeros((), jnp.int32)
    for k in range(c.capacity):
        f_n, f_t, nx, nz, xi, delta, touching, _, _ = _slot(cp, p, c, k, spin, sqrt_k, dt, q)
        fx = fx - f_n * nx + f_t * nz
        fz = fz - f_n * nz - f_t * nx
        f_t_sum = f_t_sum + f_t
        overlap = jnp.maximum(overlap, jnp.where(touching, delta, 0.0))
        touching_slots = touching_slots + jnp.sum(touching, dtype=jnp.int32)
        xi_slots.append(xi)
    return SlotSums(fx=fx, fz=fz, f_t=f_t_sum, overlap=overlap, xi=jnp.stack(xi_slots),
                    touching=touching_slots)


def _contact_forces_xla(cp: ContactParams, p: Particles, c: Contacts, radius, dt,
                        q: Partners) -> ContactResult:
    """The slots (`_slot_sums_xla`) and the wall contact in XLA: the reference formulation and
    the derivatives of the native kernel."""
    spin = radius * p.omega if cp.rotation else None
    sums = _slot_sums_xla(cp, p, c, spin, dt, q)
    f_n_w, f_t_w, xi_wall, delta_w, touching_w = _wall(cp, p, c, radius, spin, dt)
    return ContactResult(fx=sums.fx - f_t_w, fz=sums.fz + f_n_w,
                         torque=radius * sums.f_t + radius * f_t_w,
                         xi=sums.xi, xi_wall=xi_wall,
                         overlap=jnp.maximum(sums.overlap, jnp.where(touching_w, delta_w, 0.0)),
                         n_contacts=sums.touching // 2 + jnp.sum(touching_w, dtype=jnp.int32))


@jax.custom_jvp
def _contact_forces_native(cp: ContactParams, p: Particles, c: Contacts, radius, dt,
                           q: Partners) -> ContactResult:
    """`_contact_forces_xla` as the CPU custom call of `jaxsed/native/contact_slots.cc` (same
    law, same order of operations, the slots that do not touch skipped; split over XLA's
    threads): the slot loop and the wall contact of each grain in one pass. Its derivatives
    are those of the XLA formulation (custom JVP), so `grad` and `jvp` see the same function."""
    native.load()
    dtype = p.z.dtype
    name = native.CONTACT_SLOTS[jnp.dtype(dtype).name]
    spin = radius * p.omega if cp.rotation else jnp.zeros_like(p.z)
    gamma = cp.zeta if cp.gamma_const is None else cp.gamma_const
    scalars = jnp.stack([jnp.asarray(v, dtype) for v in (
        cp.k_n, gamma, cp.k_t, cp.mu_c, cp.gamma_t_ratio, dt, p.cell_width, jnp.sqrt(cp.k_n))])
    vector = jax.ShapeDtypeStruct(p.z.shape, dtype)
    shapes = (vector, vector, vector, vector, jax.ShapeDtypeStruct(c.xi.shape, dtype), vector,
              jax.ShapeDtypeStruct((), jnp.int32))
    inputs = dict(  # in the kernel's argument order (native/contact_slots.cc)
        cell=p.cell, x_local=p.x_local, z=p.z, vx=p.vx, vz=p.vz, spin=spin,
        q_cell=q.cell, q_x_local=q.x_local, q_z=q.z, q_vx=q.vx, q_vz=q.vz,
        q_spin=jnp.zeros_like(q.z) if q.spin is None else q.spin,
        nbr=c.nbr, reach=c.reach, sqrt_m_red=c.sqrt_m_red, xi=c.xi, scalars=scalars,
        radius=radius.astype(dtype), fixed=p.fixed, sqrt_k_m_wall=cp.sqrt_k_m_wall.astype(dtype),
        xi_wall=c.xi_wall)
    # the springs are updated in place (xi, xi_wall → the fifth, sixth results): no copies
    order = list(inputs)
    call = jax.ffi.ffi_call(name, shapes, vmap_method="sequential",
                            input_output_aliases={order.index("xi"): 4,
                                                  order.index("xi_wall"): 5})
    fx, fz, torque, overlap, xi, xi_wall, n_contacts = call(
        *inputs.values(), n_cells=np.int64(p.n_cells), rotation=cp.rotation, clamp=cp.clamp_normal,
        spring=cp.tangential == "spring", gamma_const=cp.gamma_const is not None)
    return ContactResult(fx=fx, fz=fz, torque=torque, xi=xi, xi_wall=xi_wall, overlap=overlap,
                         n_contacts=n_contacts)


@_contact_forces_native.defjvp
def _contact_forces_native_jvp(primals, tangents):
    return jax.jvp(_contact_forces_xla, primals, tangents)


def contact_forces(cp: ContactParams, p: Particles, c: Contacts, radius, dt,
                   partners: Partners | None = None):
    """Forces and torques of all contacts at the current positions and velocities.

    The slot-major table is walked slot by slot, by XLA or by the native kernel
    (`ContactParams.kernel`). R_i + R_j and the reduced mass of each slot were stored at the last
    rebuild. `partners` (default: `p` itself) is what the table's indices point into.
    """
    q = partners_of(cp, p, radius) if partners is None else partners
    forces = _contact_forces_native if cp.kernel == "native" else _contact_forces_xla
    return forces(cp, p, c, radius, dt, q)


def pair_forces(cp: ContactParams, p: Particles, c: Contacts, radius) -> PairForces:
    """The force of every slot at the current state, springs as stored (no increment: the force
    the last step applied, with the dashpots at the current velocities)."""
    q = partners_of(cp, p, radius)
    spin = q.spin
    sqrt_k = jnp.sqrt(cp.k_n)
    zero = jnp.zeros((), p.z.dtype)
    # all slots at once ([K, N] arrays, [N] ones broadcast): the same elementwise arithmetic as
    # the step's slot-by-slot loop in a program a K-th the size (this runs inside every averaged
    # chunk, whose compilation it dominated)
    f_n, f_t, nx, nz, _, _, _, bx, bz = _slot(cp, p, c, slice(None), spin, sqrt_k, zero, q)
    f_n_w, f_t_w, *_ = _wall(cp, p, c, radius, spin, zero)
    return PairForces(fx=-f_n * nx + f_t * nz, fz=-f_n * nz - f_t * nx, dx=bx, dz=bz,
                      partner=c.nbr, wall_fx=-f_t_w, wall_fz=f_n_w)
