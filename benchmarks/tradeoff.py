"""What each Numerics knob and physics switch costs and what error it brings (issue 7; a
benchmark, not a test).

    python benchmarks/tradeoff.py                      # both regimes, every knob (≈ 1 h, 2 cores)
    python benchmarks/tradeoff.py --regimes turbulent-bedload --knobs dt,stiffness
    python benchmarks/tradeoff.py --knobs presets --reference-from results/tradeoff-….json
    python benchmarks/tradeoff.py --quick                 # tiny sizes: checks that the script runs
    python benchmarks/tradeoff.py --plot results/tradeoff-….json

Protocol, per regime (turbulent bedload s = 2.65, Ga = 20, Θ = 0.15 ≈ 3 Θ_t; turbulent saltation
s = 2000, Ga = 5, Θ = 0.04), per seed (3 by default):
1. spin-up: the bed of `js.sweep` (settled, fluid relaxed at Θ, saltation kicked), `--spinup`
   time units with a light fluid then 1 unit with the model's inertia, in the default Numerics
   at the reference's contact stiffness (every stiffness is spun up at its own value: `spun_up`);
2. the reference continues from that state in float64 with Δt = t_c/100, k_n = 4 × 5000 and the
   fluid updated every step: `--settle` units to forget the change, then `--average` units
   averaged (in segments of `--segment`, for the averaging-time knob);
3. every variant changes one knob of the reference and runs the same settle + average from the
   same spun-up state. Its error is the mean over seeds of (variant − reference) for μ_b, Q, M
   (relative) and z_r (in d), with the standard error of those paired differences — the seeds
   share their start, so the pairing cancels most of the common noise; a difference within
   2 standard errors is not a measured bias. A variant of another stiffness starts from its own
   spin-up and is compared unpaired.
   The domain-length knob compares L = 50…400 d runs of the default Numerics (each spun up on
   its own bed) with the longest one, unpaired; the averaging-time knob gives the scatter of
   the reference's window means for windows of 1, 2, 4… segments.
Cost: particle-steps/s and wall seconds per simulated time unit of one warm run of 1 unit
(profile sampling on, compilation excluded), after the variant's runs, on the same machine.

Writes benchmarks/results/tradeoff-<regime>-<date>.json and docs/figures/tradeoff_<regime>.png.
"""

from __future__ import annotations

import argparse
import datetime
import json
import math
import time
from pathlib import Path

import jax
import numpy as np

import jaxsed as js
from jaxsed.batch import _batch_bagnold, _batch_profiles, _stack, member
from jaxsed.bed import cast
from jaxsed.scene import NUMERICS_PRESETS

from throughput import machine  # noqa: E402  (benchmarks/ is the working directory's sibling)

ROOT = Path(__file__).resolve().parent
METRICS = ("mu_b", "Q", "M", "z_r")
ABSOLUTE = {"z_r"}  # errors in d; the others relative to the reference
REGIMES = {
    "turbulent-bedload": dict(theta=0.15, length=100.0),
    "turbulent-saltation": dict(theta=0.04, length=100.0),
}
BASE = js.Numerics()  # the defaults the presets are measured against
REFERENCE = dict(dtype="float64", dt_fraction=100.0, stiffness=4 * BASE.stiffness, fluid_every=1)
# knob: [(label, Numerics changes, Scene changes)], each one knob away from the reference
KNOBS = {
    "dt": [("Δt = t_c/20", dict(dt_fraction=20.0), {}),
           ("Δt = t_c/50", dict(dt_fraction=50.0), {})],
    "stiffness": [("k_n × 1", dict(stiffness=BASE.stiffness), {}),
                  ("k_n × 16", dict(stiffness=16 * BASE.stiffness), {})],
    "fluid_every": [("fluid every 10", dict(fluid_every=10), {}),
                    ("fluid every 50", dict(fluid_every=50), {})],
    "precision": [("float32", dict(dtype="float32"), {})],
    "rotation": [("rotation off", {}, dict(rotation=False))],
    "added_mass": [("added mass off", {}, dict(added_mass=False))],
}
LENGTHS = (50.0, 100.0, 200.0, 400.0)


