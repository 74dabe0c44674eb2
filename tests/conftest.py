"""Shared fixtures: one settled dry bed of L = 40 d that the fluid tests dress with a column."""

import pytest

import jaxsed as js

BED_LENGTH = 40.0


@pytest.fixture(scope="session")
def dry_bed():
    """A settled bed (float64, default layers and polydispersity) of length BED_LENGTH."""
    return js.init(js.Scene(fluid=False, length=BED_LENGTH), js.Numerics(), seed=0)


@pytest.fixture(scope="module", autouse=True)
def _release_compiled_programs():
    """Drop JAX's compiled programs after each test module: the suite compiles hundreds of
    chunk programs (every shape is its own), and holding all of them took the process to 5.4 GB
    and an abort inside the XLA compiler near the end of the run."""
    yield
    import jax

    jax.clear_caches()
