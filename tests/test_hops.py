"""Hop statistics: a ballistic flight's length, time and height, and the means' weights."""

import math

import numpy as np
import pytest

import jaxsed as js
from jaxsed.hops import HopStatistics, Trajectories, hop_statistics, record_trajectories


def test_ballistic_hop_over_the_periodic_boundary():
    """A grain thrown up at (v_x, v_z) = (3, 4) from rest height 0.5 crosses z = 1 up and down
    T = 2 sqrt(v_z² − 1) apart and travels 3 T = 23.2 d, beyond the 20 d domain (unwrapped)."""
    scene = js.Scene(fluid=False, length=20.0, e=0.5, rotation=False)
    state = js.init_particles(scene, js.Numerics(dtype="float64"), x=[5.0], z=[0.5], vx=[3.0],
                              vz=[4.0])
    traj = record_trajectories(scene, state, 10.0, js.Numerics(dtype="float64"), every=0.05)
    hops = hop_statistics(traj, level=1.0)
    flight = 2 * math.sqrt(4.0 ** 2 - 2 * 0.5)
    assert hops.count == 1  # the second hop (after the bounce) is cut by the record's end
    assert hops.times[0] == pytest.approx(flight, rel=1e-3)
    assert hops.lengths[0] == pytest.approx(3.0 * flight, rel=1e-3)
    assert hops.heights[0] == pytest.approx(4.0 ** 2 / 2 + 0.5 - 1.0, abs=0.01)


def test_means_weight_hops_by_their_chance_to_be_seen_whole_and_by_distance():
    stats = HopStatistics(level=1.0, duration=10.0, lengths=np.array([1.0, 9.0]),
                          times=np.array([0.0, 5.0]), heights=np.array([0.1, 2.0]))
    # weights 1 and 10 / (10 − 5) = 2
    assert stats.mean_length == pytest.approx((1 + 2 * 9) / 3)
    assert stats.transport_weighted_length == pytest.approx((1 + 2 * 81) / (1 + 2 * 9))
    assert stats.mean_time == pytest.approx(10 / 3)


def test_a_grain_that_never_leaves_or_never_lands_makes_no_hop():
    t = np.linspace(0.0, 1.0, 11)
    z = np.stack([np.full(11, 0.5), np.linspace(0.5, 3.0, 11), np.full(11, 2.0)], axis=1)
    traj = Trajectories(t, np.zeros_like(z), z, state=None)
    assert hop_statistics(traj, level=1.0).count == 0


def test_record_rejects_a_record_shorter_than_two_samples():
    scene = js.Scene(fluid=False, length=20.0)
    state = js.init_particles(scene, x=[5.0], z=[0.5])
    with pytest.raises(ValueError, match="duration"):
        record_trajectories(scene, state, 0.01, every=0.02)
