"""What the grains' order in memory costs a long run, and what a second run beside it does:
the same state as stored, renumbered column by column, and at random, run in interleaved rounds.

    python benchmarks/grain_order.py --checkpoint docs/reproduction/paper/work/<condition>/<point>
    python benchmarks/grain_order.py --checkpoint <parked point>.tar.xz --copies 2

The state is a campaign point's newest checkpoint (a `work/` folder or a parked archive): a bed
that transport has stirred for hundreds of time units, which no benchmark bed built here is
(`throughput.py` tiles fresh beds in the order they were built; the transport layer scatters
that order: consecutive grains end up far apart in memory). Each round runs `--length` time
units of `js.simulate` from each order (the checkpoint's scene and numerics, profile sums on;
the first call of each compiles and is not timed); the rate is particle-steps per second, the
fastest and the median round of each order, and each order's mean Q says the physics is the
same. How scattered an order is: the median and mean |x_{i+1} − x_i| of consecutive grains and
the share more than 10 d apart. `--copies 2` runs two such processes at once, as a campaign
with two jobs does (each copy prints and writes its own figures). Results:
benchmarks/results/grain-order-<date>.json with the machine and versions.
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import jax
import numpy as np

import jax.numpy as jnp

import jaxsed as js
import throughput
from jaxsed.checkpoint import Manager
from jaxsed.parking import unpark


def load(checkpoint: Path):
    """(scene, numerics, state) of the newest checkpoint in a work/ folder or parked archive
    (unpacked into a temporary folder, dropped once read)."""
    if checkpoint.is_file():
        with tempfile.TemporaryDirectory(prefix="grain-order-") as folder:
            unpark(checkpoint, Path(folder))
            return load(Path(folder))
    manager = Manager(checkpoint)
    try:
        ckpt = manager.restore()
    finally:
        manager.close()
    return ckpt.scene, ckpt.numerics, ckpt.state


def renumbered(state, order):
    """`state` with grain `order[i]` as grain i: every per-grain array permuted, the neighbour
    table's slots with their grains and its partners renumbered (empty slots hold N), so that
    the steps compute the same physics, the sums over a bin or a fluid cell in another order."""
    p, c = state.particles, state.contacts
    n = p.count
    order = jnp.asarray(order, jnp.int32)
    new_index = jnp.zeros(n, jnp.int32).at[order].set(jnp.arange(n, dtype=jnp.int32))
    nbr = jnp.where(c.nbr < n, new_index[jnp.minimum(c.nbr, n - 1)], c.nbr)
    particles = dataclasses.replace(p, **{f.name: getattr(p, f.name)[order]
                                          for f in dataclasses.fields(p)
                                          if not f.metadata.get("static")})
    contacts = dataclasses.replace(c, nbr=nbr[:, order], xi=c.xi[:, order],
                                   reach=c.reach[:, order], sqrt_m_red=c.sqrt_m_red[:, order],
                                   xi_wall=c.xi_wall[order])
    return dataclasses.replace(state, particles=particles, contacts=contacts)


def by_column(state):
    """`state` renumbered column by column of the neighbour grid, bottom to top in each."""
    p = state.particles
    return renumbered(state, np.lexsort((np.asarray(p.z), np.asarray(p.cell))))


def spread(state, length: float) -> dict:
    """How far apart in x consecutive grains lie (minimum image, d)."""
    gap = np.abs(np.diff(np.asarray(state.particles.x, float)))
    gap = np.minimum(gap, length - gap)
    return dict(median_d=float(np.median(gap)), mean_d=float(np.mean(gap)),
                beyond_10d=float(np.mean(gap > 10.0)))


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", type=Path, required=True,
                        help="a campaign point's work/ folder or parked .tar.xz")
    parser.add_argument("--length", type=float, default=0.3, help="time units per round")
    parser.add_argument("--rounds", type=int, default=4)
    parser.add_argument("--alongside", type=int, default=0, help=argparse.SUPPRESS)
    parser.add_argument("--copies", type=int, default=1,
                        help="processes run at once (each the whole benchmark)")
    parser.add_argument("--out", default=str(Path(__file__).parent / "results"))
    args = parser.parse_args()
    if args.copies > 1:
        child = [sys.executable, __file__, "--checkpoint", str(args.checkpoint), "--length",
                 str(args.length), "--rounds", str(args.rounds), "--out", args.out,
                 "--alongside", str(args.copies - 1)]
        copies = [subprocess.Popen(child) for _ in range(args.copies)]
        return max(c.wait() for c in copies)

    scene, numerics, stored = load(args.checkpoint)
    n = stored.particles.count
    orders = {"as stored": stored, "by column": by_column(stored),
              "random": renumbered(stored, np.random.default_rng(0).permutation(n))}

    def run(state):
        tic = time.perf_counter()
        sol = js.simulate(scene, state, args.length, numerics, save_every=args.length / 2,
                          progress=False)
        jax.block_until_ready(sol.state.particles.z)
        return time.perf_counter() - tic, sol

    steps, Q = {}, {}
    for name, state in orders.items():
        _, sol = run(state)  # compiles
        steps[name], Q[name] = sol.n_steps, float(np.mean(sol.samples["Q"]))
    walls = {name: [] for name in orders}
    for k in range(args.rounds):
        for name, state in orders.items():
            wall, sol = run(state)
            walls[name].append(wall)
            print(f"round {k}: {name:>9}: {wall:6.2f} s, {n * sol.n_steps / wall:.3g} "
                  "particle-steps/s", flush=True)
    rows = {name: dict(spread=spread(state, scene.length), steps=steps[name], Q=Q[name],
                       walls_s=walls[name], fastest=n * steps[name] / min(walls[name]),
                       median=n * steps[name] / statistics.median(walls[name]))
            for name, state in orders.items()}
    base = rows["as stored"]
    for name, row in rows.items():
        gap = row["spread"]
        print(f"{name:>9}: consecutive grains {gap['median_d']:.2f} d apart (median; mean "
              f"{gap['mean_d']:.1f} d, {100 * gap['beyond_10d']:.0f} % beyond 10 d), Q "
              f"{row['Q']:.6g}: {row['fastest']:.3g} particle-steps/s at best "
              f"({row['fastest'] / base['fastest']:.2f}×), {row['median']:.3g} median "
              f"({row['median'] / base['median']:.2f}×)")
    path = throughput.write_results(
        throughput.results_path(args.out, "grain-order"), checkpoint=str(args.checkpoint),
        t=float(stored.t), particles=n, scene=str(scene), dtype=numerics.dtype,
        stiffness=numerics.stiffness, length=args.length, rounds=args.rounds,
        runs_alongside=args.alongside, orders=rows)
    print(f"results: {path}")


if __name__ == "__main__":
    sys.exit(main())