def spun_up(scene, seeds, args, stiffness: float):
    """Batched states after the spin-up (default Numerics at contact `stiffness`): `js.sweep`'s
    beds, light fluid for `args.spinup`, then one unit with the model's inertia. A bed spun up
    at one stiffness and run at another starts with overlaps of the wrong size: from ×1 to ×16
    the stored elastic energy (≈ 0.1 m̄ g̃ d per contact deep in the bed) is released at once
    and dilates the bed — measured +29 % Q over the following 12 units, an artefact. Each
    stiffness is therefore spun up at its own value."""
    res = js.sweep(scene, BASE.replace(stiffness=stiffness), seeds=seeds, spinup=args.spinup,
                   duration=1.0, save_every=1.0, progress=False)
    if np.any(res.status):
        raise RuntimeError(f"spin-up of {scene}: {res.problems()}")
    return res.state


def metrics(bag, i) -> dict:
    return {name: float(np.asarray(getattr(bag, name))[i]) for name in METRICS}


def run_variant(scene, numerics, initial, seeds, args, segments=1):
    """Settle, then average in `segments` equal windows. Returns ({metric: [per seed]} over all
    windows, [per window {metric: [per seed]}], seconds, last batched state, the problems
    `js.sweep` reported: a member whose transport died or went unstable is kept as a result)."""
    state = cast(initial, numerics)
    res = js.sweep(scene, numerics, seeds=seeds, duration=args.settle, save_every=1.0,
                   initial=state, progress=False)
    seconds, state, problems = res.wall_time, res.state, list(res.problems())
    window = args.average / segments
    windows, total = [], None
    for _ in range(segments):
        res = js.sweep(scene, numerics, seeds=seeds, duration=window, save_every=1.0,
                       initial=state, progress=False)
        seconds += res.wall_time
        problems += [p for p in res.problems() if p not in problems]  # dead or unstable: a result
        state = res.state
        windows.append(res.sums)
        total = res.sums if total is None else jax.tree.map(np.add, total, res.sums)
    scene_b = _stack([scene.replace(theta=float(scene.theta))] * len(seeds))
    per_window = [_batch_bagnold(_batch_profiles(s, scene_b), scene_b) for s in windows]
    whole = _batch_bagnold(_batch_profiles(total, scene_b), scene_b)
    values = {m: [metrics(whole, i)[m] for i in range(len(seeds))] for m in METRICS}
    windows = [{m: [metrics(b, i)[m] for i in range(len(seeds))] for m in METRICS}
               for b in per_window]
    return values, windows, seconds, state, problems


def cost(scene, numerics, state, probe) -> dict:
    """Particle-steps/s and wall seconds per time unit of a warm run of `probe` units."""
    start = cast(member(state, 0), numerics)
    js.simulate(scene, start, 0.25 * probe, numerics, progress=False)  # compiles
    sol = js.simulate(scene, start, probe, numerics, progress=False)
    return dict(particle_steps_per_second=sol.particle_steps_per_second,
                seconds_per_unit=sol.wall_time / probe, dt=sol.dt,
                particles=start.particles.count)


def paired_error(values, reference) -> dict:
    """Mean over seeds of (variant − reference) with the standard error of the differences."""
    out = {}
    for m in METRICS:
        v, r = np.asarray(values[m]), np.asarray(reference[m])
        d = v - r
        scale = 1.0 if m in ABSOLUTE else abs(np.mean(r))
        se = np.std(d, ddof=1) / math.sqrt(d.size) if d.size > 1 else float("nan")
        out[m] = dict(error=float(np.mean(d) / scale), error_se=float(se / scale),
                      mean=float(np.mean(v)), seed_std=float(np.std(v, ddof=1) / scale)
                      if v.size > 1 else float("nan"))
    return out


def unpaired_error(values, reference) -> dict:
    out = {}
    for m in METRICS:
        v, r = np.asarray(values[m]), np.asarray(reference[m])
        scale = 1.0 if m in ABSOLUTE else abs(np.mean(r))
        se = math.sqrt(np.var(v, ddof=1) / v.size + np.var(r, ddof=1) / r.size)
        out[m] = dict(error=float((np.mean(v) - np.mean(r)) / scale), error_se=float(se / scale),
                      mean=float(np.mean(v)), seed_std=float(np.std(v, ddof=1) / scale))
    return out


