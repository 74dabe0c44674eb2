"""Particle → grid fields by exact sphere–slab overlap (MODEL.md 5.1)."""

import jax.numpy as jnp
import numpy as np
import pytest

from jaxsed.fields import cell_window, grid_fields
from jaxsed.fluid import stretched_faces


def slab_overlap(z, radius, faces):
    """Dense [N, cells] sphere–slab volumes, MODEL.md 5.1 written out independently."""
    a = np.clip(np.asarray(faces)[None, :-1] - np.asarray(z)[:, None], -radius[:, None],
                radius[:, None])
    b = np.clip(np.asarray(faces)[None, 1:] - np.asarray(z)[:, None], -radius[:, None],
                radius[:, None])
    return np.pi * (radius[:, None] ** 2 * (b - a) - (b**3 - a**3) / 3.0)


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
    dense = slab_overlap(z, np.asarray(radius), faces) / np.asarray(volume)[:, None]
    expected = (np.asarray(weights) @ dense) / (length * np.diff(np.asarray(faces)))
    np.testing.assert_allclose(fields, expected, rtol=1e-10, atol=1e-13)


def test_volume_is_conserved(grains):
    z, radius = grains
    faces = jnp.asarray(stretched_faces(0.05, 10.0, 80.0))
    volume = 4.0 / 3.0 * np.pi * radius**3
    phi = grid_fields(faces, z, radius, volume[None], 25.0, cell_window(faces, 1.2))[0]
    assert float(jnp.sum(phi * jnp.diff(faces)) * 25.0) == pytest.approx(float(jnp.sum(volume)),
                                                                         rel=1e-12)
