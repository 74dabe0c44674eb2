"""One DEM step (velocity Verlet) and the jitted chunk loop that runs many of them.

MODEL.md Sec. 6. Kick–drift–kick: v½ = v + a Δt/2; x ← x + v½ Δt; forces at x and at the
half-step-predicted velocity v½ + a Δt/2 (dashpot, friction, and later drag); v ← v½ + a_new Δt/2.

The loop is two nested `while_loop`s: the inner one steps while the Verlet list is valid, the outer
one rebuilds it. Leaving the inner loop for a rebuild is cheaper on CPU than a `cond` in every step
(../shared/PERF.md), and the loop stops at the first error so the state shows where it went wrong.

Forces that are not contacts come from `body_forces` (buoyant weight; drag, ∂τ_f/∂z and added
mass from `coupling.fluid_forces`) and the effective mass from `make_constants`. With a fluid, the
inner loop also stops every `Numerics.fluid_every` steps for one implicit fluid update. The end
of a step — accelerations, final kick, error bits, the step's reductions — is `StepEnd`, by XLA
(`_step_end_xla`) or in one native pass (`native/step_end.cc`).
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .contact_law import DURAN_DAMPING, MEAN_MASS, damping_ratio, force_duration
from . import native, sharding
from .contacts import ContactParams, contact_forces, partners_of
from .coupling import FluidForcing, fluid_forces, update_fluid
from .neighbors import needs_rebuild, rebuild
from .scene import Numerics, Scene
from .state import ErrorCode, FluidColumn, Particles, SimState

__all__ = ["StepConstants", "make_constants", "time_step", "accelerations", "run_steps",
           "maintain", "fluid_update", "kinetic_energy"]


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
    fluid: FluidForcing | None
    """Fluid constants, None for a dry scene (no fluid term is traced)."""
    max_overlap: float = eqx.field(static=True)
    gravity: bool = eqx.field(static=True)
    damping: float | None = eqx.field(static=True)
    """Background damping rate (settling only): F −= damping · m v. None = off, not traced."""
    shards: int = eqx.field(static=True, default=1)
    """Devices the grains' rows are split over (inside `sharding.split`; 1 = none): the
    per-grain arrays here and in the state are this device's rows."""


def scene_arrays(scene: Scene, dtype) -> Scene:
    """The scene with every float leaf as an array of the run's dtype (jit sees values, not
    constants, so a new Θ or e does not recompile, and float32 runs stay float32)."""
    return jax.tree.map(lambda leaf: jnp.asarray(leaf, dtype), scene)


DASHPOT_STEPS = 10.0
"""Contact-time units per relaxation time 1/λ of the fastest dashpot mode (see `time_step`)."""


def time_step(scene: Scene, numerics: Numerics, min_diameter: float) -> float:
    """Δt = t_c,min / dt_fraction (or Numerics.dt): t_c,min is the force-contact duration of the
    two smallest grains (MODEL.md 6) — π sqrt(m_red/k_n) for e → 1, shorter for strongly damped
    clamped contacts (0.30 of it at e = 0.01, where the dashpot sets the time scale) — and at most
    DASHPOT_STEPS / λ, λ the relaxation rate of the pair's stiffest dashpot: γ_n/m_red normally,
    (1/m_red + Σ R²/I) γ_t = 3.5 γ_t/m_red for the tangential one with rotation: the explicit
    dashpot is unstable in a packing well before λ Δt = 1 (docs/model-notes.md 1)."""
    if numerics.dt is not None:
        return float(numerics.dt)
    k_n = numerics.stiffness * MEAN_MASS
    m_red = 0.5 * MEAN_MASS * min_diameter**3
    if scene.duran_constant_damping:
        zeta = DURAN_DAMPING / (2.0 * math.sqrt(k_n * m_red))
    else:
        zeta = float(damping_ratio(float(scene.e), scene.clamp_normal))
    tangential = float(scene.gamma_t_ratio) * (3.5 if scene.rotation else 1.0)
    rate = 2.0 * zeta * max(1.0, tangential)  # λ in units ω0 = sqrt(k_n/m_red)
    t_c = min(math.pi, float(force_duration(zeta, scene.clamp_normal)),
              DASHPOT_STEPS / max(rate, 1e-300)) * math.sqrt(m_red / k_n)
    dt = t_c / numerics.dt_fraction
    if scene.fluid:
        dt = min(dt, 0.1 * drag_time(scene, min_diameter))
    return dt


