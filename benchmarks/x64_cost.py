"""What importing jaxsed costs a user's own default-dtype JAX code (a measurement, not a test).

    python benchmarks/x64_cost.py

Importing jaxsed switches `jax_enable_x64` on for the process (README), so `jnp.linspace`,
`jnp.ones` … default to float64. This times, in one process after the import, an element-wise
expression over 10⁷ values and a 1500 × 1500 matrix product at the default dtype (float64)
and at an explicit float32 (the minimum of 5 warm calls each), and prints the ratios.
"""

import time

import jax
import jax.numpy as jnp

import jaxsed  # noqa: F401  (the import is what is measured)


def best(f, x, repeats=5):
    f(x).block_until_ready()
    times = []
    for _ in range(repeats):
        tic = time.perf_counter()
        f(x).block_until_ready()
        times.append(time.perf_counter() - tic)
    return min(times)


def main():
    elementwise = jax.jit(lambda x: jnp.sum(jnp.sin(x) * jnp.exp(-x)))
    matmul = jax.jit(lambda a: a @ a)
    rows = {}
    for dtype in (None, jnp.float32):
        x = jnp.linspace(0.0, 1.0, 10_000_000, dtype=dtype)
        a = jnp.ones((1500, 1500), dtype=dtype)
        rows[str(x.dtype)] = (best(elementwise, x), best(matmul, a), x.nbytes)
        print(f"{x.dtype}: element-wise 1e7 {rows[str(x.dtype)][0] * 1e3:.1f} ms, "
              f"matmul 1500² {rows[str(x.dtype)][1] * 1e3:.1f} ms, "
              f"{x.nbytes / 1e6:.0f} MB per 1e7 values")
    d, s = rows["float64"], rows["float32"]
    print(f"default (float64) / float32: element-wise {d[0] / s[0]:.2f}x, matmul "
          f"{d[1] / s[1]:.2f}x, memory {d[2] / s[2]:.0f}x")


if __name__ == "__main__":
    main()
