"""What is simulated (`Scene`) and how (`Numerics`), with validation and named presets.

Everything is in the model's units (MODEL.md Sec. 1.2): length d (mean diameter), density ρ_p,
acceleration g̃ = (1 − 1/s) g. Physical floats are pytree leaves, so `jax.vmap` / `jax.grad` over
`theta`, `e`, `s`, `Ga` need no special code; sizes and physics switches are static fields.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import equinox as eqx
import jax

__all__ = ["Scene", "Numerics", "PhysicalScales", "NUMERICS_PRESETS", "LIGHT_FLUID"]

TANGENTIAL_LAWS = ("spring", "viscous")
DTYPES = ("float32", "float64")

NUMERICS_PRESETS: dict[str, dict] = {
    "fast": dict(dtype="float32", dt_fraction=20.0),
    "default": dict(),
    "accurate": dict(dt_fraction=100.0, stiffness=20000.0, fluid_every=10),
}
"""Named speed/accuracy trades of `Numerics.preset`: the fields each sets. What each costs and
how far its μ_b, Q and M lie from a float64, Δt = t_c/100, k_n = 2e4 reference is measured in
benchmarks/RESULTS.md, "Speed and accuracy"."""


def _concrete(value: Any) -> bool:
    """True when `value` is a plain number we can check on the host (not a tracer in jit/vmap)."""
    return not isinstance(value, jax.core.Tracer) and getattr(value, "ndim", 0) == 0


def _check_range(name: str, value: Any, lo: float, hi: float, lo_open: bool, hi_open: bool,
                 allowed: str) -> None:
    """Raise `ValueError` naming the field when a concrete `value` is non-finite or out of range."""
    if not _concrete(value):
        return
    v = float(value)
    bad = not math.isfinite(v)
    bad = bad or (v <= lo if lo_open else v < lo) or (v >= hi if hi_open else v > hi)
    if bad:
        raise ValueError(f"Scene.{name} = {v!r} is invalid: allowed range is {allowed}")


@dataclasses.dataclass(frozen=True)
class PhysicalScales:
    """The SI units of a scene built by `Scene.from_physical`: results convert back with them."""

    d: float
    """Mean grain diameter (m)."""
    rho_p: float
    """Grain density (kg/m³)."""
    g_tilde: float
    """Buoyancy-reduced gravity (1 − ρ_f/ρ_p) g (m/s²)."""

    @property
    def velocity(self) -> float:
        """sqrt(g̃ d) in m/s."""
        return math.sqrt(self.g_tilde * self.d)

    @property
    def time(self) -> float:
        """sqrt(d/g̃) in s."""
        return math.sqrt(self.d / self.g_tilde)

    @property
    def stress(self) -> float:
        """ρ_p g̃ d in Pa."""
        return self.rho_p * self.g_tilde * self.d

    def bagnold_si(self, bag) -> dict:
        """The dimensional fields of a `BagnoldInterface`: z_r (m), Q and Q_r (kg/(m s)),
        M (kg/m²), vx_bar (m/s), tau_f_r (Pa)."""
        rate = self.rho_p * self.d * self.velocity
        return dict(z_r=float(bag.z_r) * self.d, Q=float(bag.Q) * rate,
                    Q_r=float(bag.Q_r) * rate, M=float(bag.M) * self.rho_p * self.d,
                    vx_bar=float(bag.vx_bar) * self.velocity,
                    tau_f_r=float(bag.tau_f_r) * self.stress)


class Scene(eqx.Module):
    """The physics of one run (MODEL.md Sec. 1, 2, 3, 11).

    The five dimensionless controls of the paper plus the geometry of the bed and the switches that
    say which physics the scene needs. A switched-off term is not traced at all.
    """

    s: float = 2.65
    """Density ratio ρ_p/ρ_f (> 1)."""
    Ga: float = 20.0
    """Galileo number sqrt((s − 1) g d³)/ν (> 0)."""
    theta: float = 0.1
    """Shields number Θ = τ/((ρ_p − ρ_f) g d) of the imposed fluid shear stress (≥ 0)."""
    e: float = 0.9
    """Normal restitution coefficient of a dry binary collision (0 < e ≤ 1)."""
    mu_c: float = 0.5
    """Contact (Coulomb) friction coefficient (≥ 0)."""
    k_t_ratio: float = 2.0 / 7.0
    """Tangential over normal stiffness k_t/k_n of the Cundall–Strack spring (> 0)."""
    gamma_t_ratio: float = 2.0 / 7.0
    """Tangential damping over the pair's normal damping, γ_t/γ_n (≥ 0; both laws). The default
    2/7 gives a sticking contact's tangential oscillation (stiffness k_t = 2/7 k_n, contact-point
    mass 2/7 m_red with rotation) the damping ratio ζ of the normal one (docs/model-notes.md 3)."""
    length: float = eqx.field(static=True, default=1181.0)
    """Periodic domain length L_x in d (paper: 1181)."""
    bed_layers: float = eqx.field(static=True, default=12.7)
    """Particles per unit length N/L_x, glued row included (≈ bed layers; paper ≈ 12.7)."""
    polydispersity: float = eqx.field(static=True, default=0.2)
    """Half-width of the uniform diameter distribution: 0.2 ⇒ d_n ∈ [0.8, 1.2] d."""
    fluid: bool = eqx.field(static=True, default=True)
    """Couple the particles to the 1-D RANS fluid column (MODEL.md Sec. 4–5)."""
    turbulence: bool = eqx.field(static=True, default=True)
    """Mixing-length turbulent viscosity in the fluid (MODEL.md Sec. 5.3)."""
    added_mass: bool = eqx.field(static=True, default=True)
    """Added mass C_m = 1/2 as an implicit effective mass (MODEL.md Sec. 4.4)."""
    added_mass_reaction: bool = eqx.field(static=True, default=False)
    """The fluid also pays the added-mass force C_m ρ_f V_n (∂_t u − dv_n/dt) on the grains, where
    they are (the CFD–DEM convention). False (the published model, MODEL.md 5.1): the fluid pays
    the drag and F_A; the entrained fluid C_m ρ_f V_n v_n travels with its grain. Lowers Q by a
    third to a half in turbulent bedload (docs/model-notes.md 21). Only with `added_mass`."""
    archimedes_at_centre: bool = eqx.field(static=True, default=False)
    """F_A = V_n ∂τ_f/∂z at the grain's centre (MODEL.md 4.2 as written) instead of over its
    volume (the default: consistent with the fluid seeing the grains by sphere–slab overlap,
    docs/model-notes.md 9; at the centre the mixture gains ≈ 1.6 % of τ L per unit time). The
    native kernel does the volume integral only: with this switch the fluid's forces on the
    grains run in XLA."""
    drag_at_cells: bool = eqx.field(static=True, default=False)
    """The fluid's drag sink as MODEL.md 5.1 writes it, F_k = β_k u_k − (βV)_k: every grain's
    drag re-evaluated with the velocity of each cell it overlaps, instead of the drag it feels
    at its centre (the default, docs/model-notes.md 9: momentum-conserving; the cell form lost
    15–18 % of τ L in a bedload balance). For comparison; its fluid update runs in XLA."""
    gravity: bool = eqx.field(static=True, default=True)
    """Buoyant weight −m g̃ ẑ (switch off only for unit scenes such as a binary collision)."""
    rotation: bool = eqx.field(static=True, default=True)
    """Rotational degree of freedom ω about y (False: ω ≡ 0, no torques computed)."""
    tangential: str = eqx.field(static=True, default="spring")
    """Tangential contact law: "spring" (Cundall–Strack, static friction) or "viscous" (Luding)."""
    fluid_stress_exponent: float = eqx.field(static=True, default=1.0)
    """a of the (1 − φ)^a factor of the fluid stress τ_f (MODEL.md 5.2): 1 = the corrected model
    of PD18-PRF (default), 0 = D12 as re-implemented."""
    clamp_normal: bool = eqx.field(static=True, default=True)
    """Clamp the normal force at zero (no adhesion); γ_n is then chosen for the clamped law."""
    duran_constant_damping: bool = eqx.field(static=True, default=False)
    """Use D12's constant γ_n = 4.7 m̄ sqrt(g̃/d) instead of the per-pair γ_n(e, m_red)."""
    scales: PhysicalScales | None = eqx.field(static=True, default=None)
    """SI units of the scene when built by `from_physical` (None: dimensionless only)."""

    @classmethod
    def from_physical(cls, d: float, rho_p: float, rho_f: float, nu: float, g: float = 9.81,
                      u_star: float | None = None, tau: float | None = None,
                      **rest) -> "Scene":
        """The dimensionless scene of grains of diameter `d` (m) and density `rho_p` (kg/m³) in
        a fluid of density `rho_f` and kinematic viscosity `nu` (m²/s) under gravity `g` (m/s²),
        sheared by `u_star` (m/s) or `tau` = ρ_f u*² (Pa); `rest` are other Scene fields.

            s = ρ_p/ρ_f,  Ga = sqrt((s − 1) g d³)/ν,  Θ = τ/((ρ_p − ρ_f) g d)   (MODEL.md 1.1)
        """
        given = dict(d=d, rho_p=rho_p, rho_f=rho_f, nu=nu, g=g)
        for name, value in given.items():
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"Scene.from_physical: {name} = {value!r} is invalid: allowed "
                                 f"is {name} > 0 (SI units)")
        if (u_star is None) == (tau is None):
            raise ValueError("Scene.from_physical: give exactly one of u_star (m/s) or tau (Pa)")
        if rho_p <= rho_f:
            raise ValueError(f"Scene.from_physical: rho_p = {rho_p!r} must exceed rho_f = "
                             f"{rho_f!r} (the grains must sink: s > 1)")
        if u_star is not None and not (math.isfinite(u_star) and u_star >= 0):
            raise ValueError(f"Scene.from_physical: u_star = {u_star!r} is invalid: allowed is "
                             "u_star >= 0")
        tau = rho_f * u_star**2 if tau is None else tau
        if not (math.isfinite(tau) and tau >= 0):
            raise ValueError(f"Scene.from_physical: tau = {tau!r} is invalid: allowed is tau >= 0")
        s = rho_p / rho_f
        scales = PhysicalScales(d=float(d), rho_p=float(rho_p), g_tilde=(1.0 - 1.0 / s) * g)
        return cls(s=s, Ga=math.sqrt((s - 1.0) * g * d**3) / nu,
                   theta=tau / ((rho_p - rho_f) * g * d), scales=scales, **rest)

    def __check_init__(self):
        _check_range("s", self.s, 1.0, math.inf, True, True, "s > 1")
        _check_range("Ga", self.Ga, 0.0, math.inf, True, True, "Ga > 0")
        _check_range("theta", self.theta, 0.0, math.inf, False, True, "theta >= 0")
        _check_range("e", self.e, 0.0, 1.0, True, False, "0 < e <= 1")
        _check_range("mu_c", self.mu_c, 0.0, math.inf, False, True, "mu_c >= 0")
        _check_range("k_t_ratio", self.k_t_ratio, 0.0, math.inf, True, True, "k_t_ratio > 0")
        _check_range("gamma_t_ratio", self.gamma_t_ratio, 0.0, math.inf, False, True,
                     "gamma_t_ratio >= 0")
        _check_range("polydispersity", self.polydispersity, 0.0, 0.5, False, True,
                     "0 <= polydispersity < 0.5")
        min_length = 3.0 * (1.0 + self.polydispersity) + 1.0
        _check_range("length", self.length, min_length, math.inf, False, True,
                     f"length >= {min_length:g} d (three neighbour cells of the largest pair)")
        _check_range("bed_layers", self.bed_layers, 1.0, 1000.0, False, False,
                     "1 <= bed_layers <= 1000")
        _check_range("fluid_stress_exponent", self.fluid_stress_exponent, 0.0, 1.0, False, False,
                     "0 <= fluid_stress_exponent <= 1")
        if self.tangential not in TANGENTIAL_LAWS:
            raise ValueError(f"Scene.tangential = {self.tangential!r} is invalid: allowed values "
                             f"are {TANGENTIAL_LAWS}")
        if self.scales is not None and not isinstance(self.scales, PhysicalScales):
            raise ValueError(f"Scene.scales = {self.scales!r} is invalid: allowed is None or a "
                             "PhysicalScales (build it with Scene.from_physical)")
        for name in ("fluid", "turbulence", "added_mass", "added_mass_reaction", "gravity",
                     "rotation", "clamp_normal", "duran_constant_damping", "archimedes_at_centre",
                     "drag_at_cells"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"Scene.{name} = {getattr(self, name)!r} is invalid: "
                                 "must be a bool")

    def replace(self, **changes) -> "Scene":
        """A copy with the given fields changed (validated like the constructor)."""
        unknown = set(changes) - set(self.__dataclass_fields__)
        if unknown:
            raise ValueError(f"Scene has no field(s) {sorted(unknown)}")
        values = {name: getattr(self, name) for name in self.__dataclass_fields__}
        values.update(changes)
        return Scene(**values)

    @property
    def nu(self):
        """Kinematic viscosity ν = sqrt(s)/Ga in units d sqrt(g̃ d) (MODEL.md 1.2)."""
        return self.s ** 0.5 / self.Ga

    @property
    def rho_f(self):
        """Fluid density ρ_f = 1/s in units ρ_p."""
        return 1.0 / self.s

    @property
    def u_star(self):
        """Shear velocity u* = sqrt(s Θ) in units sqrt(g̃ d)."""
        return (self.s * self.theta) ** 0.5


