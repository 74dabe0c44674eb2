"""Particle-steps per second of the dry DEM and of the fluid-coupled bed (a benchmark, not a test).

    python benchmarks/throughput.py            # both sizes, float32 and float64, dry + coupled
    python benchmarks/throughput.py --sizes large --dtypes float32 --cases coupled --steps 4000
    python benchmarks/throughput.py --cases batch --members 8     # js.sweep's program vs a loop
    python benchmarks/throughput.py --sizes 1k,4k,large,60k --repeats 2   # cost against N
    python benchmarks/throughput.py --sizes large --kernels native,xla    # the two contact kernels
    python benchmarks/throughput.py --cases collapse,saltation --sizes 4k,large  # campaign cases

The large bed is the paper's: L = 1181 d, 12.7 particles per unit length (≈ 15 000 particles),
built by settling an 1181/11 d bed and tiling it 11 times (js.tile). The small one has
L = 100 d; SIZES lists the others (1 000 to 60 000 grains, for the growth of cost with N).
Each bed is "shaken": every mobile grain gets a random kick (v_x ~ N(0, 0.5), v_z ~ U(0, 1)) so
that contacts open and close and the neighbour table is rebuilt, then runs under gravity.
Reported: compile time (first call minus a timed chunk), particle-steps/s after warm-up (median
of repeats), rebuilds, the compiled chunk's memory (XLA) and the peak resident memory.
Results go to benchmarks/results/throughput-<date>.json with machine and versions.

The coupled case (issue 3) is turbulent bedload, s = 2.65, Ga = 20, Θ = 0.1, on the same beds with
the fluid relaxed over them and 2 time units of spin-up, fluid updated every 10 steps. The fluid
update's share of the step time is measured by running the same chunk with the update switched
off (fluid_every larger than the chunk: the grains still feel the frozen fluid every step), and
the cost of the profile sampling (issue 4, every Numerics.profile_every steps) by the same chunk
with it on. The four chunks run in interleaved rounds and each share is the median of the
rounds' paired differences, so that the host's drift between minutes does not bias it.

Two cases are the campaign's harder ones (issue 25): "collapse", the grains of a bed on the loose
lattice `js.init` deposits from, falling into a packing (dry; contacts closing everywhere, many
rebuilds), timed over the whole fall (COLLAPSE_TIME, whatever `--steps`); and "saltation", turbulent
saltation (s = 2000, Ga = 5, Θ = SALTATION_THETA, the stiffness of `presets.numerics_for`) after
SALTATION_SPINUP time units from a kicked bed, with the profile sampling on (every
Numerics.profile_every steps, as a campaign samples), its cloud's height reported. Every case
reports its rebuilds per 1 000 steps beside its rate.
"""

from __future__ import annotations

import argparse
import datetime
import functools
import json
import math
import os
import platform
import resource
import statistics
import time
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import jaxsed as js
from jaxsed.bed import default_kick_speed, kick, loose_bed, tile, with_fluid
from jaxsed.diagnostics import new_sums
from jaxsed.fields import bed_surface
from jaxsed.native import resolve
from jaxsed.sharding import host_devices
from jaxsed.driver import run_chunk
from jaxsed.step import scene_arrays, time_step

SIZES = {"1k": (79.0, 1), "small": (100.0, 1), "4k": (315.0, 3), "large": (1181.0, 11),
         "60k": (4724.0, 44)}
"""name: (bed length in d, copies of a settled length/copies bed tiled along x); ≈ 12.7 grains
per unit length: 1 000, 1 270, 4 000, 15 000, 60 000 grains."""


def settled_bed(length: float, copies: int, numerics: js.Numerics, seed: int = 0):
    scene = js.Scene(fluid=False, length=length / copies)
    state = js.init(scene, numerics, seed=seed)
    if copies > 1:
        scene = scene.replace(length=length)
        state = tile(scene, numerics, state, copies)
    return scene, state