def drag_time(scene: Scene, diameter: float) -> float:
    """Viscous drag response time of a grain, effective mass included (MODEL.md 6):
    τ_p = (1 + C_m/s) sqrt(s) Ga (d_n/d)² / 18."""
    s, ga = float(scene.s), float(scene.Ga)
    return (1.0 + (0.5 / s if scene.added_mass else 0.0)) * math.sqrt(s) * ga * diameter**2 / 18.0


def make_constants(scene: Scene, numerics: Numerics, p: Particles, dt,
                   damping: float | None = None, shards: int = 1) -> StepConstants:
    """Resolve masses, inertias and contact parameters for one chunk (inside jit; with
    `shards` > 1 for one device's rows inside `sharding.split`)."""
    dtype = p.z.dtype
    radius = 0.5 * p.diameter
    mass = p.mass
    fluid = None
    kernel = native.resolve(numerics.kernel)
    if scene.fluid:
        fluid = FluidForcing(
            nu=scene.nu, rho_f=scene.rho_f, theta=scene.theta,
            added_mass=0.5 * scene.rho_f if scene.added_mass else None,
            dt_fluid=jnp.asarray(dt, dtype) * numerics.fluid_every, every=numerics.fluid_every,
            inertia=numerics.fluid_inertia,
            inertia_above_grains=numerics.fluid_inertia_above_grains,
            length=scene.length, exponent=scene.fluid_stress_exponent,
            turbulence=scene.turbulence, kernel=kernel,
            added_mass_reaction=scene.added_mass_reaction,
            archimedes_at_centre=scene.archimedes_at_centre, drag_at_cells=scene.drag_at_cells)
    effective = mass if fluid is None or fluid.added_mass is None else mass * (
        1.0 + fluid.added_mass)
    inv_mass = jnp.where(p.fixed, 0.0, 1.0 / effective)
    inv_inertia = jnp.where(p.fixed | (not scene.rotation), 0.0, 10.0 / (mass * p.diameter**2))
    k_n = jnp.asarray(numerics.stiffness * MEAN_MASS, dtype)
    contact = ContactParams(
        k_n=k_n,
        zeta=damping_ratio(scene.e, scene.clamp_normal).astype(dtype),
        gamma_const=jnp.asarray(DURAN_DAMPING, dtype) if scene.duran_constant_damping else None,
        k_t=scene.k_t_ratio * k_n, mu_c=scene.mu_c, gamma_t_ratio=scene.gamma_t_ratio,
        sqrt_k_m_wall=jnp.where(p.fixed, 0.0, jnp.sqrt(k_n * mass)),
        tangential=scene.tangential, clamp_normal=scene.clamp_normal, rotation=scene.rotation,
        kernel=kernel)
    return StepConstants(dt=jnp.asarray(dt, dtype), radius=radius, mass=mass, inv_mass=inv_mass,
                         inv_inertia=inv_inertia, contact=contact, fluid=fluid,
                         max_overlap=numerics.max_overlap, gravity=scene.gravity,
                         damping=damping, shards=shards)


def body_forces(k: StepConstants, p: Particles, fluid: FluidColumn | None):
    """Non-contact forces: buoyant weight −m g̃ ẑ (MODEL.md 4.1), the fluid's forces (drag, F_A,
    added mass; `coupling.fluid_forces`) and the settling damping if on."""
    fx = jnp.zeros_like(p.vx)
    fz = -k.mass if k.gravity else jnp.zeros_like(p.vz)
    if k.fluid is not None:
        gx, gz = fluid_forces(k.fluid, fluid, p.z, p.vx, p.vz, p.diameter, k.mass)
        fx, fz = fx + gx, fz + gz
    if k.damping is not None:
        fx = fx - k.damping * k.mass * p.vx
        fz = fz - k.damping * k.mass * p.vz
    return fx, fz


