"""The `jaxsed` command line (API.md Sec. 6).

    jaxsed presets
    jaxsed run [--preset NAME] [--s S --Ga GA --theta TH --e E --length L] [--spinup T]
               [--duration T --average T] [--dtype float32|float64] [--out DIR]

`run` builds and settles the bed of the scene, relaxes the fluid column over it, switches Θ on
(kicking a few surface grains for saltation, --kick), spins the transport up with a light fluid
(--spinup) and follows it, time-averaging the profiles, writing DIR/summary.json (with every
BagnoldInterface field), DIR/samples.npz, DIR/bed.png, DIR/profiles.npz and DIR/profiles.png.
Checkpoints and resuming are issue 5.
"""

from __future__ import annotations

import argparse
import datetime
import json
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
                             ("length", float, "periodic length in d (default 40)"),
                             ("bed-layers", float, "particles per unit length")):
        run.add_argument(f"--{name}", type=kind, default=None, help=text)
    run.add_argument("--spinup", type=float, default=10.0,
                     help="spin-up time before the run, with the fluid inertia scaled by 0.01 "
                          "so the column settles (Numerics.fluid_inertia); not averaged")
    run.add_argument("--duration", type=float, default=20.0, help="simulated time (sqrt(d/g̃))")
    run.add_argument("--average", type=float, default=None,
                     help="average the profiles over the last T time units (default: all)")
    run.add_argument("--save-every", type=float, default=0.5, help="sampling interval")
    run.add_argument("--kick", type=float, default=None,
                     help="upward kick (sqrt(g̃ d)) of 5 %% of the surface grains at t = 0 "
                          "(default 3 for saltation presets, s > 100, else 0)")
    run.add_argument("--dtype", default="float64", help="float32 or float64")
    run.add_argument("--seed", type=int, default=0)
    run.add_argument("--out", default=None, help="output folder (default runs/<time stamp>)")
    run.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    return parser


def _scene(args):
    import jaxsed as js

    overrides = {"s": args.s, "Ga": args.Ga, "theta": args.theta, "e": args.e,
                 "mu_c": args.mu_c, "length": 40.0 if args.length is None else args.length,
                 "bed_layers": args.bed_layers}
    overrides = {k: v for k, v in overrides.items() if v is not None}
    return js.presets.get(args.preset, **overrides)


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


