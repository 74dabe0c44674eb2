"""Hops of the transported grains: length, duration and height of each flight above a level.

A hop is an interval during which a grain's centre stays above `level` (the Bagnold interface
z_r, the effective elevation of the rebounds: docs/model-notes.md 14), from an upward to a
downward crossing, both interpolated linearly between records. Its length is the distance the
grain travels along x meanwhile (unwrapped across the periodic boundary). What a campaign needs
from it is the domain length: a periodic domain shorter than a few hop lengths lets a grain
meet its own wake (issue 27: L ≥ 10 hop lengths).

Two means are given. The number mean weights every hop alike, and is dominated by the many
short hops of grains that barely leave the bed. The transport-weighted mean Σ l² / Σ l weights
each hop by the distance it carries: it is the length of the hop that an average unit of the
transported distance belongs to, the one the domain must hold. A record of duration D sees a
hop of duration T whole with probability (D − T) / D, so each complete hop is weighted by
D / (D − T) (hops longer than the record are not seen at all: record several of the longest).
"""

from __future__ import annotations

import dataclasses

import jax
import numpy as np

from .driver import simulate
from .scene import Numerics, Scene
from .state import SimState

__all__ = ["Trajectories", "HopStatistics", "record_trajectories", "hop_statistics"]


@dataclasses.dataclass(frozen=True)
class Trajectories:
    """Positions of every mobile grain at the record times."""

    t: np.ndarray
    """Record times, shape (T,)."""
    x: np.ndarray
    """Streamwise positions, unwrapped across the periodic boundary (d), shape (T, N)."""
    z: np.ndarray
    """Heights of the centres (d), shape (T, N)."""
    state: SimState
    """The state after the last record (continue from it)."""


@dataclasses.dataclass(frozen=True)
class HopStatistics:
    """The complete hops of a record above `level`, and their weighted means."""

    level: float
    """The height (d) a grain's centre must exceed to hop."""
    duration: float
    """The record's duration (sqrt(d/g̃))."""
    lengths: np.ndarray
    """Each hop's streamwise travel (d)."""
    times: np.ndarray
    """Each hop's duration (sqrt(d/g̃))."""
    heights: np.ndarray
    """Each hop's highest record above `level` (d)."""

    @property
    def count(self) -> int:
        """The number of complete hops."""
        return int(self.lengths.size)

    @property
    def _weights(self) -> np.ndarray:
        return self.duration / np.maximum(self.duration - self.times, 1e-12)

    @property
    def mean_length(self) -> float:
        """Number-mean hop length (d), corrected for hops cut by the record's ends."""
        return float(np.sum(self._weights * self.lengths) / np.sum(self._weights))

    @property
    def transport_weighted_length(self) -> float:
        """Σ w l² / Σ w l (d): the mean hop length weighted by the distance each hop carries."""
        w = self._weights
        return float(np.sum(w * self.lengths ** 2) / np.sum(w * self.lengths))

    @property
    def mean_time(self) -> float:
        """Number-mean hop duration (sqrt(d/g̃))."""
        return float(np.sum(self._weights * self.times) / np.sum(self._weights))

    @property
    def mean_height(self) -> float:
        """Number-mean hop height above `level` (d)."""
        return float(np.sum(self._weights * self.heights) / np.sum(self._weights))

    def summary(self) -> dict:
        """The statistics as plain numbers (for a JSON file; NaN where there is no hop)."""
        if not self.count:
            nan = float("nan")
            return dict(level=self.level, duration=self.duration, hops=0, mean_length=nan,
                        transport_weighted_length=nan, mean_time=nan, mean_height=nan,
                        longest=nan, length_percentiles={})
        return dict(level=self.level, duration=self.duration, hops=self.count,
                    mean_length=self.mean_length,
                    transport_weighted_length=self.transport_weighted_length,
                    mean_time=self.mean_time, mean_height=self.mean_height,
                    longest=float(self.lengths.max()),
                    length_percentiles={p: float(np.percentile(self.lengths, p))
                                        for p in (50, 90, 99)})


def record_trajectories(scene: Scene, state: SimState, duration: float,
                        numerics: Numerics | None = None, every: float = 0.02) -> Trajectories:
    """Run `state` for `duration`, recording the mobile grains' positions every `every`
    (which must be short against a hop: a grain moves ≤ L / 2 between records)."""
    if not every > 0:
        raise ValueError(f"every = {every!r} is invalid: allowed is every > 0")
    count = int(round(duration / every))
    if count < 2:
        raise ValueError(f"duration = {duration!r} is invalid: allowed is at least two records "
                         f"(duration >= 2 * every = {2 * every:g})")
    mobile = ~np.asarray(state.particles.fixed)
    length = float(scene.length)
    t, xs, zs = [], [], []

    def keep(s):
        t_now, x, z = jax.device_get((s.t, s.particles.x, s.particles.z))
        t.append(float(t_now))
        xs.append(np.asarray(x, np.float64)[mobile])
        zs.append(np.asarray(z, np.float64)[mobile])

    keep(state)
    for _ in range(count):
        state = simulate(scene, state, every, numerics, progress=False, average=0).state
        keep(state)
    x = np.stack(xs)
    step = np.diff(x, axis=0)
    step -= length * np.round(step / length)
    x = np.concatenate([x[:1], x[:1] + np.cumsum(step, axis=0)])
    return Trajectories(np.asarray(t), x, np.stack(zs), state)


def hop_statistics(traj: Trajectories, level: float) -> HopStatistics:
    """The complete hops of `traj` above `level` (module docstring)."""
    t, x, z = traj.t, traj.x, traj.z
    above = (z > level).T.astype(np.int8)  # (N, T), grain-major
    change = np.diff(above, axis=1)
    grain, k = np.nonzero(change)  # sorted by grain, then time: ups and downs alternate
    up = change[grain, k] == 1
    starts = np.nonzero(up[:-1] & ~up[1:] & (grain[:-1] == grain[1:]))[0]
    g, k0, k1 = grain[starts], k[starts], k[starts + 1]

    def crossing(kk):
        z0, z1 = z[kk, g], z[kk + 1, g]
        frac = (level - z0) / (z1 - z0)
        return (t[kk] + frac * (t[kk + 1] - t[kk]), x[kk, g] + frac * (x[kk + 1, g] - x[kk, g]))

    (t_up, x_up), (t_down, x_down) = crossing(k0), crossing(k1)
    heights = np.array([z[a + 1:b + 1, j].max() for j, a, b in zip(g, k0, k1)]) - level
    return HopStatistics(float(level), float(t[-1] - t[0]), x_down - x_up, t_down - t_up,
                         heights.reshape(-1))
