"""Named transport regimes of PD18-PRF (MODEL.md Sec. 1.1, 8.1), each an overridable `Scene`.

The Θ given with each preset is a stage where transport is sustained, ≈ 3× a rough cessation
threshold (MODEL.md 8.4; for turbulent bedload 3× the threshold jaxsed's own runs imply). They are
starting points, not measured thresholds.
"""

from __future__ import annotations

import math

from .scene import Numerics, Scene

__all__ = ["names", "get", "describe", "rough_threshold", "impact_stiffness", "flight_skin",
           "numerics_for"]

IMPACT_SPEED_PER_U_STAR = 6.0
"""Largest impact speed / u* in turbulent saltation (u* = sqrt(s Θ) in sqrt(g̃ d)), from the
largest overlap of runs at Θ = 0.04-0.3 on 20-200 d (2.4-5.8 u*, docs/model-notes.md 19)."""
IMPACT_OVERLAP = 0.25
"""Overlap (d) of the head-on impact at that speed: the stiffness `impact_stiffness` sets."""
IMPACT_THETA_FLOOR = 0.1
"""Θ below which the fastest impacts no longer slow down with u* (docs/model-notes.md 19): the
stiffness there is that of Θ = 0.1."""
VISCOUS_IMPACT_SPEED = 0.6
"""Largest impact speed of viscous saltation (s > 100, Ga ≤ 1) in units of s Ga Θ² √(g̃ d):
1.5 × the fastest impacts measured at (s, Ga) = (2000, 0.5), 15.6 / 37.4 / 78.9 √(g̃ d) at
Θ = 0.2 / 0.3 / 0.45 on 200 d (≈ 400 Θ² there: the grains fly in a laminar wind that grows
linearly with height, and higher the stronger it blows; docs/model-notes.md 19)."""

_PRESETS: dict[str, tuple[dict, str]] = {
    "viscous-bedload": (
        dict(s=2.65, Ga=0.1, theta=0.4, e=0.9),
        "sand in a very viscous liquid (oil); Θ_t ≈ 0.1–0.2; Θ range 0.2–1",
    ),
    "turbulent-bedload": (
        dict(s=2.65, Ga=20.0, theta=0.2, e=0.9),
        "gravel/sand in water; classical Θ_t ≈ 0.03–0.04, jaxsed's runs give ≈ 0.07 "
        "(docs/model-notes.md 18: at Θ = 0.1 a 40 d bed's transport can die); Θ range 0.05–0.5",
    ),
    "viscous-saltation": (
        dict(s=2000.0, Ga=0.5, theta=0.2, e=0.9),
        "Mars-like: heavy grains in a thin viscous gas (large s, small Ga); Θ range 0.14–0.6 "
        "(on 800 d from rest, transport died at Θ ≤ 0.06 and, after 411 units, at 0.1)",
    ),
    "turbulent-saltation": (
        dict(s=2000.0, Ga=5.0, theta=0.02, e=0.9),
        "sand in air on Earth; Θ_t ≈ 0.006; Θ range 0.01–0.3",
    ),
}


def names() -> list[str]:
    """The preset names, in a fixed order."""
    return list(_PRESETS)


def describe(name: str) -> str:
    """One line saying what the preset models and its (s, Ga, Θ)."""
    params, text = _lookup(name)
    return f"{name}: s={params['s']:g}, Ga={params['Ga']:g}, theta={params['theta']:g} — {text}"


def get(name: str, **overrides) -> Scene:
    """The `Scene` of preset `name`, with any field overridden (e.g. ``theta=0.2, length=100``)."""
    params, _ = _lookup(name)
    return Scene(**{**params, **overrides})


def impact_speed(scene: Scene) -> float | None:
    """The fastest impact speed (√(g̃ d)) the stiffness must hold: IMPACT_SPEED_PER_U_STAR ·
    sqrt(s Θ) (Θ no lower than IMPACT_THETA_FLOOR) in turbulent saltation (s > 100, Ga > 1),
    VISCOUS_IMPACT_SPEED · s Ga Θ² in viscous saltation (s > 100, Ga ≤ 1); None in bedload,
    whose grains never approach the fluid's speed (overlaps ≤ 0.055 d at the top of each
    bedload range at the default stiffness, docs/model-notes.md 19)."""
    s, ga, theta = float(scene.s), float(scene.Ga), float(scene.theta)
    if s <= 100:
        return None
    if ga > 1:
        return IMPACT_SPEED_PER_U_STAR * math.sqrt(s * max(theta, IMPACT_THETA_FLOOR))
    return VISCOUS_IMPACT_SPEED * s * ga * theta ** 2