def _forces(k: StepConstants, p: Particles, c, fluid: FluidColumn | None):
    """(contact result, F_body,x, F_body,z) at p's positions and velocities. Split over devices,
    the table's partners are every device's grains (one gather)."""
    partners = None
    if k.shards > 1:
        mine = partners_of(k.contact, p, k.radius)
        partners = jax.tree.map(sharding.gather, mine)
    res = contact_forces(k.contact, p, c, k.radius, k.dt, partners)
    bx, bz = body_forces(k, p, fluid)
    return res, bx, bz


def _divide(k: StepConstants, res, bx, bz):
    """(a_x, a_z, α) = ((F_contact + F_body)/m_eff, τ/I)."""
    return (res.fx + bx) * k.inv_mass, (res.fz + bz) * k.inv_mass, res.torque * k.inv_inertia


def accelerations(k: StepConstants, p: Particles, c, fluid: FluidColumn | None = None):
    """(a_x, a_z, α, contact result) of all forces at p's positions and velocities."""
    res, bx, bz = _forces(k, p, c, fluid)
    return (*_divide(k, res, bx, bz), res)


def _drift(p: Particles, dt, vx, vz):
    """x ← x + v Δt in (column, offset) coordinates, re-normalising the offset into its column."""
    x_local = p.x_local + vx * dt
    shift = jnp.floor(x_local / p.cell_width)
    x_local = x_local - shift * p.cell_width
    cell = (p.cell + shift.astype(p.cell.dtype)) % p.n_cells
    return cell, x_local, p.z + vz * dt


def _total(k: StepConstants, x):
    """x summed over the devices when split (`jaxsed.sharding`)."""
    return sharding.total(x) if k.shards > 1 else x


def _largest(k: StepConstants, x):
    """x maximised over the devices when split."""
    return sharding.largest(x) if k.shards > 1 else x


class StepEnd(eqx.Module):
    """The end of a step: the final half kick and what the step reduces over its grains."""

    vx: jax.Array
    vz: jax.Array
    omega: jax.Array
    ax: jax.Array
    az: jax.Array
    alpha: jax.Array
    raised: jax.Array
    """int32 OR of the grains' ErrorCode bits (0 = healthy)."""
    culprit: jax.Array
    """int32 index of the first grain with a bit (0 when none)."""
    pace2: jax.Array
    """Largest |v½|²/h² (h the grain's margin, `Contacts.margin`): the share of its margin the
    step has used up, / Δt, squared."""
    overlap: jax.Array
    """Largest overlap."""
    bottom: jax.Array
    """float64 horizontal force on the immovable bodies: minus the contact force on the mobile
    grains (their mutual contacts cancel), plus the non-contact force on the glued grains."""


def _error_codes(k: StepConstants, p: Particles, overlap, top):
    """int32 [N] ErrorCode bits of each grain after a step (0 = healthy); `top` is the fluid
    grid's top (None without a fluid)."""
    codes = (jnp.where(~(jnp.isfinite(p.z) & jnp.isfinite(p.x_local) & jnp.isfinite(p.vx)
                         & jnp.isfinite(p.vz)), ErrorCode.NON_FINITE, 0)
             | jnp.where(overlap > k.max_overlap, ErrorCode.OVERLAP, 0)
             | jnp.where((p.z < 0.0) & ~p.fixed, ErrorCode.BELOW_WALL, 0))
    if top is not None:
        codes = codes | jnp.where(p.z + k.radius > top, ErrorCode.FLUID_TOP, 0)
    return codes.astype(jnp.int32)


