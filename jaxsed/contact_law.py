"""Scalar laws of the linear spring-dashpot contact: damping ratio from e, contact time, time step.

MODEL.md Sec. 3.1. With reduced mass m, stiffness k and damping γ the normal overlap obeys
m δ̈ = −k δ − γ δ̇. Write ω0 = sqrt(k/m) and the damping ratio ζ = γ / (2 sqrt(k m)).

* Unclamped law (force may pull at separation): e = exp(−π ζ / sqrt(1 − ζ²)), hence
  ζ = −ln e / sqrt(π² + ln² e) — the formula of MODEL.md 3.1.
* Clamped law f_n ≥ 0 (no adhesion, the default): the grains separate when k δ + γ δ̇ = 0, before
  δ returns to zero, so the same ζ gives a larger e (0.902 for a target 0.9, 0.17 for 0.01) and
  e < e^(-2) needs an overdamped contact. `restitution` gives e(ζ) in closed form for both branches
  (Schwager & Pöschel 2008, PRE 78, 051304) and `damping_ratio` inverts it, so that the dry binary
  collision has exactly the target e (docs/model-notes.md).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

__all__ = ["restitution", "damping_ratio", "force_duration", "overlap_duration", "MEAN_MASS",
           "DURAN_DAMPING"]

MEAN_MASS = math.pi / 6.0
"""m̄, mass of a sphere of the mean diameter d in units ρ_p d³."""
DURAN_DAMPING = 4.7 * MEAN_MASS
"""D12's constant normal damping γ_n = 4.7 m̄ sqrt(g̃/d) (MODEL.md 3.1)."""


def _release(zeta):
    """Release of the clamped law in units of 1/ω0 and the impact speed v0, both branches:
    (τ_f, δ_f, δ̇_f) = time, overlap and overlap rate when k δ + γ δ̇ first reaches 0."""
    zeta = jnp.asarray(zeta)
    # underdamped, ζ < 1: δ = e^{-ζτ} sin(wτ)/w, force zero at wτ_f = π − atan2(2ζw, 1 − 2ζ²)
    zu = jnp.minimum(zeta, 1.0 - 1e-6)
    w = jnp.sqrt(1.0 - zu**2)
    phase = jnp.pi - jnp.arctan2(2.0 * zu * w, 1.0 - 2.0 * zu**2)
    tau_u = phase / w
    decay = jnp.exp(-zu * tau_u)
    delta_u = decay * jnp.sin(phase) / w
    rate_u = decay * (jnp.cos(phase) - zu / w * jnp.sin(phase))
    # overdamped, ζ > 1: roots λ± = −ζ ± q; force zero at e^{2qτ} = (1 + 2ζλ−)/(1 + 2ζλ+)
    zo = jnp.maximum(zeta, 1.0 + 1e-6)
    q = jnp.sqrt(zo**2 - 1.0)
    lp, lm = -zo + q, -zo - q
    tau_o = jnp.log((1.0 + 2.0 * zo * lm) / (1.0 + 2.0 * zo * lp)) / (2.0 * q)
    delta_o = (jnp.exp(lp * tau_o) - jnp.exp(lm * tau_o)) / (2.0 * q)
    rate_o = (lp * jnp.exp(lp * tau_o) - lm * jnp.exp(lm * tau_o)) / (2.0 * q)
    under = zeta < 1.0
    return (jnp.where(under, tau_u, tau_o), jnp.where(under, delta_u, delta_o),
            jnp.where(under, rate_u, rate_o))


def restitution(zeta, clamped: bool = True):
    """Restitution coefficient of a binary collision with damping ratio `zeta` (≥ 0)."""
    zeta = jnp.asarray(zeta)
    if not clamped:
        w = jnp.sqrt(jnp.maximum(1.0 - zeta**2, 1e-30))
        return jnp.where(zeta < 1.0, jnp.exp(-jnp.pi * zeta / w), 0.0)
    return -_release(zeta)[2]


def force_duration(zeta, clamped: bool = True):
    """Time during which the pair exerts a force, in units 1/ω0 = sqrt(m_red/k).

    Unclamped: Luding's π/sqrt(1 − ζ²). Clamped: the release time τ_f (shorter; 0.94 at e = 0.01).
    """
    zeta = jnp.asarray(zeta)
    if not clamped:
        return jnp.pi / jnp.sqrt(1.0 - jnp.minimum(zeta, 1.0 - 1e-12) ** 2)
    return _release(zeta)[0]


def overlap_duration(zeta, clamped: bool = True):
    """Time during which the spheres overlap geometrically, in units 1/ω0. For the clamped law
    the spheres drift apart force-free after the release, for δ_f/|δ̇_f| more."""
    if not clamped:
        return force_duration(zeta, clamped=False)
    tau, delta, rate = _release(zeta)
    return tau + delta / jnp.abs(rate)


def damping_ratio(e, clamped: bool = True):
    """Damping ratio ζ whose binary collision has restitution `e` (0 < e ≤ 1); differentiable."""
    e = jnp.asarray(e)
    if not clamped:
        log_e = jnp.log(e)
        return -log_e / jnp.sqrt(jnp.pi**2 + log_e**2)
    return _clamped_damping_ratio(e)


@jax.custom_jvp
def _clamped_damping_ratio(e):
    """ζ(e) of the clamped law: e(ζ) decreases monotonically from 1 (ζ = 0) to 0 (ζ → ∞), so
    bisect in log ζ (80 halvings of [1e-9, 1e6]: to the last bit). The derivative is the
    implicit function's, dζ/de = 1/(de/dζ), traced only when differentiating: every chunk
    program holds this function, and a Newton step carrying the gradient made it 344 lines of
    StableHLO instead of 109 (compiled alone: 0.40 s instead of 0.20 s)."""
    return _bisect_damping_ratio(e)


@jax.jit
def _bisect_damping_ratio(e):
    """The bisection of `_clamped_damping_ratio`, compiled once per shape and dtype: called
    eagerly (time_step on every `simulate`), an unjitted loop was traced and compiled anew at
    each call (0.3 s)."""
    log_e = jnp.log(e)

    def bisect(_, bounds):
        lo, hi = bounds
        mid = 0.5 * (lo + hi)
        too_elastic = jnp.log(restitution(jnp.exp(mid), clamped=True)) > log_e
        return jnp.where(too_elastic, mid, lo), jnp.where(too_elastic, hi, mid)

    lo = jnp.full_like(log_e, math.log(1e-9))
    hi = jnp.full_like(log_e, math.log(1e6))
    lo, hi = jax.lax.fori_loop(0, 80, bisect, (lo, hi))
    return jnp.where(e >= 1.0, 0.0, jnp.exp(0.5 * (lo + hi)))


@_clamped_damping_ratio.defjvp
def _clamped_damping_ratio_jvp(primals, tangents):
    (e,), (de,) = primals, tangents
    zeta = _clamped_damping_ratio(e)
    _, slope = jax.jvp(lambda z: restitution(z, clamped=True), (zeta,), (jnp.ones_like(zeta),))
    return zeta, jnp.where(e >= 1.0, 0.0, de / slope)