def averaging_scatter(windows, reference) -> list[dict]:
    """Scatter of window means (windows of 1, 2, 4… segments, every seed) around the mean of
    the whole reference: the error one average of that length carries."""
    rows, k = [], 1
    while k <= len(windows):
        groups = [windows[j:j + k] for j in range(0, len(windows) - k + 1, k)]
        row = {}
        for m in METRICS:
            # a k-segment window's value ≈ the mean of its segments' values (equal sample counts)
            means = np.concatenate([np.mean([g[m] for g in grp], axis=0) for grp in groups])
            scale = 1.0 if m in ABSOLUTE else abs(np.mean(reference[m]))
            row[m] = dict(error=0.0, error_se=float(np.std(means, ddof=1) / scale),
                          windows=int(means.size))
        rows.append(dict(k=k, metrics=row))
        k *= 2
    return rows


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--regimes", default=",".join(REGIMES))
    parser.add_argument("--knobs", default=",".join(list(KNOBS) + ["length", "averaging"]))
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--spinup", type=float, default=10.0)
    parser.add_argument("--settle", type=float, default=2.0)
    parser.add_argument("--average", type=float, default=10.0)
    parser.add_argument("--segment", type=float, default=2.5)
    parser.add_argument("--probe", type=float, default=1.0)
    parser.add_argument("--lengths", default=",".join(f"{x:g}" for x in LENGTHS))
    parser.add_argument("--skip", default="", help="variant labels to leave out, comma-separated")
    parser.add_argument("--presets", default=",".join(NUMERICS_PRESETS),
                        help="the Numerics presets the presets knob runs")
    parser.add_argument("--resume", default=None,
                        help="JSON of an earlier run of one regime: keep its reference and "
                             "variants, run the knobs it lacks, write back to it")
    parser.add_argument("--preset-costs", action="store_true",
                        help="with --resume: measure the cost of the reference and of each "
                             "Numerics preset alone on the machine (one seed)")
    parser.add_argument("--costs-only", action="store_true",
                        help="with --resume: measure every variant's cost again (alone on the "
                             "machine) without rerunning the errors")
    parser.add_argument("--quick", action="store_true", help="tiny sizes, to check the script")
    parser.add_argument("--plot", default=None, help="only redraw the figure of this JSON")
    parser.add_argument("--table", default=None,
                        help="only print the markdown table of these JSONs (comma-separated)")
    parser.add_argument("--out", default=str(ROOT / "results"))
    args = parser.parse_args()
    if args.plot:
        plot(json.loads(Path(args.plot).read_text()), Path(args.plot).stem)
        return
    if args.table:
        for name in args.table.split(","):
            print(table(json.loads(Path(name).read_text())))
        return
    if args.quick:
        args.spinup, args.settle, args.average, args.segment, args.probe = 0.2, 0.1, 0.2, 0.1, 0.1
        args.lengths = "10,20"
    if args.resume:
        earlier = json.loads(Path(args.resume).read_text())
        args.regimes = earlier["regime"]
        for name, value in earlier["protocol"].items():
            setattr(args, name, value)
    for regime in args.regimes.split(","):
        if args.resume:
            path, out = Path(args.resume), earlier
        else:
            stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
            path = Path(args.out) / (f"tradeoff-{regime}-{stamp}"
                                     f"{'-quick' if args.quick else ''}.json")
            out = None
        if args.preset_costs:
            measure_preset_costs(out, path, args)
        elif args.costs_only:
            measure_costs(out, path, args)
        else:
            run_regime(regime, out, path, args)
        plot(out if out is not None else json.loads(path.read_text()),
             path.stem if args.quick else f"tradeoff_{regime}")


