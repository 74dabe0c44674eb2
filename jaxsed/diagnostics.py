"""Time-averaged granular profiles and the Bagnold interface (MODEL.md Sec. 7).

Three pure steps, each usable on its own:

1. `new_sums` sets up a `ProfileSums`: float64 running sums on a fixed bin grid (uniform bins of
   `Numerics.profile_dz` up to `Numerics.profile_uniform` above the bed surface, then each bin
   5 % taller, up to the top of the fluid grid). `accumulate` adds one sample of the state to it
   (the driver calls it every `Numerics.profile_every` steps inside the jitted chunk, so no
   trajectory is stored). Sums are additive: two runs' sums of the same grid can be added.
2. `profiles(sums, scene, dz)` turns the sums into `Profiles` on bins of `dz` (an integer multiple
   of the base bin; the stretched upper bins are merged by the same factor).
3. `bagnold(prof, scene)` locates the Bagnold interface z_r and evaluates the quantities of
   MODEL.md 7.5 there (`BagnoldInterface`).

`profiles` and `bagnold` are jnp functions of arrays: they vmap over a batch of sums and are
differentiable with respect to the sums and the scene's Θ, s and Ga.

Kernels (MODEL.md 7.1–7.2): particle quantities use the box kernel at the centre; contact stresses
use the segment kernel K between the two centres, exactly (the length of the segment inside each
bin, accumulated in O(N + bins) by a cumulative sum); a wall contact is a segment from the centre
down to the wall. Units: ρ_p = d = g̃ = 1, so stresses are in ρ_p g̃ d and φ⟨·⟩ needs no ρ_p.
"""

from __future__ import annotations

import functools
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from . import native
from .contacts import pair_forces
from .coupling import velocity_at
from .fields import bed_surface
from .fluid import FluidGrid
from .scene import Numerics, Scene
from .state import SimState
from .step import StepConstants, body_forces, make_constants, scene_arrays, time_step

__all__ = ["ProfileSums", "Profiles", "BagnoldInterface", "new_sums", "accumulate", "profiles",
           "bagnold", "sample_state", "shear_power", "window_integral", "stress_balance", "bed_top",
           "lower_bound",
           "PARTICLE_SUMS",
           "CONTACT_SUMS", "COLLISION_SUMS", "INTERFACES", "CENTROID_LEVEL", "check_interface"]

PARTICLE_SUMS = ("V", "vx", "vz", "vxvx", "vzvz", "vxvz", "vzvxvx", "vzvzvz", "vzvzvx",
                 "up", "up_vx", "up_vz", "down", "down_vx", "down_vz",
                 "ax", "az", "axvx", "axvz", "azvx", "azvz")
"""Box-kernel sums Σ_n V_n A_n (A = 1, v_x, …, H(v_z), a_x v_x, …) per bin; a = non-contact
acceleration (MODEL.md 7.2), up/down = H(±v_z)."""
CONTACT_SUMS = ("xx", "zz", "zx", "xz", "flux_xx", "flux_xz", "flux_zx", "flux_zz")
"""Segment-kernel sums over ordered pairs (m, n), F = force on m by n, r = x^m − x^n:
ij = Σ F_j r_i K h (xx: F_x r_x, zz: F_z r_z, zx: F_x r_z, xz: F_z r_x) and
flux_jk = Σ F_j v̄_k r_z K h with v̄ = (v^m + v^n)/2 (K h: the fraction of the segment in the bin)."""
COLLISION_SUMS = ("xx", "xz", "zx", "zz")
"""Box-kernel (at z^m) sums Σ F_i (v_j^m − v_j^n) of the collisional dissipation Γ^coll_ij."""
FLUID_SUMS = ("u", "tau")
"""Bin-width integrals of the fluid solution: ∫ u_x dz and ∫ τ_f dz over each bin."""


ROUND_UNIFORM = 5.0
ROUND_TOP = 50.0


class ProfileSums(eqx.Module):
    """Running float64 sums of the samples of a run on a fixed bin grid (see module doc)."""

    n_samples: jax.Array
    """Number of samples added."""
    escaped: jax.Array
    """Particle-samples above the grid's top (dropped from the sums; should stay 0)."""
    particle: jax.Array
    """[len(PARTICLE_SUMS), B]."""
    contact: jax.Array
    """[len(CONTACT_SUMS), B]."""
    collision: jax.Array
    """[len(COLLISION_SUMS), B]."""
    fluid: jax.Array
    """[len(FLUID_SUMS), B] (zeros for a dry scene)."""
    bins: FluidGrid = eqx.field(static=True)
    length: float = eqx.field(static=True)


def extend_sums(sums: ProfileSums, bins: FluidGrid) -> ProfileSums:
    """`sums` on the taller `bins` that extend its own (the same dz, uniform cells and stretch,
    more stretched cells: the bins of a run whose fluid column grew, `new_sums`), the new bins
    empty — nothing was sampled there while they did not exist (a grain above the old top was
    counted in `escaped`). ValueError for bins that do not extend these."""
    old = sums.bins
    if bins == old:
        return sums
    if (bins.dz, bins.n_uniform, bins.stretch) != (old.dz, old.n_uniform, old.stretch) or (
            bins.n_stretched < old.n_stretched):
        raise ValueError(f"extend_sums: bins {bins} do not extend {old} (the same dz, uniform "
                         "cells and stretch with more stretched cells)")
    extra = bins.n_cells - old.n_cells
    pad = lambda a: jnp.pad(a, ((0, 0), (0, extra)))
    return ProfileSums(n_samples=sums.n_samples, escaped=sums.escaped,
                       particle=pad(sums.particle), contact=pad(sums.contact),
                       collision=pad(sums.collision), fluid=pad(sums.fluid), bins=bins,
                       length=sums.length)


