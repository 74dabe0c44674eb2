"""Particle → grid fields by exact sphere–slab overlap (MODEL.md 5.1)."""

import jax.numpy as jnp
import numpy as np
import pytest

from jaxsed.fields import cell_window, grid_fields, slab_overlap
from jaxsed.fluid import stretched_faces


@pytest.fixture
def grains():
    rng = np.random.default_rng(0)
    n = 300
    radius = rng.uniform(0.4, 0.6, n)
    z = radius + np.concatenate([rng.uniform(0.0, 8.0, n - 10), rng.uniform(12.0, 60.0, 10)])
    return jnp.asarray(z), jnp.asarray(radius)


def test_windowed_fields_equal_the_dense_overlap(grains):
    z, radius = grains
    faces = jnp.asarray(stretched_faces(0.05, 10.0, 80.0))
    length = 25.0
    volume = 4.0 / 3.0 * np.pi * radius**3
    weights = jnp.stack([volume, 2.0 * jnp.ones_like(z), z])
    fields = grid_fields(faces, z, radius, weights, length, cell_window(faces, 1.2))
    dense = slab_overlap(z, radius, faces) / volume[:, None]  # [N, cells] volume fractions
    expected = (weights @ dense) / (length * jnp.diff(faces))
    np.testing.assert_allclose(fields, expected, rtol=1e-10, atol=1e-13)


def test_volume_is_conserved(grains):
    z, radius = grains
    faces = jnp.asarray(stretched_faces(0.05, 10.0, 80.0))
    volume = 4.0 / 3.0 * np.pi * radius**3
    phi = grid_fields(faces, z, radius, volume[None], 25.0, cell_window(faces, 1.2))[0]
    assert float(jnp.sum(phi * jnp.diff(faces)) * 25.0) == pytest.approx(float(jnp.sum(volume)),
                                                                         rel=1e-12)