def shaken(scene, numerics, state, seed):
    rng = np.random.default_rng(seed)
    p = state.particles
    mobile = ~np.asarray(p.fixed)
    vx = np.where(mobile, rng.normal(0.0, 0.5, p.count), 0.0)
    vz = np.where(mobile, rng.uniform(0.0, 1.0, p.count), 0.0)
    return js.init_particles(scene, numerics, x=np.asarray(p.x), z=np.asarray(p.z), vx=vx, vz=vz,
                             diameter=np.asarray(p.diameter), fixed=np.asarray(p.fixed))


@functools.cache
def dry_bed(size: str, dtype: str):
    """(scene, settled bed, seconds to build it) of a size, built once per process."""
    length, copies = SIZES[size]
    tic = time.perf_counter()
    scene, bed = settled_bed(length, copies, js.Numerics(dtype=dtype))
    return scene, bed, time.perf_counter() - tic


@functools.cache
def coupled_bed(size: str, dtype: str):
    """(dry scene, scene, bed with its fluid spun up for 2 time units, build seconds), once."""
    length, copies = SIZES[size]
    numerics = js.Numerics(dtype=dtype, fluid_every=10)
    tic = time.perf_counter()
    dry_scene, bed = settled_bed(length, copies, numerics)
    scene = js.presets.get("turbulent-bedload", theta=0.1, length=length)
    state = with_fluid(scene, numerics, bed, bed_surface(bed, length), relax=True)
    state = js.simulate(scene, state, 2.0, numerics, progress=False).state
    return dry_scene, scene, state, time.perf_counter() - tic


SALTATION_THETA = 0.1
SALTATION_SPINUP = 30.0
"""Time units of light-fluid spin-up before the saltation case is timed (its cloud forms)."""
COLLAPSE_TIME = 3.0
"""Time units the collapse case runs: the loose lattice's top row (≈ 4 d up) lands in ≈ 3."""


@functools.cache
def saltation_bed(size: str, dtype: str):
    """(scene, numerics, state in saltation after SALTATION_SPINUP, build seconds), once."""
    length, copies = SIZES[size]
    scene = js.presets.get("turbulent-saltation", theta=SALTATION_THETA, length=length)
    numerics = js.presets.numerics_for(scene, js.Numerics(dtype=dtype))
    tic = time.perf_counter()
    _, bed = settled_bed(length, copies, numerics)
    state = with_fluid(scene, numerics, bed, bed_surface(bed, length), relax=True)
    state = kick(state, fraction=0.05, speed=default_kick_speed(scene), seed=0)
    state = js.simulate(scene, state, SALTATION_SPINUP, numerics.light_fluid(), average=0,
                        progress=False).state
    return scene, numerics, state, time.perf_counter() - tic


def measure_case(case: str, size: str, dtype: str, steps: int, repeats: int, devices: int = 1,
                 kernel: str = "auto") -> dict:
    """The rate of "collapse" or "saltation" (module docstring): each repeat runs the same
    chunk from the same start."""
    length, _ = SIZES[size]
    if case == "collapse":
        scene = js.Scene(fluid=False, length=length)
        numerics = js.Numerics(dtype=dtype, devices=devices, kernel=kernel)
        tic = time.perf_counter()
        start = loose_bed(scene, numerics, seed=0)
        build, sums, extra = time.perf_counter() - tic, None, {}
    else:
        scene, numerics, start, build = saltation_bed(size, dtype)
        numerics = numerics.replace(devices=devices, kernel=kernel)
        sums = new_sums(scene, numerics, start)
        p = start.particles
        height = np.asarray(p.z)[~np.asarray(p.fixed)] - bed_surface(start, length)
        extra = dict(theta=SALTATION_THETA, spinup=SALTATION_SPINUP,
                     cloud_height_99=float(np.percentile(height, 99)),
                     cloud_height_max=float(height.max()), profile_every=numerics.profile_every)
    dt = jnp.asarray(time_step(scene, numerics, float(jnp.min(start.particles.diameter))), dtype)
    if case == "collapse":
        steps = int(round(COLLAPSE_TIME / float(dt)))
    arr, n = scene_arrays(scene, dtype), jnp.asarray(steps, jnp.int32)

    def chunk():
        out, *_ = run_chunk(arr, numerics, start, n, dt, None, sums)
        jax.block_until_ready(out)
        assert int(out.error) == 0, js.describe_error(int(out.error))
        return out

    tic = time.perf_counter()
    out = chunk()
    first_call = time.perf_counter() - tic
    walls = []
    for _ in range(repeats):
        tic = time.perf_counter()
        chunk()
        walls.append(time.perf_counter() - tic)
    count = start.particles.count
    rates = [count * steps / w for w in walls]
    rebuilds = int(out.contacts.n_rebuilds) - int(start.contacts.n_rebuilds)
    return dict(case=case, size=size, dtype=dtype, devices=devices, particles=count,
                kernel=resolve(kernel), length=length, steps=steps, dt=float(dt),
                stiffness=numerics.stiffness, particle_steps_per_second=statistics.median(rates),
                all_rates=rates, rebuilds_per_run=[rebuilds],
                rebuilds_per_1000_steps=1000.0 * rebuilds / steps,
                compile_seconds=first_call - statistics.median(walls), bed_build_seconds=build,
                neighbour_slots=start.contacts.capacity, window=start.contacts.window,
                program_memory_mib=program_memory_mib(arr, numerics, start, n, dt, sums),
                peak_rss_mib=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, **extra)


