"""Building states: explicit particles (`init_particles`) and the settled erodible bed (`init`).

The bed (MODEL.md Sec. 2.1–2.2): one glued row of polydisperse spheres resting on the wall z = 0,
side by side with random gaps < 0.2 d (no mobile grain slips through); above it the mobile grains
start on a loose hexagonal lattice without overlaps and settle under their buoyant weight with a
background damping until the kinetic energy per particle is below 1e-6 m̄ g̃ d.
"""

from __future__ import annotations

import logging
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from . import native
from .coupling import new_column
from .fields import bed_surface
from .fluid import FluidGrid
from .neighbors import NeighborColumns, new_contacts
from .scene import Numerics, Scene
from .state import Particles, SimState
from .step import accelerations, fluid_update, make_constants, scene_arrays, time_step

__all__ = ["init_particles", "init", "settled_bed", "fluid_grid_for", "settle", "tile",
           "glued_row", "loose_bed", "with_fluid", "kick", "default_kick_speed", "cast",
           "SETTLED_KINETIC_ENERGY"]

log = logging.getLogger("jaxsed")

SETTLED_KINETIC_ENERGY = 1e-6
"""Kinetic energy per mobile particle (units m̄ g̃ d) below which a bed counts as settled."""
DENSE_KINETIC_ENERGY = 1e-3
"""Kinetic energy per particle at which the frictionless deposition has packed the bed."""
DENSE_CAPACITY = (12, 8)
"""(cell window, neighbour slots) given to a bed while it packs (a polydisperse 2-D packing
has ≤ 7 neighbours within the skin and ≤ 11 grains in a 3-cell column window)."""
_MAX_GAP = 0.2