def kept_sums(sums: ProfileSums | None, dtype: str) -> ProfileSums | None:
    """A closed window's sums kept at the run's precision `dtype` (Numerics.dtype): summed in
    float64 while the window ran, rounded to float32 for a float32 run once it closed — the
    averaged windows a checkpoint carries take half the space, and the Bagnold fields of their
    average move by ≤ 6e-8 relative (docs/model-notes.md 26). Added up in float64 again
    (`merge_sums`)."""
    if sums is None or dtype == "float64":
        return sums
    return jax.tree.map(lambda a: jnp.asarray(a, dtype), sums)


def on_common_bins(parts: list[ProfileSums]) -> list[ProfileSums]:
    """`parts` on the tallest of their bins (`extend_sums`): the windows of one run, whose bins
    grow with its fluid column, then add up."""
    tallest = max((p.bins for p in parts), key=lambda b: b.n_cells)
    return [extend_sums(p, tallest) for p in parts]


def new_sums(scene: Scene, numerics: Numerics, state: SimState,
             bins: FluidGrid | None = None) -> ProfileSums:
    """Empty sums on `bins`, by default the bin grid of `numerics` for this state (the bed
    surface is found on the host)."""
    zeros = lambda names, b: jnp.zeros((len(names), b.n_cells), jnp.float64)
    if bins is not None:
        return ProfileSums(n_samples=jnp.zeros((), jnp.float64),
                           escaped=jnp.zeros((), jnp.float64), particle=zeros(PARTICLE_SUMS, bins),
                           contact=zeros(CONTACT_SUMS, bins),
                           collision=zeros(COLLISION_SUMS, bins), fluid=zeros(FLUID_SUMS, bins),
                           bins=bins, length=float(scene.length))
    p = state.particles
    surface = bed_surface(state, scene.length) if p.count else 0.0
    highest = float(jnp.max(p.z + 0.5 * p.diameter)) if p.count else 0.0
    # heights rounded up (5 d, 50 d) so that later runs of the same bed get the same bins and
    # reuse the compiled chunk
    uniform_top = ROUND_UNIFORM * math.ceil((surface + numerics.profile_uniform) / ROUND_UNIFORM)
    top = (state.fluid.grid.top if state.fluid is not None
           else ROUND_TOP * math.ceil((highest + ROUND_TOP) / ROUND_TOP))
    top = max(top, uniform_top + numerics.profile_dz)
    bins = FluidGrid.covering(numerics.profile_dz, uniform_top, top)
    return new_sums(scene, numerics, state, bins)


@eqx.filter_jit
def _sample_state(scene: Scene, numerics: Numerics, state: SimState, sums: ProfileSums, dt):
    return accumulate(sums, make_constants(scene, numerics, state.particles, dt), state)


def sample_state(scene: Scene, numerics: Numerics, state: SimState,
                 sums: ProfileSums | None = None) -> ProfileSums:
    """`sums` (new ones if None) plus one sample of `state`, outside a run: profiles of a
    snapshot, or of states the user produced."""
    sums = new_sums(scene, numerics, state) if sums is None else sums
    p = state.particles
    dt = time_step(scene, numerics, float(jnp.min(p.diameter)) if p.count else 1.0)
    return _sample_state(scene_arrays(scene, numerics.dtype), numerics, state, sums,
                         jnp.asarray(dt, numerics.dtype))


def _bin_scatter(bins: FluidGrid, cell, weights):
    """Σ of the rows of `weights` [F, n] into the bins `cell` [n] → [F, B]."""
    return jax.vmap(lambda w: jnp.zeros(bins.n_cells, jnp.float64).at[cell].add(w))(weights)


def _below(bins: FluidGrid, faces, z, density):
    """Σ_s density_s · (length of [0, z_s] inside each bin), for the rows of `density` [F, n]."""
    cell = bins.cell_of(z)
    part = _bin_scatter(bins, cell, density * (z - faces[cell])[None])
    count = _bin_scatter(bins, cell, density)
    above = jnp.sum(count, axis=1, keepdims=True) - jnp.cumsum(count, axis=1)
    return above * jnp.diff(faces)[None] + part


def _segment_sums(bins: FluidGrid, faces, z_lo, z_hi, weights):
    """Σ_s w_s · (fraction of the segment [z_lo, z_hi] inside each bin), exact for the box kernel
    (MODEL.md 7.2's K times the bin height); a segment shorter than 1e-9 counts at its point."""
    length = z_hi - z_lo
    point = length < 1e-9
    density = jnp.where(point, 0.0, weights / jnp.where(point, 1.0, length))
    spread = _below(bins, faces, z_hi, density) - _below(bins, faces, z_lo, density)
    return spread + _bin_scatter(bins, bins.cell_of(z_lo), jnp.where(point, weights, 0.0))


