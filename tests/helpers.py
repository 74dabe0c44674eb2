"""Shared helpers of the test suite: tiny scenes run with their trajectory recorded, and the
sphere–slab overlap written out independently of jaxsed.fields."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import jaxsed as js
from jaxsed.step import make_constants, run_steps, scene_arrays, time_step

FIELDS = ("x", "z", "vx", "vz", "omega")


@eqx.filter_jit
def _record(scene, numerics, state, n_frames, every, dt):
    k = make_constants(scene, numerics, state.particles, dt)

    def frame(s, _):
        s = run_steps(k, s, every)
        return s, tuple(getattr(s.particles, f) for f in FIELDS)

    return jax.lax.scan(frame, state, None, length=n_frames)


def dt_of(scene, numerics, state):
    return time_step(scene, numerics, float(jnp.min(state.particles.diameter)))


def trajectory(scene, numerics, state, n_steps, every=1):
    """Run `n_steps` steps; return (final state, {field: [frames, N]} every `every` steps, dt)."""
    dt = dt_of(scene, numerics, state)
    state, frames = _record(scene_arrays(scene, numerics.dtype), numerics, state,
                            n_steps // every, jnp.asarray(every, jnp.int32),
                            jnp.asarray(dt, numerics.dtype))
    assert int(state.error) == 0, js.state.describe_error(int(state.error))
    return state, {f: np.asarray(a) for f, a in zip(FIELDS, frames)}, dt


def slab_overlap(z, radius, faces):
    """Dense [N, cells] sphere–slab volumes, MODEL.md 5.1 written out in numpy."""
    z, radius, faces = (np.asarray(a, float) for a in (z, radius, faces))
    a = np.clip(faces[None, :-1] - z[:, None], -radius[:, None], radius[:, None])
    b = np.clip(faces[None, 1:] - z[:, None], -radius[:, None], radius[:, None])
    return np.pi * (radius[:, None] ** 2 * (b - a) - (b**3 - a**3) / 3.0)


def on_two_host_devices(script: str) -> dict:
    """Run `script` in a fresh Python with two host (CPU) devices and return the JSON object it
    printed last (XLA's device count is fixed when JAX starts, hence the subprocess)."""
    import json
    import os
    import subprocess
    import sys

    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2",
               JAX_PLATFORMS="cpu")
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                          env=env, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(proc.stdout.strip().splitlines()[-1])
