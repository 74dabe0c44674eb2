"""Fixed-capacity Verlet neighbour table, periodic in x, walled at z = 0, unbounded in z.

No dense grid: particles are sorted by the key (column, z-cell) with z the fast index, so the 3×3
stencil of a particle is three contiguous windows of the sorted order, found by binary search.
Empty space high above the bed costs nothing, and a grain at z = 500 d is found like any other.

Two capacities are static (they are array shapes): `window`, the most particles in one 3-cell
column window, and the table width K. Both are sized on the host from the configuration
(`required_capacity`); when a rebuild inside jit finds more, it sets an overflow bit instead of
dropping a contact, and the driver grows the capacity and re-runs the chunk.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from . import native
from .state import Contacts, ErrorCode, Particles

__all__ = ["NeighborColumns", "branch", "margins", "build_table", "rebuild", "needs_rebuild",
           "required_capacity", "new_contacts"]

_KEY_SPACE = 2**31 - 1


class NeighborColumns:
    """Geometry of the neighbour table's cells: `n_cells` columns of `cell_width` (≥ cutoff)
    along x (not the fluid's `FluidGrid`)."""

    def __init__(self, length: float, max_diameter: float, skin: float):
        cutoff = max_diameter + skin
        self.n_cells = int(math.floor(length / cutoff))
        if self.n_cells < 3:
            raise ValueError(f"Scene.length = {length!r} is too short: the neighbour stencil needs "
                             f"length >= 3 × (largest diameter + skin) = {3 * cutoff:g} d")
        self.cell_width = length / self.n_cells
        self.cell_height = cutoff


def branch(cell_i, xl_i, z_i, cell_j, xl_j, z_j, cell_width, n_cells):
    """Minimum-image branch vector r_j − r_i from (column, offset, z) coordinates."""
    dc = cell_j - cell_i
    dc = (dc + n_cells // 2) % n_cells - n_cells // 2
    return dc * cell_width + (xl_j - xl_i), z_j - z_i


def _z_cell(z, cell_height, nz):
    return jnp.clip(jnp.floor(z / cell_height), 0, nz - 1).astype(jnp.int32)


def _candidates(p: Particles, cell_height: float, window: int):
    """Indices [N, 3·window] of the grains in the 3×3 cells around each grain, largest window."""
    n = p.count
    nz = _KEY_SPACE // p.n_cells  # z-cells per column in the key; higher grains share the top one
    cz = _z_cell(p.z, cell_height, nz)
    keys = p.cell * nz + cz
    order = jnp.argsort(keys)
    sorted_keys = keys[order]
    cols = (p.cell[:, None] + jnp.arange(-1, 2, dtype=jnp.int32)[None, :]) % p.n_cells  # [N, 3]
    lo = cols * nz + jnp.maximum(cz - 1, 0)[:, None]
    hi = cols * nz + jnp.minimum(cz + 1, nz - 1)[:, None]
    start = jnp.searchsorted(sorted_keys, lo, side="left")
    stop = jnp.searchsorted(sorted_keys, hi, side="right")
    largest_window = jnp.max(stop - start)
    pos = start[:, :, None] + jnp.arange(window, dtype=start.dtype)[None, None, :]
    valid = pos < stop[:, :, None]
    cand = order[jnp.minimum(pos, n - 1)]
    cand = jnp.where(valid, cand, n).reshape(n, 3 * window)
    return cand, largest_window


def margins(p: Particles, skin: float, bed_skin: float):
    """[N] margins h_i (half skins) for a table built now: h_i = |v_i| τ within [bed_skin/2,
    skin/2], τ = (skin/2) / max|v| — the fastest grain gets skin/2, a grain at rest bed_skin/2,
    so that at constant speeds every grain uses its margin up in the same time τ and the
    table is as narrow as the bed's where the bed is still (docs/model-notes.md 27). One skin
    (bed_skin = skin): skin/2 for every grain. Every pair then found lies within the cells'
    cutoff, largest diameter + skin, as h_i + h_j ≤ skin."""
    half = 0.5 * skin
    if bed_skin >= skin:
        return jnp.full(p.z.shape, half, p.z.dtype)
    speed = jnp.sqrt(p.vx * p.vx + p.vz * p.vz)
    fastest = jnp.max(jnp.where(jnp.isfinite(speed), speed, 0.0), initial=0.0)
    share = jnp.where(fastest > 0, speed / jnp.where(fastest > 0, fastest, 1.0), 0.0)
    # a numerical choice, not physics: no derivative flows through it (nor through √ at rest)
    return jax.lax.stop_gradient(jnp.clip(half * share, 0.5 * bed_skin, half).astype(p.z.dtype))


def build_table(p: Particles, cell_height: float, margin, window: int, capacity: int):
    """Neighbour table [capacity, N] of pairs closer than R_i + R_j + h_i + h_j (`margin` [N]:
    the h of `margins`), and the largest window and neighbour count found (for overflow
    detection and sizing). Glued–glued pairs are left out: their forces act on nothing."""
    n = p.count
    cand, largest_window = _candidates(p, cell_height, window)
    j = jnp.minimum(cand, n - 1)
    dx, dz = branch(p.cell[:, None], p.x_local[:, None], p.z[:, None],
                    p.cell[j], p.x_local[j], p.z[j], p.cell_width, p.n_cells)
    reach = 0.5 * (p.diameter[:, None] + p.diameter[j]) + (margin[:, None] + margin[j])
    keep = (cand < n) & (cand != jnp.arange(n)[:, None]) & (dx * dx + dz * dz < reach * reach)
    keep = keep & ~(p.fixed[:, None] & p.fixed[j])
    slot = jnp.cumsum(keep, axis=1) - 1
    largest_count = jnp.max(slot[:, -1] + 1)
    slot = jnp.where(keep & (slot < capacity), slot, capacity)
    rows = jnp.broadcast_to(jnp.arange(n)[:, None], slot.shape)
    table = jnp.full((n, capacity + 1), n, jnp.int32).at[rows, slot].set(cand.astype(jnp.int32))
    return table[:, :capacity].T, largest_window, largest_count


_build_table = jax.jit(build_table, static_argnums=(1, 3, 4))
_largest_window = jax.jit(lambda p, cell_height: _candidates(p, cell_height, 1)[1],
                          static_argnums=1)


def _remap_history(old_nbr, old_xi, new_nbr, n: int):
    """Carry each pair's tangential spring from its old slot to its new slot (0 for new pairs;
    index `n`, the particle count, marks an empty slot)."""
    match = (new_nbr[:, None, :] == old_nbr[None, :, :]) & (new_nbr[:, None, :] < n)
    return jnp.sum(jnp.where(match, old_xi[None, :, :], 0.0), axis=1)


def _slot_constants(p: Particles, nbr, everyone: Particles | None = None):
    """(reach, sqrt_m_red) of every slot of `nbr` (rows of `p`, partners in `everyone`,
    default `p`)."""
    q = p if everyone is None else everyone
    n = q.count
    valid = nbr < n
    j = jnp.where(valid, nbr, 0)

    def radius_and_inverse_mass(r):
        return 0.5 * r.diameter, jnp.where(r.fixed, 0.0, 1.0 / r.mass)

    radius, inv_mass = radius_and_inverse_mass(p)
    radius_q, inv_mass_q = radius_and_inverse_mass(q)
    inv_sum = jnp.where(valid, inv_mass[None, :] + inv_mass_q[j], 1.0)
    return (jnp.where(valid, radius[None, :] + radius_q[j], 0.0),
            jnp.where(valid, jnp.sqrt(1.0 / inv_sum), 0.0))


def _contacts(p: Particles, nbr, xi, xi_wall, n_rebuilds, margin, window, cell_height, skin,
              bed_skin, everyone: Particles | None = None):
    reach, sqrt_m_red = _slot_constants(p, nbr, everyone)
    return Contacts(nbr=nbr, xi=xi, reach=reach, sqrt_m_red=sqrt_m_red, xi_wall=xi_wall,
                    margin=margin, travel=jnp.zeros((), p.z.dtype), n_rebuilds=n_rebuilds,
                    window=window, cell_height=cell_height, skin=skin, bed_skin=bed_skin)


def _table_xla(p: Particles, c: Contacts, margin):
    """(table, springs carried over, largest window, largest count) of `build_table` and
    `_remap_history` with the margins `margin`: the reference formulation of `_table_native`."""
    nbr, largest_window, largest_count = build_table(p, c.cell_height, margin, c.window,
                                                     c.capacity)
    return (nbr, _remap_history(c.nbr, c.xi, nbr, p.count), largest_window.astype(jnp.int32),
            largest_count.astype(jnp.int32))


def _native_table(p: Particles, margin, old_nbr, old_xi, cell_height: float, window: int,
                  capacity: int):
    """(table [capacity, N], springs carried from (old_nbr, old_xi), largest window, largest
    count) by the CPU custom call of `jaxsed/native/neighbor_table.cc`: `build_table` (margins
    `margin`) and `_remap_history`, slot for slot."""
    native.load()
    dtype = p.z.dtype
    n = p.count
    call = jax.ffi.ffi_call(native.NEIGHBOR_TABLE[jnp.dtype(dtype).name],
                            (jax.ShapeDtypeStruct((capacity, n), jnp.int32),
                             jax.ShapeDtypeStruct((capacity, n), dtype),
                             jax.ShapeDtypeStruct((), jnp.int32),
                             jax.ShapeDtypeStruct((), jnp.int32)),
                            vmap_method="sequential")
    return call(p.cell, p.x_local, p.z, p.diameter, p.fixed, margin.astype(dtype), old_nbr,
                old_xi.astype(dtype), cell_height=float(cell_height),
                cell_width=float(p.cell_width), window=int(window), n_cells=int(p.n_cells))


_native_table_jit = jax.jit(_native_table, static_argnums=(4, 5, 6))


@jax.custom_jvp
def _table_native(p: Particles, c: Contacts, margin):
    """`_table_xla` as the CPU custom call of `jaxsed/native/neighbor_table.cc`: the same
    table slot for slot, from one sort and one pass over the grains. Derivatives (of the
    carried springs; the table is integer): the XLA formulation's (custom JVP)."""
    return _native_table(p, margin, c.nbr, c.xi, c.cell_height, c.window, c.capacity)


@_table_native.defjvp
def _table_native_jvp(primals, tangents):
    return jax.jvp(_table_xla, primals, tangents)


def rebuild(p: Particles, c: Contacts, everyone: Particles | None = None, first_row=0,
            kernel: str = "xla"):
    """A fresh table at the current positions, history remapped; returns (contacts, error bits).

    With `everyone`, `p` and `c` are the rows from `first_row` of the particles `everyone`
    (one device's block, `jaxsed.sharding`): the whole table is built and those rows kept.
    `kernel` "native" builds the table of a whole (unsplit) set of grains with the CPU custom
    call (`_table_native`), else XLA builds it."""
    if everyone is None:
        margin = margins(p, c.skin, c.bed_skin)
        table = _table_native if kernel == "native" and p.count else _table_xla
        nbr, xi, largest_window, largest_count = table(p, c, margin)
    else:
        margin = margins(everyone, c.skin, c.bed_skin)
        nbr, largest_window, largest_count = build_table(everyone, c.cell_height, margin,
                                                         c.window, c.capacity)
        nbr = jax.lax.dynamic_slice_in_dim(nbr, first_row, p.count, axis=1)
        margin = jax.lax.dynamic_slice_in_dim(margin, first_row, p.count)
        xi = _remap_history(c.nbr, c.xi, nbr, everyone.count)
    error = jnp.where(largest_window > c.window, ErrorCode.WINDOW_OVERFLOW, 0)
    error = error | jnp.where(largest_count > c.capacity, ErrorCode.NEIGHBOR_OVERFLOW, 0)
    new = _contacts(p, nbr, xi, c.xi_wall, c.n_rebuilds + 1, margin, c.window, c.cell_height,
                    c.skin, c.bed_skin, everyone)
    return new, error.astype(jnp.int32)


def needs_rebuild(c: Contacts):
    """True once a grain may have moved more than its margin since the last rebuild."""
    return c.travel > 1.0


def required_capacity(p: Particles, cell_height: float, skin: float,
                      kernel: str = "xla", bed_skin: float | None = None) -> tuple[int, int]:
    """(window, neighbours): the largest cell window and neighbour count of this configuration
    with the margins of (skin, bed_skin) (`margins`; bed_skin None = skin).
    `kernel` "native": one custom call (a window of N takes every candidate) instead of two XLA
    programs, each compiled per shape and capacity (≈ 1.3 s apiece; 188 s of the test suite)."""
    margin = margins(p, skin, skin if bed_skin is None else bed_skin)
    if kernel == "native":
        empty = jnp.zeros((0, p.count), jnp.int32)
        _, _, window, count = _native_table_jit(p, margin, empty, empty.astype(p.z.dtype),
                                                cell_height, max(p.count, 1), 1)
        return max(int(window), 1), int(count)
    window = max(int(_largest_window(p, cell_height)), 1)
    _, _, count = _build_table(p, cell_height, margin, window, 3 * window)
    return window, int(count)


def new_contacts(p: Particles, cell_height: float, skin: float, safety: float,
                 previous: Contacts | None = None, at_least: tuple[int, int] = (0, 0),
                 kernel: str = "xla", bed_skin: float | None = None) -> Contacts:
    """Contacts sized for `p` with headroom `safety` (and at least `at_least` = (window, K)),
    the table built by XLA or by the native call (`kernel`, as `Numerics.kernel` resolves),
    with the margins of (skin, bed_skin) (`margins`; bed_skin None = skin).

    The springs of `previous` are carried over, so growing the buffers keeps the contact history.
    """
    n = p.count
    bed_skin = skin if bed_skin is None else min(bed_skin, skin)
    margin = margins(p, skin, bed_skin)
    window, count = required_capacity(p, cell_height, skin, kernel, bed_skin) if n else (0, 0)
    window = max(int(math.ceil(window * safety)) + 1, at_least[0])
    capacity = max(int(math.ceil(count * safety)) + 1, at_least[1])
    # without `previous` the old table is empty and every spring starts at 0
    old_nbr = jnp.zeros((0, n), jnp.int32) if previous is None else previous.nbr
    old_xi = jnp.zeros((0, n), p.z.dtype) if previous is None else previous.xi
    if not n:
        nbr = jnp.zeros((capacity, 0), jnp.int32)
        xi = jnp.zeros(nbr.shape, p.z.dtype)
    elif kernel == "native":
        nbr, xi, _, _ = _native_table_jit(p, margin, old_nbr, old_xi, cell_height, window,
                                          capacity)
    else:
        nbr, _, _ = _build_table(p, cell_height, margin, window, capacity)
        xi = _remap_history(old_nbr, old_xi, nbr, n)
    if previous is None:
        xi_wall = jnp.zeros((n,), p.z.dtype)
        n_rebuilds = jnp.zeros((), jnp.int32)
    else:
        xi_wall, n_rebuilds = previous.xi_wall, previous.n_rebuilds
    return jax.jit(_contacts, static_argnums=(6, 7, 8, 9))(p, nbr, xi, xi_wall, n_rebuilds,
                                                           margin, window, cell_height, skin,
                                                           bed_skin)
