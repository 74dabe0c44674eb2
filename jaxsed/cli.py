"""The `jaxsed` command line (API.md Sec. 6).

    jaxsed presets
    jaxsed run [--preset NAME] [--s S --Ga GA --theta TH --e E --length L] [--spinup T]
               [--duration T --average T] [--dtype float32|float64] [--out DIR] [--resume]
    jaxsed sweep --preset NAME --theta 0.05,0.1,0.2 [--e 0.9,0.5] [--seeds N] --out DIR
    jaxsed campaign SPEC --out DIR [--shard I/N] [--jobs N | --batch] [--commit] [--status]
                    [--park-every MIN] [--park]

`run` builds and settles the bed of the scene, relaxes the fluid column over it, switches Θ on
(kicking a few surface grains for saltation, --kick), spins the transport up with a light fluid
(--spinup) and follows it, time-averaging the profiles, writing DIR/summary.json (with every
BagnoldInterface field), DIR/samples.npz, DIR/bed.png, DIR/profiles.npz and DIR/profiles.png,
with checkpoints in DIR/checkpoints (--resume). `sweep` runs every (Θ, e, seed) as one vmapped
program (`js.sweep`), fits the threshold (`js.threshold`) and writes DIR/sweep.json (one entry
per run plus the fit) and DIR/sweep.png (the seed paper's Fig. 4 layout). `campaign` runs
every point of a spec to its steady state, one result file per point, resumable
(`jaxsed.campaign`), and pools the seeds into DIR/results.json; `--park` packs each started
point's newest checkpoint into DIR/parked/ (committed with --commit: the campaign resumes from
a fresh clone on another machine), `--park-every MIN` does so while the points run.
"""

from __future__ import annotations

import argparse
import datetime
import json
import math
import platform
import sys
import time
from pathlib import Path

import numpy as np

__all__ = ["main"]


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="jaxsed", description="DEM + RANS sediment transport")
    sub = parser.add_subparsers(dest="command", required=True)
    sub.add_parser("presets", help="list the named regimes")
    run = sub.add_parser("run", help="run a scene and write summary, samples and a plot")
    run.add_argument("--preset", default="turbulent-bedload", help="base scene (jaxsed presets)")
    for name, kind, text in (("s", float, "density ratio"), ("Ga", float, "Galileo number"),
                             ("theta", float, "Shields number"), ("e", float, "restitution"),
                             ("mu-c", float, "contact friction"),
                             ("length", float, "periodic length in d (default 160: on 80 the "
                                                "default scene's Q wanders by ±20 %% over the "
                                                "averaged phase and the verdict often fails)"),
                             ("bed-layers", float, "particles per unit length")):
        run.add_argument(f"--{name}", type=kind, default=None, help=text)
    for name, text in (("d", "grain diameter (m): with --rho-p, --rho-f, --nu and --u-star or "
                              "--tau, the scene comes from physical units (Scene.from_physical)"),
                       ("rho-p", "grain density (kg/m^3)"), ("rho-f", "fluid density (kg/m^3)"),
                       ("nu", "kinematic viscosity (m^2/s)"), ("g", "gravity (m/s^2, 9.81)"),
                       ("u-star", "shear velocity (m/s)"), ("tau", "fluid shear stress (Pa)")):
        run.add_argument(f"--{name}", type=float, default=None, help=text)
    _field_options(run)
    run.add_argument("--spinup", type=_spinup, default=None,
                     help="'auto' (default): spin up with the fluid inertia x 0.01 until the run "
                          "is steady (js.run_to_steady: bottom stress = theta within 2 %%, no "
                          "trend in Q, M, fluid momentum), then average with error bars; or a "
                          "fixed time T (not checked for steadiness; --resume works then)")
    run.add_argument("--max-spinup", type=float, default=300.0,
                     help="with --spinup auto: give up (and say 'not steady') after this time")
    run.add_argument("--window", type=float, default=5.0,
                     help="with --spinup auto: window of the steady-state tests and the "
                          "error bars' batches (time units)")
    run.add_argument("--windows", type=int, default=None,
                     help="with --spinup auto: windows the steady-state test spans "
                          "(default SteadyCriteria's)")
    run.add_argument("--average-inertia", type=float, default=0.01,
                     help="with --spinup auto: factor on the fluid inertia while averaging "
                          "(0.01, default: the spin-up's quasi-steady column, which carries theta "
                          "to the bed; 1: the model's, which lags a short bed's transport for "
                          "hundreds of time units: docs/model-notes.md 18)")
    run.add_argument("--quick", action="store_true",
                     help="a quick demo: --spinup 10 --duration 20 on the default scene, not "
                          "checked for steadiness (a draft, not a result)")
    run.add_argument("--duration", type=float, default=None,
                     help="simulated time after the spin-up (sqrt(d/g̃); default 50, 20 with "
                          "--quick); with --spinup auto all of it is averaged")
    run.add_argument("--average", type=float, default=None,
                     help="average the profiles over the last T time units (default: all)")
    run.add_argument("--save-every", type=float, default=0.5, help="sampling interval")
    run.add_argument("--kick", type=float, default=None,
                     help="upward kick (sqrt(g̃ d)) of 5 %% of the surface grains at t = 0 "
                          "(default 3 for saltation presets, s > 100, else 0)")
    run.add_argument("--dtype", default=None, help="float32 or float64 (default: the numerics "
                     "preset's, float64 but for fast)")
    run.add_argument("--checkpoint-every", type=float, default=5.0,
                     help="simulated time between checkpoints (DIR/checkpoints, atomic)")
    run.add_argument("--keep", type=int, default=3, help="checkpoints kept (the latest K)")
    run.add_argument("--resume", nargs="?", const=True, default=None, metavar="DIR",
                     help="continue the interrupted run in DIR (or in --out DIR) from its last "
                          "checkpoint; ends with the same result as an uninterrupted run")
    run.add_argument("--seed", type=int, default=0)
    run.add_argument("--out", default=None, help="output folder (default runs/<time stamp>)")
    _process_options(run)
    _sweep_parser(sub)
    campaign = sub.add_parser("campaign", help="run a spec's points to their steady states, "
                                               "resumably; writes DIR/points/… and results.json")
    campaign.add_argument("spec", help="the spec, TOML or JSON (jaxsed.campaign)")
    campaign.add_argument("--out", required=True, help="the campaign folder (rerun to resume)")
    campaign.add_argument("--shard", default="0/1", type=_shard,
                          help="I/N: run the points k with k mod N = I (a job array's index)")
    campaign.add_argument("--only", action="append", metavar="PATTERN", default=None,
                          help="run (or --status) only the points whose key matches this shell "
                               "pattern, e.g. 'viscous-saltation-e0.9/theta0.3-*' (repeat it: "
                               "the points run in the patterns' order, a queue)")
    campaign.add_argument("--jobs", type=int, default=None,
                          help="points run at once, one process each (default: one per core, "
                               "the most particle-steps per second the machine gives)")
    campaign.add_argument("--batch", action="store_true",
                          help="run each condition's points together as one vmapped program "
                               "in this process (an accelerator's way; js.run_to_steady_batch)")
    campaign.add_argument("--commit", action="store_true",
                          help="git-commit each point's files as they land (the folder must be "
                               "in a git repository; only those files are committed)")
    campaign.add_argument("--status", action="store_true",
                          help="run nothing: say which points are done, running, started (and "
                               "where their checkpoint is) or to run, and the time left")
    campaign.add_argument("--park", action="store_true",
                          help="run nothing: pack each started point's newest checkpoint into "
                               "DIR/parked/ (with --commit, commit it), so that a rerun on "
                               "another machine, from a fresh clone, resumes it there")
    campaign.add_argument("--park-every", type=_minutes, default=None, metavar="MIN",
                          help="while a point runs, park its newest checkpoint every MIN "
                               "minutes of its run (committed with --commit; default never)")
    campaign.add_argument("--no-compile-cache", action="store_true",
                          help="do not keep compiled programs in ~/.cache/jaxsed")
    return parser


