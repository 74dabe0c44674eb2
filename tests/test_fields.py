"""Particle → grid fields by exact sphere–slab overlap (MODEL.md 5.1)."""

import jax.numpy as jnp
import numpy as np
import pytest

import jaxsed as js
from jaxsed.fields import TOP_ROUND, grid_fields, volume_fraction
from jaxsed.fluid import FluidGrid

from helpers import slab_overlap


@pytest.fixture
def grains():
    rng = np.random.default_rng(0)
    n = 300
    radius = rng.uniform(0.4, 0.6, n)
    z = radius + np.concatenate([rng.uniform(0.0, 8.0, n - 10), rng.uniform(12.0, 60.0, 10)])
    return jnp.asarray(z), jnp.asarray(radius)


GRID = FluidGrid.covering(0.05, 10.0, 80.0)


@pytest.mark.parametrize("dtype", ["float64", "float32"])
def test_fields_equal_the_dense_overlap(grains, dtype):
    """The cumulative-cubic fields equal the sphere–slab overlaps summed cell by cell, for grains
    in the uniform and the stretched cells (float64 inside whatever the input precision)."""
    z, radius = grains
    faces = GRID.faces
    length = 25.0
    volume = 4.0 / 3.0 * np.pi * radius**3
    weights = jnp.stack([volume, 2.0 * jnp.ones_like(z), z])
    z32, r32, w32 = (np.asarray(jnp.asarray(a, dtype), float) for a in (z, radius, weights))
    fields = grid_fields(GRID, jnp.asarray(z, dtype), jnp.asarray(radius, dtype),
                         jnp.asarray(weights, dtype), length)
    assert fields.dtype == jnp.dtype(dtype)
    dense = slab_overlap(z32, r32, faces) / (4.0 / 3.0 * np.pi * r32**3)[:, None]
    expected = (w32 @ dense) / (length * np.diff(faces))
    tol = 1e-10 if dtype == "float64" else 2e-6  # float32: the rounding of the result
    np.testing.assert_allclose(fields, expected, rtol=tol, atol=tol * np.max(expected))


def test_volume_outside_the_grid_is_dropped():
    """A sphere cut by the wall keeps only its part above z = 0; one above the top is gone."""
    z, radius = jnp.asarray([0.2, 85.0]), jnp.asarray([0.5, 0.5])
    phi = grid_fields(GRID, z, radius, jnp.ones((1, 2)), 1.0)[0]
    above_wall = np.pi * (0.5**2 * 0.7 - (0.5**3 - (-0.2) ** 3) / 3.0) / (np.pi / 6.0)
    assert float(jnp.sum(phi * jnp.diff(jnp.asarray(GRID.faces)))) == pytest.approx(
        above_wall, rel=1e-12)


def test_volume_is_conserved(grains):
    """Σ φ Δz L = Σ V to 1e-10: the float64 rounding of cumulative cubic coefficients that
    reach ≈ z³ (grains up to 60 d here) and cancel above each grain (measured 1.8e-11)."""
    z, radius = grains
    faces = jnp.asarray(GRID.faces)
    volume = 4.0 / 3.0 * np.pi * radius**3
    phi = grid_fields(GRID, z, radius, volume[None], 25.0)[0]
    assert float(jnp.sum(phi * jnp.diff(faces)) * 25.0) == pytest.approx(float(jnp.sum(volume)),
                                                                         rel=1e-10)


def test_volume_fraction_keeps_its_bins_while_the_highest_grain_moves():
    """The default top is rounded up to TOP_ROUND: grains whose highest one moves within that
    span get the same bins (one compiled program for the steady loop's per-window bed
    surface), every grain's volume inside them; a grain beyond it gets taller bins."""
    scene = js.Scene(fluid=False, length=10.0)
    z = np.array([0.5, 1.5, 3.2])
    heights = []
    for top_grain in (3.2, 4.1, 7.9, 12.3):
        z[-1] = top_grain
        state = js.init_particles(scene, x=[1.0, 4.0, 7.0], z=z)
        centres, phi = volume_fraction(state, scene.length)
        heights.append(centres.size)
        assert float(np.sum(phi) * 0.05 * scene.length) == pytest.approx(3 * np.pi / 6, rel=1e-5)
    assert heights[0] == heights[1] == heights[2]
    assert heights[3] - heights[2] == round(TOP_ROUND / 0.05)  # one TOP_ROUND taller
