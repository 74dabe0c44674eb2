"""Native CPU kernels: C++ sources in `jaxsed/native/`, built on first use, called through XLA FFI.

Seven kernels, compiled into one library, each splitting its grains over XLA's thread pool
(`native/parallel.h`): the contact slot loop (`native/contact_slots.cc`, the same law as
`contacts._slot_sums_xla`), the fluid's force on each grain (`native/fluid_forces.cc`, as
`coupling._fluid_forces_xla`), the grains' fields on the fluid grid (`native/grid_fields.cc`,
as `fields._grid_fields_xla`) and, in the same file, the drag fields of the fluid update (as
`coupling._drag_fields_xla`: the drag factors and the fields in one pass), the neighbour
table's rebuild (`native/neighbor_table.cc`, as `neighbors.build_table` with the springs
carried over), and the end of a step (`native/step_end.cc`, as `step._step_end_xla`: the final
kick, the error bits and the step's reductions in one pass), and the contact part of a profile
sample (`native/contact_sample.cc`, as `diagnostics._contact_rows_xla`). Compiled with
the system's C++ compiler (`$CXX`, else `c++`, `g++` or `clang++`) against the XLA FFI headers
that ship with jaxlib, for this machine's CPU (`-march=native`), into a cache keyed by the
sources, the flags, the compiler, jaxlib and the CPU (`$JAXSED_CACHE`, else
`$XDG_CACHE_HOME/jaxsed`, else `~/.cache/jaxsed`); the library is written under a temporary
name and renamed, so concurrent processes never load a half-written file.
Building takes ≈ 10 s once per machine; a missing compiler or a failed build is reported by
`unavailable_reason()` and `Numerics.kernel = "auto"` then falls back to XLA.
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import os
import platform
import shutil
import subprocess
import tempfile
import warnings
from pathlib import Path

import jax
import jax.numpy as jnp
import jaxlib
import numpy as np

__all__ = ["CONTACT_SLOTS", "FLUID_FORCES", "GRID_FIELDS", "DRAG_FIELDS", "NEIGHBOR_TABLE",
           "STEP_END", "CONTACT_SAMPLE", "MAX_FIELDS", "build", "load", "unavailable_reason",
           "resolve", "cell_lookup"]

SOURCE_DIR = Path(__file__).with_name("native")
SOURCES = ("contact_slots.cc", "fluid_forces.cc", "grid_fields.cc", "neighbor_table.cc",
           "step_end.cc", "contact_sample.cc")
"""The kernels' sources, compiled into one library."""
HEADERS = ("parallel.h", "fluid_grid.h")
CONTACT_SLOTS = {"float32": "jaxsed_contact_slots_f32", "float64": "jaxsed_contact_slots_f64"}
"""FFI target name of the contact slot loop for each precision."""
FLUID_FORCES = {"float32": "jaxsed_fluid_forces_f32", "float64": "jaxsed_fluid_forces_f64"}
"""FFI target name of the fluid's force on the grains for each precision."""
GRID_FIELDS = {"float32": "jaxsed_grid_fields_f32", "float64": "jaxsed_grid_fields_f64"}
"""FFI target name of the grains' fields on the fluid grid for each precision."""
NEIGHBOR_TABLE = {"float32": "jaxsed_neighbor_table_f32",
                  "float64": "jaxsed_neighbor_table_f64"}
"""FFI target name of the neighbour-table rebuild for each precision."""
MAX_FIELDS = 4
"""Most weight rows the native grid-fields call takes (its loops are unrolled per count)."""
DRAG_FIELDS = {"float32": "jaxsed_drag_fields_f32", "float64": "jaxsed_drag_fields_f64"}
"""FFI target name of the fluid update's drag fields (φ, β, drag) for each precision."""
STEP_END = {"float32": "jaxsed_step_end_f32", "float64": "jaxsed_step_end_f64"}
"""FFI target name of the end of a step (final kick, error bits, reductions) per precision."""
CONTACT_SAMPLE = {"float32": "jaxsed_contact_sample_f32",
                  "float64": "jaxsed_contact_sample_f64"}
"""FFI target name of a profile sample's contact rows, per precision of the slots' forces."""
_SYMBOLS = {CONTACT_SAMPLE["float32"]: "JaxsedContactSampleF32",
            CONTACT_SAMPLE["float64"]: "JaxsedContactSampleF64",
            CONTACT_SLOTS["float32"]: "JaxsedContactSlotsF32",
            CONTACT_SLOTS["float64"]: "JaxsedContactSlotsF64",
            FLUID_FORCES["float32"]: "JaxsedFluidForcesF32",
            FLUID_FORCES["float64"]: "JaxsedFluidForcesF64",
            GRID_FIELDS["float32"]: "JaxsedGridFieldsF32",
            GRID_FIELDS["float64"]: "JaxsedGridFieldsF64",
            DRAG_FIELDS["float32"]: "JaxsedDragFieldsF32",
            DRAG_FIELDS["float64"]: "JaxsedDragFieldsF64",
            NEIGHBOR_TABLE["float32"]: "JaxsedNeighborTableF32",
            NEIGHBOR_TABLE["float64"]: "JaxsedNeighborTableF64",
            STEP_END["float32"]: "JaxsedStepEndF32",
            STEP_END["float64"]: "JaxsedStepEndF64"}
FLAGS = ("-O3", "-march=native", "-fno-math-errno", "-fopenmp-simd", "-std=c++17", "-shared",
         "-fPIC")
