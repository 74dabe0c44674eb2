"""One run over several devices (`Numerics.devices`): the grains split into blocks of rows.

Device d holds the rows [d R, (d + 1) R) (R = N/D) of every per-grain array and of the
neighbour table; the fluid column and the scalars are replicated. In each step it gathers the
moved positions, velocities and spins of all grains (one `all_gather`: its table's partners
may be anywhere), evaluates the forces of its own rows, and joins the few global reductions
(largest speed, overlap, error bits, the force on the bottom) with one collective each. A
neighbour rebuild gathers the grains and builds the whole table on every device (the same
program on the same data, so the devices agree), then keeps its own rows; a fluid update sums
the devices' grid fields; a profile sample gathers the state. Every loop predicate is thus
the same on every device. This is JAX's own `shard_map` over a `jax.sharding.Mesh`, on CPU
host devices or GPUs alike (benchmarks/RESULTS.md: the throughput on 2 host devices).

A replicated state with each device slicing its rows per step was tried first: 2.2–2.6× slower
than one device (XLA's dynamic slices of the replicated arrays at the device's offset).

On CPU, JAX shows one device unless the process starts with
XLA_FLAGS=--xla_force_host_platform_device_count=D (`host_devices` sets it before JAX's first
computation).
"""

from __future__ import annotations

import os

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

__all__ = ["AXIS", "host_devices", "device_mesh", "split", "gather", "gather_state", "total",
           "largest", "first_row", "first_error", "on_mesh", "on_one_device"]

AXIS = "rows"
"""Mesh axis over which the grains' rows are split."""

_HOST_FLAG = "--xla_force_host_platform_device_count"


def host_devices(count: int) -> None:
    """Ask XLA's CPU backend for `count` host devices (the cores are shared between them; GPU
    backends are not affected). Must run before JAX's first computation in the process; raises
    RuntimeError if that came first and the CPU backend has fewer devices."""
    if count < 1:
        raise ValueError(f"devices = {count!r} is invalid: allowed is devices >= 1")
    flags = [f for f in os.environ.get("XLA_FLAGS", "").split() if not f.startswith(_HOST_FLAG)]
    os.environ["XLA_FLAGS"] = " ".join(flags + [f"{_HOST_FLAG}={count}"])
    if jax.default_backend() == "cpu" and len(jax.devices()) < count:
        raise RuntimeError(f"JAX was started before host_devices({count}) and sees "
                           f"{len(jax.devices())} device(s): set XLA_FLAGS={_HOST_FLAG}={count} "
                           "before the first JAX computation")


def device_mesh(count: int) -> Mesh:
    """A one-axis mesh of the first `count` devices of the default backend."""
    available = jax.devices()
    if count > len(available):
        raise ValueError(
            f"Numerics.devices = {count} but JAX sees {len(available)} device(s) "
            f"({available[0].platform}): on CPU start the process with "
            f"XLA_FLAGS={_HOST_FLAG}={count} (jaxsed run --devices {count} does it), or use "
            f"devices <= {len(available)}")
    return Mesh(np.array(available[:count]), (AXIS,))


def _rows_of(state):
    """The state's per-grain leaves: every particle array and the table's (rows last)."""
    c = state.contacts
    return (*jax.tree.leaves(state.particles), c.nbr, c.xi, c.reach, c.sqrt_m_red, c.xi_wall,
            c.margin)


def _state_specs(state):
    """PartitionSpecs of a SimState: per-grain arrays split along their last axis (the rows),
    everything else replicated."""
    specs = jax.tree.map(lambda _: PartitionSpec(), state)
    split_rows = [PartitionSpec(*([None] * (x.ndim - 1)), AXIS) for x in _rows_of(state)]
    return eqx.tree_at(_rows_of, specs, split_rows,
                       is_leaf=lambda x: isinstance(x, PartitionSpec))


def gather_state(state):
    """The whole state from this device's rows (inside `split`)."""
    return eqx.tree_at(_rows_of, state, [gather(x) for x in _rows_of(state)])


def split(fn, count: int, state, *rest):
    """`fn(state, *rest)` with the state's rows split over `count` devices (`rest` and the
    results but the returned state replicated). `fn` returns (state, anything)."""
    n = state.particles.count
    if n % count:
        raise ValueError(f"Numerics.devices = {count} does not divide the {n} grains: allowed "
                         f"is a device count that divides the particle count (or devices = 1)")
    specs = _state_specs(state)
    replicated = PartitionSpec()
    return jax.shard_map(fn, mesh=device_mesh(count),
                         in_specs=(specs,) + (replicated,) * len(rest),
                         out_specs=(specs, replicated), check_vma=False)(state, *rest)


def on_mesh(tree, count: int):
    """`tree` with every array replicated on the `count` devices of `device_mesh(count)` (the
    input of a split chunk)."""
    replicated = NamedSharding(device_mesh(count), PartitionSpec())
    return jax.tree.map(lambda x: jax.device_put(x, replicated)
                        if isinstance(x, jax.Array) else x, tree)


def on_one_device(tree):
    """`tree` with every array that spans several devices copied to the first device."""
    def one(x):
        if isinstance(x, jax.Array) and len(x.sharding.device_set) > 1:
            return jax.device_put(x, jax.devices()[0])
        return x

    return jax.tree.map(one, tree)


def gather(x):
    """All devices' rows of `x` (rows along its last axis), joined in device order."""
    return jax.lax.all_gather(x, AXIS, axis=x.ndim - 1, tiled=True)


def total(x):
    """Sum over the devices."""
    return jax.lax.psum(x, AXIS)


def largest(x):
    """Maximum over the devices."""
    return jax.lax.pmax(x, AXIS)


def first_row(rows: int):
    """Global index of this device's first row."""
    return jax.lax.axis_index(AXIS) * rows


def first_error(raised, culprit):
    """(OR of every device's error bits, the culprit of the first device that raised any)."""
    both = jax.lax.all_gather(jnp.stack([raised, culprit]), AXIS)  # [devices, 2]
    codes, culprits = both[:, 0], both[:, 1]
    first = jnp.argmax(codes != 0)
    return jax.lax.reduce(codes, jnp.int32(0), jax.lax.bitwise_or, (0,)), culprits[first]