def _raised(k: StepConstants, p: Particles, overlap, top):
    """(OR of the error bits, first grain with one). The codes are only sorted out when some
    grain has one: one reduction per healthy step instead of three passes (XLA; coupled float32
    run, 15 004 grains, 8 alternations: 1.204 against 1.235 ms per step at best, 1.399 against
    1.502 median)."""
    any_raised = jnp.max(_error_codes(k, p, overlap, top), initial=0) != 0

    def sort_out(_):
        codes = _error_codes(k, p, overlap, top)
        return (jax.lax.reduce(codes, jnp.int32(0), jax.lax.bitwise_or, (0,)),
                _first_nonzero(codes))

    zero = jnp.zeros((), jnp.int32)
    return jax.lax.cond(any_raised, sort_out, lambda _: (zero, zero), None)


def _first_nonzero(codes):
    """Index of the first nonzero entry of `codes` (0 when none, as argmax would give): a min
    over an int32 iota, which vectorises; argmax's (value, int64 index) reduction cost 0.22 ms
    of a 1.6 ms step (15 004 grains, float32, CPU)."""
    n = codes.shape[0]
    first = jnp.min(jnp.where(codes != 0, jnp.arange(n, dtype=jnp.int32), n), initial=n)
    return jnp.where(first < n, first, 0).astype(jnp.int32)


def _step_end_xla(k: StepConstants, p: Particles, half_kicked, res, bx, bz, top,
                  margin) -> StepEnd:
    """The end of a step in XLA, the reference of `_step_end_native`: accelerations from the
    forces at the moved grains `p`, the final half kick of the velocities `half_kicked` (v½,
    ω½), the error bits of the kicked grains and the step's reductions (`margin` [N]: each
    grain's h, `Contacts.margin`)."""
    ax, az, alpha = _divide(k, res, bx, bz)
    vx_half, vz_half, omega_half = half_kicked
    half = 0.5 * k.dt
    vx, vz = vx_half + half * ax, vz_half + half * az
    kicked = eqx.tree_at(lambda q: (q.vx, q.vz), p, (vx, vz))
    raised, culprit = _raised(k, kicked, res.overlap, top)
    bottom = jnp.sum(jnp.where(p.fixed, bx, -res.fx).astype(jnp.float64))
    return StepEnd(vx=vx, vz=vz, omega=omega_half + half * alpha, ax=ax, az=az, alpha=alpha,
                   raised=raised, culprit=culprit,
                   pace2=_max_skipping_nan((vx_half * vx_half + vz_half * vz_half)
                                           / (margin * margin)),
                   overlap=_max_skipping_nan(res.overlap), bottom=bottom)


def _max_skipping_nan(values):
    """max(0, the largest non-NaN value): a NaN raises NON_FINITE, and the maxima of the step
    stay the same whatever order a reduction takes (as in native/step_end.cc)."""
    return jnp.max(jnp.where(values > 0, values, 0), initial=0)


@jax.custom_jvp
def _step_end_native(k: StepConstants, p: Particles, half_kicked, res, bx, bz,
                     top, margin) -> StepEnd:
    """`_step_end_xla` as the CPU custom call of `jaxsed/native/step_end.cc`: one pass over the
    grains instead of a dozen fusions and four reductions. Derivatives: the XLA formulation's
    (custom JVP)."""
    native.load()
    dtype = p.z.dtype
    vector = jax.ShapeDtypeStruct(p.z.shape, dtype)
    scalar = jax.ShapeDtypeStruct((), dtype)
    int_scalar = jax.ShapeDtypeStruct((), jnp.int32)
    call = jax.ffi.ffi_call(native.STEP_END[jnp.dtype(dtype).name],
                            (vector,) * 6 + (int_scalar, int_scalar, scalar, scalar,
                                             jax.ShapeDtypeStruct((), jnp.float64)),
                            vmap_method="sequential")
    scalars = jnp.stack([jnp.asarray(v, dtype) for v in (
        0.5 * k.dt, k.max_overlap, jnp.inf if top is None else top)])
    out = call(*half_kicked, res.fx, res.fz, res.torque, res.overlap, bx, bz,
               k.inv_mass, k.inv_inertia, p.z, p.x_local, k.radius, p.fixed, margin, scalars,
               non_finite=np.int64(ErrorCode.NON_FINITE), too_deep=np.int64(ErrorCode.OVERLAP),
               below_wall=np.int64(ErrorCode.BELOW_WALL),
               fluid_top=np.int64(ErrorCode.FLUID_TOP), check_top=top is not None)
    return StepEnd(*out)