def save(out: dict, path: Path):
    """Write the results so far (after every variant: a crash keeps what was measured)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(out, indent=1))
    tmp.replace(path)


def run_regime(regime: str, out: dict | None, path: Path, args):
    seeds = list(range(args.seeds)) if out is None else out["seeds"]
    setup = dict(REGIMES[regime]) if out is None else out["scene"]
    if args.quick:
        setup.update(length=10.0, bed_layers=3)
    scene = js.presets.get(regime, **setup)
    reference_numerics = BASE.replace(**REFERENCE)
    spin = {}

    def initial():  # the reference's spun-up states, built when a paired run first needs them
        if "states" not in spin:
            tic = time.perf_counter()
            spin["states"] = spun_up(scene, seeds, args, reference_numerics.stiffness)
            spin["seconds"] = time.perf_counter() - tic
        return spin["states"]

    segments = max(1, round(args.average / args.segment))
    windows = None
    if out is None:
        ref_values, windows, seconds, last, problems = run_variant(
            scene, reference_numerics, initial(), seeds, args, segments)
        ref_cost = cost(scene, reference_numerics, last, args.probe)
        out = dict(regime=regime, scene=setup, seeds=seeds, reference_numerics=REFERENCE,
                   protocol=dict(spinup=args.spinup, settle=args.settle, average=args.average,
                                 segment=args.segment, probe=args.probe),
                   spinup_seconds=spin["seconds"],
                   reference=dict(values=ref_values, cost=ref_cost, problems=problems,
                                  run_seconds=seconds), variants=[], machine=machine())
        save(out, path)
    ref_values, ref_cost = out["reference"]["values"], out["reference"]["cost"]
    print(f"{regime}: reference {ref_values} ({ref_cost['seconds_per_unit']:.2f} s/unit) "
          f"{out['reference'].get('problems') or ''}", flush=True)
    done = {(v["knob"], v["label"]) for v in out["variants"]}
    for knob in args.knobs.split(","):
        if knob in KNOBS:
            for label, num_changes, scene_changes in KNOBS[knob]:
                if ((knob == "added_mass" and float(scene.s) < 100) or (knob, label) in done
                        or label in args.skip.split(",")):
                    continue  # the issue asks for added mass off at s = 2000 only
                run_knob(out, knob, label, scene.replace(**scene_changes),
                         reference_numerics.replace(**num_changes), initial, seeds, args)
                save(out, path)
        elif knob == "presets":
            for name in args.presets.split(","):
                out["variants"] = [v for v in out["variants"]
                                   if (v["knob"], v["label"]) != ("presets", name)]
                run_knob(out, "presets", name, scene, js.Numerics.preset(name), initial,
                         seeds, args)
                save(out, path)
        elif knob == "length":
            if not any(v["knob"] == "length" for v in out["variants"]):
                windows = run_lengths(out, scene, seeds, args, segments)
                add_averaging(out, windows, segments, args, "default Numerics")
                save(out, path)
        elif knob == "averaging":
            if windows is not None:
                add_averaging(out, windows, segments, args, "reference")
                save(out, path)
        else:
            raise SystemExit(f"unknown knob {knob!r}")
    print(f"wrote {path}", flush=True)


def measure_preset_costs(out: dict, path: Path, args):
    """The warm cost of the reference and of every Numerics preset, one seed, nothing else
    running: the figures of the preset table."""
    scene = js.presets.get(out["regime"], **out["scene"])
    rows, states = {}, {}
    named = {"reference": BASE.replace(**REFERENCE)}
    named.update({name: js.Numerics.preset(name) for name in NUMERICS_PRESETS})
    for name, numerics in named.items():
        if numerics.stiffness not in states:
            states[numerics.stiffness] = spun_up(scene, [0], args, numerics.stiffness)
        rows[name] = cost(scene, numerics, states[numerics.stiffness], args.probe)
        print(f"  {name:10s} {rows[name]['seconds_per_unit']:.2f} s/unit "
              f"{rows[name]['particle_steps_per_second']:.3g} particle-steps/s", flush=True)
    out["preset_costs"] = dict(rows, machine=machine(), alone=True)
    save(out, path)


def measure_costs(out: dict, path: Path, args):
    """Every variant's warm cost again, from one seed's spun-up state (errors unchanged)."""
    scene = js.presets.get(out["regime"], **out["scene"])
    reference_numerics = BASE.replace(**REFERENCE)
    states = {}

    def start(sc, stiffness):  # one seed's spun-up state per (length, stiffness)
        key = (float(sc.length), float(stiffness))
        if key not in states:
            states[key] = spun_up(sc, [0], args, stiffness)
        return states[key]

    out["reference"]["cost"] = cost(scene, reference_numerics,
                                    start(scene, reference_numerics.stiffness), args.probe)
    options = {(k, label): (num, sc) for k, rows in KNOBS.items() for label, num, sc in rows}
    for v in out["variants"]:
        key = (v["knob"], v["label"])
        if key in options:
            num, sc = options[key]
            numerics = reference_numerics.replace(**num)
            v["cost"] = cost(scene.replace(**sc), numerics, start(scene, numerics.stiffness),
                             args.probe)
        elif v["knob"] == "presets":
            numerics = js.Numerics.preset(v["label"])
            v["cost"] = cost(scene, numerics, start(scene, numerics.stiffness), args.probe)
        elif v["knob"] == "length":
            sc = scene.replace(length=float(v["label"].split("=")[1].split()[0]))
            v["cost"] = cost(sc, BASE, start(sc, BASE.stiffness), args.probe)
        elif v["knob"] == "averaging":
            span = v["cost"]["seconds"] / v["cost"]["seconds_per_unit"]
            v["cost"] = dict(out["reference"]["cost"],
                             seconds=out["reference"]["cost"]["seconds_per_unit"] * span)
        v["cost"]["remeasured"] = True
        report(v)
        save(out, path)


def add_averaging(out, windows, segments, args, numerics_name):
    """The averaging-time rows from the windows of one run (the reference, or the default
    Numerics run at the regime's L when the reference's windows are not at hand)."""
    if windows is None or any(v["knob"] == "averaging" for v in out["variants"]):
        return
    base = next((v for v in out["variants"] if v["knob"] == "length"
                 and v["label"] == f"L = {out['scene']['length']:g} d"), None)
    cost_row = out["reference"]["cost"] if numerics_name == "reference" or base is None \
        else base["cost"]
    for row in averaging_scatter(windows, out["reference"]["values"]):
        span = row["k"] * args.average / segments
        out["variants"].append(dict(
            knob="averaging", label=f"average {span:g}", metrics=row["metrics"],
            numerics=numerics_name,
            cost=dict(cost_row, seconds=cost_row["seconds_per_unit"] * span)))


def run_knob(out, knob, label, scene, numerics, initial, seeds, args):
    """One variant from the reference's spun-up states (errors paired by seed), or from its own
    spin-up when its contact stiffness differs (errors unpaired)."""
    paired = numerics.stiffness == REFERENCE["stiffness"]
    initial = initial() if paired else spun_up(scene, seeds, args, numerics.stiffness)
    values, _, seconds, last, problems = run_variant(scene, numerics, initial, seeds, args)
    error = paired_error if paired else unpaired_error
    row = dict(knob=knob, label=label, metrics=error(values, out["reference"]["values"]),
               paired=paired, values=values, run_seconds=seconds, problems=problems,
               cost=cost(scene, numerics, last, args.probe))
    out["variants"].append(row)
    report(row)


def run_lengths(out, scene, seeds, args, segments):
    """Default Numerics at each L, each spun up on its own bed; errors against the longest.
    Returns the averaging windows of the run at the regime's own L."""
    rows, windows = [], None
    for length in [float(x) for x in args.lengths.split(",")]:
        sc = scene.replace(length=length)
        initial = spun_up(sc, seeds, args, BASE.stiffness)
        own = length == float(scene.length)
        values, parts, seconds, last, problems = run_variant(sc, BASE, initial, seeds, args,
                                                             segments if own else 1)
        windows = parts if own else windows
        rows.append(dict(knob="length", label=f"L = {length:g} d", values=values,
                         run_seconds=seconds, problems=problems,
                         cost=cost(sc, BASE, last, args.probe)))
    for row in rows:
        row["metrics"] = unpaired_error(row["values"], rows[-1]["values"])
        out["variants"].append(row)
        report(row)
    return windows


