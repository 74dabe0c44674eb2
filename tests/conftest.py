"""Shared fixtures: one settled dry bed of L = 40 d that the fluid tests dress with a column;
one compilation cache for the run."""

import os
import shutil
import tempfile

import pytest

import jaxsed as js
from jaxsed import compile_cache

# One fresh persistent compilation cache per test run, shared by the xdist workers (spawned after
# this module is imported in the controller, they inherit the variables) and by the processes the
# tests start (the CLI's killed run, the split run, the two-device sweep): a program compiled
# once in the run is loaded, not compiled, by any other process. Nothing is kept from an earlier
# run (pytest_unconfigure removes the folder).
if "JAXSED_TEST_COMPILE_CACHE" not in os.environ:
    os.environ["JAXSED_TEST_COMPILE_CACHE"] = tempfile.mkdtemp(prefix="jaxsed-test-xla-")
os.environ.update(compile_cache.environment(os.environ["JAXSED_TEST_COMPILE_CACHE"]))
compile_cache.enable(os.environ["JAXSED_TEST_COMPILE_CACHE"])

BED_LENGTH = 40.0


GROUPS = {
    # the CLI's tiny run and sweep and the notebooks at smoke size have the same shapes: in one
    # process each program is compiled once (the notebooks: 206 s in separate workers, 46 s
    # after the CLI tests)
    "test_cli.py": "tiny-run-shapes", "test_notebooks.py": "tiny-run-shapes",
    # modules whose module-scoped fixtures or per-module caches (settled beds, relaxed columns,
    # a spun-up bed: 20–35 s each) both workers built when their tests were spread over them
    "test_native.py": "test_native", "test_diagnostics.py": "test_diagnostics",
    "test_sweep.py": "test_sweep", "test_sensitivity.py": "test_sensitivity",
}
"""xdist groups (`--dist loadgroup`, pyproject.toml): the tests of a group run in one worker."""


def pytest_unconfigure(config):
    if not hasattr(config, "workerinput"):  # the controller, or a run without workers
        shutil.rmtree(os.environ["JAXSED_TEST_COMPILE_CACHE"], ignore_errors=True)


def pytest_collection_modifyitems(items):
    for item in items:
        group = GROUPS.get(item.path.name)
        if group is not None:
            item.add_marker(pytest.mark.xdist_group(group))


@pytest.fixture(scope="session")
def dry_bed():
    """A settled bed (float64, default layers and polydispersity) of length BED_LENGTH."""
    return js.init(js.Scene(fluid=False, length=BED_LENGTH), js.Numerics(), seed=0)


@pytest.fixture(scope="module", autouse=True)
def _release_compiled_programs():
    """Drop JAX's compiled programs after a test module once the process holds more than 3 GB:
    the suite compiles hundreds of chunk programs (every shape is its own), and holding all of
    them took the process to 5.4 GB and an abort inside the XLA compiler near the end."""
    yield
    import os

    import jax

    try:
        with open("/proc/self/statm") as statm:
            resident = int(statm.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except OSError:  # not Linux: always release
        resident = 1 << 62
    if resident > 3 << 30:
        jax.clear_caches()
