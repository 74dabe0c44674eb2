"""How far a gradient through the simulation can be trusted (a measurement, not a test).

    python benchmarks/gradient_horizon.py [--length 10] [--seeds 3] [--of Q]   # then --of M

(--of M failed on 2026-12-14 (3df42c4) with LLVM "Cannot allocate memory": each compiled M gradient
program holds ≈ 10 000 memory mappings and the seeds had one program each, 3 seeds × 4 horizons
past vm.max_map_count = 65 530. Since the seeds share their shapes (one program per horizon)
it runs: 26 600 mappings at the end, 2026-12-15, docs/figures/gradient_horizon_M_vertex.json.
On this 10 d bed the finite difference of M is dominated by jumps of the detected z_r — σ of the FD
3.06 at 1 unit against |AD| 0.07 — so "agree" there is vacuous, not a trusted horizon.)

For each horizon, the seeds' mean of dQ/dΘ (and dM/dΘ) by reverse mode against a central
difference (±2 %) of the seeds' mean diagnostic (js.sensitivity with horizons: z_r by the
continuous "centroid" interface, agreement and conclusiveness from the σ of the per-seed
differences); writes docs/figures/gradient_horizon_<of>.json (or --out). 2026-12-16: Q trusted
to 1 unit (gradient_horizon_Q_paired.json), M to 0.5 (gradient_horizon_M_paired.json).
notebooks/sweep_and_threshold.py makes the same measurement on a larger bed with a plot.
"""

import argparse
import json
import time
from pathlib import Path

import jaxsed as js


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--length", type=float, default=10.0)
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--of", default="Q")
    parser.add_argument("--horizons", default="0.05,0.2,0.5,1.0")
    parser.add_argument("--theta", type=float, default=0.3)
    parser.add_argument("--interface", default="centroid",
                        help="how z_r is placed (jaxsed.diagnostics.INTERFACES)")
    parser.add_argument("--fd-step", type=float, default=0.02,
                        help="relative step of the central difference in Θ")
    parser.add_argument("--out", default=None, help="JSON path (default docs/figures/…)")
    args = parser.parse_args()
    scene = js.presets.get("turbulent-bedload", length=args.length, theta=args.theta)
    numerics = js.Numerics()
    horizons = [float(h) for h in args.horizons.split(",")]
    out = {}
    for of in args.of.split(","):
        tic = time.perf_counter()
        sens = js.sensitivity(scene, numerics, wrt=("theta",), of=of, horizons=horizons,
                              seeds=range(args.seeds), spinup=5.0,
                              interface=args.interface, fd_step=args.fd_step)
        out[of] = dict(gradient=sens.gradient, gradient_err=sens.gradient_err,
                       horizon=sens.horizon, trusted=sens.trusted, table=sens.table,
                       interface=sens.interface, fd_step=args.fd_step,
                       seconds=time.perf_counter() - tic)
        print(f"d{of}/dΘ = {sens.gradient['theta']:.4g} ± {sens.gradient_err['theta']:.2g}, "
              f"trusted up to horizon {sens.horizon:g} ({sens.trusted})", flush=True)
        for row in sens.table:
            print("   ", {k: (round(v, 5) if isinstance(v, float) else v)
                         for k, v in row.items()}, flush=True)
    path = Path(args.out) if args.out else (
        Path(__file__).resolve().parent.parent / "docs" / "figures"
        / f"gradient_horizon_{args.of.replace(',', '_')}"
          f"{'' if args.interface == 'centroid' else '_' + args.interface}.json")
    path.write_text(json.dumps(dict(scene=dict(length=args.length, theta=args.theta,
                                               preset="turbulent-bedload"),
                                    seeds=args.seeds, results=out), indent=1, default=float))
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