KERNELS = ("auto", "native", "xla")
"""Values of Numerics.kernel."""
EXECUTION_FIELDS = ("devices", "kernel", "bed_skin")
"""Numerics fields that choose how a run executes, not what it computes: a checkpoint resumes
under any value of them."""


class Numerics(eqx.Module):
    """How a scene is integrated: precision, step, stiffness and buffer sizes.

    Every field trades speed for error; the defaults are the safe side of each trade.
    """

    dtype: str = eqx.field(static=True, default="float64")
    """Precision of the dynamics, "float32" (≈ 2× faster) or "float64". Long-time averages are
    always accumulated in float64. Positions are stored as (cell index, local offset), so float32
    keeps 1e-7 d resolution anywhere along the 1181 d domain."""
    dt: float | None = eqx.field(static=True, default=None)
    """Time step in sqrt(d/g̃); None = t_c,min / dt_fraction (smallest pair's contact time)."""
    dt_fraction: float = eqx.field(static=True, default=50.0)
    """Steps per contact time of the smallest pair when dt is None (20 = fast, 50 = default, 100
    = accurate; the error each brings: benchmarks/RESULTS.md, "Speed and accuracy")."""
    stiffness: float = eqx.field(static=True, default=5000.0)
    """Normal contact stiffness k_n in m̄ g̃/d (m̄ = π/6; D12: 5000). Stiffer = smaller overlaps,
    smaller Δt (Δt ∝ k_n^(-1/2))."""
    skin: float = eqx.field(static=True, default=0.15)
    """Verlet skin in d: larger = fewer neighbour rebuilds but more candidate pairs per step.
    It sizes the neighbour search's cells and is the skin of the fastest grain (`bed_skin`)."""
    bed_skin: float | None = eqx.field(static=True, default=None)
    """Skin in d of a grain at rest (None = `skin`: one skin for all). Between the two each grain
    gets a skin ∝ its speed at the rebuild, the fastest `skin` (docs/model-notes.md 27): in
    saltation the bed keeps a narrow table while the cloud's fast grains keep a wide margin.
    A pair is listed when its gap is below the mean of its grains' skins; it changes which
    pairs are tested, never a force, so a checkpoint resumes under any value."""
    capacity_safety: float = eqx.field(static=True, default=1.0)
    """Neighbour slots and cell windows are sized as the current maximum times this factor,
    plus one. Every slot costs time in every step, and an overflow only costs the re-run of one
    chunk (the driver grows the buffers by itself), so the default headroom is small."""
    max_overlap: float = eqx.field(static=True, default=0.35)
    """Overlap (in d) beyond which the run stops with a SimulationError."""
    fluid_every: int = eqx.field(static=True, default=10)
    """DEM steps per implicit fluid update (MODEL.md 5.5; 1 = most faithful, 10 = default)."""
    fluid_dz: float = eqx.field(static=True, default=0.05)
    """Fluid cell height in d from the wall to `fluid_uniform` above the bed surface."""
    fluid_uniform: float = eqx.field(static=True, default=3.0)
    """Height above the bed surface (d) up to which the fluid grid is uniform."""
    fluid_stretch: float = eqx.field(static=True, default=1.05)
    """Growth factor of each fluid cell over the one below, above the uniform part (≤ 1.2)."""
    fluid_height: float = eqx.field(static=True, default=50.0)
    """Height of the fluid grid's top above the highest grain (d, ≥ 10; MODEL.md 5.4: ≥ 10 d
    above every grain, ≥ 50 d above the bed). Above the grains τ_f = Θ in the steady state, so
    the height does not change it, but the column's spin-up time grows ∝ height (≈ 4 height/u*,
    docs/model-notes.md 12; see fluid_inertia). When a grain reaches the top the grid grows by
    itself."""
    fluid_inertia: float = eqx.field(static=True, default=1.0)
    """Factor on the fluid's inertia ρ_f ∂u/∂t in the fluid update (1 = the model). The column
    above the grains settles to a new bed roughness in ≈ 4 H/u* (H its height): hundreds of
    time units; a factor 0.01 reaches the same steady state ~100× sooner. `js.run_to_steady`
    spins up and averages with 0.01 by default (docs/model-notes.md 12, 18)."""
    fluid_inertia_above_grains: bool = eqx.field(static=True, default=False)
    """Apply `fluid_inertia` only above the highest fluid cell a grain reaches into (the
    particle-free column, whose steady state does not depend on its inertia); the cells with
    grains keep the model's inertia, so the bed and transport layer see the model's fluid
    (docs/model-notes.md 18)."""
    profile_every: int = eqx.field(static=True, default=100)
    """DEM steps between two samples of the time-averaged profiles (MODEL.md 7). A sample costs
    as much as many DEM steps (benchmarks/RESULTS.md); samples closer than a few contact
    times (≈ 50 steps each) are strongly correlated anyway."""
    profile_dz: float = eqx.field(static=True, default=0.025)
    """Height (d) of the bins the profiles are accumulated on; `js.profiles(…, dz)` merges them
    into any integer multiple (MODEL.md 7.1 uses 0.05 d)."""
    profile_uniform: float = eqx.field(static=True, default=10.0)
    """Height above the bed surface (d) up to which the profile bins are uniform; above, each bin
    is 5 % taller than the one below (the rarefied region, MODEL.md 7.1)."""
    devices: int = eqx.field(static=True, default=1)
    """Devices a chunk runs on: the state replicated, each step's force evaluation split by rows
    (`jaxsed.sharding`; results equal to one device's up to rounding). On CPU the devices are
    host devices sharing the cores (`jaxsed.sharding.host_devices`, `jaxsed run --devices`)."""
    kernel: str = eqx.field(static=True, default="auto")
    """Who evaluates the per-grain loops (the contact slots, the fluid's forces): "native" (C++
    custom calls built on first use with the system's compiler, faster on CPU: RESULTS.md;
    `jaxsed.native`), "xla" (the JAX formulation, any device) or "auto" (native on a CPU where
    it builds, else xla). Same equations; results agree to rounding; derivatives are always
    the XLA formulation's."""

    def __check_init__(self):
        if self.dtype not in DTYPES:
            raise ValueError(f"Numerics.dtype = {self.dtype!r} is invalid: allowed values are "
                             f"{DTYPES}")
        if self.kernel not in KERNELS:
            raise ValueError(f"Numerics.kernel = {self.kernel!r} is invalid: "
                             f"allowed values are {KERNELS}")
        if self.dt is not None and not (math.isfinite(self.dt) and self.dt > 0):
            raise ValueError(f"Numerics.dt = {self.dt!r} is invalid: allowed is None or dt > 0")
        if self.bed_skin is not None and not (0.01 <= self.bed_skin <= self.skin):
            raise ValueError(f"Numerics.bed_skin = {self.bed_skin!r} is invalid: allowed is None "
                             f"or 0.01 <= bed_skin <= skin = {self.skin!r}")
        checks = (("dt_fraction", self.dt_fraction, 5.0, "dt_fraction >= 5"),
                  ("stiffness", self.stiffness, 1e-300, "stiffness > 0"),
                  ("skin", self.skin, 0.01, "skin >= 0.01"),
                  ("capacity_safety", self.capacity_safety, 1.0, "capacity_safety >= 1"),
                  ("max_overlap", self.max_overlap, 1e-6, "0 < max_overlap < 1"),
                  ("fluid_every", self.fluid_every, 1, "fluid_every >= 1 (an integer)"),
                  ("fluid_dz", self.fluid_dz, 1e-4, "0.0001 <= fluid_dz <= 0.5"),
                  ("fluid_uniform", self.fluid_uniform, 0.0, "fluid_uniform >= 0"),
                  ("fluid_stretch", self.fluid_stretch, 1.0, "1 <= fluid_stretch <= 1.2"),
                  ("fluid_height", self.fluid_height, 10.0, "fluid_height >= 10"),
                  ("fluid_inertia", self.fluid_inertia, 1e-6, "0 < fluid_inertia <= 1"),
                  ("profile_every", self.profile_every, 1, "profile_every >= 1 (an integer)"),
                  ("profile_dz", self.profile_dz, 1e-4, "0.0001 <= profile_dz <= 0.5"),
                  ("profile_uniform", self.profile_uniform, 0.0, "profile_uniform >= 0"),
                  ("devices", self.devices, 1, "devices >= 1 (an integer)"))
        for name, value, lo, allowed in checks:
            too_high = ((name == "max_overlap" and value >= 1)
                        or (name == "fluid_dz" and value > 0.5)
                        or (name == "fluid_stretch" and value > 1.2)
                        or (name == "fluid_inertia" and value > 1)
                        or (name == "profile_dz" and value > 0.5)
                        or (name in ("fluid_every", "profile_every", "devices")
                            and value != int(value)))
            if not (math.isfinite(value) and value >= lo) or too_high:
                raise ValueError(f"Numerics.{name} = {value!r} is invalid: allowed is {allowed}")

    @classmethod
    def preset(cls, name: str, **overrides) -> "Numerics":
        """The Numerics of a named speed/accuracy trade ("fast", "default", "accurate"), with
        any field overridden; benchmarks/RESULTS.md gives the cost and the error each carries."""
        if name not in NUMERICS_PRESETS:
            raise ValueError(f"Numerics.preset: unknown name {name!r}: allowed are "
                             f"{list(NUMERICS_PRESETS)}")
        return cls(**{**NUMERICS_PRESETS[name], **overrides})

    def replace(self, **changes) -> "Numerics":
        """A copy with the given fields changed (validated like the constructor)."""
        values = {name: getattr(self, name) for name in self.__dataclass_fields__}
        unknown = set(changes) - set(values)
        if unknown:
            raise ValueError(f"Numerics has no field(s) {sorted(unknown)}")
        values.update(changes)
        return Numerics(**values)

    def light_fluid(self, factor: float | None = None) -> "Numerics":
        """A copy whose fluid inertia is `factor` (default LIGHT_FLUID) times this one's: the
        spin-up recipe of `run_to_steady`, `sweep` and `jaxsed run --spinup` (the column settles
        ~1/factor times sooner, docs/model-notes.md 12)."""
        factor = LIGHT_FLUID if factor is None else factor
        if not 0 < factor <= 1:
            raise ValueError(f"light_fluid: factor = {factor!r} is invalid: allowed is 0 < factor "
                             "<= 1")
        return self.replace(fluid_inertia=self.fluid_inertia * factor)


LIGHT_FLUID = 0.01
"""Default factor of `Numerics.light_fluid`: the fluid's inertia while spinning up."""