def _spinup(text: str):
    if text == "auto":
        return text
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: give 'auto' or a time") from None


def _shard(text: str) -> tuple[int, int]:
    try:
        index, count = (int(v) for v in text.split("/"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: give I/N, e.g. 0/4") from None
    if not (count >= 1 and 0 <= index < count):
        raise argparse.ArgumentTypeError(f"{text!r}: allowed is 0 <= I < N")
    return index, count


def _minutes(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: give minutes, e.g. 60") from None
    if not value > 0:
        raise argparse.ArgumentTypeError(f"{text!r}: allowed is minutes > 0")
    return value


def _numbers(text: str) -> list[float]:
    try:
        values = [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"{text!r} is not a comma-separated list of numbers") from None
    if not values:
        raise argparse.ArgumentTypeError("an empty list")
    return values


def _sweep_parser(sub) -> None:
    sweep = sub.add_parser("sweep", help="run a batch of (theta, e, seed) as one program and fit "
                                         "the threshold; writes sweep.json and sweep.png")
    sweep.add_argument("--preset", default="turbulent-bedload", help="base scene")
    sweep.add_argument("--theta", type=_numbers, required=True,
                       help="Shields numbers, comma-separated (e.g. 0.05,0.1,0.2)")
    sweep.add_argument("--e", type=_numbers, default=None,
                       help="restitution coefficients, comma-separated (default: the preset's)")
    sweep.add_argument("--seeds", type=int, default=1, help="seeds per (theta, e): 0 … N-1")
    for name, text in (("s", "density ratio"), ("Ga", "Galileo number"),
                       ("mu-c", "contact friction"), ("length", "periodic length in d "
                                                                "(default 40)"),
                       ("bed-layers", "particles per unit length")):
        sweep.add_argument(f"--{name}", type=float, default=None, help=text)
    _field_options(sweep)
    sweep.add_argument("--spinup", type=float, default=10.0,
                       help="spin-up with the fluid inertia x 0.01, not averaged")
    sweep.add_argument("--duration", type=float, default=20.0, help="simulated time after it")
    sweep.add_argument("--average", type=float, default=None,
                       help="average over the last T time units (default: all of --duration)")
    sweep.add_argument("--save-every", type=float, default=1.0, help="sampling interval")
    sweep.add_argument("--dtype", default=None, help="float32 or float64 (default: the numerics "
                       "preset's, float64 but for fast)")
    sweep.add_argument("--out", default=None, help="output folder (default sweeps/<time>)")
    _process_options(sweep)


def _process_options(command) -> None:
    command.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    command.add_argument("--no-compile-cache", action="store_true",
                         help="compile every program afresh: by default compiled programs are "
                              "kept in $JAX_COMPILATION_CACHE_DIR or ~/.cache/jaxsed/xla-<cpu> "
                              "and a later run loads them (jaxsed.compile_cache)")


PHYSICAL = ("d", "rho_p", "rho_f", "nu", "g", "u_star", "tau")
RUN_LENGTH = 160.0
"""Default domain length of `jaxsed run` (d): on 160 d seeds 0 and 1 were steady through the
averaged phase; on 80 d seed 0's averaged Q drifted by ±20 % in two tries (2026-12-18,
benchmarks/RESULTS.md "Steady runs")."""
REPAIR_FIELDS = ("stiffness", "dt_fraction", "dt", "max_overlap")
"""Numerics fields a resumed run may change: the fixes a SimulationError asks for."""
SCENE_OPTIONS = ("s", "Ga", "theta", "e", "mu_c", "length", "bed_layers")
"""Scene fields with their own option above; every other field gets --scene-like flags below."""


def _boolean(text: str) -> bool:
    if text.lower() in ("1", "true", "yes", "on"):
        return True
    if text.lower() in ("0", "false", "no", "off"):
        return False
    raise argparse.ArgumentTypeError(f"{text!r} is not a boolean (true/false)")


def _field_options(run) -> None:
    """An option for every other Scene and Numerics field (`--k-t-ratio`, `--stiffness`, …),
    typed from its default; validation stays with Scene / Numerics."""
    import dataclasses

    from jaxsed.scene import NUMERICS_PRESETS, Numerics, Scene

    run.add_argument("--numerics-preset", choices=list(NUMERICS_PRESETS), default=None,
                     dest="preset_of_numerics",
                     help="speed/accuracy trade (Numerics.preset, default 'default'; cost and "
                          "error of each in benchmarks/RESULTS.md); --dtype and the Numerics "
                          "options below override its fields")
    for cls, prefix in ((Scene, "scene"), (Numerics, "numerics")):
        for field in dataclasses.fields(cls):
            if field.name in SCENE_OPTIONS + ("scales", "dtype"):
                continue
            default = field.default
            kind = (_boolean if isinstance(default, bool) else int if isinstance(default, int)
                    else str if isinstance(default, str) else float)
            run.add_argument(f"--{field.name.replace('_', '-')}", type=kind, default=None,
                             dest=f"{prefix}_{field.name}",
                             help=f"{cls.__name__}.{field.name} (default {default!r})")


def _numerics(args, js):
    """The Numerics of --numerics-preset with --dtype and the Numerics options applied."""
    dtype = {} if args.dtype is None else {"dtype": args.dtype}
    return js.Numerics.preset(args.preset_of_numerics or "default", **dtype,
                              **_given(args, "numerics"))


def _regime_numerics(args, js, scene):
    """`_numerics` with the stiffness and the skins the scene's flights need
    (`js.presets.numerics_for`), each unless given (--stiffness, --skin, --bed-skin)."""
    numerics = _numerics(args, js)
    given = _given(args, "numerics")
    raised = js.presets.numerics_for(scene, numerics)
    raised = raised.replace(**{k: getattr(numerics, k) for k in ("stiffness", "skin", "bed_skin")
                               if k in given})
    if raised.stiffness != numerics.stiffness:
        print(f"stiffness {raised.stiffness:.4g} (not {numerics.stiffness:g}): the fastest "
              f"impacts at theta = {float(scene.theta):g} overlap by "
              f"{js.presets.IMPACT_OVERLAP:g} d (js.presets.impact_stiffness; --stiffness K "
              f"sets it)")
    if raised.skin != numerics.skin:
        print(f"skin {raised.skin:g} (not {numerics.skin:g}): grains flying at the wind's "
              f"speed would rebuild the neighbour table every few steps "
              f"(js.presets.flight_skin; --skin S sets it)"
              + ("" if raised.bed_skin is None else
                 f"; grains at rest keep {raised.bed_skin:g} (--bed-skin B sets it)"))
    return raised


def _given(args, prefix: str) -> dict:
    """The Scene ("scene") or Numerics ("numerics") fields set on the command line."""
    start = prefix + "_"
    return {k[len(start):]: v for k, v in vars(args).items()
            if k.startswith(start) and v is not None}


def _scene(args):
    import jaxsed as js

    overrides = {"s": args.s, "Ga": args.Ga, "theta": args.theta, "e": args.e,
                 "mu_c": args.mu_c, "length": RUN_LENGTH if args.length is None else args.length,
                 "bed_layers": args.bed_layers}
    overrides = {k: v for k, v in overrides.items() if v is not None}
    overrides.update(_given(args, "scene"))
    physical = {k: getattr(args, k) for k in PHYSICAL if getattr(args, k) is not None}
    if not physical:
        return js.presets.get(args.preset, **overrides)
    clash = sorted({"s", "Ga", "theta"} & set(overrides))
    if clash:
        raise ValueError(f"--{clash[0]} cannot be combined with physical units (--d ...): "
                         "s, Ga and theta follow from them")
    missing = [k for k in ("d", "rho_p", "rho_f", "nu") if k not in physical]
    if missing:
        raise ValueError(f"--{missing[0].replace('_', '-')} is needed with physical units")
    base = js.presets.get(args.preset)
    overrides.setdefault("e", float(base.e))
    scene = js.Scene.from_physical(**physical, **overrides)
    print(f"from physical units: s = {float(scene.s):.4g}, Ga = {float(scene.Ga):.4g}, "
          f"theta = {float(scene.theta):.4g} (d = {scene.scales.d:g} m, sqrt(g~ d) = "
          f"{scene.scales.velocity:.4g} m/s, sqrt(d/g~) = {scene.scales.time:.4g} s)")
    return scene


def _json_fields(module) -> dict:
    from jaxsed.checkpoint import field_values

    return field_values(module)


def _versions() -> dict:
    import equinox
    import jax

    import jaxsed

    return dict(jaxsed=jaxsed.__version__, jax=jax.__version__, equinox=equinox.__version__,
                numpy=np.__version__, python=platform.python_version(),
                device=str(jax.devices()[0]), machine=platform.platform())


def _save(fig, path: Path):
    import matplotlib.pyplot as plt

    fig.savefig(path, dpi=120)
    plt.close(fig)


def _segments(length: float, every: float) -> list[tuple[float, float]]:
    """[a, b) pieces of a phase of `length` between two checkpoints."""
    count = max(1, math.ceil(length / every - 1e-9)) if length > 0 else 0
    return [(i * every, min((i + 1) * every, length)) for i in range(count)]


def _start(args, js):
    """A new run: (scene, numerics, state, schedule) with the bed built and kicked."""
    import jax.numpy as jnp

    from jaxsed.bed import default_kick_speed, kick

    scene = _scene(args)
    numerics = _regime_numerics(args, js, scene)
    for option in ("spinup", "duration", "average", "checkpoint_every", "max_spinup"):
        value = getattr(args, option)
        if value is not None and value != "auto" and not value >= 0:
            raise ValueError(f"--{option.replace('_', '-')} {value}: allowed is a time >= 0")
    if not args.checkpoint_every > 0:
        raise ValueError(f"--checkpoint-every {args.checkpoint_every}: allowed is a time > 0")
    print(f"jaxsed run: preset {args.preset}: s={scene.s:g} Ga={scene.Ga:g} "
          f"theta={scene.theta:g} e={scene.e:g} L={scene.length:g} d, {numerics.dtype}")
    tic = time.perf_counter()
    state = js.init(scene, numerics, seed=args.seed)
    build = time.perf_counter() - tic
    p = state.particles
    if state.fluid is None:
        raise ValueError("--fluid false: jaxsed run follows fluid-driven transport; use "
                         "js.simulate for dry scenes")
    print(f"bed: {p.count} grains ({int(jnp.sum(p.fixed))} glued) settled, fluid relaxed "
          f"({state.fluid.grid.n_cells} cells up to z = {state.fluid.grid.top:.0f} d) in "
          f"{build:.1f} s")
    speed = default_kick_speed(scene) if args.kick is None else args.kick
    if speed > 0:
        state = kick(state, fraction=0.05, speed=speed, seed=args.seed)
    schedule = dict(spinup=args.spinup, duration=args.duration,
                    average=args.duration if args.average is None else min(args.average,
                                                                            args.duration),
                    save_every=args.save_every, checkpoint_every=args.checkpoint_every,
                    segment=0, samples={}, build_s=build, wall_s=0.0, preset=args.preset)
    return scene, numerics, state, None, schedule


def _resume(args, js, out: Path):
    """The latest checkpoint of `out`; explicit scene options must match it."""
    from jaxsed.checkpoint import read_checkpoint
    from jaxsed.scene import EXECUTION_FIELDS, NUMERICS_PRESETS

    ckpt = read_checkpoint(out / "checkpoints")
    given = {"s": args.s, "Ga": args.Ga, "theta": args.theta, "e": args.e, "mu_c": args.mu_c,
             "length": args.length, "bed_layers": args.bed_layers}
    for name, value in given.items():
        if value is not None and float(getattr(ckpt.scene, name)) != value:
            raise ValueError(f"--resume: the run in {out} has {name} = "
                             f"{float(getattr(ckpt.scene, name)):g}, not {value:g}")
    changeable = EXECUTION_FIELDS + REPAIR_FIELDS
    numerics = ckpt.numerics.replace(**{name: value for name, value in
                                        _given(args, "numerics").items()
                                        if name in changeable})
    for name in REPAIR_FIELDS:
        if getattr(numerics, name) != getattr(ckpt.numerics, name):
            print(f"--resume: {name} = {getattr(numerics, name)!r} from here on (the run so far "
                  f"had {getattr(ckpt.numerics, name)!r})")
    for label, saved in (("scene", ckpt.scene), ("numerics", ckpt.numerics)):
        for name, value in _given(args, label).items():
            if label == "numerics" and name in changeable:
                continue
            if getattr(saved, name) != value:
                raise ValueError(f"--resume: the run in {out} has {name} = "
                                 f"{getattr(saved, name)!r}, not {value!r}")
    if args.dtype is not None and args.dtype != ckpt.numerics.dtype:
        raise ValueError(f"--resume: the run in {out} is {ckpt.numerics.dtype}, not {args.dtype}")
    if args.preset_of_numerics is not None:  # the preset's fields the options did not override
        wanted = _numerics(args, js)
        for name in NUMERICS_PRESETS[args.preset_of_numerics]:
            if getattr(ckpt.numerics, name) != getattr(wanted, name):
                raise ValueError(f"--resume: the run in {out} has {name} = "
                                 f"{getattr(ckpt.numerics, name)!r}, not the "
                                 f"{args.preset_of_numerics!r} preset's "
                                 f"{getattr(wanted, name)!r}")
    schedule = ckpt.extra
    print(f"jaxsed run: resuming {out} at t = {float(ckpt.state.t):.4g} "
          f"(checkpoint {schedule['segment']})")
    return ckpt.scene, numerics, ckpt.state, ckpt.sums, schedule


def _run(args) -> int:
    import jaxsed as js

    if args.quick:
        if args.spinup is not None or args.duration is not None:
            raise ValueError("--quick sets --spinup 10 --duration 20 itself")
        args.spinup, args.duration = 10.0, 20.0
    if args.resume is not None:
        if args.spinup == "auto":
            raise ValueError("--resume continues a fixed schedule (--spinup T); a run with "
                             "--spinup auto starts again from its bed")
        return _run_fixed(args, js)
    if args.duration is None:
        args.duration = 50.0
    if args.spinup in (None, "auto"):
        args.spinup = "auto"
        return _run_steady(args, js)
    return _run_fixed(args, js)


def _out_folder(args) -> Path:
    out = Path(args.out or Path("runs") / datetime.datetime.now().strftime("%Y%m%d-%H%M%S"))
    if (out / "checkpoints").exists():
        raise ValueError(f"--out {out} holds a run already: resume it with --resume {out} "
                         f"or choose another folder")
    return out


def _run_steady(args, js) -> int:
    """--spinup auto: `js.run_to_steady`, then the results with the verdict and error bars."""
    from jaxsed.steady import SteadyCriteria

    scene, numerics, state, _, schedule = _start(args, js)
    out = _out_folder(args)
    out.mkdir(parents=True, exist_ok=True)
    criteria = SteadyCriteria(window=args.window, max_time=args.max_spinup,
                              **({} if args.windows is None else {"windows": args.windows}))
    print(f"spin-up: fluid inertia x 0.01 until steady (windows of {criteria.window:g}, "
          f"tested over {criteria.span:g}; at most {criteria.max_time:g}), then "
          f"{args.duration:g} time units averaged")

    def report(phase, window, verdict):
        line = (f"  {phase} t = {window.t0:6.1f}-{window.t1:6.1f}: Q = {window.Q:.4g}, "
                f"M = {window.M:.4g}, bottom stress {window.bottom_stress / float(scene.theta):.3f}"
                f" theta")
        if verdict is not None and len(verdict.trends):
            line += f"; {verdict.reason}"
        print(line, flush=True)

    run = js.run_to_steady(scene, state, numerics, average=args.duration, criteria=criteria,
                           save_every=args.save_every, average_inertia=args.average_inertia,
                           progress=False if args.no_progress else None, on_window=report)
    schedule.update(spinup="auto", spinup_time=run.spinup_time, duration=run.averaged_time,
                    average=run.averaged_time, wall_s=run.wall_time)
    steady = run.summary()
    main = run.samples["phase"] == 1 if run.averaged_time > 0 else np.ones_like(
        run.samples["t"], bool)
    samples = dict(run.samples)
    extra = dict(steady=steady["steady"], bagnold_stderr=steady["bagnold_stderr"],
                 error_bars=dict(batches=run.batches, batch_length=run.batch_length,
                                 correlation_time_Q=run.correlation_time),
                 died_at=run.died_at)
    _write_results(args, js, out, scene, numerics, run.state, samples, main, run.sums,
                   schedule, extra, interface=run.bagnold)
    print(f"{'STEADY' if run.steady else 'NOT STEADY'}: {run.reason}")
    return 0


def _run_fixed(args, js) -> int:
    """--spinup T: the fixed schedule, checkpointed by segments (--resume)."""
    from jaxsed.checkpoint import Manager
    from jaxsed.scene import LIGHT_FLUID

    if args.resume is not None:
        out = Path(args.out if args.resume is True else args.resume)
        if args.resume is True and args.out is None:
            raise ValueError("--resume: name the run folder (--resume DIR or --out DIR)")
        scene, numerics, state, sums, schedule = _resume(args, js, out)
    else:
        scene, numerics, state, sums, schedule = _start(args, js)
        out = _out_folder(args)
    out.mkdir(parents=True, exist_ok=True)
    args.run_folder = out
    manager = Manager(out / "checkpoints", keep=args.keep)
    progress = False if args.no_progress else None
    light = numerics.light_fluid()
    pieces = ([("spinup", a, b) for a, b in _segments(schedule["spinup"],
                                                       schedule["checkpoint_every"])]
              + [("main", a, b) for a, b in _segments(schedule["duration"],
                                                     schedule["checkpoint_every"])])
    samples = {k: list(v) for k, v in schedule["samples"].items()}
    tic = time.perf_counter()
    try:
        for index in range(schedule["segment"], len(pieces)):
            phase, a, b = pieces[index]
            if phase == "spinup":
                if a == 0.0:
                    print(f"spin-up: {schedule['spinup']:g} time units with the fluid inertia "
                          f"x {LIGHT_FLUID:g} (fixed: not checked for steadiness)")
                sol = js.simulate(scene, state, b - a, light, save_every=schedule["save_every"],
                                  progress=progress, average=0)
            else:
                averaged = max(0.0, b - max(a, schedule["duration"] - schedule["average"]))
                sol = js.simulate(scene, state, b - a, numerics,
                                  save_every=schedule["save_every"], progress=progress,
                                  average=averaged, sums=sums)
                sums = sol.sums
                for name, values in sol.samples.items():
                    samples.setdefault(name, []).extend(float(v) for v in values)
            state = sol.state
            schedule.update(segment=index + 1, samples=samples,
                            wall_s=schedule["wall_s"] + time.perf_counter() - tic)
            tic = time.perf_counter()
            manager.save(index + 1, state, scene, numerics, sums, extra=schedule)
    except KeyboardInterrupt:
        print(f"\ninterrupted: the last checkpoint is {schedule['segment']} of {len(pieces)}; "
              f"continue with: jaxsed run --resume {out}", file=sys.stderr)
        return 130
    finally:
        manager.close()
    samples = {k: np.asarray(v) for k, v in samples.items()}
    main = np.ones_like(samples["t"], bool)
    _write_results(args, js, out, scene, numerics, state, samples, main, sums, schedule,
                   dict(steady=dict(reached=False, reason="fixed schedule: not tested "
                                                          "(--spinup auto tests it)")))
    print("not checked for steadiness (fixed --spinup): a draft, not a result")
    return 0


def _write_results(args, js, out, scene, numerics, state, samples, main, sums, schedule,
                   extra, interface=None) -> None:
    """summary.json (with `extra`), samples.npz, profiles.npz/png, bed.png, and the summary
    lines; `main` marks the samples after the spin-up; `interface` the Bagnold fields to report
    (a steady run's, whose z_r its batches chose; default `js.bagnold` of the profiles)."""
    from jaxsed.fields import bed_surface, volume_fraction
    from jaxsed.native import resolve
    from jaxsed.plot import bed as plot_bed
    from jaxsed.step import time_step

    p = state.particles
    prof = js.profiles(sums, scene) if sums is not None else None
    wall = schedule["wall_s"]
    dt = time_step(scene, numerics, float(np.min(np.asarray(p.diameter))))
    spun = schedule.get("spinup_time", schedule["spinup"])
    main_steps = int(round(schedule["duration"] / dt))
    all_steps = main_steps + int(round(spun / dt))
    rate = p.count * all_steps / max(wall, 1e-12)
    z, phi = (np.asarray(a) for a in volume_fraction(state, scene.length))
    surface = bed_surface(state, scene.length)
    interior = (z > 2.0) & (z < surface - 2.0)
    last = {k: v[main] for k, v in samples.items()}
    half = len(last["Q"]) // 2
    summary = dict(
        scene=_json_fields(scene), numerics=_json_fields(numerics),
        schedule={k: schedule.get(k) for k in ("preset", "spinup", "spinup_time", "duration",
                                                "average", "save_every", "checkpoint_every")},
        versions=_versions(), particles=p.count, steps=main_steps, dt=dt,
        kernel=resolve(numerics.kernel),
        wall_time_s=wall, bed_build_s=schedule["build_s"], particle_steps_per_second=rate,
        final_kinetic_energy_per_grain=float(samples["kinetic_energy"][-1]),
        Q_second_half=float(np.mean(last["Q"][half:])),
        bottom_stress_second_half=float(np.mean(last["bottom_stress"][half:])),
        max_overlap=float(np.max(samples["max_overlap"])),
        neighbour_rebuilds=int(samples["n_rebuilds"][-1]),
        bed_interior_phi=float(phi[interior].mean()) if interior.any() else None,
        bed_surface_z=surface, status=int(state.error), **extra)
    if prof is not None:
        bag = js.bagnold(prof, scene) if interface is None else interface
        summary["bagnold"] = {name: float(getattr(bag, name)) for name in bag.__dataclass_fields__}
        summary["profile_samples"] = int(prof.n_samples)
        if scene.scales is not None:
            summary["bagnold_si"] = scene.scales.bagnold_si(bag)
        np.savez(out / "profiles.npz", **{name: np.asarray(getattr(prof, name))
                                          for name in prof.__dataclass_fields__})
        _save(js.plot.profiles(prof, bag), out / "profiles.png")
    (out / "summary.json").write_text(json.dumps(summary, indent=2, default=float))
    fluid_z, fluid_u = js.fluid_profile(state)
    np.savez(out / "samples.npz", **samples, z=z, phi=phi, fluid_z=fluid_z, fluid_u=fluid_u)
    _save(plot_bed(state, scene.length, samples), out / "bed.png")
    print(f"{all_steps} steps (spin-up included) in {wall:.1f} s: {rate:.3g} particle-steps/s; "
          f"max overlap {summary['max_overlap']:.4f} d; Q (second half) "
          f"{summary['Q_second_half']:.4g} rho_p d sqrt(g~ d); stress on the bottom "
          f"{summary['bottom_stress_second_half']:.4g} (theta = {float(scene.theta):g}); bed "
          f"interior phi {summary['bed_interior_phi'] or float('nan'):.3f}")
    if "bagnold" in summary:
        b = summary["bagnold"]
        err = summary.get("bagnold_stderr") or {}

        def pm(name, fmt):
            value = fmt.format(b[name])
            e = err.get(name)
            return value if e is None or not math.isfinite(e) else f"{value} +- {e:.2g}"

        print(f"Bagnold interface: z_r = {pm('z_r', '{:.3f}')} d, mu_b = {pm('mu_b', '{:.3f}')}, "
              f"Q = {pm('Q', '{:.4g}')}, Q_r/Q = {pm('Q_r_over_Q', '{:.3f}')}, "
              f"M = {pm('M', '{:.4g}')}, phi(z_r) = {pm('phi_r', '{:.3f}')}, "
              f"tau_f(z_r) = {pm('tau_f_r', '{:.4g}')} ({summary['profile_samples']} samples"
              + (f", error bars from {summary['error_bars']['batches']} batches of "
                 f"{summary['error_bars']['batch_length']:g}" if "error_bars" in summary
                 else "") + ")")
        if "bagnold_si" in summary:
            si = summary["bagnold_si"]
            print(f"in SI: z_r = {si['z_r']:.4g} m, Q = {si['Q']:.4g} kg/(m s), M = "
                  f"{si['M']:.4g} kg/m^2, vx_bar = {si['vx_bar']:.4g} m/s, tau_f(z_r) = "
                  f"{si['tau_f_r']:.4g} Pa")
    written = [out / name for name in ("summary.json", "samples.npz", "bed.png", "profiles.npz",
                                       "profiles.png") if (out / name).exists()]
    print("wrote " + ", ".join(str(w) for w in written))


def _sweep(args) -> int:
    import jaxsed as js

    if args.seeds < 1:
        raise ValueError(f"--seeds {args.seeds}: allowed is an integer >= 1")
    overrides = {"s": args.s, "Ga": args.Ga, "mu_c": args.mu_c,
                 "length": 40.0 if args.length is None else args.length,
                 "bed_layers": args.bed_layers}
    overrides = {k: v for k, v in overrides.items() if v is not None}
    overrides.update(_given(args, "scene"))
    scene = js.presets.get(args.preset, **overrides)
    numerics = _regime_numerics(args, js, scene.replace(theta=max(args.theta)))
    out = Path(args.out or Path("sweeps") / datetime.datetime.now().strftime("%Y%m%d-%H%M%S"))
    out.mkdir(parents=True, exist_ok=True)
    print(f"jaxsed sweep: preset {args.preset}: s={scene.s:g} Ga={scene.Ga:g} "
          f"L={scene.length:g} d, theta {args.theta}, e {args.e or [float(scene.e)]}, "
          f"{args.seeds} seed(s), {numerics.dtype}")
    res = js.sweep(scene, numerics, theta=args.theta, e=args.e, seeds=range(args.seeds),
                   spinup=args.spinup, duration=args.duration, average=args.average,
                   save_every=args.save_every, progress=False if args.no_progress else None)
    fields = list(js.BagnoldInterface.__dataclass_fields__)
    runs = [dict(theta=float(res.params["theta"][i]), e=float(res.params["e"][i]),
                 seed=int(res.params["seed"][i]), status=int(res.status[i]),
                 alive=bool(res.alive[i]),
                 bagnold={f: float(np.asarray(getattr(res.bagnold, f))[i]) for f in fields})
            for i in range(res.size)]
    try:
        fit = js.threshold(res)
        threshold = fit.to_dict()
    except ValueError as error:
        fit, threshold = None, {"error": str(error)}
    summary = dict(scene=_json_fields(scene), numerics=_json_fields(res.numerics),
                   schedule=dict(spinup=args.spinup, duration=args.duration,
                                 average=args.average, save_every=args.save_every),
                   versions=_versions(), devices=res.devices, wall_time_s=res.wall_time,
                   particle_steps_per_second=res.particle_steps_per_second,
                   runs=runs, threshold=threshold, problems=res.problems())
    (out / "sweep.json").write_text(json.dumps(summary, indent=2, default=float))
    _save(js.plot.sweep(res, fit), out / "sweep.png")
    for run in runs:
        b = run["bagnold"]
        print(f"theta {run['theta']:g} e {run['e']:g} seed {run['seed']}: M = {b['M']:.4g}, "
              f"mu_b = {b['mu_b']:.3f}, Q_r/Q = {b['Q_r_over_Q']:.3f}, status {run['status']}"
              f"{'' if run['alive'] else ' (transport died)'}")
    if fit is not None:
        print(f"threshold: theta_t = {fit.theta_t:.4g} +- {fit.theta_t_err:.2g}, slope "
              f"{fit.slope:.3g} +- {fit.slope_err:.2g} (errors from {fit.errors_from})")
    else:
        print(f"threshold: not fitted: {threshold['error']}")
    print(f"{res.size} runs in {res.wall_time:.1f} s ({res.particle_steps_per_second:.3g} "
          f"particle-steps/s on {res.devices} device(s)); wrote {out / 'sweep.json'}, "
          f"{out / 'sweep.png'}")
    return 0


def _campaign_status(campaign, spec, args) -> int:
    every = campaign.status(spec, args.out, shard=args.shard)  # the paces: all the shard's
    if args.only is None:
        rows = every
    else:  # the chosen points' rows, in `--only`'s order (the checkpoints are read once)
        by_key = {row["key"]: row for row in every}
        rows = [by_key[p.key] for p in campaign.select(campaign.shard_points(spec, args.shard),
                                                       args.only)]
    # per condition: seconds per unit of load × time (load = L/Δt, campaign.point_load) of its
    # latest finished point (the code's pace now: older points ran slower code), and the mean
    # run time of all its finished ones; else its started points' pace. Where some of a
    # condition's finished points share the row's domain length, only those (viscous
    # saltation's 800 d stages run shorter and thinner than its 1 181 d ones)
    finished: dict = {}
    started: dict = {}
    for row in every:
        condition = row["key"].split("/")[0]
        if row["state"] == "done" and row["t"]:
            finished.setdefault(condition, []).append(row)
        elif row["state"] != "done" and row["t"]:
            started.setdefault(condition, []).append(row["wall_s"] / (row["t"] * row["load"]))

    def finished_like(row) -> list:
        done = finished[row["key"].split("/")[0]]
        same = [r for r in done if r.get("length") == row.get("length")]
        return same or done
    jobs = campaign.default_jobs() if args.jobs is None else args.jobs
    cores = campaign.default_jobs()

    def timed(run) -> bool:
        return bool(run.get("cpu_s")) and run["wall_s"] > 0

    def at_once(run) -> float:
        """How many points like `run` (a finished one) run at once at `jobs`: as many as the
        cores hold, by the cores one of them kept busy (CPU / wall time: 1.8 of 2 for a
        1 181 d saltation point alone, where a second adds nothing, benchmarks/RESULTS.md;
        ≈ 1 for a 300 d bed or a point that shared the cores, whose pace then is the shared one).
        A run without its CPU time (files before 2026-12-21) is taken to keep busy what the
        latest timed run on its domain length did (1 if none did)."""
        if not timed(run):
            alike = [r for r in every if r["state"] == "done" and timed(r)
                     and r.get("length") == run.get("length")]
            run = max(alike, key=lambda r: r.get("finished") or "") if alike else None
        busy = 1.0 if run is None else min(max(run["cpu_s"] / run["wall_s"], 1.0), cores)
        return max(1.0, min(jobs, cores / busy))

    left, bound, paced, untimed = 0.0, 0.0, 0, 0
    for row in rows:
        where = "" if row["t"] is None else f" at t = {row['t']:.4g}"
        extra = ""
        condition = row["key"].split("/")[0]
        if row["state"] == "done":
            extra = " " + campaign.outcome(row["steady"], row["died_at"])
        elif condition in finished:
            done = finished_like(row)
            latest = max(done, key=lambda r: r.get("finished") or "")
            pace = latest["wall_s"] / (latest["t"] * latest["load"])
            typical = sum(r["t"] for r in done) / len(done)
            share = max(0.0, pace * typical * row["load"] - row["wall_s"])
            left += share / at_once(latest)
            extra = f", ≈ {share / 3600:.1f} h left"
        elif condition in started:  # none finished: its started ones' pace, to the longest run
            pace = sum(started[condition]) / len(started[condition])
            share = max(0.0, pace * row["longest"] * row["load"] - row["wall_s"])
            bound += share / jobs
            paced += 1
            extra = f", ≤ {share / 3600:.1f} h left"
        else:
            untimed += 1
        print(f"  {row['key']}: {row['state']}{where}{extra} ({row['wall_s'] / 60:.0f} min, "
              f"{row['averaged']:.0f} averaged)")
    counts = {s: sum(r["state"] == s for r in rows) for s in ("done", "running", "started",
                                                              "parked", "to run")}
    if not counts["parked"]:  # a fresh clone's state: named where there is one
        del counts["parked"]
    estimate = (f"≈ {left / 3600:.1f} h left at {jobs} at a time (each point as long as "
                "its condition's finished ones at the pace of the latest, scaled by its grains "
                "and steps per time unit; as many at once as the cores hold by the cores the "
                "latest kept busy)")
    if paced:
        estimate += (f", and ≤ {bound / 3600:.1f} h for {paced} point(s) of conditions "
                     "with none finished (at their started points' pace, each to its longest "
                     "run: spin-up bound + average)")
    if untimed:
        estimate += f", and {untimed} point(s) of conditions with none started to time them"
    print(f"campaign {spec.name!r}, shard {args.shard[0]}/{args.shard[1]}: "
          + ", ".join(f"{n} {s}" for s, n in counts.items()) + f"; {estimate}")
    return 0


def _campaign(args) -> int:
    from jaxsed import campaign

    if args.status:
        try:
            return _campaign_status(campaign, campaign.load_spec(args.spec), args)
        except (ValueError, FileNotFoundError) as error:
            print(f"jaxsed: error: {error}", file=sys.stderr)
            return 2
    if args.park:
        try:
            spec = campaign.load_spec(args.spec)
        except (ValueError, FileNotFoundError) as error:
            print(f"jaxsed: error: {error}", file=sys.stderr)
            return 2
        rows = campaign.park_started(spec, args.out, shard=args.shard, only=args.only,
                                     commit=args.commit)
        print(f"campaign {spec.name!r}: parked {len(rows)} started point(s), "
              f"{sum(r['bytes'] for r in rows) / 1e6:.1f} MB"
              + (f", {sum(r['committed'] for r in rows)} committed" if args.commit else ""))
        return 0 if all(r["committed"] for r in rows) or not args.commit else 1
    failed = None
    try:
        spec = campaign.load_spec(args.spec)
        jobs = ((1 if args.batch else campaign.default_jobs()) if args.jobs is None
                else args.jobs)
        results = campaign.run_campaign(
            spec, args.out, shard=args.shard, jobs=jobs, batch=args.batch,
            on_point=(lambda r: campaign.commit_point(args.out, r)) if args.commit else None,
            only=args.only, commit_parked=args.commit,
            park_every=None if args.park_every is None else args.park_every * 60.0)
    except (ValueError, FileNotFoundError) as error:
        print(f"jaxsed: error: {error}", file=sys.stderr)
        return 2
    except campaign.CampaignError as error:
        failed = error
        results = [json.loads(p.read_text()) for p in sorted(
            (Path(args.out) / "points").glob("*/*.json"))]
    pooled = campaign.collect(args.out)
    steady = sum(r["steady"]["reached"] for r in results)
    print(f"campaign {spec.name!r}: {len(results)} points in this shard, {steady} steady; "
          f"wrote {Path(args.out) / 'results.json'}")
    for cond in pooled["conditions"]:
        for row in cond["points"]:
            print(f"  {cond['condition']} theta {row['theta']:g}: M = {row['M']:.4g} +- "
                  f"{row['M_err']:.2g}, mu_b = {row['mu_b']:.3f} +- {row['mu_b_err']:.2g}, "
                  f"Q = {row['Q']:.4g} +- {row['Q_err']:.2g} (seeds {row['seeds']}"
                  f"{'' if row['steady'] else ', NOT all steady'})")
    if failed is not None:
        print(f"jaxsed campaign: {failed} — rerun the same command to resume them",
              file=sys.stderr)
        return 1
    return 0


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    if args.command == "presets":
        import jaxsed as js

        for name in js.presets.names():
            print(js.presets.describe(name))
        return 0
    if getattr(args, "dtype", None) not in (None, "float32", "float64"):
        print(f"jaxsed: error: --dtype {args.dtype!r}: choose float32 or float64", file=sys.stderr)
        return 2
    if not args.no_compile_cache:
        from jaxsed import compile_cache

        compile_cache.enable()
    devices = getattr(args, "numerics_devices", None)
    if devices is not None and devices > 1:  # host devices on CPU, before JAX starts
        from jaxsed.sharding import host_devices

        try:
            host_devices(devices)
        except RuntimeError as error:
            print(f"jaxsed: error: --devices {devices}: {error}", file=sys.stderr)
            return 2
    if args.command == "campaign":
        return _campaign(args)
    from jaxsed.driver import SimulationError

    try:
        return _sweep(args) if args.command == "sweep" else _run(args)
    except ValueError as error:
        print(f"jaxsed: error: {error}", file=sys.stderr)
        return 2
    except SimulationError as error:
        print(f"jaxsed: the run stopped: {error}\n{_fix(error, args, argv)}", file=sys.stderr)
        return 3


def _fix(error, args, argv) -> str:
    """The command that reruns (or, for a checkpointed fixed schedule, resumes) the stopped
    run with the numerics its error asks for."""
    from jaxsed.scene import Numerics
    from jaxsed.state import ErrorCode

    words = list(sys.argv[1:] if argv is None else argv)
    if error.code & (ErrorCode.OVERLAP | ErrorCode.BELOW_WALL):
        name = "stiffness"
        value = 4.0 * (getattr(args, "numerics_stiffness", None) or Numerics().stiffness)
    else:
        name = "dt-fraction"
        value = 2.0 * (getattr(args, "numerics_dt_fraction", None) or Numerics().dt_fraction)
    option = f"--{name}"
    for i, word in enumerate(words):  # drop the old value of the option
        if word == option:
            del words[i:i + 2]
            break
        if word.startswith(option + "="):
            del words[i]
            break
    out = getattr(args, "run_folder", None)
    if out is not None and (Path(out) / "checkpoints").exists() and args.spinup != "auto":
        return f"resume with the fix: jaxsed run --resume {out} {option} {value:g}"
    return "rerun with the fix: jaxsed " + " ".join(words + [option, f"{value:g}"])


if __name__ == "__main__":
    sys.exit(main())