def measure(size: str, dtype: str, steps: int, repeats: int, devices: int = 1,
            kernel: str = "auto") -> dict:
    length, copies = SIZES[size]
    numerics = js.Numerics(dtype=dtype, devices=devices, kernel=kernel)
    scene, bed, build = dry_bed(size, dtype)
    state = shaken(scene, numerics, bed, seed=1)
    dt = jnp.asarray(time_step(scene, numerics, float(jnp.min(state.particles.diameter))), dtype)
    arr = scene_arrays(scene, dtype)
    n = jnp.asarray(steps, jnp.int32)

    tic = time.perf_counter()
    out, *_ = run_chunk(arr, numerics, state, n, dt)  # compiles, then runs the chunk once
    jax.block_until_ready(out)
    first_call = time.perf_counter() - tic
    rates, rebuilds = [], []
    for r in range(repeats):
        start = shaken(scene, numerics, bed, seed=2 + r)
        before = int(start.contacts.n_rebuilds)
        tic = time.perf_counter()
        out, *_ = run_chunk(arr, numerics, start, n, dt)
        jax.block_until_ready(out)
        elapsed = time.perf_counter() - tic
        assert int(out.error) == 0, js.state.describe_error(int(out.error))
        rates.append(state.particles.count * steps / elapsed)
        rebuilds.append(int(out.contacts.n_rebuilds) - before)
    compile_time = first_call - state.particles.count * steps / statistics.median(rates)
    return dict(size=size, dtype=dtype, devices=devices, particles=state.particles.count,
                kernel=resolve(kernel), length=length,
                program_memory_mib=program_memory_mib(arr, numerics, state, n, dt),
                steps=steps, dt=float(dt), particle_steps_per_second=statistics.median(rates),
                all_rates=rates, rebuilds_per_run=rebuilds, compile_seconds=compile_time,
                bed_build_seconds=build, neighbour_slots=state.contacts.capacity,
                window=state.contacts.window,
                peak_rss_mib=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)


def program_memory_mib(arr, numerics, state, n, dt, sums=None) -> float:
    """Device memory of the compiled chunk (XLA's arguments + outputs + temporaries, donated or
    aliased buffers counted once): the per-program peak, unlike the process's resident set."""
    compiled = run_chunk.lower(arr, numerics, state, n, dt, None, sums).compile().compiled
    m = compiled.memory_analysis()
    return (m.argument_size_in_bytes + m.output_size_in_bytes - m.alias_size_in_bytes
            + m.temp_size_in_bytes) / 2**20


