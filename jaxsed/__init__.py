"""jaxsed — DEM + RANS simulation of non-suspended sediment transport in JAX.

The public surface is this package's namespace (`__all__`, with `js.presets`, `js.plot`,
`js.campaign`, `js.hops` and `js.paper`); the modules behind it are the implementation and may
change.

The model of Durán, Andreotti & Claudin (2012) as corrected by Pähtz & Durán (MODEL.md). Units:
length d, density ρ_p, acceleration g̃ = (1 − 1/s) g.

64-bit types are enabled on import, for the whole process (README: what that costs your own
code): float64 dynamics and the float64 accumulators of long time averages need them. The
precision of a run is chosen by `Numerics.dtype`.
"""

import jax

jax.config.update("jax_enable_x64", True)

from . import presets  # noqa: E402
from .bed import init, init_particles, kick, tile  # noqa: E402
from .compile_cache import enable as enable_compile_cache  # noqa: E402
from .coupling import fluid_profile  # noqa: E402
from .diagnostics import BagnoldInterface, Profiles, ProfileSums, bagnold, profiles  # noqa: E402
from .scene import Numerics, Scene  # noqa: E402
from .driver import Solution, simulate  # noqa: E402
from .sharding import host_devices  # noqa: E402
from .state import (Contacts, ErrorCode, Particles, SimState, SimulationError,  # noqa: E402
                    describe_error)
from .steady import SteadyCriteria, SteadyRun, SteadyVerdict, run_to_steady  # noqa: E402
from .batch import SweepResult, batch_states, sweep  # noqa: E402
from .steady_batch import run_to_steady_batch  # noqa: E402
from .transport_threshold import ThresholdFit, threshold  # noqa: E402
from .gradients import Sensitivity, sensitivity  # noqa: E402

__version__ = "0.1.0"


def __getattr__(name):
    """matplotlib (js.plot) and orbax (checkpoints, campaigns) are imported on first use only."""
    import importlib

    if name in ("plot", "checkpoint", "campaign", "hops", "paper"):
        return importlib.import_module(f".{name}", __name__)
    if name in ("save_checkpoint", "load_checkpoint", "read_checkpoint", "CheckpointManager"):
        module = importlib.import_module(".checkpoint", __name__)
        return module.Manager if name == "CheckpointManager" else getattr(module, name)
    raise AttributeError(f"module 'jaxsed' has no attribute {name!r}")

__all__ = ["Scene", "Numerics", "presets", "plot", "campaign", "hops", "paper", "init",
           "init_particles", "simulate", "Solution", "SimulationError", "SimState", "fluid_profile",
           "profiles", "bagnold", "Profiles", "ProfileSums", "BagnoldInterface", "save_checkpoint",
           "load_checkpoint", "Particles", "Contacts", "ErrorCode", "describe_error", "sweep",
           "SweepResult", "threshold", "ThresholdFit", "sensitivity", "Sensitivity",
           "run_to_steady", "run_to_steady_batch", "batch_states", "SteadyCriteria", "SteadyRun",
           "SteadyVerdict", "kick", "tile",
           "host_devices", "read_checkpoint", "CheckpointManager", "enable_compile_cache"]
