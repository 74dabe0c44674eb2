"""The GPU figures of issue 25 in one prepared run (a benchmark, not a test): under 10 minutes on
one H100, one call of the lent device.

    python benchmarks/gpu.py                      # on the GPU machine; results to $OUT or results/
    python benchmarks/gpu.py --members 2 --size small --steps 200     # a smoke run on a CPU

Runs, each after the previous one has printed its line (so a timeout keeps what finished),
the short third first:
1. the coupled turbulent-bedload chunk of throughput.py on the paper's bed (15 004 grains) with
   `kernel="xla"` (the formulation a GPU runs), float32 then float64, with the shares of the
   fluid update and the profile sampling;
2. a vmapped batch of `--members` × 15 004 grains (js.sweep's program, members at Θ from 0.08 to
   0.15 with jittered velocities), float32, batched only (its sequential figure is member
   count × the single run's). Goal: ≥ 1e9 particle-steps/s summed over the batch on an H100;
3. `js.run_to_steady_batch` (what `jaxsed campaign --batch` runs) of two members on 10 d for
   three windows, vmapped on the device: the campaign's accelerator path runs there, and what
   a window costs with its host-side bookkeeping.
Writes gpu-<date>.json with the device, versions and every figure.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import jax

import throughput


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", default="large")
    parser.add_argument("--steps", type=int, default=2000)
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--members", type=int, default=64)
    parser.add_argument("--batch-steps", type=int, default=1000)
    parser.add_argument("--out", default=os.environ.get("OUT") or
                        str(Path(__file__).parent / "results"))
    args = parser.parse_args()
    print(f"devices: {jax.devices()}", flush=True)
    path = throughput.results_path(args.out, "gpu")
    results = []

    def keep(r):  # written after every case: a run cut short keeps what it measured
        results.append(r)
        throughput.write_results(path, results=results)

    r = steady_batch_smoke()
    keep(r)
    print(f"run_to_steady_batch 2 x N={r['particles']}: {r['seconds']:.1f} s for 3 windows "
          f"(compile included), {r['reasons']}", flush=True)
    for dtype in ("float32", "float64"):
        tic = time.perf_counter()
        r = throughput.measure_coupled(args.size, dtype, args.steps, args.repeats,
                                       kernel="xla")
        keep(r)
        print(f"coupled {args.size} {dtype}: {r['particle_steps_per_second']:.3g} "
              f"particle-steps/s (N={r['particles']}; fluid update "
              f"{100 * r['fluid_update_share']:.1f} %, profile sampling "
              f"+{100 * r['profiles_overhead']:.1f} %; compile {r['compile_seconds']:.1f} s; "
              f"{time.perf_counter() - tic:.0f} s in all)", flush=True)
    length, copies = throughput.SIZES[args.size]
    tic = time.perf_counter()
    r = throughput.measure_batch(args.members, length, copies, "float32", args.batch_steps,
                                 args.repeats, sequential=False, kernel="xla")
    keep(r)
    print(f"batch {args.members} x N={r['particles']} float32: "
          f"{r['particle_steps_per_second']:.3g} particle-steps/s summed (compile "
          f"{r['compile_seconds']:.1f} s; {time.perf_counter() - tic:.0f} s in all)", flush=True)
    print(f"wrote {path}")


def steady_batch_smoke() -> dict:
    """Two 10 d turbulent-bedload members, three 1-unit windows, vmapped."""
    import jaxsed as js
    from jaxsed.batch import member

    numerics = js.Numerics(dtype="float32")
    scenes = [js.Scene(s=2.65, Ga=20.0, theta=t, e=0.9, length=10.0) for t in (0.2, 0.3)]
    state = js.batch_states(scenes, numerics, seeds=[0, 1])
    tic = time.perf_counter()
    runs = js.run_to_steady_batch(
        scenes, [member(state, i) for i in range(2)], numerics, average=1.0,
        criteria=js.SteadyCriteria(window=1.0, windows=3, max_time=3.0), vectorize=True)
    return dict(case="steady_batch_smoke", particles=int(member(state, 0).particles.count),
                seconds=time.perf_counter() - tic,
                reasons=[getattr(r, "reason", repr(r)) for r in runs],
                backend=jax.default_backend())


if __name__ == "__main__":
    main()
