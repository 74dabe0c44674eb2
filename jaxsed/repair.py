"""Repairs of the fixed-capacity buffers, one policy for single runs and batches.

A chunk that raises only capacity bits (`ErrorCode.CAPACITY`: the neighbour table's slots, the cell
window, the fluid grid's top) is re-run from its start with what overflowed grown to what the failed
configuration needs, plus a margin: the slots by `SLOT_SPARE`, the window by `WINDOW_GROWTH`, the
fluid grid to `Numerics.fluid_height` above the highest grain. The result equals a run that never
overflowed (tests/test_neighbors.py, test_coupling.py, test_sweep.py). `run_repaired` is the loop,
used by `simulate` (`simulate.run_checked`) and `sweep` (`batch.run_batch`); it gives up with a
`SimulationError` after `MAX_REPAIRS` re-runs of one chunk.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from .neighbors import required_capacity
from .state import Contacts, ErrorCode, Particles, SimState, SimulationError

__all__ = ["MAX_REPAIRS", "SLOT_SPARE", "WINDOW_GROWTH", "repairable", "grown_buffers",
           "grown_top", "run_repaired"]

log = logging.getLogger("jaxsed")

MAX_REPAIRS = 8
"""Re-runs of one chunk before giving up: each grows a buffer to the failed configuration's
need, so a second overflow in one chunk is already rare; eight mean something else is wrong."""

SLOT_SPARE = 2
"""Neighbour slots added to the failed configuration's largest count (and at least one more)."""

WINDOW_GROWTH = 1.5
"""Factor on the failed configuration's largest cell window (and at least one more)."""

_BUFFERS = ErrorCode.NEIGHBOR_OVERFLOW | ErrorCode.WINDOW_OVERFLOW


def repairable(codes) -> np.ndarray:
    """Per code: only capacity bits raised (an instability among them is not repaired)."""
    codes = np.asarray(codes)
    return ((codes & ErrorCode.CAPACITY) != 0) & ((codes & ~ErrorCode.CAPACITY) == 0)


def grown_buffers(contacts: Contacts, codes, failed: Sequence[Particles],
                  kernel: str) -> tuple[int, int]:
    """(window, slots) that hold every configuration of `failed` (those of the chunk's end that
    raised `codes`, one per member), or the current sizes grown by the margin when `failed` is
    empty; a buffer whose bit is not in `codes` keeps its size."""
    codes = np.asarray(codes)
    window, capacity = contacts.window, contacts.capacity
    if not np.any(codes & _BUFFERS):
        return window, capacity
    need = ([required_capacity(p, contacts.cell_height, contacts.skin, kernel,
                               contacts.bed_skin) for p in failed] or [(window, capacity)])
    if np.any(codes & ErrorCode.WINDOW_OVERFLOW):
        window = max(math.ceil(max(w for w, _ in need) * WINDOW_GROWTH), window + 1)
    if np.any(codes & ErrorCode.NEIGHBOR_OVERFLOW):
        capacity = max(max(k for _, k in need) + SLOT_SPARE, capacity + 1)
    return window, capacity


def grown_top(failed: Sequence[Particles], fluid_height: float) -> float:
    """The fluid grid's new top: `fluid_height` above the highest grain of any of `failed`."""
    return max(float(jnp.max(p.z + 0.5 * p.diameter)) for p in failed) + fluid_height


def run_repaired(run: Callable[[SimState], tuple], state: SimState,
                 repair: Callable[[SimState, SimState, np.ndarray], SimState]):
    """`run(state)` → (new state, …) until its error codes carry no repairable bit: each time
    some do, `repair(state, new state, codes)` (codes zero where nothing is to repair) grows
    what overflowed and the chunk is run again from `state`. Returns run's outputs and the final
    codes (an int for one state, an array for a batch). Raises SimulationError naming the
    first overflowing member's particle and time after MAX_REPAIRS re-runs."""
    for attempt in range(MAX_REPAIRS + 1):
        out = run(state)
        new_state = out[0]
        codes = np.asarray(jax.device_get(new_state.error))
        fix = repairable(codes)
        if not fix.any():
            return (*out, int(codes) if codes.ndim == 0 else codes)
        if attempt < MAX_REPAIRS:
            state = repair(state, new_state, np.where(fix, codes, 0))
    at = int(np.flatnonzero(np.atleast_1d(fix))[0])
    particle, when = (np.atleast_1d(np.asarray(jax.device_get(x)))[at]
                      for x in (new_state.error_particle, new_state.error_time))
    raise SimulationError(int(np.atleast_1d(codes)[at]), int(particle), float(when),
                          f" (still after {MAX_REPAIRS} repairs of one chunk: raise "
                          "Numerics.capacity_safety, or look for grains packed beyond reason)")
