"""jaxsed.repair: the one growth policy and retry loop of `simulate` and `sweep` (that a repaired
run equals a never-overflowed one is tested in test_neighbors, test_coupling and test_sweep)."""

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import pytest

import jaxsed as js
from jaxsed.repair import MAX_REPAIRS, grown_buffers, repairable, run_repaired

CODES = js.ErrorCode


def test_only_pure_capacity_codes_are_repairable():
    codes = [0, CODES.NEIGHBOR_OVERFLOW, CODES.WINDOW_OVERFLOW | CODES.FLUID_TOP,
             CODES.NEIGHBOR_OVERFLOW | CODES.OVERLAP, CODES.NON_FINITE]
    assert repairable(codes).tolist() == [False, True, True, False, False]


def test_a_buffer_grows_only_for_its_own_bit_and_by_the_margin():
    scene = js.Scene(fluid=False, gravity=False, length=20.0)
    state = js.init_particles(scene, js.Numerics(), x=[5.0, 6.0, 12.0], z=[5.0, 5.0, 5.0])
    c = state.contacts
    assert grown_buffers(c, CODES.FLUID_TOP, [], "xla") == (c.window, c.capacity)
    window, slots = grown_buffers(c, CODES.NEIGHBOR_OVERFLOW, [], "xla")
    assert window == c.window and slots == c.capacity + 2  # the need is the current size
    window, slots = grown_buffers(c, CODES.WINDOW_OVERFLOW, [state.particles], "xla")
    assert slots == c.capacity and window >= c.window + 1


def test_the_loop_gives_up_naming_the_member_particle_and_time():
    scene = js.Scene(fluid=False, gravity=False, length=20.0)
    state = js.init_particles(scene, js.Numerics(), x=[5.0, 6.0], z=[5.0, 5.0])
    failed = eqx.tree_at(lambda s: (s.error, s.error_particle, s.error_time), state,
                         (jnp.asarray(int(CODES.NEIGHBOR_OVERFLOW), jnp.int32),
                          jnp.asarray(1, jnp.int32), jnp.asarray(0.25)))
    repairs = []

    def repair(s, bad, codes):
        repairs.append(int(codes))
        return s

    with pytest.raises(js.SimulationError, match=f"after {MAX_REPAIRS} repairs") as info:
        run_repaired(lambda s: (failed, "sample"), state, repair)
    assert repairs == [int(CODES.NEIGHBOR_OVERFLOW)] * MAX_REPAIRS
    assert (info.value.particle, info.value.time) == (1, 0.25)
    assert info.value.code == CODES.NEIGHBOR_OVERFLOW
    out = run_repaired(lambda s: (s, "sample"), state, repair)  # healthy: one run, code 0
    assert out[1:] == ("sample", 0) and len(repairs) == MAX_REPAIRS
    assert np.asarray(out[0].error) == 0
