"""Fixed-shape simulation state: `Particles`, `Contacts`, `SimState`, and the error-code bits.

Positions along the periodic direction are stored as an integer column index of the neighbour
grid plus a local offset in [0, cell_width): branch vectors are then differences of small numbers,
so float32 keeps ≈ 1e-7 d resolution on a 1181 d domain (absolute float32 x near 1024 d has a
spacing of 1.2e-4 d, ≈ 10 % of a typical overlap — ../shared/PERF.md).
"""

from __future__ import annotations

import enum

import equinox as eqx
import jax
import jax.numpy as jnp

from .fluid import FluidGrid

__all__ = ["Particles", "Contacts", "FluidColumn", "SimState", "ErrorCode", "describe_error",
           "SimulationError"]


class ErrorCode(enum.IntFlag):
    """Bits of `SimState.error` and `Solution.status` (OR-combined; 0 = healthy). An `IntFlag`:
    members combine with `|`, test with `&`, and compare equal to the plain ints stored in the
    state's int32 arrays; `describe_error` spells a combination out."""

    NEIGHBOR_OVERFLOW = 1
    """A particle has more neighbours than the slots of the neighbour table."""
    WINDOW_OVERFLOW = 2
    """A 3-cell column window holds more particles than the candidate window."""
    NON_FINITE = 4
    """A position or velocity became NaN or infinite."""
    OVERLAP = 8
    """An overlap exceeded Numerics.max_overlap."""
    BELOW_WALL = 16
    """A mobile particle's centre went below the bottom wall z = 0."""
    FLUID_TOP = 32
    """A particle reached the top of the fluid grid."""

    TRANSPORT_DIED = 64
    """Not an error: transport stopped for good (`simulate(dead_after=…)`, `Solution.died_at`);
    only ever set in `Solution.status`, never in `SimState.error`."""

    CAPACITY = NEIGHBOR_OVERFLOW | WINDOW_OVERFLOW | FLUID_TOP
    """Bits the driver repairs by itself: grow the buffers / the fluid grid, re-run the chunk."""


_ERROR_TEXT = {
    ErrorCode.NEIGHBOR_OVERFLOW: ("neighbour table overflow (`simulate` and `sweep` grow it and "
                                  "retry; elsewhere raise Numerics.capacity_safety)"),
    ErrorCode.WINDOW_OVERFLOW: ("cell window overflow (`simulate` and `sweep` grow it and retry; "
                                "elsewhere raise Numerics.capacity_safety)"),
    ErrorCode.NON_FINITE: ("non-finite position or velocity: the step is too large for the "
                           "forces; reduce Numerics.dt / raise Numerics.dt_fraction"),
    ErrorCode.OVERLAP: ("overlap beyond Numerics.max_overlap: contacts too soft for the impact "
                        "speeds; raise Numerics.stiffness (and the step shrinks with it)"),
    ErrorCode.BELOW_WALL: ("a particle passed through the bottom wall: impacts too violent for "
                           "the stiffness or the step; raise Numerics.stiffness or dt_fraction"),
    ErrorCode.FLUID_TOP: ("a particle reached the top of the fluid grid (`simulate` and `sweep` "
                          "grow it and retry; elsewhere raise Numerics.fluid_height)"),
    ErrorCode.TRANSPORT_DIED: "transport died: the bed came to rest (not an error; the run "
                              "stopped and the dead span was not averaged)",
}


def describe_error(code: int) -> str:
    """Human-readable list of the problems encoded in `code` (ErrorCode bits; "no error" for 0)."""
    parts = [text for bit, text in _ERROR_TEXT.items() if int(code) & bit]
    return "; ".join(parts) if parts else "no error"


class SimulationError(RuntimeError):
    """A run went unstable (`simulate`, `run_to_steady`, `sensitivity`: jaxsed's one exception
    for it). Attributes: `code` (ErrorCode bits), `particle`, `time`."""

    def __init__(self, code: int, particle: int, time: float, detail: str = ""):
        self.code, self.particle, self.time = ErrorCode(code), particle, time
        super().__init__(f"simulation stopped at t = {time:.6g} (particle {particle}): "
                         f"{describe_error(code)}{detail}")

    @classmethod
    def from_state(cls, state: SimState, detail: str = "") -> SimulationError:
        code, particle, when = jax.device_get((state.error, state.error_particle,
                                               state.error_time))
        return cls(int(code), int(particle), float(when), detail)


