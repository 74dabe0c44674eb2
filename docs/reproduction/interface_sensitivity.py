"""How a campaign's z_r and φ(z_r) depend on the interface's smoothing and on the width φ is
averaged over, from the points' saved profiles (the npz beside each point file).

    python docs/reproduction/interface_sensitivity.py docs/reproduction/paper viscous-bedload-e0.9

For each point: the outcome, z_r and φ(z_r) as the campaign has them (γ̇ smoothed over 0.5 d,
φ of the 0.05 d bin), φ averaged over 0.25 / 0.5 / 1 d around that z_r, z_r with γ̇ smoothed
over 0.25 / 0.5 / 1 d, and the top of the bed (`diagnostics.bed_top`: the highest bin whose
1 d mean φ exceeds 0.3).
"""

import argparse
import json
from pathlib import Path
from types import SimpleNamespace

import jax.numpy as jnp
import numpy as np

from jaxsed import diagnostics

def row(point: Path) -> str:
    d = json.loads(point.read_text())
    b = d["bagnold"]
    saved = np.load(point.with_suffix(".npz"))
    prof = SimpleNamespace(**{k: jnp.asarray(saved[k]) for k in ("z", "dz", "phi", "vx", "P_zz")})
    z = saved["z"]

    def mean_phi(width):
        return np.asarray(diagnostics.window_integral(prof, prof.phi, width)) / width

    around = [float(np.interp(b["z_r"], z, mean_phi(w))) for w in (0.25, 0.5, 1.0)]
    z_r = [float(diagnostics._interface_height(prof, s)) for s in (0.25, 0.5, 1.0)]
    top = diagnostics.bed_top(prof)
    outcome = "steady" if d["steady"]["reached"] else "not steady"
    return (f"| {d['theta']:g} | {outcome} | {b['z_r']:.2f} | {b['phi_r']:.3f} | "
            + " / ".join(f"{v:.3f}" for v in around) + " | "
            + " / ".join(f"{v:.2f}" for v in z_r) + f" | {top:.2f} |")


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("folder", type=Path)
    parser.add_argument("condition")
    args = parser.parse_args()
    print("| Θ | outcome | z_r | φ(z_r) | φ over 0.25 / 0.5 / 1 d | z_r, γ̇ over 0.25 / 0.5 / 1 d"
          " | bed top |")
    print("|---|---|---|---|---|---|---|")
    files = sorted((args.folder / "points" / args.condition).glob("*.json"),
                   key=lambda f: json.loads(f.read_text())["theta"])
    for point in files:
        print(row(point))


if __name__ == "__main__":
    main()
