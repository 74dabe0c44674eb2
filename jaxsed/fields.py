"""Particle → height-bin fields by exact sphere–slab overlap volume (MODEL.md Sec. 5.1).

    V_n,k = π [R² (b − a) − (b³ − a³)/3],  a = clip(z_k⁻ − z_n, −R, R),  b = clip(z_k⁺ − z_n, −R, R)

is the volume of sphere n inside the slab [z_k⁻, z_k⁺]; φ_k = Σ_n V_n,k / (L_x d Δz_k) with the
nominal slab depth d (MODEL.md 2.1). The fluid coupling weights drag densities the same way.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["volume_fraction", "grid_fields", "cell_window", "bed_surface"]


def _slab_volume(z, radius, lower, upper):
    """Volume of spheres (centre z, radius) inside slabs [lower, upper] (broadcasting)."""
    a = jnp.clip(lower - z, -radius, radius)
    b = jnp.clip(upper - z, -radius, radius)
    return jnp.pi * (radius**2 * (b - a) - (b**3 - a**3) / 3.0)


def volume_fraction(state, length: float, dz: float = 0.05, top: float | None = None):
    """(z centres, φ) of the state's particles (glued included) on bins of height `dz`."""
    p = state.particles
    top = float(jnp.max(p.z + 0.5 * p.diameter)) + dz if top is None else top
    faces = jnp.arange(0.0, top + dz, dz, dtype=p.z.dtype)
    window = cell_window(faces, float(jnp.max(p.diameter)))
    phi = jax.jit(grid_fields, static_argnums=(4, 5))(faces, p.z, 0.5 * p.diameter,
                                                      p.mass[None], length, window)[0]
    return 0.5 * (faces[1:] + faces[:-1]), phi


def cell_window(faces, max_diameter: float) -> int:
    """Cells a sphere of `max_diameter` can touch on `faces` (static window of `grid_fields`)."""
    return int(np.ceil(max_diameter / float(np.min(np.diff(np.asarray(faces)))))) + 2


def grid_fields(faces, z, radius, weights, length: float, window: int):
    """Σ_n w_n V_n,k / V_n / (L Δz_k) on the cells between `faces` for each row of `weights`.

    `weights` [F, N]: per-particle quantities distributed by volume fraction (a row of V_n gives φ;
    the drag factors c_n and c_n v_n give β and βV, MODEL.md 5.1). Each sphere only touches the
    `window` cells from the one holding its bottom (`cell_window`), so the cost is O(N · window),
    not O(N · cells); the sums are a scatter-add. Spheres must lie inside [faces[0], faces[-1]]
    (the fluid grid reaches above the highest grain, MODEL.md 5.4); volume outside is dropped.
    """
    first = jnp.clip(jnp.searchsorted(faces, z - radius, side="right") - 1, 0,
                     faces.shape[0] - 2)
    cells = first[:, None] + jnp.arange(window)[None, :]  # [N, window]
    inside = cells < faces.shape[0] - 1
    cells = jnp.minimum(cells, faces.shape[0] - 2)
    fraction = _slab_volume(z[:, None], radius[:, None], faces[cells], faces[cells + 1]) / (
        4.0 / 3.0 * jnp.pi * radius[:, None] ** 3)
    fraction = jnp.where(inside, fraction, 0.0)
    sums = jax.vmap(lambda w: jnp.zeros(faces.shape[0] - 1, z.dtype).at[cells].add(
        w[:, None] * fraction))(weights)
    return sums / (length * jnp.diff(faces))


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
