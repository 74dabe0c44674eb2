"""Particle → height-bin fields by exact sphere–slab overlap volume (MODEL.md Sec. 5.1).

    V_n,k = π [R² (b − a) − (b³ − a³)/3],  a = clip(z_k⁻ − z_n, −R, R),  b = clip(z_k⁺ − z_n, −R, R)

is the volume of sphere n inside the slab [z_k⁻, z_k⁺]; φ_k = Σ_n V_n,k / (L_x d Δz_k) with the
nominal slab depth d (MODEL.md 2.1). The fluid coupling weights drag densities the same way.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from . import native
from .fluid import FluidGrid

__all__ = ["volume_fraction", "grid_fields", "bed_surface"]


TOP_ROUND = 10.0
"""`volume_fraction`'s default top, above the highest grain, is rounded up to a multiple of
this (d): a moving bed then keeps its bins, and its compiled program, from call to call (the
steady-state loop calls it once per window; with the exact top it compiled anew each time:
≈ 0.8 s of compilation per call on 1 270 grains)."""


def volume_fraction(state, length: float, dz: float = 0.05, top: float | None = None):
    """(z centres, φ) of the state's particles (glued included) on bins of height `dz` up to
    `top` (default: above the highest grain, rounded up to a multiple of TOP_ROUND)."""
    p = state.particles
    if top is None:
        highest = float(jnp.max(p.z + 0.5 * p.diameter)) + dz
        top = TOP_ROUND * math.ceil(highest / TOP_ROUND)
    # 1e-9: 10 / 0.05 = 200.00000000000003 is 200 cells, not 201
    bins = FluidGrid(float(dz), max(int(math.ceil(top / dz - 1e-9)), 1), 1, 1.0)
    phi = _grid_fields_jit(bins, p.z, 0.5 * p.diameter, p.mass[None], length)[0]
    return bins.centres, phi


def grid_fields(grid: FluidGrid, z, radius, weights, length: float, kernel: str = "xla"):
    """Σ_n w_n V_n,k / V_n / (L Δz_k) on the cells of `grid` for each row of `weights`.

    `weights` [F, N]: per-particle quantities distributed by volume fraction (a row of V_n gives φ;
    the drag factors c_n and c_n v_n give β and βV, MODEL.md 5.1). Computed by XLA
    (`_grid_fields_xla`, which gives the equations) or by the native CPU kernel
    (`kernel="native"`, `jaxsed/native/grid_fields.cc`: the same construction in one pass over
    the grains, its derivatives the XLA formulation's; up to `native.MAX_FIELDS` rows, XLA
    beyond)."""
    native_fits = weights.shape[0] <= native.MAX_FIELDS
    fields = _grid_fields_native if kernel == "native" and native_fits else _grid_fields_xla
    return fields(grid, z, radius, weights, length)


_grid_fields_jit = jax.jit(grid_fields, static_argnums=(0, 4))


@functools.partial(jax.custom_jvp, nondiff_argnums=(0, 4))
def _grid_fields_native(grid: FluidGrid, z, radius, weights, length: float):
    native.load()
    dtype = z.dtype
    table, lookup = native.cell_lookup(grid)
    call = jax.ffi.ffi_call(native.GRID_FIELDS[jnp.dtype(dtype).name],
                            jax.ShapeDtypeStruct((weights.shape[0], grid.n_cells), dtype),
                            vmap_method="sequential")
    return call(z, radius.astype(dtype), weights.astype(dtype), table,
                jnp.asarray(grid.faces[1:], dtype), jnp.asarray(grid.faces, jnp.float64),
                length=float(length), **lookup)


@_grid_fields_native.defjvp
def _grid_fields_native_jvp(grid, length, primals, tangents):
    return jax.jvp(lambda *a: _grid_fields_xla(grid, *a, length), primals, tangents)


def _grid_fields_xla(grid: FluidGrid, z, radius, weights, length: float):
    """`grid_fields` in XLA, the reference formulation. The share of sphere n below height y is
    a cubic in y between its bottom a_n and top b_n,

        C_n(y)/V_n = (π/V_n) [(z³/3 − R² z + 2R³/3) + (R² − z²) y + z y² − y³/3],

    0 below and 1 above, so Σ_n w_n C_n(f)/V_n at every face f is a cumulative sum over faces
    of the cubics' coefficients, scattered once at the first face above a_n (added) and above
    b_n (removed, and w_n added): O(N + cells), and the cell sums are differences at the faces
    — the same exact overlap as a sum over the cells each sphere touches, at one fifth of its
    cost (15 000 grains, 3 fields: 2.1–2.3 ms against 10.7–12.7 ms). In float64 whatever the
    precision of z: the cubic's terms reach z³ and cancel to the sphere's share. Volume below
    the wall (z < 0) and above the top face is dropped."""
    f64, cells = jnp.float64, grid.n_cells
    faces = jnp.asarray(grid.faces, f64)
    zz, r = z.astype(f64), radius.astype(f64)
    coefficients = (3.0 / (4.0 * r**3)) * jnp.stack(
        [zz**3 / 3.0 - r**2 * zz + 2.0 * r**3 / 3.0, r**2 - zz**2, zz, -jnp.ones_like(zz) / 3.0])

    def first_face_above(y):
        return jnp.where(y < 0.0, 0, jnp.where(y >= grid.top, cells + 1, grid.cell_of(y) + 1))

    below, above = first_face_above(z - radius), first_face_above(z + radius)
    w = weights.astype(f64)
    terms = (w[:, None, :] * coefficients[None]).reshape(-1, z.shape[0])  # [F·4, N]
    cubic = jnp.zeros((terms.shape[0], cells + 1), f64)
    cubic = cubic.at[:, below].add(terms, mode="drop").at[:, above].add(-terms, mode="drop")
    cubic = jnp.cumsum(cubic, axis=-1).reshape(w.shape[0], 4, cells + 1)
    whole = jnp.cumsum(jnp.zeros((w.shape[0], cells + 1), f64).at[:, above].add(w, mode="drop"),
                       axis=-1)
    share = jnp.sum(cubic * (faces[None, :] ** jnp.arange(4)[:, None])[None], axis=1) + whole
    return (jnp.diff(share, axis=-1) / (length * jnp.diff(faces))).astype(z.dtype)


def bed_surface(state, length: float, dz: float = 0.05) -> float:
    """Height of the bed surface: the highest bin where φ ≥ φ_b/2, with φ_b the median volume
    fraction of the bed's interior (bins 1.5 d above the wall to 60 % of the packing height).
    The fluid starts from the particle-free profile above it (MODEL.md 2.2)."""
    z, phi = (np.asarray(a) for a in volume_fraction(state, length, dz))
    packed = z[phi > 0.1]
    if packed.size == 0:
        return 0.0
    interior = (z > 1.5) & (z < 0.6 * packed.max())
    phi_b = float(np.median(phi[interior])) if interior.any() else float(phi.max())
    return float(z[phi >= 0.5 * phi_b].max() + 0.5 * dz)