@_step_end_native.defjvp
def _step_end_native_jvp(primals, tangents):
    return jax.jvp(_step_end_xla, primals, tangents)


def _step_end(k: StepConstants, p: Particles, half_kicked, res, bx, bz, top,
              margin) -> StepEnd:
    """`StepEnd` by XLA or by the native kernel (`ContactParams.kernel`)."""
    end = _step_end_native if k.contact.kernel == "native" else _step_end_xla
    return end(k, p, half_kicked, res, bx, bz, top, margin)


def step(k: StepConstants, state: SimState) -> SimState:
    """Advance one velocity-Verlet step."""
    p, c, dt = state.particles, state.contacts, k.dt
    half = 0.5 * dt
    vx_half = p.vx + half * p.ax
    vz_half = p.vz + half * p.az
    omega_half = p.omega + half * p.alpha
    cell, x_local, z = _drift(p, dt, vx_half, vz_half)
    # velocity-dependent forces see the velocity predicted at the new time, v½ + a_old Δt/2:
    # second order in Δt (the half-step velocity alone biases e by O(Δt), 4 % at e = 0.3)
    moved = eqx.tree_at(lambda q: (q.cell, q.x_local, q.z, q.vx, q.vz, q.omega), p,
                        (cell, x_local, z, vx_half + half * p.ax, vz_half + half * p.az,
                         omega_half + half * p.alpha))
    res, bx, bz = _forces(k, moved, c, state.fluid)
    top = None if k.fluid is None else state.fluid.grid.top
    end = _step_end(k, moved, (vx_half, vz_half, omega_half), res, bx, bz, top, c.margin)
    t = state.t + dt.astype(state.t.dtype)

    particles = eqx.tree_at(lambda q: (q.vx, q.vz, q.omega, q.ax, q.az, q.alpha), moved,
                            (end.vx, end.vz, end.omega, end.ax, end.az, end.alpha))
    raised, culprit = end.raised, end.culprit
    if k.shards > 1:
        raised, culprit = sharding.first_error(raised, culprit + sharding.first_row(p.count))
    first = (state.error == 0) & (raised != 0)
    travel = c.travel + dt * jnp.sqrt(_largest(k, end.pace2))
    contacts = eqx.tree_at(lambda q: (q.xi, q.xi_wall, q.travel), c, (res.xi, res.xi_wall, travel))
    state = eqx.tree_at(
        lambda s: (s.particles, s.contacts, s.t, s.error, s.error_particle, s.error_time,
                   s.max_overlap, s.bottom_impulse),
        state, (particles, contacts, t, state.error | raised,
                jnp.where(first, culprit, state.error_particle),
                jnp.where(first, t, state.error_time),
                jnp.maximum(state.max_overlap, _largest(k, end.overlap)),
                state.bottom_impulse + dt.astype(jnp.float64) * _total(k, end.bottom)))
    if k.fluid is not None:
        state = eqx.tree_at(lambda s: s.fluid.since_update, state, state.fluid.since_update + 1)
    return state


def fluid_update(k: StepConstants, state: SimState) -> SimState:
    """One implicit fluid step; the fluid's wall stress joins the bottom impulse for Δt_f."""
    p = state.particles if state.particles.count else None
    column, wall_stress = update_fluid(k.fluid, state.fluid, p, k.mass,
                                       sharding.total if k.shards > 1 else None)
    impulse = (k.fluid.dt_fluid * wall_stress * k.fluid.length).astype(jnp.float64)
    return eqx.tree_at(lambda s: (s.fluid, s.bottom_impulse), state,
                       (column, state.bottom_impulse + impulse))


def _fluid_due(k: StepConstants, state: SimState):
    return state.fluid.since_update >= k.fluid.every