def report(row):
    errs = ", ".join(f"{m} {100 * e['error']:+.1f}±{100 * e['error_se']:.1f} %"
                     if m not in ABSOLUTE else f"{m} {e['error']:+.3f}±{e['error_se']:.3f} d"
                     for m, e in row["metrics"].items())
    print(f"  {row['knob']:11s} {row['label']:16s} {row['cost']['seconds_per_unit']:7.2f} s/unit "
          f"{row['cost']['particle_steps_per_second']:.3g} p-s/s | {errs} "
          f"{'; '.join(row.get('problems') or [])}", flush=True)


def table(out: dict) -> str:
    """benchmarks/RESULTS.md rows: cost and error ± standard error of every variant."""
    ref = out["reference"]
    head = (f"**{out['regime']}** (L = {out['scene']['length']:g} d, Θ = "
            f"{out['scene']['theta']:g}, {len(out['seeds'])} seeds; reference "
            + ", ".join(f"{m} = {np.mean(ref['values'][m]):.4g}" for m in METRICS)
            + f"; {ref['cost']['seconds_per_unit']:.2f} s per time unit)\n\n"
            "| knob | variant | s per unit | particle-steps/s | μ_b | Q | M | z_r (d) | notes |\n"
            "|---|---|---|---|---|---|---|---|---|")
    rows = []
    for v in out["variants"]:
        cells = []
        for m in METRICS:
            e = v["metrics"][m]
            if v["knob"] == "averaging":
                cells.append(f"± {e['error_se']:.3f}" if m in ABSOLUTE
                             else f"± {100 * e['error_se']:.1f} %")
            elif m in ABSOLUTE:
                cells.append(f"{e['error']:+.3f} ± {e['error_se']:.3f}")
            else:
                cells.append(f"{100 * e['error']:+.1f} ± {100 * e['error_se']:.1f} %")
        c = v["cost"]
        spent = (f"{c['seconds']:.1f} s per window" if v["knob"] == "averaging"
                 else f"{c['seconds_per_unit']:.2f}")
        notes = "; ".join(v.get("problems") or []) or ("unpaired" if v.get("paired") is False
                                                       or v["knob"] == "length" else "")
        if v["knob"] == "averaging":
            notes = f"scatter of one window ({v.get('numerics', 'reference')})"
        rows.append(f"| {v['knob']} | {v['label']} | {spent} | "
                    f"{c['particle_steps_per_second']:.3g} | " + " | ".join(cells)
                    + f" | {notes} |")
    return head + "\n" + "\n".join(rows) + "\n"