def _contact_rows_xla(bins: FluidGrid, z, vx, vz, partner, fx, fz, dx, dz, wall_fx, wall_fz):
    """The contact part of a sample: [8, B] contact-stress and flux rows spread over each
    contact's segment (MODEL.md 7.2's box kernel), [4, B] collisional rows at the owner's bin;
    the bottom wall as a partner at (x_m, 0). Heights and velocities in float64, the slots'
    forces and branch vectors [K, N] in the run's precision (`contacts.PairForces`)."""
    faces = jnp.asarray(bins.faces, jnp.float64)
    f64 = lambda a: a.astype(jnp.float64)
    count = z.shape[0]
    inside = (z >= 0.0) & (z < bins.top)
    j = jnp.minimum(partner, count - 1)
    valid = (partner < count) & inside[None, :] & inside[j]
    fx, fz = f64(fx), f64(fz)
    rx, rz = -f64(dx), -f64(dz)  # x^m − x^n, m = the slot's owner, n = its partner
    vbx, vbz = 0.5 * (vx[None] + vx[j]), 0.5 * (vz[None] + vz[j])
    zm = jnp.broadcast_to(z[None], rz.shape)
    lo, hi = jnp.minimum(zm, zm - rz), jnp.maximum(zm, zm - rz)
    pair = jnp.stack([fx * rx, fz * rz, fx * rz, fz * rx,
                      fx * vbx * rz, fx * vbz * rz, fz * vbx * rz, fz * vbz * rz])
    pair = jnp.where(valid[None], pair, 0.0)
    # the wall as partner at (x_m, 0): r = (0, z_m), v^n = 0, counted once (both orderings)
    wx, wz = f64(wall_fx) * 2.0, f64(wall_fz) * 2.0
    wall = jnp.where(inside, 1.0, 0.0) * jnp.stack(
        [0.0 * z, wz * z, wx * z, 0.0 * z, wx * 0.5 * vx * z, wx * 0.5 * vz * z,
         wz * 0.5 * vx * z, wz * 0.5 * vz * z])
    n_pair = pair.shape[0]
    contact = _segment_sums(bins, faces, jnp.concatenate([lo.reshape(-1), 0.0 * z]),
                            jnp.concatenate([hi.reshape(-1), z]),
                            jnp.concatenate([pair.reshape(n_pair, -1), wall], axis=1))
    dvx, dvz = vx[None] - vx[j], vz[None] - vz[j]
    coll = jnp.where(valid[None], jnp.stack([fx * dvx, fx * dvz, fz * dvx, fz * dvz]), 0.0)
    wall_coll = jnp.stack([wx * vx, wx * vz, wz * vx, wz * vz]) * 0.5
    collision = _bin_scatter(bins, bins.cell_of(z),
                             jnp.sum(coll, axis=1) + jnp.where(inside, wall_coll, 0.0))
    return contact, collision


@functools.partial(jax.custom_jvp, nondiff_argnums=(0,))
def _contact_rows_native(bins: FluidGrid, z, vx, vz, partner, fx, fz, dx, dz, wall_fx, wall_fz):
    """`_contact_rows_xla` as one CPU custom call (`native/contact_sample.cc`); derivatives: the
    XLA formulation's."""
    native.load()
    table, lookup = native.cell_lookup(bins)
    n_cells = bins.n_cells
    call = jax.ffi.ffi_call(native.CONTACT_SAMPLE[jnp.dtype(fx.dtype).name],
                            (jax.ShapeDtypeStruct((8, n_cells), jnp.float64),
                             jax.ShapeDtypeStruct((4, n_cells), jnp.float64)),
                            vmap_method="sequential")
    faces = jnp.asarray(bins.faces, jnp.float64)
    return call(z, vx, vz, partner.astype(jnp.int32), fx, fz, dx, dz, wall_fx, wall_fz, table,
                faces[1:], faces, **lookup)


@_contact_rows_native.defjvp
def _contact_rows_native_jvp(bins, primals, tangents):
    return jax.jvp(functools.partial(_contact_rows_xla, bins), primals, tangents)


def _non_contact_accelerations(k: StepConstants, state: SimState):
    """a^n of MODEL.md 7.2: every non-contact force per dry mass, with the added-mass reaction
    −C_m ρ_f V (dv/dt − ∂_t u) at the actual acceleration (its ∂_t u part is in body_forces)."""
    p = state.particles
    fx, fz = body_forces(k, p, state.fluid)
    if k.fluid is not None and k.fluid.added_mass is not None:
        fx = fx - k.fluid.added_mass * k.mass * p.ax
        fz = fz - k.fluid.added_mass * k.mass * p.az
    return fx / k.mass, fz / k.mass


def accumulate(sums: ProfileSums, k: StepConstants, state: SimState) -> ProfileSums:
    """`sums` plus one sample of `state` (pure; traced inside the chunk)."""
    bins = sums.bins
    faces = jnp.asarray(bins.faces, jnp.float64)
    p = state.particles
    f64 = lambda a: a.astype(jnp.float64)
    z, vx, vz, volume = f64(p.z), f64(p.vx), f64(p.vz), f64(k.mass)
    inside = (z >= 0.0) & (z < bins.top)
    cell = bins.cell_of(z)
    ax, az = (f64(a) for a in _non_contact_accelerations(k, state))
    up, down = (vz > 0.0).astype(jnp.float64), (vz < 0.0).astype(jnp.float64)
    one = jnp.ones_like(z)
    per_particle = jnp.stack([one, vx, vz, vx * vx, vz * vz, vx * vz, vz * vx * vx, vz * vz * vz,
                              vz * vz * vx, up, up * vx, up * vz, down, down * vx, down * vz,
                              ax, az, ax * vx, ax * vz, az * vx, az * vz])
    particle = _bin_scatter(bins, cell, per_particle * jnp.where(inside, volume, 0.0)[None])

    pf = pair_forces(k.contact, p, state.contacts, k.radius)
    rows = _contact_rows_native if k.contact.kernel == "native" else _contact_rows_xla
    contact, collision = rows(bins, z, vx, vz, pf.partner, pf.fx, pf.fz, pf.dx, pf.dz,
                              pf.wall_fx, pf.wall_fz)

    fluid = sums.fluid
    if state.fluid is not None:
        fluid = fluid + _fluid_integrals(bins, faces, state)
    return eqx.tree_at(
        lambda s: (s.n_samples, s.escaped, s.particle, s.contact, s.collision, s.fluid), sums,
        (sums.n_samples + 1.0, sums.escaped + jnp.sum(~inside), sums.particle + particle,
         sums.contact + contact, sums.collision + collision, fluid))


