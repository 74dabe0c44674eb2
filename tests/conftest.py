"""Shared fixtures: one settled dry bed of L = 40 d that the fluid tests dress with a column."""

import pytest

import jaxsed as js

BED_LENGTH = 40.0


@pytest.fixture(scope="session")
def dry_bed():
    """A settled bed (float64, default layers and polydispersity) of length BED_LENGTH."""
    return js.init(js.Scene(fluid=False, length=BED_LENGTH), js.Numerics(), seed=0)
