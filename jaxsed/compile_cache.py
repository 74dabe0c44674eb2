"""JAX's persistent compilation cache, set up for jaxsed's programs.

Every shape of a run (grains, slots, fluid cells, chunk length) is its own XLA program, and a
fresh process compiles them all again: the CLI's tiny run spends 15 s in a new process, 7 s
when its programs come from this cache (benchmarks/RESULTS.md, "Compilation cache"). The cache
key is JAX's (the program, its compile options, the jax and jaxlib versions); the folder adds
the CPU's model and feature flags because XLA:CPU compiles for the host's instruction set.
Native kernels are called by name, so a cached program calls the kernels of this process.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

import jax
from jax.experimental.compilation_cache import compilation_cache

__all__ = ["default_dir", "enable", "environment"]

MAX_BYTES = 2 << 30
"""Default size bound of the cache (least recently used entries go first)."""


def default_dir() -> Path:
    """<jaxsed cache>/xla-<hash of the CPU's model and flags> (`native.cache_dir`)."""
    from jaxsed.native import cache_dir, cpu_signature

    cpu = hashlib.sha256(cpu_signature().encode()).hexdigest()[:12]
    return cache_dir() / f"xla-{cpu}"


def enable(path: str | os.PathLike | None = None, *, max_bytes: int = MAX_BYTES) -> Path:
    """Keep every compiled program of this process on disk, and load one instead of compiling.

    `path` None: the folder already configured (`$JAX_COMPILATION_CACHE_DIR` or
    `jax.config`), else `default_dir()`. Programs of any compile time and size are kept (JAX's
    defaults keep only those over 1 s: the tiny run's fresh process then takes 13 s, not 7 s);
    `max_bytes` bounds the folder (≥ 1 MiB, or -1: unbounded and unlocked, for one process at a
    time). Programs compiled before the call are not kept. Returns the folder.

    Raises ValueError for a `max_bytes` out of range."""
    folder, values = _settings(path, max_bytes)
    folder.mkdir(parents=True, exist_ok=True)
    for name, value in values.items():
        jax.config.update(name, value)
    compilation_cache.reset_cache()  # JAX reads these settings at its first compilation
    return folder


def environment(path: str | os.PathLike | None = None, *,
                max_bytes: int = MAX_BYTES) -> dict[str, str]:
    """The environment variables that make a child process start as `enable(path, max_bytes)`
    leaves this one (JAX reads `JAX_<SETTING>` when it is imported)."""
    _, values = _settings(path, max_bytes)
    return {name.upper(): str(value) for name, value in values.items()}


def _settings(path, max_bytes: int) -> tuple[Path, dict[str, object]]:
    if max_bytes != -1 and max_bytes < 1 << 20:
        raise ValueError(f"max_bytes = {max_bytes}: choose at least 1 MiB (1048576) or -1 "
                         f"(unbounded)")
    if path is None:
        path = jax.config.jax_compilation_cache_dir or default_dir()
    folder = Path(path).expanduser()
    return folder, {
        "jax_compilation_cache_dir": str(folder),
        "jax_persistent_cache_min_compile_time_secs": 0.0,
        "jax_persistent_cache_min_entry_size_bytes": -1,
        # a bounded cache also locks the folder for every read and write (filelock), so
        # processes that share it never read an entry another one is writing
        "jax_compilation_cache_max_size": max_bytes,
    }