def _fluid_integrals(bins: FluidGrid, faces, state: SimState):
    """∫ u_x dz and ∫ τ_f dz over each bin (midpoint rule on 4 sub-points per bin)."""
    column = state.fluid
    grid = column.grid
    sub = (np.arange(4) + 0.5) / 4.0
    z = faces[:-1, None] + jnp.diff(faces)[:, None] * jnp.asarray(sub)[None, :]
    z = jnp.minimum(z, grid.top).astype(column.u.dtype)
    u = velocity_at(column, z.reshape(-1)).reshape(z.shape)
    grid_faces = jnp.asarray(grid.faces, column.tau.dtype)
    tau = jnp.interp(z.reshape(-1), grid_faces, column.tau).reshape(z.shape)
    width = jnp.diff(faces)
    return jnp.stack([jnp.mean(u, axis=1).astype(jnp.float64) * width,
                      jnp.mean(tau, axis=1).astype(jnp.float64) * width])


class Profiles(eqx.Module):
    """Time-averaged profiles on bins (MODEL.md 7.1–7.4); every field is an array over bins.

    Stresses in ρ_p g̃ d, velocities in sqrt(g̃ d), rates in sqrt(g̃/d). Empty bins give 0."""

    z: jax.Array
    """Bin centres (height above the wall)."""
    dz: jax.Array
    """Bin heights."""
    n_samples: jax.Array
    phi: jax.Array
    """Volume fraction φ (box kernel at the centres)."""
    vx: jax.Array
    """⟨v_x⟩ (volume-weighted mean)."""
    vz: jax.Array
    ux: jax.Array
    """Fluid velocity u_x (bin average of the fluid solution; 0 for a dry scene)."""
    tau_f_fluid: jax.Array
    """Fluid shear stress τ_f from the fluid solution (5.2), bin average."""
    Pt_xx: jax.Array
    """Kinetic stress ρ_p φ ⟨c_i c_j⟩."""
    Pt_zz: jax.Array
    Pt_zx: jax.Array
    Pc_xx: jax.Array
    """Contact stress (1/2Δ) Σ F_j (x_i^m − x_i^n) K (segment kernel)."""
    Pc_zz: jax.Array
    Pc_zx: jax.Array
    """Contact stress with i = z, j = x: Σ F_x (z^m − z^n) K / 2Δ."""
    Pc_xz: jax.Array
    """Contact stress with i = x, j = z (≠ Pc_zx where contacts carry torque)."""
    P_xx: jax.Array
    P_zz: jax.Array
    """Normal bed pressure P^t_zz + P^c_zz."""
    P_zx: jax.Array
    """−P_zx is the particle shear stress."""
    gamma_dot: jax.Array
    """d⟨v_x⟩/dz (central differences)."""
    mu: jax.Array
    """−P_zx/P_zz."""
    mu_t: jax.Array
    mu_c: jax.Array
    tau_f: jax.Array
    """τ + P_zx (the fluid stress the momentum balance implies)."""
    I: jax.Array  # noqa: E741 — the paper's name
    """Inertial number γ̇ d / sqrt(P_zz/ρ_p)."""
    J: jax.Array
    """Viscous number ρ_f ν γ̇ / P_zz."""
    K: jax.Array
    """Viscoinertial number sqrt(I² + 2|J|)."""
    ax: jax.Array
    """⟨a_x⟩, mean non-contact acceleration (momentum balance P'_zx = ρ_p φ ⟨a_x⟩)."""
    az: jax.Array
    phi_up: jax.Array
    """φ⟨H(v_z)⟩ (grains moving up); `_down` for H(−v_z)."""
    phi_down: jax.Array
    vx_up: jax.Array
    vx_down: jax.Array
    vz_up: jax.Array
    vz_down: jax.Array
    production_xz: jax.Array
    """½ P_zz γ̇, production of the cross-correlation energy −ρ_p φ ⟨c_z c_x⟩ (MODEL.md 7.4)."""
    production_ii: jax.Array
    """−P_zx γ̇, production of ρ_p φ ⟨c²⟩."""
    drag_xz: jax.Array
    """Γ^drag_(xz) = −ρ_p φ ⟨a_(x c_z)⟩ (symmetrised)."""
    drag_ii: jax.Array
    """Γ^drag_ii = −ρ_p φ ⟨a_i c_i⟩."""
    coll_xz: jax.Array
    """Γ^coll_(xz), collisional dissipation (box kernel at z^m)."""
    coll_ii: jax.Array
    flux_xz: jax.Array
    """q_z(xz): kinetic (ρ_p φ/2)⟨c_z c_x c_z⟩ plus contact part, c_k at a contact = mean of the
    partners' velocities minus ⟨v_k⟩ at the kernel point [I]."""
    flux_ii: jax.Array
    """q_zii."""
    dflux_xz: jax.Array
    """d q_z(xz)/dz: balance −dflux_xz = production_xz + drag_xz + coll_xz."""
    dflux_ii: jax.Array
    """d q_zii/dz: balance dflux_ii = production_ii − drag_ii − coll_ii."""


