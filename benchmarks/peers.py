"""jaxsed's dry DEM beside LAMMPS on the same machine, in one run (a benchmark, not a test).

    python benchmarks/peers.py                       # jaxsed, then LAMMPS on 1 and 2 ranks
    python benchmarks/peers.py --ranks 2 --steps 4000 --dtypes float32,float64

jaxsed's cases are throughput.py's on the paper's bed (L = 1181 d, 15 004 grains): "dry", the
shaken bed under gravity, and "collapse", a loose bed falling into a packing. The peer is
../shared/peers/lammps/in.bedload2d (14 760 + 1 181 spheres, `gran/hooke/history`), run right
after them where `lmp` is on the PATH (`apt-get install lammps`; this script installs
nothing): its "bed" phase (the settled bed at rest, gravity only) is the one the dry case is
compared with, its "settle" phase (the lattice falling and compacting under damping) the one
the collapse is; the one-way "drive" phase is skipped (`-var ndrive 0`). A LAMMPS rate is
atoms × steps / loop time from its log (`Loop time of T on N procs for M steps with A atoms`),
the frozen row included, as ../shared/peers/lammps/README.md counts it. Printed: each rate and
the ratios jaxsed / LAMMPS; written to benchmarks/results/peers-<date>.json with the machine.
"""

from __future__ import annotations

import argparse
import re
import shutil
import subprocess
import tempfile
import time
from pathlib import Path

import throughput

PEER_INPUT = Path(__file__).resolve().parents[2] / "shared" / "peers" / "lammps" / "in.bedload2d"
"""The LAMMPS bed (../shared/peers/lammps/ beside the repository)."""
LOOP = re.compile(r"Loop time of ([0-9.eE+-]+) on (\d+) procs for (\d+) steps with (\d+) atoms")
PHASES = ("settle", "bed")
"""The timed runs of in.bedload2d in the order its log reports them (the drive is skipped)."""


def lammps_rates(ranks: int, input_file: Path = PEER_INPUT, settle: int = 30000,
                 bed: int = 10000, timeout: float = 1800.0) -> dict:
    """{phase: particle-steps/s, ...} of one LAMMPS run of `input_file` on `ranks` MPI ranks."""
    lmp = shutil.which("lmp")
    if lmp is None:
        raise FileNotFoundError("lmp is not on the PATH (apt-get install lammps)")
    command = [lmp, "-in", str(input_file), "-log", "log.lammps", "-screen", "none",
               "-var", "nsettle", str(settle), "-var", "nbed", str(bed), "-var", "ndrive", "0"]
    if ranks > 1:
        command = ["mpirun", "--allow-run-as-root", "--oversubscribe", "-np", str(ranks),
                   *command]
    with tempfile.TemporaryDirectory(prefix="jaxsed-lammps-") as work:
        tic = time.perf_counter()
        done = subprocess.run(command, cwd=work, capture_output=True, text=True,
                              timeout=timeout)
        wall = time.perf_counter() - tic
        log = Path(work, "log.lammps").read_text() if Path(work, "log.lammps").exists() else ""
    loops = LOOP.findall(log)
    if done.returncode != 0 or len(loops) < len(PHASES):
        tail = "\n".join((done.stderr or done.stdout or log).splitlines()[-5:])
        raise RuntimeError(f"LAMMPS failed ({' '.join(command)}): {tail}")
    out = dict(ranks=ranks, wall_seconds=wall, command=" ".join(command))
    for phase, (seconds, procs, steps, atoms) in zip(PHASES, loops):
        out[phase] = dict(particle_steps_per_second=int(atoms) * int(steps) / float(seconds),
                          seconds=float(seconds), steps=int(steps), atoms=int(atoms),
                          procs=int(procs))
    version = re.search(r"LAMMPS \(([^)]*)\)", log)
    out["version"] = version.group(1) if version else None
    return out


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dtypes", default="float32")
    parser.add_argument("--steps", type=int, default=2000, help="jaxsed's dry chunk")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--ranks", default="1,2", help="comma-separated LAMMPS rank counts")
    parser.add_argument("--lammps-input", default=str(PEER_INPUT))
    parser.add_argument("--out", default=str(Path(__file__).parent / "results"))
    args = parser.parse_args()
    ours = []
    for dtype in args.dtypes.split(","):
        for case in ("dry", "collapse"):
            r = (throughput.measure("large", dtype, args.steps, args.repeats) if case == "dry"
                 else throughput.measure_case(case, "large", dtype, args.steps, args.repeats))
            r["case"] = case
            ours.append(r)
            print(f"jaxsed {case:8s} {dtype:8s} N={r['particles']:6d} "
                  f"{r['particle_steps_per_second']:.3g} particle-steps/s", flush=True)
    peers = []
    if shutil.which("lmp") is None:
        print("LAMMPS: lmp is not on the PATH (apt-get install lammps); no ratio")
    for ranks in [int(r) for r in args.ranks.split(",")] if shutil.which("lmp") else []:
        r = lammps_rates(ranks, Path(args.lammps_input))
        peers.append(r)
        print(f"LAMMPS {ranks} rank(s): settle {r['settle']['particle_steps_per_second']:.3g}, "
              f"bed at rest {r['bed']['particle_steps_per_second']:.3g} particle-steps/s "
              f"(N={r['bed']['atoms']})", flush=True)
    ratios = []
    for mine in ours:
        phase = "bed" if mine["case"] == "dry" else "settle"
        for peer in peers:
            ratio = mine["particle_steps_per_second"] / peer[phase]["particle_steps_per_second"]
            ratios.append(dict(case=mine["case"], dtype=mine["dtype"], lammps_phase=phase,
                               lammps_ranks=peer["ranks"], ratio=ratio))
            print(f"ratio jaxsed {mine['case']} {mine['dtype']} / LAMMPS {phase} on "
                  f"{peer['ranks']} rank(s): {ratio:.2f}")
    path = throughput.write_results(throughput.results_path(args.out, "peers"), jaxsed=ours,
                                    lammps=peers, ratios=ratios)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
