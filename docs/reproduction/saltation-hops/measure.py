"""Hop lengths of saltation (turbulent: s = 2000, Ga = 5; viscous: Ga = 0.5), to size the
campaign's domain (issue 27).

Each stage: the preset's bed on `--length`, spun up to its steady state (`js.run_to_steady`,
averaging 20 units for z_r), then every mobile grain recorded every 0.02 units for `--record`
units and its flights measured (jaxsed/hops.py) above two levels: z_r, and 1 d above the bed
surface (the highest bin at φ ≥ BED_PHI) — in a dilute cloud a short average can put z_r in
the cloud (docs/model-notes.md 22). Writes theta<Θ>-L<L>.json here (viscous-saltation-… for
that preset).

    python docs/reproduction/saltation-hops/measure.py --theta 0.03 0.1 --length 100
    python docs/reproduction/saltation-hops/measure.py --preset viscous-saltation --theta 0.2 \
        --length 200 --record 30
"""

import argparse
import json
from pathlib import Path

import numpy as np

import jaxsed as js
from jaxsed.bed import default_kick_speed
from jaxsed.hops import hop_statistics, record_trajectories
from jaxsed.presets import numerics_for
from jaxsed.scene import LIGHT_FLUID

HERE = Path(__file__).resolve().parent
BED_PHI = 0.3
"""φ at the bed surface: about half the random packing's 0.58."""


def measure(theta: float, length: float, record: float, seed: int = 0,
            max_spinup: float = 300.0, preset: str = "turbulent-saltation") -> dict:
    scene = js.presets.get(preset, theta=theta, length=length)
    numerics = numerics_for(scene, js.Numerics(dtype="float32"))
    state = js.kick(js.init(scene, numerics, seed=seed), fraction=0.05,
                    speed=default_kick_speed(scene), seed=seed)
    run = js.run_to_steady(scene, state, numerics, average=20.0,
                           criteria=js.SteadyCriteria(max_time=max_spinup), progress=False)
    if run.died_at is not None:  # no cloud to measure
        return dict(preset=preset, theta=theta, length=length, seed=seed, steady=False,
                    reason=run.reason,
                    died_at=float(run.died_at), particles=int(run.state.particles.count))
    light = numerics.light_fluid(LIGHT_FLUID)
    interface = run.bagnold
    if interface is None:  # not steady: z_r from a 20-unit average all the same
        sol = js.simulate(scene, run.state, 20.0, light, progress=False)
        run_state, interface, prof = sol.state, js.bagnold(sol.profiles, scene), sol.profiles
    else:
        run_state, prof = run.state, run.profiles(scene)
    z_r = float(interface.z_r)
    # the bed surface: the highest bin still at half the random packing's φ
    z, phi = np.asarray(prof.z), np.asarray(prof.phi)
    surface = float(z[phi >= BED_PHI].max())
    traj = record_trajectories(scene, run_state, record, light, every=0.02)
    levels = {"z_r": z_r, "surface + 1": surface + 1.0}
    return dict(preset=preset, theta=theta, length=length, seed=seed, steady=bool(run.steady),
                reason=run.reason, t_steady_from=float(run.spinup_time), z_r=z_r,
                bed_surface=surface, Q=float(interface.Q), M=float(interface.M),
                hops={name: hop_statistics(traj, level).summary()
                      for name, level in levels.items()},
                particles=int(run_state.particles.count))


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--theta", type=float, nargs="+", default=[0.03, 0.1])
    parser.add_argument("--length", type=float, default=100.0)
    parser.add_argument("--record", type=float, default=40.0)
    parser.add_argument("--max-spinup", type=float, default=300.0)
    parser.add_argument("--preset", default="turbulent-saltation",
                        choices=["turbulent-saltation", "viscous-saltation"])
    parser.add_argument("--out", type=Path, default=HERE)
    args = parser.parse_args()
    prefix = "" if args.preset == "turbulent-saltation" else args.preset + "-"
    for theta in args.theta:
        result = measure(theta, args.length, args.record, max_spinup=args.max_spinup,
                         preset=args.preset)
        path = args.out / f"{prefix}theta{theta:g}-L{args.length:g}.json"
        path.write_text(json.dumps(result, indent=1))
        print(json.dumps(result, indent=1), flush=True)


if __name__ == "__main__":
    main()
