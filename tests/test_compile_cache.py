"""The persistent compilation cache (jaxsed.compile_cache): a fresh process loads the programs
another one compiled, native kernel calls included, and computes the same numbers."""

import json
import os
import subprocess
import sys

import pytest

from jaxsed import compile_cache

RUN = """
import json, jax, numpy as np
import jaxsed as js
events = []
jax.monitoring.register_event_listener(lambda name, **kw: events.append(name))
scene = js.Scene(fluid=False, length=6.0)
state = js.init_particles(scene, x=np.arange(6.0) + 0.5, z=0.5 + 0.1 * np.arange(6.0),
                          vx=np.linspace(-1.0, 1.0, 6), vz=np.zeros(6))
sol = js.simulate(scene, state, 0.3, progress=False)
print(json.dumps({"requests": events.count("/jax/compilation_cache/compile_requests_use_cache"),
                  "hits": events.count("/jax/compilation_cache/cache_hits"),
                  "z": np.asarray(sol.state.particles.z).tolist()}))
"""


def _run_fresh(folder):
    env = {**os.environ, **compile_cache.environment(folder)}
    done = subprocess.run([sys.executable, "-c", RUN], capture_output=True, text=True, env=env,
                          timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    return json.loads(done.stdout.splitlines()[-1])


def test_a_fresh_process_loads_the_programs_another_compiled(tmp_path):
    first = _run_fresh(tmp_path / "xla")
    entries = sorted(p.name for p in (tmp_path / "xla").glob("*-cache"))
    second = _run_fresh(tmp_path / "xla")
    # the first process compiles nearly all (a program it compiles twice is loaded the second time)
    assert first["requests"] > 10 * first["hits"] and entries
    assert second["hits"] == second["requests"] == first["requests"]
    assert sorted(p.name for p in (tmp_path / "xla").glob("*-cache")) == entries
    assert second["z"] == first["z"]  # bit for bit


def test_prune_deletes_the_least_recently_used_entries_first(tmp_path):
    for age, name in enumerate("edcba"):  # a is the oldest
        entry = tmp_path / f"{name}-cache"
        entry.write_bytes(bytes(1000))
        os.utime(entry, (1e9 - 1e5 * age, 1e9 - 1e5 * age))
    (tmp_path / "notes.txt").write_bytes(bytes(5000))  # not an entry: left alone
    assert compile_cache.prune(tmp_path, 2500) == 3
    assert sorted(p.name for p in tmp_path.iterdir()) == ["d-cache", "e-cache", "notes.txt"]
    assert compile_cache.prune(tmp_path, 2500) == 0


def test_a_folder_the_user_configured_keeps_its_entries_and_its_bound(tmp_path):
    """enable() in a process started with $JAX_COMPILATION_CACHE_DIR and JAX's own size bound:
    that folder is used, nothing in it is deleted, and the bound stays, also in the environment
    given to a child process."""
    (tmp_path / "old-cache").write_bytes(bytes(2 << 20))
    script = ("import jax\nfrom jaxsed import compile_cache\n"
              "child = compile_cache.environment()\n"
              "print(compile_cache.enable(max_bytes=1 << 20), "
              "jax.config.jax_compilation_cache_max_size, "
              "child['JAX_COMPILATION_CACHE_DIR'], 'JAX_COMPILATION_CACHE_MAX_SIZE' in child)")
    env = {**os.environ, "JAX_COMPILATION_CACHE_DIR": str(tmp_path),
           "JAX_COMPILATION_CACHE_MAX_SIZE": str(5 << 30)}
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                          env=env, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.split() == [str(tmp_path), str(5 << 30), str(tmp_path), "False"]
    assert (tmp_path / "old-cache").exists()


def test_max_bytes_out_of_range_is_named():
    with pytest.raises(ValueError, match="max_bytes"):
        compile_cache.enable("unused", max_bytes=1000)