def plot(out: dict, stem: str):
    """|error| against wall seconds per time unit, one panel per metric, one colour per knob;
    bars are ±2 standard errors; the grey band is 2 standard errors of the reference's own
    seed mean (errors inside it are not resolved by this many seeds)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 2, figsize=(11, 8), constrained_layout=True)
    knobs = sorted({v["knob"] for v in out["variants"]})
    colours = dict(zip(knobs, plt.cm.tab10.colors))
    ref = out["reference"]["values"]
    for ax, m in zip(axes.flat, METRICS):
        r = np.asarray(ref[m], float)
        scale = 1.0 if m in ABSOLUTE else abs(np.mean(r))
        floor = 2 * np.std(r, ddof=1) / math.sqrt(r.size) / scale
        ax.axhspan(1e-4, floor, color="0.85", zorder=0)
        for v in out["variants"]:
            e = v["metrics"][m]
            averaging = v["knob"] == "averaging"
            x = v["cost"]["seconds"] if averaging else v["cost"]["seconds_per_unit"]
            y = max(e["error_se"] if averaging else abs(e["error"]), 1e-4)
            ax.errorbar(x, y, yerr=None if averaging else 2 * e["error_se"], fmt="o",
                        color=colours[v["knob"]], ms=5, capsize=2)
            ax.annotate(v["label"], (x, y), fontsize=6, xytext=(3, 3),
                        textcoords="offset points")
        ax.axvline(out["reference"]["cost"]["seconds_per_unit"], color="k", lw=0.8, ls=":")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("wall s per simulated time unit (averaging: s per window)")
        ax.set_ylabel(f"|error of {m}|" + (" (d)" if m in ABSOLUTE else " (relative)"))
    handles = [plt.Line2D([], [], marker="o", ls="", color=colours[k]) for k in knobs]
    fig.legend(handles, knobs, loc="outside right upper", fontsize=8)
    fig.suptitle(f"{out['regime']} (L = {out['scene']['length']:g} d, Θ = "
                 f"{out['scene']['theta']:g}, {len(out['seeds'])} seeds): error against cost\n"
                 "dotted: the reference's cost; grey: its 2σ noise floor; averaging: the scatter "
                 "of one window", fontsize=9)
    path = (ROOT.parent / "docs" / "figures" / f"{stem}.png") if not stem.endswith("quick") \
        else Path("/tmp") / f"{stem}.png"
    fig.savefig(path, dpi=110)
    print(f"wrote {path}", flush=True)


if __name__ == "__main__":
    main()
