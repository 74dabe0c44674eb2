"""float32 against float64 on values: a short turbulent-bedload run from the same bed in both
precisions gives the same transport within its seed-to-seed noise (benchmarks/RESULTS.md's
trade-off table says "within noise"; this says how much)."""

import numpy as np
import pytest

import jaxsed as js
from jaxsed.bed import cast, kick, with_fluid
from jaxsed.fields import bed_surface

from conftest import BED_LENGTH

SEEDS = (0, 1, 2)
SIGMAS = 3.0
"""Allowed difference of the two precisions' means, in standard errors of that difference."""


def _transport(dry_bed, dtype):
    """(Q, bottom stress) averaged over t = 5–10 of Θ = 0.2 on the shared 40 d bed, per kick seed,
    with the quasi-steady column (Numerics.fluid_inertia = 0.01, model notes 18)."""
    scene = js.presets.get("turbulent-bedload", theta=0.2, length=BED_LENGTH)
    numerics = js.Numerics(dtype=dtype, fluid_inertia=0.01)
    out = []
    for seed in SEEDS:
        bed = cast(dry_bed, numerics)
        state = with_fluid(scene, numerics, bed, bed_surface(bed, scene.length), relax=True)
        state = kick(state, fraction=0.05, speed=1.0, seed=seed)
        sol = js.simulate(scene, state, 10.0, numerics, save_every=0.5, average=0)
        t, impulse = sol.samples["t"], sol.samples["bottom_impulse"]
        late = t > 5.0 + 1e-9
        first = np.argmax(late) - 1
        bottom = (impulse[-1] - impulse[first]) / (t[-1] - t[first]) / scene.length
        out.append((float(np.mean(sol.samples["Q"][late])), float(bottom)))
    return np.asarray(out)


@pytest.mark.slow  # ≈ 30 s: the default suite ran 918 s with it on 2026-12-18, over 15 min
def test_float32_transport_equals_float64_within_its_noise(dry_bed):
    """Q and the bottom stress: the float32 mean over three kick seeds within 3 standard errors
    of the float64 mean (measured with four seeds: Q 0.369 against 0.362, seed-to-seed sd
    0.05 / 0.035; bottom stress 0.223 against 0.217 for Θ = 0.2, sd 0.014 / 0.008), and each
    precision's bottom stress within 20 % of Θ (the column carries τ to the bed)."""
    single, double = _transport(dry_bed, "float32"), _transport(dry_bed, "float64")
    n = len(SEEDS)
    for k, name in enumerate(("Q", "bottom stress")):
        a, b = single[:, k], double[:, k]
        stderr = np.sqrt(a.var(ddof=1) / n + b.var(ddof=1) / n)
        print(f"{name}: float32 {a.mean():.4f} ± {a.std(ddof=1):.4f}, float64 {b.mean():.4f} ± "
              f"{b.std(ddof=1):.4f}; difference {a.mean() - b.mean():+.4f} (stderr {stderr:.4f})")
        assert abs(a.mean() - b.mean()) < SIGMAS * stderr, name
    for values in (single, double):
        assert np.all(values[:, 0] > 0.1)  # transport, not a resting bed
        np.testing.assert_allclose(values[:, 1], 0.2, rtol=0.2)