def _as_1d(name: str, value, n: int | None, default: float | None = None) -> np.ndarray:
    if value is None:
        if default is None or n is None:
            raise ValueError(f"init_particles: {name} is required")
        return np.full(n, default)
    a = np.asarray(value, dtype=np.float64)
    if a.ndim != 1 or (n is not None and a.shape[0] != n):
        raise ValueError(f"init_particles: {name} must be a 1-D array of length {n}, "
                         f"got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"init_particles: {name} contains non-finite values")
    return a


def init_particles(scene: Scene, numerics: Numerics | None = None, x=None, z=None, vx=None,
                   vz=None, omega=None, diameter=None, fixed=None,
                   fluid_surface: float | str | None = "auto",
                   grid_diameter: float | None = None) -> SimState:
    """A `SimState` from explicit particles (any count, zero included; no bed is built).

    Arrays are 1-D of equal length (in d, sqrt(g̃ d), sqrt(g̃/d)); velocities and ω default to 0,
    diameters to 1, `fixed` (glued) to False. x is wrapped into [0, length).
    With `scene.fluid` the column starts with u = 0 below `fluid_surface` and the particle-free
    steady profile of τ = Θ over a smooth wall at that height above it (MODEL.md 2.2): "auto"
    (default) puts it at the top of the highest glued grain, or at the wall z = 0 without glued
    grains; None starts the column at rest (it then takes hundreds of time units to become
    turbulent near the wall: docs/model-notes.md 12).
    The neighbour grid is sized for the largest diameter, or for `grid_diameter` when given (a
    batch of beds shares one grid: `sweep`).
    """
    numerics = Numerics() if numerics is None else numerics
    x = _as_1d("x", [] if x is None else x, None)
    n = x.shape[0]
    z = _as_1d("z", z, n, None if n else 0.0)
    vx, vz, omega = (_as_1d(name, v, n, 0.0) for name, v in (("vx", vx), ("vz", vz),
                                                              ("omega", omega)))
    diameter = _as_1d("diameter", diameter, n, 1.0)
    if np.any(diameter <= 0):
        raise ValueError("init_particles: diameter must be > 0")
    if np.any(z < 0):
        raise ValueError("init_particles: z must be >= 0 (the bottom wall is at z = 0)")
    fixed = np.zeros(n, bool) if fixed is None else np.asarray(fixed, bool)
    if fixed.shape != (n,):
        raise ValueError(f"init_particles: fixed must be a 1-D array of length {n}")
    vx, vz, omega = (np.where(fixed, 0.0, v) for v in (vx, vz, omega))
    if not scene.rotation:
        omega = np.zeros(n)

    max_d = float(diameter.max()) if n else 1.0 + scene.polydispersity
    if grid_diameter is not None:
        if n and grid_diameter < max_d:
            raise ValueError(f"init_particles: grid_diameter = {grid_diameter!r} is below the "
                             f"largest diameter {max_d!r}")
        max_d = grid_diameter
    grid = NeighborColumns(scene.length, max_d, numerics.skin)
    x = np.mod(x, scene.length)
    cell = np.minimum(np.floor(x / grid.cell_width).astype(np.int32), grid.n_cells - 1)
    dtype = jnp.dtype(numerics.dtype)
    arr = lambda a: jnp.asarray(a, dtype)  # noqa: E731
    particles = Particles(cell=jnp.asarray(cell, jnp.int32),
                          x_local=arr(x - cell * grid.cell_width),
                          z=arr(z), vx=arr(vx), vz=arr(vz), omega=arr(omega), ax=arr(np.zeros(n)),
                          az=arr(np.zeros(n)), alpha=arr(np.zeros(n)), diameter=arr(diameter),
                          fixed=jnp.asarray(fixed), cell_width=grid.cell_width,
                          n_cells=grid.n_cells)
    contacts = new_contacts(particles, grid.cell_height, numerics.skin,
                            numerics.capacity_safety, kernel=native.resolve(numerics.kernel),
                            bed_skin=numerics.bed_skin)
    state = SimState(particles=particles, contacts=contacts, fluid=None,
                     t=jnp.zeros((), jnp.float64),
                     error=jnp.zeros((), jnp.int32), error_particle=jnp.full((), -1, jnp.int32),
                     error_time=jnp.full((), jnp.nan, jnp.float64),
                     max_overlap=jnp.zeros((), dtype), bottom_impulse=jnp.zeros((), jnp.float64))
    if scene.fluid:
        if isinstance(fluid_surface, str):
            if fluid_surface != "auto":
                raise ValueError(f"init_particles: fluid_surface = {fluid_surface!r} is invalid: "
                                 "allowed are 'auto', None (at rest) or a height >= 0")
            fluid_surface = float(np.max(z[fixed] + 0.5 * diameter[fixed])) if fixed.any() else 0.0
        elif fluid_surface is not None and not (math.isfinite(fluid_surface)
                                                and fluid_surface >= 0):
            raise ValueError(f"init_particles: fluid_surface = {fluid_surface!r} is invalid: "
                             "allowed are 'auto', None (at rest) or a height >= 0")
        return with_fluid(scene, numerics, state, fluid_surface)
    return with_accelerations(scene, numerics, state)


def with_fluid(scene: Scene, numerics: Numerics, state: SimState, surface: float | None,
               relax: bool = False, grid: FluidGrid | None = None) -> SimState:
    """`state` with a new fluid column (MODEL.md 2.2, 5.4): uniform cells of Numerics.fluid_dz up
    to `fluid_uniform` above `surface` (or above the highest grain), stretched up to
    `fluid_height` above the highest grain; u = 0 below `surface` and the particle-free profile
    above it (at rest if `surface` is None). One fluid update makes τ_f consistent at once; with
    `relax`, RELAX_UPDATES implicit steps of Δt_f = RELAX_DT bring the fluid to its steady state
    over the frozen grains first. A given `grid` replaces the one this bed would get (a batch of
    beds shares one: `fluid_grid_for`)."""
    p = state.particles
    grid = fluid_grid_for(numerics, [state], [surface]) if grid is None else grid
    column = new_column(grid, jnp.dtype(numerics.dtype), scene.theta, scene.nu, scene.rho_f,
                        surface, scene.turbulence)
    state = eqx.tree_at(lambda s: s.fluid, state, column, is_leaf=lambda x: x is None)
    scene_arr = scene_arrays(scene, numerics.dtype)
    if relax:
        state = _fluid_updates(scene_arr, numerics, state,
                               jnp.asarray(RELAX_DT / numerics.fluid_every, numerics.dtype),
                               RELAX_UPDATES)
    dt = time_step(scene, numerics, float(jnp.min(p.diameter)) if p.count else 1.0)
    state = _fluid_updates(scene_arr, numerics, state, jnp.asarray(dt, numerics.dtype), 1)
    return with_accelerations(scene, numerics, state)


def fluid_grid_for(numerics: Numerics, states, surfaces, agree=None) -> FluidGrid:
    """The fluid grid of MODEL.md 5.4 covering every bed of `states`: uniform cells up to
    `fluid_uniform` above the highest of the `surfaces` (None: the bed's top), stretched up to
    `fluid_height` above the highest grain. `agree` maps the (base, top) found here to the
    element-wise maxima over all processes of a distributed run."""
    bases, tops = [], []
    for state, surface in zip(states, surfaces):
        p = state.particles
        top = float(jnp.max(p.z + 0.5 * p.diameter)) if p.count else 0.0
        bases.append(top if surface is None else surface)
        tops.append(max(top, bases[-1]))
    base, top = (max(bases), max(tops)) if agree is None else agree([max(bases), max(tops)])
    return FluidGrid.covering(numerics.fluid_dz, float(base) + numerics.fluid_uniform,
                              float(top) + numerics.fluid_height, numerics.fluid_stretch)


RELAX_DT = 1e3
"""Δt_f of the fluid relaxation over a frozen bed (implicit, so any step is stable: each update
is then one Picard sweep of the steady problem)."""
RELAX_UPDATES = 300
"""Fluid updates of the relaxation (the slowest mode decays by ≈ 3 % per update: 300 leave
≈ 1e-5)."""


@eqx.filter_jit
def _fluid_updates(scene: Scene, numerics: Numerics, state: SimState, dt, n: int) -> SimState:
    """`n` fluid updates over the frozen grains with the run's Δt_f = fluid_every · `dt`."""
    k = make_constants(scene, numerics, state.particles, dt)
    impulse, ax = state.bottom_impulse, state.particles.ax
    # the grains are held: no acceleration for the fluid to pay (Scene.added_mass_reaction)
    state = eqx.tree_at(lambda s: s.particles.ax, state, jnp.zeros_like(ax))
    state = jax.lax.fori_loop(0, n, lambda _, s: fluid_update(k, s), state)
    # nothing is transmitted before t = 0, and the adjustment is not a fluid acceleration
    return eqx.tree_at(lambda s: (s.bottom_impulse, s.fluid.du_dt, s.particles.ax), state,
                       (impulse, jnp.zeros_like(state.fluid.du_dt), ax))


def with_accelerations(scene: Scene, numerics: Numerics, state: SimState) -> SimState:
    """Set the accelerations that velocity Verlet carries from the current positions/velocities."""
    if state.particles.count == 0:
        return state
    if state.fluid is None:
        scene = scene.replace(fluid=False)
    return _with_accelerations(scene_arrays(scene, numerics.dtype), numerics, state)


@eqx.filter_jit
def _with_accelerations(scene: Scene, numerics: Numerics, state: SimState) -> SimState:
    ax, az, alpha, *_ = accelerations(make_constants(scene, numerics, state.particles, 0.0),
                                      state.particles, state.contacts, state.fluid)
    return eqx.tree_at(lambda s: (s.particles.ax, s.particles.az, s.particles.alpha), state,
                       (ax, az, alpha))


def glued_row(length: float, polydispersity: float, rng: np.random.Generator):
    """(x, diameter) of a row of touching-or-nearly polydisperse spheres filling [0, length).

    Gaps are random in [0, 0.2) d, the last one closing the periodic row."""
    lo, hi = 1.0 - polydispersity, 1.0 + polydispersity
    n = int(math.floor(length / (1.0 + 0.5 * _MAX_GAP)))
    for _ in range(1000):
        d = rng.uniform(lo, hi, n)
        slack = length - d.sum()
        if slack <= 0:
            n -= 1
            continue
        weights = rng.uniform(0.0, 1.0, n)
        gaps = slack * weights / weights.sum()
        if gaps.max() < _MAX_GAP:
            break
        if slack / n > 0.5 * _MAX_GAP:
            n += 1
    else:  # pragma: no cover - only for pathological lengths
        raise RuntimeError("could not build the glued row")
    x = np.cumsum(np.concatenate([[0.0], 0.5 * d[:-1] + gaps[:-1] + 0.5 * d[1:]])) + 0.5 * d[0]
    return x, d


def _lattice(length: float, count: int, polydispersity: float, z_start: float,
             rng: np.random.Generator):
    """`count` non-overlapping positions on a loose hexagonal lattice above z_start."""
    reach = 1.0 + polydispersity + 0.05
    per_row = max(int(math.floor(length / reach)), 1)
    ax = length / per_row
    h = math.sqrt(max(reach**2 - (0.5 * ax) ** 2, 0.0)) + 0.02
    rows = math.ceil(count / per_row)
    i = np.arange(rows * per_row)[:count]
    row, col = np.divmod(i, per_row)
    x = (col + 0.5 * (row % 2)) * ax + rng.uniform(-0.01, 0.01, count)
    z = z_start + row * h
    return np.mod(x, length), z


def init(scene: Scene, numerics: Numerics | None = None, seed: int = 0,
         max_settle_time: float = 400.0, settle_friction: float = 0.0,
         relax_fluid: bool = True) -> SimState:
    """A settled bed for `scene`: glued row + N = bed_layers × length grains at rest, t = 0.

    With a fluid (MODEL.md 2.2): u = 0 below the bed surface (`fields.bed_surface`), the
    particle-free profile of τ = Θ above it, then (`relax_fluid`) the fluid relaxed to its steady
    state over the still-frozen bed, so that the run starts from Θ switched on over a static bed.

    The grains are deposited with contact friction `settle_friction` (default 0: a dense random
    packing, interior φ ≈ 0.575 like the quasistatic bed φ ≈ 0.58 of PD18-PRF; with μ_c = 0.5 it
    is ≈ 0.555) until the kinetic energy per particle falls below DENSE_KINETIC_ENERGY; then the
    scene's friction stops the slow creep and the bed comes to rest.
    """
    numerics = Numerics() if numerics is None else numerics
    state = settled_bed(scene, numerics, seed, max_settle_time, settle_friction)
    if scene.fluid:
        state = with_fluid(scene, numerics, state, bed_surface(state, scene.length),
                           relax=relax_fluid)
    return state


def settled_bed(scene: Scene, numerics: Numerics, seed: int = 0, max_settle_time: float = 400.0,
                settle_friction: float = 0.0, grid_diameter: float | None = None) -> SimState:
    """The settled bed of `init` without its fluid (it depends on the seed, the geometry, e and
    μ_c of `scene`, not on Θ); `grid_diameter` as in `init_particles`.

    The bed is deposited in float64 whatever `numerics.dtype` and then cast: a float32 height
    is resolved to ≈ 1e-6 d at z ≈ 10 d, and at rest a grain then hops between neighbouring
    heights with a kinetic energy ~ m (ulp/Δt)², above SETTLED_KINETIC_ENERGY once Δt is short
    (stiffness ≳ 5e4 m̄ g̃/d never settled in float32; docs/model-notes.md 4)."""
    deposit = numerics.replace(dtype="float64")
    state = _deposit(scene, deposit, seed, max_settle_time, settle_friction, grid_diameter)
    return cast(state, numerics)


def _deposit(scene, numerics, seed, max_settle_time, settle_friction, grid_diameter):
    state = loose_bed(scene, numerics, seed, grid_diameter)
    # frictionless grains pack densely but then creep like a liquid; friction stops the creep
    state = settle(scene, numerics, state, max_settle_time, friction=settle_friction,
                   until=DENSE_KINETIC_ENERGY)
    return settle(scene, numerics, state, max_settle_time)


def loose_bed(scene: Scene, numerics: Numerics, seed: int = 0,
              grid_diameter: float | None = None) -> SimState:
    """What `init` deposits from (dry, at rest): the glued row and N = bed_layers × length
    grains on a loose hexagonal lattice above it, the neighbour table sized for the packing
    they fall into (DENSE_CAPACITY)."""
    rng = np.random.default_rng(seed)
    xg, dg = glued_row(scene.length, scene.polydispersity, rng)
    n_total = int(round(scene.bed_layers * scene.length))
    n_mobile = max(n_total - xg.size, 0)
    dm = rng.uniform(1.0 - scene.polydispersity, 1.0 + scene.polydispersity, n_mobile)
    xm, zm = _lattice(scene.length, n_mobile, scene.polydispersity,
                      1.5 * (1.0 + scene.polydispersity) + 0.05, rng)
    state = init_particles(
        scene.replace(fluid=False), numerics, x=np.concatenate([xg, xm]),
        z=np.concatenate([0.5 * dg, zm]),
        diameter=np.concatenate([dg, dm]),
        fixed=np.concatenate([np.ones(xg.size, bool), np.zeros(n_mobile, bool)]),
        grid_diameter=grid_diameter)
    # the loose lattice has few neighbours: size the table for the packing it becomes instead of
    # growing it (and recompiling) on the way
    c = state.contacts
    state = eqx.tree_at(lambda s: s.contacts, state, new_contacts(
        state.particles, c.cell_height, c.skin, numerics.capacity_safety, previous=c,
        at_least=DENSE_CAPACITY, kernel=native.resolve(numerics.kernel), bed_skin=c.bed_skin))
    return state


def settle(scene: Scene, numerics: Numerics, state: SimState, max_time: float = 400.0,
           damping: float = 2.0, friction: float | None = None,
           until: float = SETTLED_KINETIC_ENERGY) -> SimState:
    """Relax `state` under gravity with background damping until the kinetic energy per mobile
    particle is below `until` (m̄ g̃ d); returns the state at t = 0.

    Raises RuntimeError if it is still above after `max_time`. `friction` replaces the scene's
    μ_c while settling (None: keep it).
    """
    from .driver import SimulationError, run_checked

    dt = time_step(scene, numerics, float(jnp.min(state.particles.diameter)))
    n = max(1, int(round(0.5 / dt)))
    settling = scene.replace(fluid=False) if friction is None else scene.replace(
        fluid=False, mu_c=friction)
    scene_arr = scene_arrays(settling, numerics.dtype)
    elapsed = 0.0
    while True:
        state, sample, _, code = run_checked(scene_arr, numerics, state, n, dt, damping)
        if code:
            raise SimulationError.from_state(state, " (while settling the bed)")
        elapsed += n * dt
        energy = float(sample["kinetic_energy"])
        if energy < until:
            break
        if elapsed > max_time:
            raise RuntimeError(f"bed not settled after t = {elapsed:.0f}: kinetic energy per "
                               f"particle {energy:.3g} > {until:g} m̄ g̃ d")
    log.info("jaxsed: bed settled in t = %.1f (kinetic energy %.2g)", elapsed, energy)
    state = eqx.tree_at(lambda s: s.t, state, jnp.zeros_like(state.t))
    return with_accelerations(scene, numerics, state)


def tile(scene: Scene, numerics: Numerics, state: SimState, copies: int) -> SimState:
    """`copies` periodic copies of `state` side by side: a bed of `copies` × its length.

    A settled periodic bed tiles into a settled longer bed: every contact across a tile edge is
    the one across the original periodic edge, and its tangential spring is carried over. So a
    1181 d bed costs the settling of a 107 d one. `scene.length` must be `copies` × tile length.
    """
    p, c = state.particles, state.contacts
    tile_length = p.n_cells * p.cell_width
    if not math.isclose(scene.length, copies * tile_length, rel_tol=1e-9):
        raise ValueError(f"Scene.length = {scene.length!r} must equal copies × tile length = "
                         f"{copies} × {tile_length!r}")
    n = p.count
    x = np.asarray(p.cell, np.float64) * p.cell_width + np.asarray(p.x_local, np.float64)
    shifts = np.repeat(np.arange(copies) * tile_length, n)
    rep = lambda a: np.tile(np.asarray(a, np.float64), copies)  # noqa: E731
    tiled = init_particles(scene.replace(fluid=False), numerics, x=rep(x) + shifts, z=rep(p.z),
                           vx=rep(p.vx), vz=rep(p.vz), omega=rep(p.omega), diameter=rep(p.diameter),
                           fixed=np.tile(np.asarray(p.fixed), copies))
    # the partner of slot (i, k) in copy m lies in copy m + (−1, 0 or +1 if the pair wraps)
    nbr = np.asarray(c.nbr).T  # [N, K]
    valid = nbr < n
    j = np.where(valid, nbr, 0)
    dx = x[j] - x[:, None]
    wrap = np.round(dx / tile_length).astype(np.int64)  # −1, 0, +1
    copy = np.arange(copies)[:, None, None]
    partner = ((copy - wrap[None]) % copies) * n + j[None]
    mapped = np.where(valid[None], partner, copies * n).reshape(copies * n, -1).T
    previous = eqx.tree_at(lambda q: (q.nbr, q.xi, q.xi_wall), tiled.contacts,
                           (jnp.asarray(mapped, jnp.int32), jnp.tile(c.xi, (1, copies)),
                            jnp.tile(c.xi_wall, copies)))
    contacts = new_contacts(tiled.particles, c.cell_height, c.skin, numerics.capacity_safety,
                            previous=previous, kernel=native.resolve(numerics.kernel),
                            bed_skin=c.bed_skin)
    # the column is per unit bed area: the tiled bed has the same one
    tiled = eqx.tree_at(lambda s: (s.contacts, s.fluid), tiled, (contacts, state.fluid),
                        is_leaf=lambda x: x is None)
    return with_accelerations(scene, numerics, tiled)


def default_kick_speed(scene: Scene) -> float:
    """Upward kick that starts a run: 3 sqrt(g̃ d) for saltation scenes (s > 100), whose
    transport does not start from rest (MODEL.md 2.2 item 4), else 0 (no kick)."""
    return 3.0 if float(scene.s) > 100 else 0.0


def kick(state: SimState, fraction: float = 0.01, speed: float = 3.0, seed: int = 0,
         depth: float = 1.5) -> SimState:
    """`state` with a random `fraction` of the mobile grains within `depth` of the top of the bed
    given an upward velocity `speed` (sqrt(g̃ d)): starts impact-sustained transport (saltation,
    near threshold), which does not start from rest (MODEL.md 2.2 item 4). At least one grain."""
    if not (0 < fraction <= 1 and speed > 0 and depth > 0):
        raise ValueError(f"kick: need 0 < fraction <= 1, speed > 0, depth > 0; got {fraction!r}, "
                         f"{speed!r}, {depth!r}")
    p = state.particles
    z, mobile = np.asarray(p.z), ~np.asarray(p.fixed)
    if not mobile.any():
        raise ValueError("kick: the state has no mobile grains")
    surface = np.flatnonzero(mobile & (z > np.quantile(z[mobile], 0.98) - depth))
    rng = np.random.default_rng(seed)
    chosen = rng.choice(surface, size=min(max(1, round(fraction * surface.size)), surface.size),
                        replace=False)
    vz = np.asarray(p.vz).copy()
    vz[chosen] = speed
    return eqx.tree_at(lambda s: s.particles.vz, state, jnp.asarray(vz, p.vz.dtype))


def cast(state: SimState, numerics: Numerics) -> SimState:
    """`state` in the precision of `numerics` (float leaves of the dynamics; the float64 time
    and accumulators stay float64)."""
    dtype = jnp.dtype(numerics.dtype)
    keep = (state.t, state.error_time, state.bottom_impulse)
    state = jax.tree.map(lambda a: a.astype(dtype) if jnp.issubdtype(a.dtype, jnp.floating)
                         else a, state)
    return eqx.tree_at(lambda s: (s.t, s.error_time, s.bottom_impulse), state, keep)
