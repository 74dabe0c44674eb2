"""Q's integrated correlation time near threshold: one averaged span against the whole record
(docs/model-notes.md 30).

    python docs/reproduction/correlation-time/check.py

Reads the 5-unit windows of viscous saltation Θ = 0.14 seed 1 (vs-theta0.14-seed1-windows.csv)
and prints `jaxsed.steady.correlation_time` over its averaged span (t = 535–735), over 200-unit
spans and over the whole record from t = 35; then the same estimator on synthetic AR(1) series
of the same spacing (true integrated time 29 units) over 200 and 700 units.
"""

from pathlib import Path

import numpy as np

from jaxsed.steady import correlation_time

HERE = Path(__file__).parent


def main():
    t, q = np.loadtxt(HERE / "vs-theta0.14-seed1-windows.csv", delimiter=",", comments="#",
                      skiprows=2, unpack=True)
    for a in range(0, 735, 100):
        sel = (t >= a) & (t < a + 100)
        print(f"100-unit mean of Q, t = {a}-{a + 100}: {q[sel].mean():.4f}")
    for a, b in ((535, 735), (135, 335), (235, 435), (335, 535), (435, 635), (35, 385),
                 (385, 735), (35, 735)):
        sel = (t >= a) & (t < b)
        print(f"τ_Q over t = {a}-{b} ({sel.sum()} windows): {correlation_time(q[sel], 5.0):.1f}")
    rng = np.random.default_rng(0)
    phi = np.exp(-5 / 29.0)
    print(f"AR(1): true integrated time {5 * (0.5 + phi / (1 - phi)):.1f} units")
    for windows, repeats in ((40, 2000), (140, 500)):
        estimates = []
        for _ in range(repeats):
            x = np.zeros(windows + 200)
            for i in range(1, len(x)):
                x[i] = phi * x[i - 1] + rng.normal()
            estimates.append(correlation_time(x[200:], 5.0))
        estimates = np.asarray(estimates)
        print(f"AR(1) over {5 * windows} units: median estimate {np.median(estimates):.1f}, "
              f"below 10 in {100 * np.mean(estimates < 10):.0f} % of {repeats}")


if __name__ == "__main__":
    main()