def _merge(a, factor: int):
    """Sum consecutive groups of `factor` bins along the last axis (the last group may be short)."""
    n = a.shape[-1]
    pad = (-n) % factor
    a = jnp.concatenate([a, jnp.zeros(a.shape[:-1] + (pad,), a.dtype)], axis=-1)
    return a.reshape(a.shape[:-1] + ((n + pad) // factor, factor)).sum(-1)


def _ratio(a, b):
    """a/b where b ≠ 0, else 0 (safe under jax.grad)."""
    ok = b != 0.0
    return jnp.where(ok, a / jnp.where(ok, b, 1.0), 0.0)


def _derivative(f, z):
    """Central differences on non-uniform centres (one-sided at the ends)."""
    inner = (f[2:] - f[:-2]) / (z[2:] - z[:-2])
    first = (f[1] - f[0]) / (z[1] - z[0])
    last = (f[-1] - f[-2]) / (z[-1] - z[-2])
    return jnp.concatenate([first[None], inner, last[None]])


def merge_factor(sums: ProfileSums, dz: float | None) -> int:
    """Base bins per output bin for the bin height `dz` (None = the base bins)."""
    if dz is None:
        return 1
    factor = dz / sums.bins.dz
    if not (math.isfinite(factor) and factor >= 1 - 1e-9 and abs(factor - round(factor)) < 1e-6):
        raise ValueError(f"dz = {dz!r} is invalid: allowed are integer multiples of the "
                         f"accumulated bin height Numerics.profile_dz = {sums.bins.dz}")
    return int(round(factor))


@eqx.filter_jit
def profiles(sums: ProfileSums, scene: Scene, dz: float | None = 0.05) -> Profiles:
    """`Profiles` of the accumulated `sums` on bins of height `dz` (MODEL.md 7.1: 0.05 d)."""
    factor = merge_factor(sums, dz)
    faces = np.asarray(sums.bins.faces)[::factor]
    faces = np.append(faces, sums.bins.top) if faces[-1] < sums.bins.top else faces
    h = jnp.asarray(np.diff(faces))
    z = jnp.asarray(0.5 * (faces[1:] + faces[:-1]))
    n = jnp.maximum(sums.n_samples, 1.0)
    norm = sums.length * h * n  # Δ Δz × samples
    s = dict(zip(PARTICLE_SUMS, _merge(sums.particle, factor)))
    c = dict(zip(CONTACT_SUMS, _merge(sums.contact, factor)))
    g = dict(zip(COLLISION_SUMS, _merge(sums.collision, factor)))
    fluid = dict(zip(FLUID_SUMS, _merge(sums.fluid, factor)))
    mean = {name: _ratio(value, s["V"]) for name, value in s.items()}
    phi = s["V"] / norm
    vx, vz = mean["vx"], mean["vz"]
    Pt_xx = phi * (mean["vxvx"] - vx * vx)
    Pt_zz = phi * (mean["vzvz"] - vz * vz)
    Pt_zx = phi * (mean["vxvz"] - vx * vz)
    Pc = {name: c[name] / (2.0 * norm) for name in ("xx", "zz", "zx", "xz")}
    P_xx, P_zz, P_zx = Pt_xx + Pc["xx"], Pt_zz + Pc["zz"], Pt_zx + Pc["zx"]
    gamma_dot = _derivative(vx, z)
    I = _ratio(gamma_dot, jnp.sqrt(jnp.maximum(P_zz, 0.0)))  # noqa: E741
    J = _ratio(scene.rho_f * scene.nu * gamma_dot, P_zz)
    ax, az = mean["ax"], mean["az"]
    drag = {f"{i}{j}": -phi * (mean[f"a{i}v{j}"] - mean[f"a{i}"] * mean[f"v{j}"])
            for i in "xz" for j in "xz"}
    coll = {name: -g[name] / (2.0 * norm) for name in COLLISION_SUMS}
    czxx = mean["vzvxvx"] - vz * mean["vxvx"] - 2 * vx * mean["vxvz"] + 2 * vz * vx * vx
    czzz = mean["vzvzvz"] - 3 * vz * mean["vzvz"] + 2 * vz**3
    czzx = mean["vzvzvx"] - vx * mean["vzvz"] - 2 * vz * mean["vxvz"] + 2 * vz * vz * vx
    flux = {name: c[f"flux_{name}"] / (2.0 * norm) for name in ("xx", "xz", "zx", "zz")}
    # contact flux with c_k = v̄_k − ⟨v_k⟩: subtract ⟨v_k⟩ times the contact stress P^c_zj
    q_xz = 0.5 * phi * czzx + 0.5 * (flux["xz"] - vz * Pc["zx"] + flux["zx"] - vx * Pc["zz"])
    q_ii = 0.5 * phi * (czxx + czzz) + (flux["xx"] - vx * Pc["zx"] + flux["zz"] - vz * Pc["zz"])
    return Profiles(
        z=z, dz=h, n_samples=sums.n_samples, phi=phi, vx=vx, vz=vz,
        ux=fluid["u"] / (h * n), tau_f_fluid=fluid["tau"] / (h * n),
        Pt_xx=Pt_xx, Pt_zz=Pt_zz, Pt_zx=Pt_zx, Pc_xx=Pc["xx"], Pc_zz=Pc["zz"], Pc_zx=Pc["zx"],
        Pc_xz=Pc["xz"], P_xx=P_xx, P_zz=P_zz, P_zx=P_zx, gamma_dot=gamma_dot,
        mu=_ratio(-P_zx, P_zz), mu_t=_ratio(-Pt_zx, Pt_zz), mu_c=_ratio(-Pc["zx"], Pc["zz"]),
        tau_f=scene.theta + P_zx, I=I, J=J, K=jnp.sqrt(I * I + 2.0 * jnp.abs(J)),
        ax=ax, az=az, phi_up=phi * mean["up"], phi_down=phi * mean["down"],
        vx_up=_ratio(s["up_vx"], s["up"]), vx_down=_ratio(s["down_vx"], s["down"]),
        vz_up=_ratio(s["up_vz"], s["up"]), vz_down=_ratio(s["down_vz"], s["down"]),
        production_xz=0.5 * P_zz * gamma_dot, production_ii=-P_zx * gamma_dot,
        drag_xz=0.5 * (drag["xz"] + drag["zx"]), drag_ii=drag["xx"] + drag["zz"],
        coll_xz=0.5 * (coll["xz"] + coll["zx"]), coll_ii=coll["xx"] + coll["zz"],
        flux_xz=q_xz, flux_ii=q_ii, dflux_xz=_derivative(q_xz, z), dflux_ii=_derivative(q_ii, z))


class BagnoldInterface(eqx.Module):
    """The quantities of MODEL.md 7.5 at the Bagnold interface z_r (floats, or a batch)."""

    z_r: jax.Array
    """Height of the maximum of P_zz γ̇ (γ̇ of ⟨v_x⟩ smoothed over 0.5 d; sub-bin: vertex of a
    parabola through 5 bins)."""
    mu_b: jax.Array
    """Friction coefficient −P_zx/P_zz at z_r."""
    mu_t_b: jax.Array
    mu_c_b: jax.Array
    Q: jax.Array
    """Transport rate ∫ ρ_p φ ⟨v_x⟩ dz over the whole column."""
    Q_r: jax.Array
    """∫ above z_r."""
    Q_r_over_Q: jax.Array
    M: jax.Array
    """Transported mass ρ_p ∫_{z_r}^∞ φ dz."""
    vx_bar: jax.Array
    """Q_r / M."""
    phi_r: jax.Array
    tau_f_r: jax.Array
    """τ + P_zx(z_r)."""
    Pt_over_P_r: jax.Array
    I_r: jax.Array
    J_r: jax.Array
    K_r: jax.Array


def window_integral(prof: Profiles, values, width: float):
    """∫ values dz over [z − width/2, z + width/2] at each bin centre (divide by `width` for the
    running mean), from the piecewise-linear cumulative integral: exact for bin-constant values
    on any bins."""
    lower = prof.z - 0.5 * prof.dz
    faces = jnp.concatenate([lower, lower[-1:] + prof.dz[-1:]])
    cumulative = jnp.concatenate([jnp.zeros(1, values.dtype), jnp.cumsum(values * prof.dz)])
    up = jnp.interp(prof.z + 0.5 * width, faces, cumulative)
    down = jnp.interp(prof.z - 0.5 * width, faces, cumulative)
    return up - down


BED_PHI = 0.3
"""Volume fraction, averaged over a grain diameter, above which a height counts as bed (about
half the random packing's 0.58)."""


def bed_top(prof: Profiles, phi: float = BED_PHI, width: float = 1.0) -> float:
    """The highest bin centre whose φ averaged over `width` d exceeds `phi`: the top of the bed
    in the time-averaged profiles (NaN when no height does). Where z_r lies against it tells an
    interface at the bed (within a grain of it in bedload) from one in a dilute cloud."""
    mean = np.asarray(window_integral(prof, prof.phi, width)) / width
    dense = np.flatnonzero(mean > phi)
    return float(np.asarray(prof.z)[dense[-1]]) if dense.size else math.nan


def stress_balance(prof: Profiles, scene: Scene, smooth: float = 1.0) -> dict:
    """The steady momentum balance of grains and fluid, split in its two halves, each / Θ and
    averaged over `smooth` d (docs/model-notes.md 18, 21):

    - "total": (τ_f − P_zx)/τ, τ_f the fluid's own stress (1 when steady, MODEL.md 5.3);
    - "effective": (τ_f − P_zx − C_m ρ_f P^t_zx)/τ, the same with the kinetic stress of the
      grains' entrained fluid: with added mass and the fluid not paying it (the published model,
      Scene.added_mass_reaction False) the fluid C_m ρ_f V_n v_n travels with its grain, and
      this is the balance that closes; otherwise equal to "total";
    - "grains": (−P_zx − ∫_z^∞ ρ_p φ⟨a_x⟩ dz')/τ — the grains' balance P'_zx = ρ_p φ⟨a_x⟩
      (MODEL.md 7.2), 0 up to the change of the grains' momentum over the average;
    - "exchange": (τ − τ_f − ∫_z^∞ ρ_p φ⟨a_x⟩ dz')/τ — the fluid's sink against the non-contact
      force the grains feel at their centres: the fluid takes each grain's force over its volume
      (MODEL.md 7.1 "[S vs T]"), so this is the O(d²) spread of that force, not a loss (its
      integral across the transport layer vanishes), and the unpaid added-mass force.

    total = 1 + grains − exchange."""
    theta = scene.theta
    force = prof.phi * prof.ax * prof.dz
    above = jnp.cumsum(force[::-1])[::-1] - 0.5 * force  # ∫_z^∞ ρ_p φ ⟨a_x⟩ at bin centres
    entrained = 0.5 * scene.rho_f if scene.added_mass and not scene.added_mass_reaction else 0.0
    mean = lambda f: window_integral(prof, f, smooth) / smooth  # noqa: E731
    return dict(z=prof.z, total=mean((prof.tau_f_fluid - prof.P_zx) / theta),
                effective=mean((prof.tau_f_fluid - prof.P_zx - entrained * prof.Pt_zx) / theta),
                grains=mean((-prof.P_zx - above) / theta),
                exchange=mean((theta - prof.tau_f_fluid - above) / theta))


def shear_power(prof: Profiles, smooth: float = 0.5):
    """P_zz γ̇_s, with γ̇_s the derivative of ⟨v_x⟩ averaged (φ-weighted) over `smooth` d.

    The raw γ̇ of thin bins is noise-dominated inside the bed, where P_zz is large: a grain
    layering of the box kernel leaves bins with few samples. Smoothing over a fixed height
    (not a number of bins) makes z_r independent of the bin size."""
    momentum = window_integral(prof, prof.phi * prof.vx, smooth)
    volume = window_integral(prof, prof.phi, smooth)
    return prof.P_zz * _derivative(_ratio(momentum, volume), prof.z), volume


INTERFACES = ("vertex", "centroid")
"""How `bagnold` places z_r on the shear power P_zz γ̇_s: "vertex" of the parabola through the
bins within ±VERTEX_HALF_WIDTH of its discrete maximum (MODEL.md 7.5's sub-bin refinement), or
"centroid" of the region where it exceeds `CENTROID_LEVEL` × its maximum (continuous in the
profiles)."""
INTERFACE_PHI_FLOOR = 1e-3
"""z_r is searched where the volume fraction averaged over the smoothing height exceeds this: in a
window holding a speck of grain volume the φ-weighted ⟨v_x⟩ is one grain's velocity, and its
derivative times the deep bed's P_zz can outweigh the transport layer (beside the gap above the
glued row; docs/model-notes.md 14). A bin counts when it and the two neighbours of its central
difference pass."""
BOTTOM_CLEARANCE = 1.5
"""z_r is searched at least this high (d) above the lowest grain volume of the profiles: the
glued row, the gap above it and the first mobile layer are the bed's bottom, where the largest
P_zz of the bed times the first layer's creep over the glued grains' zero outweighed a weak
transport layer (viscous bedload at Θ = 0.16, float32: z_r = 0.87 d, M = 6.36, the whole bed;
docs/model-notes.md 23)."""
VERTEX_HALF_WIDTH = 0.125
"""Half height (d) of the "vertex" parabola's window: MODEL.md 7.5's 5 bins at its Δz = 0.05 d,
held at that height for every bin size (5 bins of 0.025 d moved z_r by 0.11 d against 0.1 d
bins on the same run: a narrower fit of an asymmetric peak; docs/model-notes.md 14)."""
VERTEX_BINS = 12
"""Bins on each side of the maximum that the vertex window may reach (≥ VERTEX_HALF_WIDTH for
bins down to 0.0104 d)."""
CENTROID_LEVEL = 0.5
"""Fraction of the maximum of P_zz γ̇_s above which bins weigh in the "centroid" z_r."""


def check_interface(interface: str, caller: str = "bagnold"):
    """ValueError naming `caller` unless `interface` is one of `INTERFACES`."""
    if interface not in INTERFACES:
        raise ValueError(f"{caller}: interface = {interface!r}: choose one of {INTERFACES}")


SIGNIFICANCE = 2.0
"""Jackknife standard errors subtracted from the shear power when batches rank the bins
(`lower_bound`)."""


def lower_bound(whole, leave_one_out, sigmas: float = SIGNIFICANCE):
    """The shear power P_zz γ̇_s of the whole average (`whole`, [bins]) less `sigmas` jackknife
    standard errors, from its values without each of n batches (`leave_one_out`, [n, bins]);
    None with fewer than two batches or no positive bin. Where the maximum is resolved, its
    bin has the highest bound too; a noise spike of a dilute cloud, which rests on one batch,
    does not. Bins whose shear power is not positive rank last (−∞): z_r is never where
    γ̇_s ≤ 0."""
    loo = np.asarray(leave_one_out, float)
    n = loo.shape[0]
    if n < 2:
        return None
    whole = np.asarray(whole, float)
    pseudo = n * whole[None, :] - (n - 1) * loo
    bound = whole - sigmas * np.std(pseudo, axis=0, ddof=1) / math.sqrt(n)
    ranked = np.where(whole > 0, bound, -np.inf)
    return ranked if np.isfinite(ranked).any() else None  # nothing positive: the power ranks


def _interface_height(prof: Profiles, smooth: float, interface: str = "vertex", rank=None):
    """z_r on `shear_power` among bins holding grains (`INTERFACES`).

    "vertex": the discrete maximum refined to the vertex of the least-squares parabola through
    the bins within ±VERTEX_HALF_WIDTH of it (kept within one bin or half that height of the
    maximum). It jumps by bins when noise moves the maximum between two near-equal peaks, so
    a finite difference of M(z_r) across a parameter is dominated by those jumps
    (docs/model-notes.md 15). "centroid": Σ z w dz / Σ w dz with w = max(P − CENTROID_LEVEL ·
    max P, 0): the same height for a symmetric peak, and a continuous function of the profiles
    (two competing peaks are averaged, not chosen). `rank` ([bins], e.g. `lower_bound`) picks
    the vertex rule's discrete maximum instead of the shear power itself (the parabola is still
    fitted to the shear power)."""
    check_interface(interface)
    power, volume = shear_power(prof, smooth)
    holds = volume > INTERFACE_PHI_FLOOR * smooth
    lowest = jnp.min(jnp.where(prof.phi > 0, prof.z - 0.5 * prof.dz, jnp.inf))
    holds = holds & (prof.z > lowest + BOTTOM_CLEARANCE)
    # γ̇_s of a bin is a central difference: its neighbours must hold grains too
    holds = holds & jnp.concatenate([holds[:1], holds[:-1]]) & jnp.concatenate([holds[1:],
                                                                                holds[-1:]])
    if interface == "centroid":
        power = jnp.where(holds, power, 0.0)
        weight = jnp.maximum(power - CENTROID_LEVEL * jnp.max(power), 0.0) * prof.dz
        return jnp.sum(weight * prof.z) / jnp.maximum(jnp.sum(weight), jnp.finfo(power.dtype).tiny)
    n = power.shape[0]
    i = jnp.argmax(jnp.where(holds, power if rank is None else rank, -jnp.inf))
    index = i + jnp.arange(-VERTEX_BINS, VERTEX_BINS + 1)
    window = jnp.clip(index, 0, n - 1)
    x = prof.z[window] - prof.z[i]
    # each bin weighs by the fraction of it inside ±VERTEX_HALF_WIDTH of the maximum's centre
    half = 0.5 * prof.dz[window]
    inside = jnp.clip(jnp.minimum(x + half, VERTEX_HALF_WIDTH)
                      - jnp.maximum(x - half, -VERTEX_HALF_WIDTH), 0.0, None) / (2.0 * half)
    root = jnp.sqrt(jnp.where((index >= 0) & (index < n), inside, 0.0))
    design = jnp.stack([jnp.ones_like(x), x, x * x], axis=1) * root[:, None]
    coef = jnp.linalg.lstsq(design, power[window] * root)[0]
    # the vertex stays within one bin or half the window of the maximum, whichever is wider
    lo = jnp.minimum(prof.z[jnp.maximum(i - 1, 0)] - prof.z[i], -0.5 * VERTEX_HALF_WIDTH)
    hi = jnp.maximum(prof.z[jnp.minimum(i + 1, n - 1)] - prof.z[i], 0.5 * VERTEX_HALF_WIDTH)
    concave = coef[2] < 0.0
    vertex = jnp.where(concave, -coef[1] / (2.0 * jnp.where(concave, coef[2], -1.0)), 0.0)
    return prof.z[i] + jnp.clip(vertex, lo, hi)


@eqx.filter_jit
def bagnold(prof: Profiles, scene: Scene, smooth: float = 0.5,
            interface: str = "vertex", rank=None) -> BagnoldInterface:
    """`BagnoldInterface` of time-averaged `Profiles` (MODEL.md 7.5); `smooth` (d) is the height
    over which ⟨v_x⟩ is averaged for the γ̇ that locates z_r (`shear_power`), `interface` how z_r
    is placed on it (`INTERFACES`: "vertex", the default, or "centroid", continuous in the
    profiles, which `js.sensitivity` uses); `rank` ([bins]) what picks the vertex rule's bin
    (None: the shear power; `js.run_to_steady` passes its `lower_bound` over the batches)."""
    z_r = _interface_height(prof, smooth, interface, rank)
    at = lambda f: jnp.interp(z_r, prof.z, f)
    upper_face = prof.z + 0.5 * prof.dz
    above = jnp.clip(upper_face - z_r, 0.0, prof.dz)  # length of each bin above z_r
    flux = prof.phi * prof.vx
    Q = jnp.sum(flux * prof.dz)
    Q_r = jnp.sum(flux * above)
    M = jnp.sum(prof.phi * above)
    P_zz, P_zx = at(prof.P_zz), at(prof.P_zx)
    I, J = at(prof.I), at(prof.J)  # noqa: E741
    return BagnoldInterface(
        z_r=z_r, mu_b=_ratio(-P_zx, P_zz), mu_t_b=_ratio(-at(prof.Pt_zx), at(prof.Pt_zz)),
        mu_c_b=_ratio(-at(prof.Pc_zx), at(prof.Pc_zz)), Q=Q, Q_r=Q_r, Q_r_over_Q=_ratio(Q_r, Q),
        M=M, vx_bar=_ratio(Q_r, M), phi_r=at(prof.phi), tau_f_r=scene.theta + P_zx,
        Pt_over_P_r=_ratio(at(prof.Pt_zz), P_zz), I_r=I, J_r=J, K_r=at(prof.K))