def _interleaved(variants: dict, state, n, repeats: int):
    """Seconds per chunk of each variant {name: (scene arrays, numerics, state, dt, sums)}, timed
    in rounds that run every variant once (alternate rounds in reverse order), so that a drift
    of the host's speed falls on all of them alike; a variant's first call (compilation
    included) comes before the rounds. Returns ({name: [seconds per round]}, {name: seconds of
    its first call}, rebuilds in the first variant's chunk)."""
    def chunk(name):
        arr, numerics, start, dt, sums = variants[name]
        out, *_ = run_chunk(arr, numerics, start, n, dt, None, sums)
        jax.block_until_ready(out)
        assert int(out.error) == 0, js.state.describe_error(int(out.error))
        return out

    first_call, seconds, outs = {}, {name: [] for name in variants}, {}
    for name in variants:
        tic = time.perf_counter()
        outs[name] = chunk(name)
        first_call[name] = time.perf_counter() - tic
    first = outs[next(iter(variants))]
    rebuilds = int(first.contacts.n_rebuilds) - int(state.contacts.n_rebuilds)
    for r in range(repeats):
        for name in (list(variants) if r % 2 == 0 else list(variants)[::-1]):
            tic = time.perf_counter()
            chunk(name)
            seconds[name].append(time.perf_counter() - tic)
    return seconds, first_call, rebuilds


def measure_coupled(size: str, dtype: str, steps: int, repeats: int, devices: int = 1,
                    kernel: str = "auto") -> dict:
    """The coupled bed's rate, and the shares of the step that go to the fluid update (the same
    chunk with `fluid_every` beyond its end: the grains still feel the frozen fluid) and to the
    fluid's forces (the dry scene on the same bed), each the median over the rounds of the
    paired difference (`_interleaved`), and the cost of the profile sampling."""
    length, copies = SIZES[size]
    numerics = js.Numerics(dtype=dtype, fluid_every=10, devices=devices, kernel=kernel)
    dry_scene, scene, state, build = coupled_bed(size, dtype)
    dt = jnp.asarray(time_step(scene, numerics, float(jnp.min(state.particles.diameter))), dtype)
    n = jnp.asarray(steps, jnp.int32)
    arr = scene_arrays(scene, dtype)
    t, first_call, rebuilds = _interleaved({
        "coupled": (arr, numerics, state, dt, None),
        "frozen": (arr, numerics.replace(fluid_every=steps + 1), state, dt, None),
        "dry": (scene_arrays(dry_scene.replace(length=length), dtype), numerics,
                eqx.tree_at(lambda s: s.fluid, state, None), dt, None),
        "profiles": (arr, numerics, state, dt, new_sums(scene, numerics, state)),
    }, state, n, repeats)
    full, frozen, dry, profiles = (np.asarray(t[k]) for k in ("coupled", "frozen", "dry",
                                                              "profiles"))
    rates = state.particles.count * steps / full
    rate = float(np.median(rates))
    return dict(size=size, dtype=dtype, devices=devices, case="coupled",
                particles=state.particles.count, kernel=resolve(kernel),
                program_memory_mib=program_memory_mib(arr, numerics, state, n, dt),
                length=length, steps=steps, dt=float(dt), fluid_every=10,
                fluid_cells=state.fluid.grid.n_cells, particle_steps_per_second=rate,
                all_rates=rates.tolist(),
                frozen_fluid_particle_steps_per_second=float(
                    np.median(state.particles.count * steps / frozen)),
                dry_particle_steps_per_second=float(np.median(state.particles.count * steps / dry)),
                fluid_update_share=float(np.median((full - frozen) / full)),
                fluid_forces_share=float(np.median((frozen - dry) / full)),
                profiles_particle_steps_per_second=float(
                    np.median(state.particles.count * steps / profiles)),
                profiles_overhead=float(np.median(profiles / full - 1.0)),
                rebuilds_per_run=[rebuilds],
                compile_seconds=first_call["coupled"] - float(np.median(full)),
                bed_build_seconds=build, neighbour_slots=state.contacts.capacity,
                window=state.contacts.window,
                peak_rss_mib=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)


