"""Particle → height-bin fields by exact sphere–slab overlap volume (MODEL.md Sec. 5.1).

    V_n,k = π [R² (b − a) − (b³ − a³)/3],  a = clip(z_k⁻ − z_n, −R, R),  b = clip(z_k⁺ − z_n, −R, R)

is the volume of sphere n inside the slab [z_k⁻, z_k⁺]; φ_k = Σ_n V_n,k / (L_x d Δz_k) with the
nominal slab depth d (MODEL.md 2.1). The fluid coupling weights drag densities the same way.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

__all__ = ["slab_overlap", "volume_fraction"]


def slab_overlap(z, radius, edges):
    """[N, K] volume of each sphere (centre z, radius) inside each slab between `edges` [K+1]."""
    a = jnp.clip(edges[None, :-1] - z[:, None], -radius[:, None], radius[:, None])
    b = jnp.clip(edges[None, 1:] - z[:, None], -radius[:, None], radius[:, None])
    r2 = radius[:, None] ** 2
    return jnp.pi * (r2 * (b - a) - (b**3 - a**3) / 3.0)


@jax.jit
def _volume_fraction(z, diameter, edges, length):
    volume = jnp.sum(slab_overlap(z, 0.5 * diameter, edges), axis=0)
    return volume / (length * jnp.diff(edges))


def volume_fraction(state, length: float, dz: float = 0.05, top: float | None = None):
    """(z centres, φ) of the state's particles (glued included) on bins of height `dz`."""
    p = state.particles
    top = float(jnp.max(p.z + 0.5 * p.diameter)) + dz if top is None else top
    edges = jnp.arange(0.0, top + dz, dz, dtype=p.z.dtype)
    phi = _volume_fraction(p.z, p.diameter, edges, length)
    return 0.5 * (edges[1:] + edges[:-1]), phi
