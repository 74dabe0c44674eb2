"""The periodic direction has no preferred place: a coupled bed moved along x runs the same run."""

import functools

import equinox as eqx
import numpy as np
import pytest

import jaxsed as js
from jaxsed import native
from jaxsed.bed import init_particles, kick, with_accelerations
from jaxsed.neighbors import new_contacts


def _moved(scene, numerics, state, shift):
    """`state` with every grain moved by `shift` along x (wrapped into the domain), its contact
    springs and fluid column carried over."""
    p, c = state.particles, state.contacts
    x = (np.asarray(p.x, np.float64) + shift) % scene.length
    moved = init_particles(scene.replace(fluid=False), numerics, x=x, z=p.z, vx=p.vx, vz=p.vz,
                           omega=p.omega, diameter=p.diameter, fixed=p.fixed)
    contacts = new_contacts(moved.particles, c.cell_height, c.skin, numerics.capacity_safety,
                            previous=c, kernel=native.resolve(numerics.kernel))
    moved = eqx.tree_at(lambda s: (s.contacts, s.fluid), moved, (contacts, state.fluid),
                        is_leaf=lambda v: v is None)
    return with_accelerations(scene, numerics, moved)


@functools.cache
def _kicked_bed(scene):
    """The bed both kernels start from, built once with the default kernel (the XLA one builds
    the same bed 4× slower on a CPU; `_moved` rebuilds the contacts with the run's kernel)."""
    numerics = js.Numerics(dtype="float64")
    return kick(js.init(scene, numerics, seed=0), fraction=0.3, speed=2.0, seed=1)


@pytest.mark.parametrize("kernel", ["xla", "native"])
def test_a_bed_moved_along_the_periodic_direction_runs_the_same_run(kernel):
    """Turbulent bedload (Θ = 0.3, 30 % of the surface kicked) on 20 d, float64, run for 2 time
    units from its place and from 7.3 d further along: the grains end within 1e-8 d and 1e-7
    √(g̃ d) of each other (measured 2026-12-21 at 2f110dd, positions and vx, vz, ω: 1.7e-10 d
    and 1.7e-8 with the XLA kernel, 2.6e-10 d and 4.1e-8 with the native one). With the minimum
    image dropped
    from the branch vector (2026-12-21, by hand) the XLA case fails it and the native kernel's
    bed does not even settle. The test rules out a seam artefact as the cause of the
    domain-length difference of docs/reproduction/README.md (paper, "The domain"). Both
    kernels: the native one runs on CPU, the XLA one on an accelerator."""
    scene = js.Scene(s=2.65, Ga=20.0, theta=0.3, length=20.0)
    if kernel == "native" and native.unavailable_reason() is not None:
        pytest.skip(native.unavailable_reason())
    numerics = js.Numerics(dtype="float64", kernel=kernel)
    state = _kicked_bed(scene)
    shift = 7.3
    here = js.simulate(scene, _moved(scene, numerics, state, 0.0), 2.0, numerics, average=0,
                       progress=False).state.particles
    there = js.simulate(scene, _moved(scene, numerics, state, shift), 2.0, numerics, average=0,
                        progress=False).state.particles
    assert float(np.abs(np.asarray(here.vx)).max()) > 1.0  # the grains do move
    half = 0.5 * scene.length
    dx = (np.asarray(there.x) - shift - np.asarray(here.x) + half) % scene.length - half
    assert np.abs(dx).max() < 1e-8
    assert np.abs(np.asarray(there.z) - np.asarray(here.z)).max() < 1e-8
    for v in ("vx", "vz", "omega"):
        assert np.abs(np.asarray(getattr(there, v)) - np.asarray(getattr(here, v))).max() < 1e-7
