"""JAX's persistent compilation cache, set up for jaxsed's programs.

Every shape of a run (grains, slots, fluid cells, chunk length) is its own XLA program, and a
fresh process compiles them all again: the CLI's tiny run spends 15 s in a new process, 7 s
when its programs come from this cache (benchmarks/RESULTS.md, "Compilation cache"). The cache
key is JAX's (the program, its compile options, the jax and jaxlib versions); the folder adds
the CPU's model and feature flags because XLA:CPU compiles for the host's instruction set.
Native kernels are called by name, so a cached program calls the kernels of this process.

JAX's own size bound (`jax_compilation_cache_max_size`) is not used: it takes a file lock and
scans the whole folder at every write, and it fails (a warning per write) on a folder whose
entries were written without it. `enable` trims the folder once instead, oldest first. As in
JAX's default mode, processes that share the folder do not lock it: one that reads an entry
while another writes it gets a warning and compiles the program itself.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

import jax
from jax.experimental.compilation_cache import compilation_cache

__all__ = ["default_dir", "enable", "environment", "prune"]

MAX_BYTES = 2 << 30
"""Default size bound of the cache folder, kept by `prune` when the cache is enabled."""


def default_dir() -> Path:
    """<jaxsed cache>/xla-<hash of the CPU's model and flags> (`native.cache_dir`)."""
    from jaxsed.native import cache_dir, cpu_signature

    cpu = hashlib.sha256(cpu_signature().encode()).hexdigest()[:12]
    return cache_dir() / f"xla-{cpu}"


def enable(path: str | os.PathLike | None = None, *, max_bytes: int = MAX_BYTES) -> Path:
    """Keep every compiled program of this process on disk, and load one instead of compiling.

    `path` None: the folder already configured (`$JAX_COMPILATION_CACHE_DIR` or
    `jax.config`), else `default_dir()`. Programs of any compile time and size are kept (JAX's
    defaults keep only those over 1 s: the tiny run's fresh process then takes 13 s, not 7 s).
    The folder is first trimmed to `max_bytes` (`prune`), unless it is one configured outside
    this call: that one is the user's, perhaps shared with other work, and keeps its own bound
    (`jax_compilation_cache_max_size`) and contents. Programs compiled before the call are not
    kept. Returns the folder.

    Raises ValueError for a `max_bytes` below 1 MiB."""
    if max_bytes < 1 << 20:
        raise ValueError(f"max_bytes = {max_bytes}: choose at least 1 MiB (1048576)")
    folder, values, configured = _settings(path)
    folder.mkdir(parents=True, exist_ok=True)
    if not configured:
        prune(folder, max_bytes)
    for name, value in values.items():
        jax.config.update(name, value)
    compilation_cache.reset_cache()  # JAX reads these settings at its first compilation
    return folder


def environment(path: str | os.PathLike | None = None) -> dict[str, str]:
    """The environment variables that make a child process start with the cache `enable(path)`
    sets up here (JAX reads `JAX_<SETTING>` when it is imported); the child does not trim it."""
    _, values, _ = _settings(path)
    return {name.upper(): str(value) for name, value in values.items()}


def prune(folder: str | os.PathLike, max_bytes: int) -> int:
    """Delete the least recently used entries of the cache `folder` (by access or write time,
    whichever is later) until the rest take at most `max_bytes`. Returns the count deleted."""
    entries = []
    for path in Path(folder).glob("*-cache"):
        try:
            info = path.stat()
        except FileNotFoundError:  # another process pruned it
            continue
        entries.append((max(info.st_atime, info.st_mtime), info.st_size, path))
    total = sum(size for _, size, _ in entries)
    deleted = 0
    for _, size, path in sorted(entries, key=lambda entry: entry[0]):
        if total <= max_bytes:
            break
        path.unlink(missing_ok=True)
        total -= size
        deleted += 1
    return deleted


def _settings(path) -> tuple[Path, dict[str, object], bool]:
    """(folder, JAX settings, whether the folder was configured outside jaxsed): a configured
    folder keeps its own size bound, so the settings leave it out."""
    configured = path is None and bool(jax.config.jax_compilation_cache_dir)
    if path is None:
        path = jax.config.jax_compilation_cache_dir or default_dir()
    folder = Path(path).expanduser()
    values = {
        "jax_enable_compilation_cache": True,
        "jax_compilation_cache_dir": str(folder),
        "jax_persistent_cache_min_compile_time_secs": 0.0,
        "jax_persistent_cache_min_entry_size_bytes": -1,
    }
    if not configured:
        values["jax_compilation_cache_max_size"] = -1  # no lock and scan at every write (above)
    return folder, values, configured
