"""Memory of a reverse-mode gradient through the simulation against the horizon (a benchmark).

    python benchmarks/gradient_memory.py

js.sensitivity runs the horizon as an outer scan of sqrt(n) checkpointed segments of sqrt(n)
steps: the backward pass keeps one state per segment plus the steps of one segment, so the
temporary memory should grow like sqrt(n). For comparison the same gradient with one segment
of n steps (checkpointing nothing) keeps every step: linear in n. Reported: XLA's temporary
buffer size of each compiled gradient (memory_analysis), turbulent bedload on a 10 d bed
(127 grains), float64. Results go to benchmarks/results/gradient-memory-<date>.json.
"""

from pathlib import Path

import jax
import jax.numpy as jnp

import jaxsed as js
from jaxsed.diagnostics import new_sums
from jaxsed.gradients import _with, rollout
from jaxsed.step import scene_arrays, time_step

from throughput import results_path, write_results  # noqa: E402  (benchmarks/ is the working directory's sibling)


def temp_bytes(scene, numerics, state, n, segment):
    arr = scene_arrays(scene, numerics.dtype)
    dt = jnp.asarray(time_step(scene, numerics, float(jnp.min(state.particles.diameter))))
    sums = new_sums(scene, numerics, state)

    def q(theta):
        final, acc, _ = rollout(_with(arr, {"theta": theta}), numerics, state, dt, n, sums,
                                segment=segment)
        return jnp.sum(final.particles.vx)

    compiled = jax.jit(jax.grad(q)).lower(jnp.asarray(0.3)).compile()
    return compiled.memory_analysis().temp_size_in_bytes


def main():
    scene = js.presets.get("turbulent-bedload", length=10.0, theta=0.3)
    numerics = js.Numerics(dtype="float64")
    state = js.init(scene, numerics, seed=0)
    rows = []
    for n in (400, 1600, 6400):
        seg = int(n ** 0.5)
        row = dict(steps=n, checkpointed_segment=seg,
                   checkpointed_mib=temp_bytes(scene, numerics, state, n, seg) / 2**20,
                   unsegmented_mib=temp_bytes(scene, numerics, state, n, n) / 2**20)
        rows.append(row)
        print(f"{n:6d} steps: checkpointed (segments of {seg}) {row['checkpointed_mib']:.1f} MiB,"
              f" one segment {row['unsegmented_mib']:.1f} MiB", flush=True)
    path = write_results(results_path(Path(__file__).parent / "results", "gradient-memory"),
                         particles=state.particles.count, results=rows)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