def impact_stiffness(scene: Scene) -> float:
    """The contact stiffness (m̄ g̃/d) at which the fastest impacts of `scene` (`impact_speed`)
    overlap by IMPACT_OVERLAP: k_n = (m̄/2) (v_i / δ_i)², never below the default 5000 (which
    bedload keeps). Turbulent saltation: 57 600 up to Θ = 0.1, 172 800 at 0.3; viscous saltation
    at (2000, 0.5): 5000 up to Θ ≈ 0.2, 23 300 at 0.3, 118 000 at 0.45. Δt follows
    (∝ k_n^(-1/2))."""
    default = Numerics().stiffness
    speed = impact_speed(scene)
    return default if speed is None else max(default, 0.5 * (speed / IMPACT_OVERLAP) ** 2)


FLIGHT_SKIN = 1.0
"""Verlet skin (d) of the fastest grain in saltation, whose grains fly at the wind's speed (the
grains at rest keep the default 0.15 d: `numerics_for` sets `Numerics.bed_skin`). The table is
rebuilt once a grain may have crossed its margin, and grains at ≈ 100–300 √(g̃ d) high in the
cloud cross the default 0.15 d's half in ≈ 5 steps. One skin for all (2026-12-20, 4 002 grains
at Θ = 0.1): 166 rebuilds per 1 000 steps at 0.15 d, 55 at 0.5 d for a table 9 slots wide
instead of 8; 0.5 d was the best single skin (docs/model-notes.md 19). A skin per grain keeps
the bed's 8 slots at any flight skin (docs/model-notes.md 27; viscous saltation Θ = 0.45, 14 999
grains, benchmarks/results/saltation-profile-20261221-222728.json, -222833.json): the chunk
at best of 3 1.50–1.63 s at 0.5 d for all, 1.46 s at 0.5 / 0.15, 1.36 at 0.8 / 0.15,
1.23–1.26 at 1.0 / 0.15 (55 rebuilds instead of 111), 1.17 at 1.3, 1.15 at 1.6: 1.0 d takes
most of the gain while the cells (largest diameter + skin) stay small."""


def flight_skin(scene: Scene) -> float:
    """FLIGHT_SKIN where grains fly fast enough to raise `impact_stiffness` above the default
    (turbulent saltation always, viscous saltation above Θ ≈ 0.2), the default skin elsewhere
    (bedload rebuilds ≈ 8 times per 1 000 steps: a wider skin only widens its table)."""
    fast = impact_stiffness(scene) > Numerics().stiffness
    return FLIGHT_SKIN if fast else Numerics().skin


def numerics_for(scene: Scene, numerics: Numerics | None = None) -> Numerics:
    """`numerics` (default `Numerics()`) with the stiffness raised to `impact_stiffness(scene)`
    and the skin to `flight_skin(scene)` where those are higher: numerics that hold over the
    scene's impacts and do not rebuild the neighbour table every few steps (`jaxsed run` and
    `jaxsed campaign` use it unless the stiffness / the skin / the bed skin is given). Where
    the skin is raised, the grains at rest keep the skin they had (`Numerics.bed_skin`, unless
    set): only the fast grains get the wider one (docs/model-notes.md 27)."""
    numerics = Numerics() if numerics is None else numerics
    skin = max(numerics.skin, flight_skin(scene))
    bed_skin = numerics.bed_skin
    if bed_skin is None and skin > numerics.skin:
        bed_skin = numerics.skin
    return numerics.replace(stiffness=max(numerics.stiffness, impact_stiffness(scene)),
                            skin=skin, bed_skin=bed_skin)


def _lookup(name: str):
    if name not in _PRESETS:
        raise ValueError(f"unknown preset {name!r}: choose one of {names()}")
    return _PRESETS[name]


def rough_threshold(s: float, Ga: float) -> float:
    """A rough cessation threshold Θ_t(s, Ga) for choosing transport stages — not a measurement.

    MODEL.md 8.4 (classical values, [L]): viscous (Ga ≤ 1) Θ_t ≈ 0.12 (the drag on a surface grain
    in a viscous shear flow scales with Θ alone, whatever s); turbulent bedload (s ≲ 10, Ga ≥ 20)
    ≈ 0.03; aeolian saltation (s ≳ 100, Ga ≥ 20) ≈ 0.006. Interpolated in log Ga between 1 and 20
    and in log s between 10 and 100.
    """
    if not (s > 1 and Ga > 0):
        raise ValueError(f"rough_threshold: need s > 1 and Ga > 0, got s={s!r}, Ga={Ga!r}")
    frac_s = min(max(math.log(s / 10.0) / math.log(10.0), 0.0), 1.0)
    turbulent = math.exp((1 - frac_s) * math.log(0.03) + frac_s * math.log(0.006))
    frac_ga = min(max(math.log(Ga) / math.log(20.0), 0.0), 1.0)
    return math.exp((1 - frac_ga) * math.log(0.12) + frac_ga * math.log(turbulent))