def _run(args) -> int:
    import jax.numpy as jnp

    import jaxsed as js
    from jaxsed.bed import kick
    from jaxsed.fields import bed_surface, volume_fraction
    from jaxsed.plot import bed as plot_bed

    scene = _scene(args)
    numerics = js.Numerics(dtype=args.dtype)
    for option in ("spinup", "duration", "average"):
        value = getattr(args, option)
        if value is not None and not value >= 0:
            raise ValueError(f"--{option} {value}: allowed is a time >= 0")
    out = Path(args.out or Path("runs") / datetime.datetime.now().strftime("%Y%m%d-%H%M%S"))
    out.mkdir(parents=True, exist_ok=True)
    print(f"jaxsed run: preset {args.preset}: s={scene.s:g} Ga={scene.Ga:g} "
          f"theta={scene.theta:g} e={scene.e:g} L={scene.length:g} d, {numerics.dtype}")
    tic = time.perf_counter()
    state = js.init(scene, numerics, seed=args.seed)
    build = time.perf_counter() - tic
    p = state.particles
    print(f"bed: {p.count} grains ({int(jnp.sum(p.fixed))} glued) settled, fluid relaxed "
          f"({state.fluid.grid.n_cells} cells up to z = {state.fluid.grid.top:.0f} d) in "
          f"{build:.1f} s")
    speed = (3.0 if float(scene.s) > 100 else 0.0) if args.kick is None else args.kick
    if speed > 0:
        state = kick(state, fraction=0.05, speed=speed, seed=args.seed)
    progress = False if args.no_progress else None
    if args.spinup > 0:
        print(f"spin-up: {args.spinup:g} time units with the fluid inertia x 0.01")
        state = js.simulate(scene, state, args.spinup, numerics.replace(fluid_inertia=0.01),
                            save_every=args.save_every, progress=progress, average=0).state
    sol = js.simulate(scene, state, args.duration, numerics, save_every=args.save_every,
                      progress=progress, average=args.average)
    z, phi = (np.asarray(a) for a in volume_fraction(sol.state, scene.length))
    surface = bed_surface(sol.state, scene.length)
    interior = (z > 2.0) & (z < surface - 2.0)
    summary = dict(
        scene={k: getattr(scene, k) for k in scene.__dataclass_fields__},
        numerics={k: getattr(numerics, k) for k in numerics.__dataclass_fields__},
        versions=_versions(), particles=p.count, steps=sol.n_steps, dt=sol.dt,
        wall_time_s=sol.wall_time, bed_build_s=build,
        particle_steps_per_second=sol.particle_steps_per_second,
        final_kinetic_energy_per_grain=float(sol.samples["kinetic_energy"][-1]),
        Q_second_half=float(np.mean(sol.samples["Q"][len(sol.samples["Q"]) // 2:])),
        bottom_stress_second_half=float(np.mean(
            sol.samples["bottom_stress"][len(sol.samples["Q"]) // 2:])),
        max_overlap=float(np.max(sol.samples["max_overlap"])),
        neighbour_rebuilds=int(sol.samples["n_rebuilds"][-1]),
        bed_interior_phi=float(phi[interior].mean()) if interior.any() else None,
        bed_surface_z=surface, status=sol.status)
    if sol.profiles is not None:
        bag = js.bagnold(sol.profiles, scene)
        summary["bagnold"] = {name: float(getattr(bag, name)) for name in bag.__dataclass_fields__}
        summary["profile_samples"] = int(sol.profiles.n_samples)
        np.savez(out / "profiles.npz", **{name: np.asarray(getattr(sol.profiles, name))
                                          for name in sol.profiles.__dataclass_fields__})
        _save(js.plot.profiles(sol.profiles, bag), out / "profiles.png")
    (out / "summary.json").write_text(json.dumps(summary, indent=2, default=float))
    fluid_z, fluid_u = js.fluid_profile(sol.state)
    np.savez(out / "samples.npz", **sol.samples, z=z, phi=phi, fluid_z=fluid_z, fluid_u=fluid_u)
    _save(plot_bed(sol.state, scene.length, sol.samples), out / "bed.png")
    print(f"{sol.n_steps} steps in {sol.wall_time:.1f} s: "
          f"{sol.particle_steps_per_second:.3g} particle-steps/s; max overlap "
          f"{summary['max_overlap']:.4f} d; Q (second half) {summary['Q_second_half']:.4g} "
          f"rho_p d sqrt(g~ d); stress on the bottom {summary['bottom_stress_second_half']:.4g} "
          f"(theta = {float(scene.theta):g}); bed interior phi "
          f"{summary['bed_interior_phi'] or float('nan'):.3f}")
    if "bagnold" in summary:
        b = summary["bagnold"]
        print(f"Bagnold interface: z_r = {b['z_r']:.3f} d, mu_b = {b['mu_b']:.3f}, "
              f"Q = {b['Q']:.4g}, Q_r/Q = {b['Q_r_over_Q']:.3f}, M = {b['M']:.4g}, "
              f"phi(z_r) = {b['phi_r']:.3f}, tau_f(z_r) = {b['tau_f_r']:.4g} "
              f"({summary['profile_samples']} samples)")
    written = [out / name for name in ("summary.json", "samples.npz", "bed.png", "profiles.npz",
                                       "profiles.png") if (out / name).exists()]
    print("wrote " + ", ".join(str(w) for w in written))
    return 0


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    if args.command == "presets":
        import jaxsed as js

        for name in js.presets.names():
            print(js.presets.describe(name))
        return 0
    if args.dtype not in ("float32", "float64"):
        print(f"jaxsed: error: --dtype {args.dtype!r}: choose float32 or float64", file=sys.stderr)
        return 2
    try:
        return _run(args)
    except ValueError as error:
        print(f"jaxsed: error: {error}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