def measure_batch(members: int, length: float, copies: int, dtype: str, steps: int,
                  repeats: int, sequential: bool = True, kernel: str = "auto") -> dict:
    """A batch of `members` coupled beds as one vmapped chunk (js.sweep's program) against the
    same members run one after the other (unless not `sequential`). Members differ in Θ and in
    a velocity jitter, so their neighbour rebuilds fall at different steps (the batched while
    loop waits for the slowest member: the honest case); each starts from the column relaxed
    over the bed at the first member's Θ."""
    from jaxsed.batch import _batch_chunk, _stack

    numerics = js.Numerics(dtype=dtype, fluid_every=10, kernel=kernel)
    _, bed = settled_bed(length, copies, numerics)
    thetas = np.linspace(0.08, 0.15, members)
    states, scenes = [], []
    first = js.presets.get("turbulent-bedload", theta=float(thetas[0]), length=length)
    relaxed = with_fluid(first, numerics, bed, bed_surface(bed, length), relax=True)
    for i, theta in enumerate(thetas):
        scene = js.presets.get("turbulent-bedload", theta=float(theta), length=length)
        state = relaxed
        rng = np.random.default_rng(i)
        mobile = ~np.asarray(state.particles.fixed)
        jitter = np.where(mobile, rng.normal(0.0, 0.05, state.particles.count), 0.0)
        state = eqx.tree_at(lambda s: s.particles.vx, state,
                            state.particles.vx + jnp.asarray(jitter, state.particles.vx.dtype))
        states.append(state)
        scenes.append(scene_arrays(scene, dtype))
    dt = jnp.asarray(min(time_step(sc, numerics, float(jnp.min(bed.particles.diameter)))
                         for sc in scenes), dtype)
    n = jnp.asarray(steps, jnp.int32)
    batch_state, batch_scene = _stack(states), _stack(scenes)

    def batched():
        out, *_ = _batch_chunk(batch_scene, numerics, batch_state, n, dt, None, None, False)
        return jax.block_until_ready(out)

    def one_by_one():
        return [jax.block_until_ready(run_chunk(sc, numerics, st, n, dt)[0])
                for sc, st in zip(scenes, states)]

    timings = {}
    runs = (("batched", batched), ("sequential", one_by_one))[:2 if sequential else 1]
    for name, run in runs:
        tic = time.perf_counter()
        run()
        first = time.perf_counter() - tic
        walls = []
        for _ in range(repeats):
            tic = time.perf_counter()
            out = run()
            walls.append(time.perf_counter() - tic)
        timings[name] = (statistics.median(walls), first - statistics.median(walls))
        errors = [np.asarray(o.error) for o in (out if isinstance(out, list) else [out])]
        assert not any(np.any(e) for e in errors), (name, errors)
    work = members * bed.particles.count * steps
    loop = timings.get("sequential", (math.nan, math.nan))
    return dict(case="batch", dtype=dtype, members=members, particles=bed.particles.count,
                length=length, steps=steps, dt=float(dt), kernel=resolve(kernel),
                particle_steps_per_second=work / timings["batched"][0],
                sequential_particle_steps_per_second=work / loop[0],
                speedup=loop[0] / timings["batched"][0],
                compile_seconds=timings["batched"][1],
                sequential_compile_seconds=loop[1],
                rebuilds_per_run=[], neighbour_slots=bed.contacts.capacity,
                peak_rss_mib=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)


def cpu_model() -> str:
    """The CPU's model name with its family and model numbers (/proc/cpuinfo on Linux, where a
    virtual machine may name only the vendor; `platform.processor()` elsewhere, often empty):
    figures compare only on the same CPU."""
    try:
        fields = {}
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, value = line.partition(":")
            if not key.strip():
                break  # the first processor's block is enough
            fields.setdefault(key.strip(), value.strip())
        return (f"{fields['model name']} (family {fields.get('cpu family', '?')}, "
                f"model {fields.get('model', '?')})")
    except (OSError, KeyError):
        return platform.processor()


def machine() -> dict:
    return dict(platform=platform.platform(), processor=platform.processor(), cpu=cpu_model(),
                cpus=os.cpu_count(), python=platform.python_version(), jax=jax.__version__,
                jaxlib=jax.lib.__version__ if hasattr(jax, "lib") else None,
                jaxsed=js.__version__, device=str(jax.devices()[0]),
                xla_flags=os.environ.get("XLA_FLAGS", ""))


