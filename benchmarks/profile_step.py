"""Where the time of a DEM step goes (a benchmark, not a test).

    python benchmarks/profile_step.py [--dtype float32] [--cores 1] [--case coupled]
    python benchmarks/profile_step.py --checkpoint <a campaign point's work/ folder or archive>

On the shaken 15 004-grain bed of throughput.py (`--case coupled`: the turbulent-bedload bed of
its coupled case, fluid spun up) it times, in one process: the step alone in a `fori_loop` (no
rebuilds, no fluid updates), the step with the contact kernel replaced by zero forces, and for
the coupled bed also with the fluid's forces on the grains zeroed and with both zeroed; then one
neighbour rebuild (and one fluid update). `--cores 1` pins the process to one core before JAX
starts, to see how much XLA uses the second one. `--checkpoint`: a campaign point's newest
state (`grain_order.load`) with its own scene and numerics instead (coupled: a transport layer
that hundreds of time units have made, e.g. a saltation cloud). Prints ms per step and
particle-steps/s.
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
    parser.add_argument("--case", choices=("dry", "coupled"), default="dry")
    parser.add_argument("--checkpoint", default=None,
                        help="a campaign point's work/ folder or parked archive (its newest state)")
    args = parser.parse_args()
    if args.cores:
        os.sched_setaffinity(0, set(range(args.cores)))

    import jax
    import jax.numpy as jnp

    import jaxsed as js
    import jaxsed.step as step_module
    from jaxsed.contacts import ContactResult
    from jaxsed.native import resolve
    from jaxsed.neighbors import rebuild
    from throughput import coupled_bed, settled_bed, shaken

    if args.checkpoint is not None:
        from pathlib import Path

        import grain_order

        scene, numerics, state = grain_order.load(Path(args.checkpoint))
        args.dtype, args.case = numerics.dtype, "coupled" if state.fluid is not None else "dry"
        print(f"{args.checkpoint}: t = {float(state.t):.4g}, {state.particles.count} grains, "
              f"{state.contacts.capacity} slots, k_n = {numerics.stiffness:g}, {args.dtype}")
    elif args.case == "coupled":
        numerics = js.Numerics(dtype=args.dtype, fluid_every=10)
        _, scene, state, _ = coupled_bed("large", args.dtype)
    else:
        numerics = js.Numerics(dtype=args.dtype)
        scene, bed = settled_bed(1181.0, 11, numerics)
        state = shaken(scene, numerics, bed, seed=1)
    arr = step_module.scene_arrays(scene, args.dtype)
    min_diameter = float(jnp.min(state.particles.diameter))
    dt = jnp.asarray(step_module.time_step(scene, numerics, min_diameter), args.dtype)
    n = state.particles.count

    def best_of(fn, repeats):
        jax.block_until_ready(fn(state))
        times = []
        for _ in range(repeats):
            tic = time.perf_counter()
            jax.block_until_ready(fn(state))
            times.append(time.perf_counter() - tic)
        return min(times)

    def timed(name):  # a fresh function per timing: jit caches by function identity
        def steps(s):
            k = step_module.make_constants(arr, numerics, s.particles, dt)
            return jax.lax.fori_loop(0, args.steps, lambda i, q: step_module.step(k, q), s)
        per_step = best_of(jax.jit(steps), 3) / args.steps
        print(f"{name:44s} {per_step * 1e3:7.3f} ms/step  {n / per_step:.3g} particle-steps/s")
        return per_step

    def no_contacts(cp, p, c, radius, dt, partners=None):
        zero = jnp.zeros_like(p.z)
        return ContactResult(fx=zero, fz=zero, torque=zero, xi=c.xi, xi_wall=c.xi_wall,
                             overlap=zero, n_contacts=jnp.zeros((), jnp.int32))

    def no_fluid_forces(ff, column, z, vx, vz, diameter, volume):
        return jnp.zeros_like(z), jnp.zeros_like(z)

    full = timed("step (fori_loop, no rebuilds)")
    real_contacts, real_fluid = step_module.contact_forces, step_module.fluid_forces
    try:
        step_module.contact_forces = no_contacts
        rest = timed("step with the contact kernel zeroed")
        if args.case == "coupled":
            step_module.fluid_forces = no_fluid_forces
            timed("step with contacts and fluid forces zeroed")
            step_module.contact_forces = real_contacts
            fluid_free = timed("step with the fluid forces zeroed")
    finally:
        step_module.contact_forces, step_module.fluid_forces = real_contacts, real_fluid
    print(f"contact kernel share: {1 - rest / full:.1%}")
    if args.case == "coupled":
        print(f"fluid forces share: {1 - fluid_free / full:.1%}")

    kernel = resolve(numerics.kernel)  # the table builder the run uses
    build = jax.jit(lambda s: rebuild(s.particles, s.contacts, kernel=kernel)[0])
    best = best_of(build, 10)
    label = f"one neighbour rebuild ({kernel})"
    print(f"{label:44s} {best * 1e3:7.3f} ms  = {best / full:.2f} steps")
    if kernel == "native":  # of it, the table's custom call (native/neighbor_table.cc) alone
        from jaxsed.neighbors import _native_table, margins

        def table(s):
            c = s.contacts
            return _native_table(s.particles, margins(s.particles, c.skin, c.bed_skin), c.nbr,
                                 c.xi, c.cell_height, c.window, c.capacity)

        best_table = best_of(jax.jit(table), 10)
        print(f"{'  of which the native table call':44s} {best_table * 1e3:7.3f} ms")
    if args.case == "coupled":
        def update(s):
            k = step_module.make_constants(arr, numerics, s.particles, dt)
            return step_module.fluid_update(k, s).fluid
        best = best_of(jax.jit(update), 10)
        print(f"{'one fluid update':44s} {best * 1e3:7.3f} ms  = {best / full:.2f} steps")


if __name__ == "__main__":
    main()
