"""Checkpoints: exact restart, clear mismatch errors, the last K kept, atomic folders."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxsed as js
from jaxsed.checkpoint import CheckpointMismatch, Manager, read_checkpoint
from jaxsed.step import time_step


def _leaves(tree):
    return [np.asarray(x) for x in jax.tree.leaves(tree)]


def _names(tree):
    return [jax.tree_util.keystr(path) for path, _ in jax.tree_util.tree_flatten_with_path(tree)[0]]


@pytest.fixture(scope="module")
def run():
    """A small coupled bed (L = 10 d, 3 layers, Θ = 0.3) and its Δt."""
    scene = js.Scene(length=10.0, theta=0.3, bed_layers=3)
    numerics = js.Numerics()
    state = js.init(scene, numerics, seed=0)
    return scene, numerics, state, time_step(scene, numerics,
                                             float(jnp.min(state.particles.diameter)))


@pytest.mark.parametrize("first_steps, whole_every, part_every", [
    (500, 500, 500),    # T1 and save_every multiples of profile_every (100 steps)
    (437, 1000, None),  # T1 off the sampling grid, one chunk against several
    (437, 250, 333),    # every chunk boundary off the grid, different save_every
])
def test_restart_is_exact(run, tmp_path, first_steps, whole_every, part_every):
    """simulate(T1 + T2) = simulate(T1) → save → load → simulate(T2), every array of the state
    and of the profile sums (float64, CPU), for any T1 and save_every: the profiles are sampled
    on the global step grid. Not compared: `max_overlap`, the largest overlap since the chunk
    began (a sample's readout, reset at each chunk)."""
    scene, numerics, state, dt = run
    t1, t2 = first_steps * dt, (1000 - first_steps) * dt
    whole = js.simulate(scene, state, t1 + t2, numerics, save_every=whole_every * dt)
    parts = {} if part_every is None else dict(save_every=part_every * dt)
    first = js.simulate(scene, state, t1, numerics, **parts)
    js.save_checkpoint(tmp_path / "c", first.state, scene, numerics, sums=first.sums)
    ckpt = read_checkpoint(tmp_path / "c", scene, numerics)
    assert isinstance(js.load_checkpoint(tmp_path / "c"), js.SimState)
    second = js.simulate(ckpt.scene, ckpt.state, t2, ckpt.numerics, sums=ckpt.sums, **parts)
    for name, a, b in zip(_names(whole.state), _leaves(whole.state), _leaves(second.state)):
        if name != ".max_overlap":
            np.testing.assert_array_equal(a, b, err_msg=name)
    for name, a, b in zip(_names(whole.sums), _leaves(whole.sums), _leaves(second.sums)):
        np.testing.assert_array_equal(a, b, err_msg=name)
    assert int(whole.sums.n_samples) == 10
    assert float(second.state.t) == pytest.approx(t1 + t2)
    assert not np.array_equal(_leaves(whole.state)[1], _leaves(state)[1])  # it moved


def test_mismatched_scene_or_numerics_is_refused_by_name(run, tmp_path):
    scene, numerics, state, _ = run
    js.save_checkpoint(tmp_path / "c", state, scene, numerics)
    with pytest.raises(CheckpointMismatch, match="Scene.theta = 0.3, not 0.2"):
        js.load_checkpoint(tmp_path / "c", scene.replace(theta=0.2))
    with pytest.raises(ValueError, match="Numerics.dtype = 'float64', not 'float32'"):
        js.load_checkpoint(tmp_path / "c", None, numerics.replace(dtype="float32"))
    with pytest.raises(FileNotFoundError):
        js.load_checkpoint(tmp_path / "nothing")


def test_manager_keeps_the_last_k_and_loads_the_latest(run, tmp_path):
    scene, numerics, state, _ = run
    manager = Manager(tmp_path / "m", keep=2)
    for step in range(1, 5):
        manager.save(step, state, scene, numerics, extra={"step": step})
    manager.close()
    assert sorted(p.name for p in (tmp_path / "m").iterdir() if p.name.isdigit()) == ["3", "4"]
    assert read_checkpoint(tmp_path / "m").extra == {"step": 4}
    assert not [p for p in (tmp_path / "m").rglob("*tmp*")]  # no half-written folder left
    with pytest.raises(ValueError, match="keep"):
        Manager(tmp_path / "n", keep=0)


def test_physical_scales_survive_a_checkpoint(tmp_path):
    scene = js.Scene.from_physical(d=2e-4, rho_p=2650.0, rho_f=1000.0, nu=1e-6, u_star=0.02,
                                   length=10.0, bed_layers=2)
    numerics = js.Numerics()
    state = js.init_particles(scene, numerics, x=[1.0, 4.0], z=[1.0, 1.0], fluid_surface=0.5)
    js.save_checkpoint(tmp_path / "c", state, scene, numerics)
    assert read_checkpoint(tmp_path / "c", scene, numerics).scene.scales == scene.scales


def test_a_layout_2_checkpoint_restores_and_runs_on_as_it_did():
    """A checkpoint of layout 2 (tests/data, written by the code of commit cda2f72, before the
    table kept a margin per grain) restores with its one skin as every grain's margin and its
    travel as the share of it used, and 1 time unit on it gives what that code gave."""
    from pathlib import Path

    data = Path(__file__).parent / "data"
    ckpt = read_checkpoint(data / "format2-checkpoint")
    c = ckpt.state.contacts
    assert c.bed_skin == c.skin == 0.15
    np.testing.assert_array_equal(c.margin, np.full(ckpt.state.particles.count, 0.075))
    assert 0.0 < float(c.travel) < 1.0
    later = js.simulate(ckpt.scene, ckpt.state, 1.0, ckpt.numerics, progress=False).state
    expected = np.load(data / "format2-checkpoint-later.npz")
    assert float(later.t) == pytest.approx(float(expected["t"]), abs=1e-12)
    assert int(later.contacts.n_rebuilds) == int(expected["n_rebuilds"])
    for name, value in (("z", later.particles.z), ("vx", later.particles.vx),
                        ("x", later.particles.x)):
        np.testing.assert_allclose(value, expected[name], rtol=0, atol=1e-9, err_msg=name)


def test_the_table_slot_constants_are_recomputed_not_saved(run, tmp_path):
    """A checkpoint leaves out the table's reach and reduced masses (they follow from the table
    and the grains) and restores them bit for bit."""
    import json

    scene, numerics, state, _ = run
    js.save_checkpoint(tmp_path / "c", state, scene, numerics)
    saved = json.loads((tmp_path / "c" / "arrays" / "_METADATA").read_text())["tree_metadata"]
    kinds = {key: entry["value_metadata"]["value_type"] for key, entry in saved.items()}
    assert kinds["('state', 'contacts', 'reach')"] == "None"  # an empty entry, no array
    assert kinds["('state', 'contacts', 'sqrt_m_red')"] == "None"
    assert kinds["('state', 'contacts', 'nbr')"] == "jax.Array"
    restored = js.load_checkpoint(tmp_path / "c")
    for name in ("reach", "sqrt_m_red", "nbr", "xi", "margin"):
        np.testing.assert_array_equal(getattr(restored.contacts, name),
                                      getattr(state.contacts, name), err_msg=name)