def results_path(out, prefix: str) -> Path:
    """`out`/<prefix>-<date>-<time>.json, the folder made if missing."""
    Path(out).mkdir(parents=True, exist_ok=True)
    return Path(out) / f"{prefix}-{datetime.datetime.now().strftime('%Y%m%d-%H%M%S')}.json"


def write_results(path: Path, **payload) -> Path:
    """`payload` with the machine and versions (`machine()`) as JSON at `path`."""
    path.write_text(json.dumps(dict(machine=machine(), **payload), indent=2))
    return path


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="small,large")
    parser.add_argument("--dtypes", default="float32,float64")
    parser.add_argument("--cases", default="dry,coupled")
    parser.add_argument("--steps", type=int, default=2000)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--members", type=int, default=8, help="batch case: members")
    parser.add_argument("--batch-length", type=float, default=157.5,
                        help="batch case: bed length per member (157.5 d ≈ 2 000 grains)")
    parser.add_argument("--devices", default="1",
                        help="comma-separated Numerics.devices to time (CPU: host devices)")
    parser.add_argument("--kernels", default="auto",
                        help="comma-separated Numerics.kernel to time (auto, native, xla)")
    parser.add_argument("--out", default=str(Path(__file__).parent / "results"))
    args = parser.parse_args()
    device_counts = [int(d) for d in args.devices.split(",")]
    if max(device_counts) > 1:
        host_devices(max(device_counts))
    results = []
    if "batch" in args.cases.split(","):
        for dtype in args.dtypes.split(","):
            r = measure_batch(args.members, args.batch_length, 4, dtype, args.steps,
                              args.repeats)
            results.append(r)
            print(f"batch   {args.members} x N={r['particles']} {dtype:8s} "
                  f"{r['particle_steps_per_second']:.3g} particle-steps/s batched, "
                  f"{r['sequential_particle_steps_per_second']:.3g} sequential "
                  f"(x{r['speedup']:.2f}); compile {r['compile_seconds']:.1f} s batched, "
                  f"{r['sequential_compile_seconds']:.1f} s single", flush=True)
    for case in [c for c in args.cases.split(",") if c != "batch"]:
        for size in args.sizes.split(","):
            for dtype, devices, kernel in [(t, d, k) for t in args.dtypes.split(",")
                                           for d in device_counts
                                           for k in args.kernels.split(",")]:
                if case in ("collapse", "saltation"):
                    r = measure_case(case, size, dtype, args.steps, args.repeats, devices,
                                     kernel)
                else:
                    run = measure if case == "dry" else measure_coupled
                    r = run(size, dtype, args.steps, args.repeats, devices, kernel)
                r.setdefault("case", case)
                r.setdefault("rebuilds_per_1000_steps",
                             1000.0 * statistics.mean(r["rebuilds_per_run"]) / r["steps"])
                results.append(r)
                extra = (f"  fluid update {100 * r['fluid_update_share']:.1f} %, fluid forces "
                         f"{100 * r['fluid_forces_share']:.1f} % of the step; profile "
                         f"sampling +{100 * r['profiles_overhead']:.1f} %"
                         if case == "coupled" else
                         f"  cloud 99 % below {r['cloud_height_99']:.1f} d (max "
                         f"{r['cloud_height_max']:.1f} d)" if case == "saltation" else "")
                print(f"{case:7s} {size:6s} {dtype:8s} devices {devices} {r['kernel']:6s} "
                      f"N={r['particles']:6d}  "
                      f"{r['particle_steps_per_second']:.3g} particle-steps/s  "
                      f"compile {r['compile_seconds']:.1f} s  rebuilds/1000 steps "
                      f"{r['rebuilds_per_1000_steps']:.1f}  slots {r['neighbour_slots']}  program "
                      f"{r['program_memory_mib']:.0f} MiB, peak RSS "
                      f"{r['peak_rss_mib']:.0f} MiB{extra}", flush=True)
    path = write_results(results_path(args.out, "throughput"), results=results)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
