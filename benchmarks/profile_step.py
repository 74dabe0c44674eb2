"""Where the time of a DEM step goes (a benchmark, not a test).

    python benchmarks/profile_step.py [--dtype float32] [--cores 1]

On the shaken 15 004-grain bed of throughput.py it times, in one process: the step alone in a
`fori_loop` (no rebuilds), the step with the contact kernel replaced by zero forces (the rest of
the step), and one neighbour rebuild. `--cores 1` pins the process to one core before JAX starts,
to see how much XLA uses the second one. Prints ms per step and particle-steps/s.
"""

from __future__ import annotations

import argparse
import os
import time


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dtype", default="float32")
    parser.add_argument("--cores", type=int, default=0, help="pin to this many cores (0 = all)")
    parser.add_argument("--steps", type=int, default=200)
    args = parser.parse_args()
    if args.cores:
        os.sched_setaffinity(0, set(range(args.cores)))

    import jax
    import jax.numpy as jnp

    import jaxsed as js
    import jaxsed.step as step_module
    from jaxsed.contacts import ContactResult
    from jaxsed.neighbors import rebuild
    from throughput import settled_bed, shaken

    numerics = js.Numerics(dtype=args.dtype)
    scene, bed = settled_bed(1181.0, 11, numerics)
    state = shaken(scene, numerics, bed, seed=1)
    arr = step_module.scene_arrays(scene, args.dtype)
    dt = jnp.asarray(step_module.time_step(scene, numerics, 0.8), args.dtype)
    n = state.particles.count

    def timed(name, fn):
        fn = jax.jit(fn)
        jax.block_until_ready(fn(state))
        best = min(_once(fn) for _ in range(3))
        per_step = best / args.steps
        print(f"{name:40s} {per_step * 1e3:7.3f} ms/step  {n / per_step:.3g} particle-steps/s")
        return per_step

    def _once(fn):
        tic = time.perf_counter()
        jax.block_until_ready(fn(state))
        return time.perf_counter() - tic

    def make_steps():  # a fresh function per timing: jit caches by function identity
        def steps(s):
            k = step_module.make_constants(arr, numerics, s.particles, dt)
            return jax.lax.fori_loop(0, args.steps, lambda i, q: step_module.step(k, q), s)
        return steps

    full = timed("step (fori_loop, no rebuilds)", make_steps())
    real = step_module.contact_forces

    def no_contacts(cp, p, c, radius, dt, partners=None):
        zero = jnp.zeros_like(p.z)
        return ContactResult(fx=zero, fz=zero, torque=zero, xi=c.xi, xi_wall=c.xi_wall,
                             overlap=zero, n_contacts=jnp.zeros((), jnp.int32))

    step_module.contact_forces = no_contacts
    try:
        rest = timed("step with the contact kernel zeroed", make_steps())
    finally:
        step_module.contact_forces = real
    print(f"contact kernel share: {1 - rest / full:.1%}")

    build = jax.jit(lambda s: rebuild(s.particles, s.contacts)[0])
    jax.block_until_ready(build(state))
    best = min(_once(build) for _ in range(10))
    print(f"{'one neighbour rebuild':40s} {best * 1e3:7.3f} ms  = {best / full:.2f} steps")


if __name__ == "__main__":
    main()
