"""The machine's throughput for many runs: one run on every core against one run per core
(a benchmark, not a test; issue 25 item 3).

    python benchmarks/many_runs.py                     # 4 000 grains, coupled, float32
    python benchmarks/many_runs.py --size large --seconds 60

For a campaign the figure that matters is the particle-steps per second summed over all that
the machine runs. Three layouts of the coupled turbulent-bedload chunk of throughput.py
(Θ = 0.1, profile sampling on, as a campaign runs it), each worker a fresh process:

- "one": one run alone, free to use every core (XLA's thread pool and the native kernels'
  blocks);
- "per-core, pinned": one run per core at the same time, each pinned to its core
  (os.sched_setaffinity, as `jaxsed campaign --jobs` can);
- "per-core, free": the same runs, not pinned (what `--jobs` did before it could pin).

Every worker builds its bed and compiles first, then all of a layout's workers time their
chunks over the same wall-clock span (`--seconds`), so the runs overlap fully. Printed: each
layout's summed rate and its ratio to "one"; written to benchmarks/results/many-runs-<date>.json.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path


def worker(size: str, dtype: str, steps: int, start_at: float, seconds: float,
           core: int | None) -> dict:
    """Build and compile, wait for `start_at`, then run chunks for `seconds`: the rate."""
    if core is not None:
        os.sched_setaffinity(0, {core})
    import jax
    import jax.numpy as jnp

    import throughput
    import jaxsed as js
    from jaxsed.diagnostics import new_sums
    from jaxsed.driver import run_chunk
    from jaxsed.step import scene_arrays, time_step

    numerics = js.Numerics(dtype=dtype, fluid_every=10)
    _, scene, state, _ = throughput.coupled_bed(size, dtype)
    dt = jnp.asarray(time_step(scene, numerics, float(jnp.min(state.particles.diameter))), dtype)
    arr, n = scene_arrays(scene, dtype), jnp.asarray(steps, jnp.int32)
    sums = new_sums(scene, numerics, state)
    jax.block_until_ready(run_chunk(arr, numerics, state, n, dt, None, sums)[0])
    ready = time.time()
    time.sleep(max(0.0, start_at - time.time()))
    chunks, tic = 0, time.perf_counter()
    while time.perf_counter() - tic < seconds:
        out = run_chunk(arr, numerics, state, n, dt, None, sums)[0]
        jax.block_until_ready(out)
        chunks += 1
    wall = time.perf_counter() - tic
    return dict(core=core, particles=state.particles.count, chunks=chunks, wall=wall,
                late=ready > start_at,
                particle_steps_per_second=state.particles.count * steps * chunks / wall)


def layout(name: str, workers: list[int | None], args) -> dict:
    """Start one worker process per entry (its core, or None), time them together."""
    start_at = time.time() + args.warmup
    command = [sys.executable, __file__, "--worker", "--size", args.size, "--dtype", args.dtype,
               "--steps", str(args.steps), "--seconds", str(args.seconds),
               "--start-at", str(start_at)]
    procs = [subprocess.Popen(command + ([] if core is None else ["--core", str(core)]),
                              stdout=subprocess.PIPE, text=True) for core in workers]
    results = [json.loads(p.communicate()[0].strip().splitlines()[-1]) for p in procs]
    if any(r["late"] for r in results):
        print(f"  {name}: a worker was not ready at the start; raise --warmup", flush=True)
    total = sum(r["particle_steps_per_second"] for r in results)
    return dict(layout=name, workers=results, total_particle_steps_per_second=total)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", default="4k")
    parser.add_argument("--dtype", default="float32")
    parser.add_argument("--steps", type=int, default=500, help="steps per timed chunk")
    parser.add_argument("--seconds", type=float, default=40.0, help="timed span per layout")
    parser.add_argument("--warmup", type=float, default=90.0,
                        help="seconds allowed for building the bed and compiling")
    parser.add_argument("--out", default=str(Path(__file__).parent / "results"))
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--core", type=int, default=None, help=argparse.SUPPRESS)
    parser.add_argument("--start-at", type=float, default=0.0, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        print(json.dumps(worker(args.size, args.dtype, args.steps, args.start_at, args.seconds,
                                args.core)))
        return
    cores = sorted(os.sched_getaffinity(0))
    layouts = [layout("one", [None], args),
               layout("per-core, pinned", cores, args),
               layout("per-core, free", [None] * len(cores), args)]
    one = layouts[0]["total_particle_steps_per_second"]
    for r in layouts:
        rates = ", ".join(f"{w['particle_steps_per_second']:.3g}" for w in r["workers"])
        print(f"{r['layout']:17s} {r['total_particle_steps_per_second']:.3g} particle-steps/s "
              f"summed ({rates}); x{r['total_particle_steps_per_second'] / one:.2f} of one run")
    import throughput

    path = throughput.write_results(throughput.results_path(args.out, "many-runs"),
                                    size=args.size, dtype=args.dtype, steps=args.steps,
                                    seconds=args.seconds, cores=cores, layouts=layouts)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
