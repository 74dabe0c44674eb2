"""Where a turbulent-saltation chunk's time goes, and what the neighbour skin trades (issue 25).

    python benchmarks/saltation_profile.py                      # 4 002 grains, float32
    python benchmarks/saltation_profile.py --state /tmp/salt-4k # reuse (or keep) the spun-up bed
    python benchmarks/saltation_profile.py --checkpoint <a campaign point's work/ folder or
        parked archive> --no-dry             # a campaign's own state (e.g. 1 181 d, k_n 118 000)

The saltation case of `throughput.py` (s = 2000, Ga = 5, Θ = 0.1, the stiffness of
`presets.numerics_for`, after 30 time units from a kicked bed, profile sampling on) runs the
same 1 000-step chunk from the same start in interleaved rounds:

- at the default skin and at larger ones (`Numerics.skin`: the table is rebuilt with it), with
  the rebuilds each makes and the table's width: a larger skin rebuilds less often for wider
  slots; and with a skin per grain (`--bed-skins skin/bed_skin,…`: `Numerics.bed_skin`, the
  skin of a grain at rest, the fastest grain's `skin`), each with its step and rebuild alone;
- and its parts alone, each the fastest of several repeats (the host's scatter is one-sided: a
  repeat is only ever slowed): a step without maintenance, a rebuild (the native table and the
  springs carried over), a fluid update and a profile sample. The chunk's time is split as
  steps × a step + rebuilds × a rebuild + updates × an update + samples × a sample.

The dry shaken bed of the same size runs in the same rounds, so the ratio to it is of one run
(`--no-dry`: not run). With `--checkpoint` the state is a campaign point's newest checkpoint
(`grain_order.load`), with its own scene and numerics, in place of the built saltation bed.
Results: benchmarks/results/saltation-profile-<date>.json with the machine and versions.
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import time
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import grain_order
import jaxsed as js
import throughput
from jaxsed import neighbors
from jaxsed.diagnostics import accumulate, new_sums
from jaxsed.driver import run_chunk
from jaxsed.step import _rebuild, fluid_update, make_constants, scene_arrays, step, time_step

PART_CALLS = 50
"""Calls of a part per timed repeat (a step: 4 × as many)."""


def fastest(call, repeats: int) -> float:
    """The fastest of `repeats` timed calls of `call` (compiled by a first one), seconds."""
    jax.block_until_ready(call())
    walls = []
    for _ in range(repeats):
        tic = time.perf_counter()
        jax.block_until_ready(call())
        walls.append(time.perf_counter() - tic)
    return min(walls)


def part_seconds(arr, numerics, state, dt, sums, repeats: int, only=None) -> dict:
    """Seconds of one step, rebuild, fluid update (where there is a fluid) and profile sample,
    each alone (loops of PART_CALLS inside one program; the fastest of `repeats`); `only`:
    those parts."""
    def looped(body, calls):
        @eqx.filter_jit
        def run(state, sums):
            k = make_constants(arr, numerics, state.particles, dt)
            return jax.lax.fori_loop(0, calls, lambda _, c: body(k, c), (state, sums))
        return lambda: run(state, sums)

    parts = dict(step=(lambda k, c: (step(k, c[0]), c[1]), 4 * PART_CALLS),
                 rebuild=(lambda k, c: (_rebuild(k, c[0]), c[1]), PART_CALLS),
                 fluid_update=(lambda k, c: (fluid_update(k, c[0]), c[1]), PART_CALLS),
                 profile_sample=(lambda k, c: (c[0], accumulate(c[1], k, c[0])), PART_CALLS))
    if state.fluid is None:
        del parts["fluid_update"]
    if only is not None:
        parts = {name: parts[name] for name in only}
    return {name: fastest(looped(body, calls), repeats) / calls
            for name, (body, calls) in parts.items()}


def rebuild_horizon(state, dt) -> dict:
    """Steps until the next neighbour rebuild at the state's speeds, by the table's criterion
    (every grain within skin/2 of where the table was built: at most (skin/2) / (max |v| Δt))
    and by a per-grain one a table could carry instead: grain i may travel half its clearance
    c_i, the surface gap to the nearest grain not in its table — the nearest grain with a gap
    ≥ skin, or, nearer, any grain outside the 3 × 3 cells it is searched in (centre beyond the
    block's edge, gap ≥ edge distance − R_i − R_max). A pair outside the table then cannot
    close: t_i + t_j < (c_i + c_j)/2 ≤ its gap. Needs scipy (the `test` extra)."""
    from scipy.spatial import cKDTree

    p, c = state.particles, state.contacts
    skin, height, width = float(c.skin), float(c.cell_height), float(p.cell_width)
    x = np.asarray(p.cell, float) * width + np.asarray(p.x_local, float)
    z, d = np.asarray(p.z, float), np.asarray(p.diameter, float)
    speed = np.hypot(np.asarray(p.vx, float), np.asarray(p.vz, float))
    mobile = ~np.asarray(p.fixed)
    length = width * int(p.n_cells)
    points = np.c_[x % length, z]
    distance, index = cKDTree(points, boxsize=[length, 2 * z.max() + 10]).query(
        points, k=min(48, len(z)))
    gap = distance - 0.5 * (d[:, None] + d[index])
    nearest_outside = np.where((gap >= skin) & (index != np.arange(len(z))[:, None]),
                               gap, np.inf).min(axis=1)
    x_in, cz = np.asarray(p.x_local, float), np.floor(z / height)
    edge = np.minimum.reduce([x_in + width, 2 * width - x_in, z - (cz - 1) * height,
                              (cz + 2) * height - z])
    clearance = np.maximum(np.minimum(nearest_outside, edge - 0.5 * d - 0.5 * d.max()), skin)
    step_travel = np.maximum(speed[mobile], 1e-12) * float(dt)
    per_grain = clearance[mobile] / 2 / step_travel
    limiting = np.argsort(per_grain)[:10]
    return dict(table_criterion_steps=float(skin / 2 / step_travel.max()),
                per_grain_clearance_steps=float(per_grain.min()),
                limiting_speeds=speed[mobile][limiting].tolist(),
                limiting_heights=z[mobile][limiting].tolist(),
                limiting_clearances=clearance[mobile][limiting].tolist(),
                speed_percentiles={q: float(np.percentile(speed[mobile], q))
                                   for q in (50, 90, 99, 100)})


def saltation_start(size: str, dtype: str, state_path: str | None):
    """(scene, numerics, state) of throughput's saltation case, read from `state_path` where a
    checkpoint is there, else built (and saved there when given)."""
    if state_path and Path(state_path).exists():
        ck = js.checkpoint.read_checkpoint(state_path)
        return ck.scene, ck.numerics, ck.state
    scene, numerics, state, _ = throughput.saltation_bed(size, dtype)
    if state_path:
        js.save_checkpoint(state_path, state, scene, numerics)
    return scene, numerics, state


def with_skin(scene, state, numerics, skin: float, bed_skin: float | None = None,
              extra_slots: int = 0):
    """The state with its grains binned into the cells of `skin` (largest diameter + skin, as a
    bed built with it has) and its table rebuilt for (skin, bed_skin), as wide as that needs
    (with `numerics.capacity_safety`'s headroom, as a run sizes it) plus `extra_slots`: a
    narrower skin has fewer slots for every step to pay for."""
    p, c = state.particles, state.contacts
    grid = neighbors.NeighborColumns(scene.length, float(jnp.max(p.diameter)), skin)
    x = p.cell * p.cell_width + p.x_local
    cell = jnp.minimum(jnp.floor(x / grid.cell_width).astype(jnp.int32), grid.n_cells - 1)
    p = dataclasses.replace(p, cell=cell, x_local=x - cell * grid.cell_width,
                            cell_width=grid.cell_width, n_cells=grid.n_cells)
    sized = neighbors.new_contacts(p, grid.cell_height, skin, numerics.capacity_safety,
                                   previous=c, kernel="native", bed_skin=bed_skin)
    contacts = neighbors.new_contacts(p, grid.cell_height, skin, numerics.capacity_safety,
                                      previous=c, kernel="native", bed_skin=bed_skin,
                                      at_least=(sized.window, sized.capacity + extra_slots))
    state = dataclasses.replace(state, particles=p, contacts=contacts)
    return state, numerics.replace(skin=skin, bed_skin=bed_skin)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", default="4k")
    parser.add_argument("--dtype", default="float32")
    parser.add_argument("--steps", type=int, default=1000)
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--skins", default="0.15,0.25,0.35,0.5")
    parser.add_argument("--bed-skins", default="",
                        help="skin/bed_skin pairs, e.g. 0.5/0.15,1.0/0.15 (a skin per grain)")
    parser.add_argument("--state", default=None, help="checkpoint of the spun-up saltation bed")
    parser.add_argument("--checkpoint", type=Path, default=None,
                        help="a campaign point's work/ folder or parked archive (its newest state)")
    parser.add_argument("--no-dry", action="store_true", help="no dry shaken bed beside it")
    parser.add_argument("--horizon", action="store_true",
                        help="also the steps to the next rebuild by the table's criterion and a "
                             "per-grain clearance (rebuild_horizon; needs scipy)")
    parser.add_argument("--out", default=str(Path(__file__).parent / "results"))
    args = parser.parse_args()

    if args.checkpoint is not None:
        scene, numerics, start = grain_order.load(args.checkpoint)
        args.dtype = numerics.dtype
    else:
        scene, numerics, start = saltation_start(args.size, args.dtype, args.state)
    dt = jnp.asarray(time_step(scene, numerics, float(jnp.min(start.particles.diameter))),
                     args.dtype)
    arr = scene_arrays(scene, args.dtype)
    n = jnp.asarray(args.steps, jnp.int32)
    sums = new_sums(scene, numerics, start)
    default = f"skin {numerics.skin:g}"
    variants = {default: (start, numerics)}  # the state as a campaign runs it
    for skin in (float(s) for s in args.skins.split(",") if s):
        variants.setdefault(f"skin {skin:g}", with_skin(scene, start, numerics, skin))
    for pair in (p for p in args.bed_skins.split(",") if p):
        skin, bed_skin = (float(v) for v in pair.split("/"))
        variants.setdefault(f"skin {skin:g} bed {bed_skin:g}",
                            with_skin(scene, start, numerics, skin, bed_skin))

    if not args.no_dry:
        dry_scene, dry_bed, _ = throughput.dry_bed(args.size, args.dtype)
        dry_numerics = js.Numerics(dtype=args.dtype)
        dry_start = throughput.shaken(dry_scene, dry_numerics, dry_bed, seed=0)
        dry_dt = jnp.asarray(time_step(dry_scene, dry_numerics,
                                       float(jnp.min(dry_start.particles.diameter))), args.dtype)
        dry_arr = scene_arrays(dry_scene, args.dtype)

    def chunk(name):
        if name == "dry shaken bed":
            out, *_ = run_chunk(dry_arr, dry_numerics, dry_start, n, dry_dt, None, None)
            first = dry_start
        else:
            first, nums = variants[name]
            out, *_ = run_chunk(arr, nums, first, n, dt, None, sums)
        jax.block_until_ready(out)
        return int(out.error), int(out.contacts.n_rebuilds) - int(first.contacts.n_rebuilds)

    names = list(variants) + ([] if args.no_dry else ["dry shaken bed"])
    rebuilds = {}
    for name in names:  # compiles; a wider skin's table grows until its chunk fits
        error, rebuilds[name] = chunk(name)
        extra = 0
        while error & (js.ErrorCode.NEIGHBOR_OVERFLOW | js.ErrorCode.WINDOW_OVERFLOW) and extra < 8:
            extra += 1
            nums = variants[name][1]
            variants[name] = with_skin(scene, start, numerics, nums.skin, nums.bed_skin, extra)
            error, rebuilds[name] = chunk(name)
        assert error == 0, js.describe_error(error)
    walls = {name: [] for name in names}
    for _ in range(args.rounds):
        for name in names:
            tic = time.perf_counter()
            chunk(name)
            walls[name].append(time.perf_counter() - tic)

    parts = part_seconds(arr, numerics, start, dt, sums, args.rounds)
    # a step alone at every skin: the table's width (its slots) is what a step pays for
    alone = {name: part_seconds(arr, nums, first, dt, sums, args.rounds, ["step", "rebuild"])
             for name, (first, nums) in variants.items()}
    step_ms = {name: 1e3 * v["step"] for name, v in alone.items()}
    rebuild_ms = {name: 1e3 * v["rebuild"] for name, v in alone.items()}
    calls = dict(step=args.steps, rebuild=rebuilds[default],
                 fluid_update=args.steps / numerics.fluid_every,
                 profile_sample=args.steps / numerics.profile_every)
    fastest_chunk = min(walls[default])
    split = {name: calls[name] * parts[name] / fastest_chunk for name in parts}

    count = start.particles.count
    rows = []
    for name in names:
        wall = statistics.median(walls[name])
        first = variants[name][0] if name in variants else dry_start
        rows.append(dict(variant=name, particles=first.particles.count,
                         particle_steps_per_second=first.particles.count * args.steps / wall,
                         all_walls=walls[name], rebuilds_per_1000_steps=1000.0 * rebuilds[name]
                         / args.steps, neighbour_slots=first.contacts.capacity,
                         step_ms=step_ms.get(name), rebuild_ms=rebuild_ms.get(name),
                         window=first.contacts.window))
    by = {r["variant"]: r for r in rows}
    shares = dict(
        part_ms={name: 1e3 * v for name, v in parts.items()},
        share_of_fastest_chunk=split, fastest_chunk_s=fastest_chunk,
        ratio_to_dry=None if args.no_dry else by[default]["particle_steps_per_second"]
        / by["dry shaken bed"]["particle_steps_per_second"])
    for r in rows:
        print(f"{r['variant']:18s} N={r['particles']:5d} {r['particle_steps_per_second']:.3g} "
              f"particle-steps/s  rebuilds/1000 steps {r['rebuilds_per_1000_steps']:.0f}  "
              f"slots {r['neighbour_slots']}"
              + ("" if r["step_ms"] is None else f"  a step alone {r['step_ms']:.3f} ms, "
                 f"a rebuild {r['rebuild_ms']:.2f} ms"),
              flush=True)
    print(f"at the default skin, the fastest chunk {fastest_chunk:.3f} s = "
          + ", ".join(f"{calls[k]:g} × {name} {1e3 * parts[k]:.3f} ms ({100 * split[k]:.1f} %)"
                      for k, name in [("step", "a step"), ("rebuild", "a rebuild"),
                                      ("fluid_update", "a fluid update"),
                                      ("profile_sample", "a sample")])
          + f" (sum {100 * sum(split.values()):.0f} %)"
          + ("" if args.no_dry else
             f"; {shares['ratio_to_dry']:.2f}× the dry shaken bed of {count} grains"))
    if args.horizon:
        shares["rebuild_horizon"] = horizon = rebuild_horizon(start, dt)
        print(f"steps to the next rebuild: {horizon['table_criterion_steps']:.1f} by the table's "
              f"criterion, {horizon['per_grain_clearance_steps']:.1f} by a per-grain clearance "
              f"(limiting grains at {np.round(horizon['limiting_heights'][:3], 1)} d, speeds "
              f"{np.round(horizon['limiting_speeds'][:3], 0)}, clearances "
              f"{np.round(horizon['limiting_clearances'][:3], 2)} d)")
    path = throughput.write_results(
        throughput.results_path(args.out, "saltation-profile"),
        size=None if args.checkpoint is not None else args.size, dtype=args.dtype,
        steps=args.steps, rounds=args.rounds, theta=float(scene.theta),
        particles=count, t=float(start.t),
        checkpoint=None if args.checkpoint is None else str(args.checkpoint),
        spinup=None if args.checkpoint is not None else throughput.SALTATION_SPINUP,
        results=rows, **shares)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