"""-fno-math-errno lets the compiler vectorise the loop with sqrt; no -ffast-math (it would
reorder the sums and drop the NaN checks); -fopenmp-simd honours `#pragma omp simd` (the
reductions of native/step_end.cc) without OpenMP's runtime."""
GCC_FLAGS = ("-mtune-ctrl=^use_gather_2parts,^use_gather_4parts,^use_gather",)
"""GCC only: load a vector of partners element by element instead of with AVX2 gather
instructions, which are slow on many x86 cores (the contact slots took about twice as long with
gathers: benchmarks/RESULTS.md, "Native kernels")."""


def _compiler() -> str | None:
    for name in (os.environ.get("CXX"), "c++", "g++", "clang++"):
        if name and shutil.which(name):
            return shutil.which(name)
    return None


def cache_dir() -> Path:
    """jaxsed's cache folder: $JAXSED_CACHE, else $XDG_CACHE_HOME/jaxsed or ~/.cache/jaxsed."""
    if os.environ.get("JAXSED_CACHE"):
        return Path(os.environ["JAXSED_CACHE"])
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "jaxsed"


def cpu_signature() -> str:
    """Model and feature flags of this CPU (the library is built with -march=native)."""
    try:
        lines = Path("/proc/cpuinfo").read_text().splitlines()
    except OSError:
        return platform.processor() or platform.machine()
    keep = [line for line in lines if line.startswith(("model name", "flags"))][:2]
    return "\n".join(keep) or platform.machine()


def build() -> Path:
    """Path of the compiled library of SOURCES, compiling it if it is not cached yet.

    Raises RuntimeError naming the compiler, the command and its first error lines."""
    cxx = _compiler()
    if cxx is None:
        raise RuntimeError("no C++ compiler found (set $CXX, or install g++ or clang++)")
    sources = [SOURCE_DIR / name for name in SOURCES]
    include = jax.ffi.include_dir()
    version = subprocess.run([cxx, "--version"], capture_output=True, text=True).stdout
    flags = FLAGS + (GCC_FLAGS if "Free Software Foundation" in version else ())
    texts = [(SOURCE_DIR / name).read_text() for name in SOURCES + HEADERS]
    key = hashlib.sha256("\0".join([*texts, " ".join(flags),
                                    version, jaxlib.__version__, cpu_signature()]).encode())
    cache = cache_dir()
    target = cache / f"kernels-{key.hexdigest()[:16]}.so"
    if target.exists():
        return target
    cache.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=cache, prefix=".kernels-", suffix=".so")
    os.close(fd)
    command = [cxx, *flags, "-I", include, *map(str, sources), "-o", tmp]
    done = subprocess.run(command, capture_output=True, text=True)
    if done.returncode != 0 and flags != FLAGS:  # a GCC that lacks those tuning names
        command = [cxx, *FLAGS, "-I", include, *map(str, sources), "-o", tmp]
        done = subprocess.run(command, capture_output=True, text=True)
    if done.returncode != 0:
        os.unlink(tmp)
        errors = [line for line in done.stderr.splitlines() if "error" in line][:5]
        raise RuntimeError(f"building {', '.join(SOURCES)} failed ({' '.join(command)}):\n"
                           + "\n".join(errors or done.stderr.splitlines()[-5:]))
    os.replace(tmp, target)
    return target


@functools.cache
def _loaded() -> str | None:
    """Build, load and register the kernels once per process; None on success, else why not."""
    try:
        library = ctypes.CDLL(str(build()))
    except (RuntimeError, OSError, AttributeError) as error:
        return str(error)
    for name, symbol in _SYMBOLS.items():
        jax.ffi.register_ffi_target(name, jax.ffi.pycapsule(getattr(library, symbol)),
                                    platform="cpu")
    return None


def unavailable_reason() -> str | None:
    """None when the native kernels are built and registered in this process, else the reason."""
    return _loaded()


def load():
    """Build and register the native kernels; RuntimeError with the reason if that fails."""
    reason = _loaded()
    if reason is not None:
        raise RuntimeError(f"the native kernels are not available: {reason}")


@functools.cache
def _warn_fallback(reason: str):
    warnings.warn(f"jaxsed: the native kernels are not available ({reason}); the XLA "
                  "formulation runs instead (≈ 3× slower on CPU). Numerics(kernel='xla') "
                  "silences this.", RuntimeWarning, stacklevel=3)


def resolve(choice: str) -> str:
    """The kernel a `Numerics.kernel` choice runs on the default backend: "native" or
    "xla". "native" off a CPU or without a working build raises ValueError saying why."""
    on_cpu = jax.default_backend() == "cpu"
    if choice == "xla":
        return "xla"
    if choice == "native":
        if not on_cpu:
            raise ValueError("Numerics.kernel = 'native' runs on CPU only (the default "
                             f"backend is {jax.default_backend()!r}): use 'auto' or 'xla'")
        reason = unavailable_reason()
        if reason is not None:
            raise ValueError(f"Numerics.kernel = 'native' cannot be used: {reason}. "
                             "Use 'auto' or 'xla'.")
        return "native"
    if not on_cpu:
        return "xla"
    reason = unavailable_reason()
    if reason is not None:
        _warn_fallback(reason)
        return "xla"
    return "native"


def cell_lookup(grid):
    """(table, attributes) that the kernels' `jaxsed::CellOf` (native/fluid_grid.h) reads for
    `FluidGrid.cell_of`: the int32 table of cells at resolution dz (a dummy entry on a uniform
    grid) and the call attributes `dz` and `stretched`; the upper faces go with it in the
    precision of the heights looked up."""
    stretched = grid.stretch != 1.0
    table = grid._fine_cells if stretched else np.zeros(1, np.int32)
    return jnp.asarray(table, jnp.int32), dict(dz=float(grid.dz), stretched=stretched)