def _rebuild(k: StepConstants, state: SimState) -> SimState:
    p = state.particles
    if k.shards > 1:  # every device builds the whole table and keeps its rows
        contacts, error = rebuild(p, state.contacts, jax.tree.map(sharding.gather, p),
                                  sharding.first_row(p.count))
    else:
        contacts, error = rebuild(p, state.contacts, kernel=k.contact.kernel)
    return eqx.tree_at(lambda s: (s.contacts, s.error), state, (contacts, state.error | error))


def maintain(k: StepConstants, state: SimState, differentiable: bool = False) -> SimState:
    """What falls due before a step, in this order: the neighbour rebuild (skin exceeded), then
    the fluid update (every `Numerics.fluid_every` steps, MODEL.md 5.5). Every loop over steps
    runs it before each step: `run_steps` (one-pass while loops, `_when`) and the checkpointed
    scan of `js.sensitivity` (`differentiable`: `cond`s, which reverse mode can differentiate)."""
    when = _cond if differentiable else _when
    state = when(needs_rebuild(state.contacts), lambda q: _rebuild(k, q), state)
    if k.fluid is not None:
        state = when(_fluid_due(k, state), lambda q: fluid_update(k, q), state)
    return state


def _cond(pred, f, state):
    """`f(state)` if `pred` else `state`, as a `cond` (differentiable in reverse mode)."""
    return jax.lax.cond(pred, f, lambda q: q, state)


def _when(pred, f, state):
    """`f(state)` if `pred` else `state`, as a while loop of at most one pass. Alone it is a
    `cond`; under `vmap` (js.sweep) a `cond` with a batched predicate becomes a select that
    computes `f` for every member at every call, while the loop runs `f` only when some member
    needs it (measured: rebuilds and fluid updates of all 8 members at every fluid update made
    the batch 2–3× slower than the members one after the other)."""
    return jax.lax.while_loop(lambda c: c[0], lambda c: (jnp.zeros_like(c[0]), f(c[1])),
                              (pred, state))[1]


def run_steps(k: StepConstants, state: SimState, n_steps) -> SimState:
    """Run `n_steps` steps (a traced integer), rebuilding the neighbour table when due.

    Stops early at the first error; `state.t` then tells how far it got.
    """
    if state.particles.count == 0:
        return _fluid_only(k, state, n_steps)
    fluid = k.fluid is not None

    def healthy(s, i):
        return (i < n_steps) & (s.error == 0)

    def inner(carry):
        s, i = carry
        return step(k, s), i + 1

    def stepping(carry):
        s = carry[0]
        go = healthy(*carry) & ~needs_rebuild(s.contacts)
        return go & ~_fluid_due(k, s) if fluid else go

    def outer(carry):  # the maintenance, then the steps until some is due again
        s, i = carry
        return jax.lax.while_loop(stepping, inner, (maintain(k, s), i))

    state, _ = jax.lax.while_loop(lambda cr: healthy(*cr), outer, (state, jnp.zeros((), jnp.int32)))
    return state


def _fluid_only(k: StepConstants, state: SimState, n_steps) -> SimState:
    """A column without grains: the fluid updates that fall due in `n_steps` steps, in the order
    the stepping loop would do them (an update before any step at which since_update ≥ every)."""
    t = state.t + n_steps * k.dt.astype(state.t.dtype)
    state = eqx.tree_at(lambda s: s.t, state, t)
    if k.fluid is None:
        return state
    every, since = k.fluid.every, state.fluid.since_update
    first = jnp.maximum(every - since, 0)  # index of the step preceded by the first update
    count = jnp.where(first < n_steps, 1 + (n_steps - 1 - first) // every, 0)
    state = jax.lax.fori_loop(0, count, lambda _, s: fluid_update(k, s), state)
    last = first + every * (count - 1)
    since = jnp.where(count > 0, n_steps - last, since + n_steps)
    return eqx.tree_at(lambda s: s.fluid.since_update, state, since.astype(jnp.int32))


def kinetic_energy(p: Particles):
    """Translational + rotational kinetic energy of the mobile particles (dry masses)."""
    rot = 0.1 * p.diameter**2 * p.omega**2
    return 0.5 * jnp.sum(jnp.where(p.fixed, 0.0, p.mass * (p.vx**2 + p.vz**2 + rot)))