class Particles(eqx.Module):
    """Per-particle arrays, all of shape [N], in the order given to `init_particles`."""

    cell: jax.Array
    """int32 column index of the neighbour grid along x (0 … n_cells − 1)."""
    x_local: jax.Array
    """Offset of the centre inside its column, in [0, cell_width)."""
    z: jax.Array
    """Height of the centre above the bottom wall."""
    vx: jax.Array
    vz: jax.Array
    omega: jax.Array
    """Angular velocity about +y (surface velocity ω ŷ × r)."""
    ax: jax.Array
    """Accelerations of the last force evaluation (velocity Verlet carries them)."""
    az: jax.Array
    alpha: jax.Array
    diameter: jax.Array
    fixed: jax.Array
    """bool: glued particles (infinite mass, zero velocity)."""
    cell_width: float = eqx.field(static=True)
    n_cells: int = eqx.field(static=True)

    @property
    def x(self) -> jax.Array:
        """Absolute position along the periodic direction, in [0, length)."""
        return self.cell * self.cell_width + self.x_local

    @property
    def mass(self) -> jax.Array:
        """Dry mass π d³/6 in ρ_p d³ (also the buoyant weight in ρ_p g̃ d³)."""
        return jnp.pi / 6.0 * self.diameter**3

    @property
    def count(self) -> int:
        return self.z.shape[0]


class Contacts(eqx.Module):
    """Verlet neighbour table with the tangential spring history of each slot.

    The table is full (each pair stored for both partners); `nbr == N` marks an empty slot. The
    scalar spring ξ of a pair is the same in both of its slots (the tangent flips with the normal).
    """

    nbr: jax.Array
    """int32 [K, N] partner of slot k of particle i, N for empty (slot-major: the force loop
    reads one contiguous row per slot)."""
    xi: jax.Array
    """[K, N] tangential spring elongation of each slot."""
    reach: jax.Array
    """[K, N] R_i + R_j of each slot; 0 for empty slots, which therefore never touch."""
    sqrt_m_red: jax.Array
    """[K, N] sqrt of the pair's dry reduced mass (m_i against a glued partner), for γ_n."""
    xi_wall: jax.Array
    """[N] tangential spring of the contact with the bottom wall."""
    margin: jax.Array
    """[N] h_i, half of grain i's skin, fixed at the last rebuild (`neighbors.margins`): the
    table holds every pair closer than R_i + R_j + h_i + h_j, so it stays valid while every
    grain has moved less than its own h_i."""
    travel: jax.Array
    """Upper bound of the largest share of its margin any grain has moved since the last
    rebuild, Σ_steps Δt·max_i |v_i|/h_i: the table is valid while it is below 1 (one reduction
    per step, no position bookkeeping)."""
    n_rebuilds: jax.Array
    """int32 number of rebuilds so far (reported, never used for control)."""
    window: int = eqx.field(static=True)
    """Candidate slots per 3-cell column window of the search."""
    cell_height: float = eqx.field(static=True)
    skin: float = eqx.field(static=True)
    """Skin of the fastest grain (Numerics.skin), which sizes the search's cells."""
    bed_skin: float = eqx.field(static=True)
    """Skin of a grain at rest (Numerics.bed_skin; = skin for one skin for all)."""

    @property
    def capacity(self) -> int:
        return self.nbr.shape[0]


class FluidColumn(eqx.Module):
    """The horizontally averaged fluid (MODEL.md 5): cell-centred u_x on a static `FluidGrid`."""

    u: jax.Array
    """[M] fluid velocity u_x at the cell centres."""
    tau: jax.Array
    """[M+1] fluid shear stress τ_f at the faces from the last update (wall face first)."""
    du_dt: jax.Array
    """[M] ∂u_x/∂t over the last update × Numerics.fluid_inertia (drives the added-mass force,
    MODEL.md 4.4; the same factor as on the fluid's own ρ_f ∂_t u)."""
    since_update: jax.Array
    """int32 DEM steps since the last fluid update (the update is due at Numerics.fluid_every)."""
    grid: FluidGrid = eqx.field(static=True)


class SimState(eqx.Module):
    """Everything needed to continue a run exactly."""

    particles: Particles
    contacts: Contacts
    fluid: FluidColumn | None
    """Fluid column (None for a dry scene)."""
    t: jax.Array
    """float64 simulated time in sqrt(d/g̃)."""
    error: jax.Array
    """int32 OR of ErrorCode bits; 0 = healthy. The integration stops at the first error."""
    error_particle: jax.Array
    """int32 index of the particle that raised the first error (−1 if none)."""
    error_time: jax.Array
    """float64 time of the first error (NaN if none)."""
    max_overlap: jax.Array
    """Largest overlap seen since the last sample (in d)."""
    bottom_impulse: jax.Array
    """float64 ∫ F_bottom dt since t = 0: time integral of the horizontal force (ρ_p g̃ d³) that
    the mobile grains and the fluid exert on the glued grains and the wall. Its rate is the stress
    the bed passes to the bottom (τ·L in a steady state): a momentum-balance readout."""
