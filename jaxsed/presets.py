"""Named transport regimes of PD18-PRF (MODEL.md Sec. 1.1, 8.1), each an overridable `Scene`.

The Θ given with each preset is ≈ 3× a rough cessation threshold (MODEL.md 8.4): a transport stage
where transport is sustained. They are starting points, not measured thresholds.
"""

from __future__ import annotations

from .scene import Scene

__all__ = ["names", "get", "describe"]

_PRESETS: dict[str, tuple[dict, str]] = {
    "viscous-bedload": (
        dict(s=2.65, Ga=0.1, theta=0.4, e=0.9),
        "sand in a very viscous liquid (oil); Θ_t ≈ 0.1–0.2; Θ range 0.2–1",
    ),
    "turbulent-bedload": (
        dict(s=2.65, Ga=20.0, theta=0.1, e=0.9),
        "gravel/sand in water; Θ_t ≈ 0.02–0.05; Θ range 0.05–0.5",
    ),
    "viscous-saltation": (
        dict(s=2000.0, Ga=0.5, theta=0.05, e=0.9),
        "Mars-like: heavy grains in a thin viscous gas (large s, small Ga); Θ range 0.02–0.2",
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


def _lookup(name: str):
    if name not in _PRESETS:
        raise ValueError(f"unknown preset {name!r}: choose one of {names()}")
    return _PRESETS[name]
