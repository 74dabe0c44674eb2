"""js.sweep: the vmapped batch equals a loop of single runs, member for member; members fail
alone; the batch grows its buffers for all; sharded over two devices equals one device."""

import os
import subprocess
import sys
import textwrap

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxsed as js
from jaxsed.batch import batch_states, member
from jaxsed.neighbors import new_contacts
from jaxsed.step import time_step

from helpers import on_two_host_devices

SCENE = js.presets.get("turbulent-bedload", length=10.0)
NUMERICS = js.Numerics(dtype="float64")
THETAS, SEEDS = (0.1, 0.3), (0, 1)


@pytest.fixture(scope="module")
def initial():
    scenes = [SCENE.replace(theta=t) for t in THETAS for _ in SEEDS]
    return batch_states(scenes, NUMERICS, [s for _ in THETAS for s in SEEDS])


@pytest.fixture(scope="module")
def swept(initial):
    return js.sweep(SCENE, NUMERICS, theta=THETAS, seeds=SEEDS, duration=1.0, average=0.5,
                    save_every=0.25, progress=False, initial=initial, vectorize=True)


def test_members_are_the_product_seed_fastest(swept):
    assert swept.size == 4
    np.testing.assert_array_equal(swept.params["theta"], [0.1, 0.1, 0.3, 0.3])
    np.testing.assert_array_equal(swept.params["seed"], [0, 1, 0, 1])
    assert swept.bagnold.M.shape == (4,) and swept.samples["Q"].shape == (4, 4)
    assert np.all(swept.status == 0)


def test_vmapped_sweep_equals_a_loop_of_single_runs(swept, initial):
    looped = js.sweep(SCENE, NUMERICS, theta=THETAS, seeds=SEEDS, duration=1.0, average=0.5,
                      save_every=0.25, progress=False, initial=initial, vectorize=False)
    assert swept.vectorized and not looped.vectorized
    for i in range(swept.size):
        scene = SCENE.replace(theta=float(swept.params["theta"][i]))
        sol = js.simulate(scene, member(initial, i), 1.0, swept.numerics, save_every=0.25,
                          average=0.5, progress=False)
        np.testing.assert_allclose(swept.samples["Q"][i], sol.samples["Q"], rtol=1e-9,
                                   atol=1e-12)
        # the unvectorized sweep runs the single-run program itself: equal to the last bit
        np.testing.assert_array_equal(looped.samples["Q"][i], sol.samples["Q"])
        bag = js.bagnold(sol.profiles, scene)
        for field in ("z_r", "mu_b", "Q", "M", "phi_r"):
            np.testing.assert_allclose(getattr(swept.bagnold, field)[i], getattr(bag, field),
                                       rtol=1e-7, err_msg=f"member {i} {field}")
        mine, theirs = member(swept.state, i).particles, sol.state.particles
        np.testing.assert_allclose(mine.z, theirs.z, rtol=0, atol=1e-8)
        np.testing.assert_allclose(mine.vx, theirs.vx, rtol=0, atol=1e-6)


def test_the_sweep_steps_at_every_members_own_time_step():
    """Over e and seeds (Δt follows e's dashpot and each bed's smallest grain): the batch's Δt
    is the smallest of the members' own, so no member steps beyond t_c,min/dt_fraction of its
    bed; a member equals its single run at that Δt."""
    scene = SCENE.replace(polydispersity=0.3)
    es, seeds = (0.9, 0.9, 0.05, 0.05), (0, 1, 0, 1)  # the sweep's order
    states = batch_states([scene.replace(e=e) for e in es], NUMERICS, list(seeds))
    sweep = js.sweep(scene, NUMERICS, theta=(0.3,), e=(0.9, 0.05), seeds=(0, 1),
                     duration=0.2, progress=False, vectorize=False, initial=states)
    np.testing.assert_array_equal(sweep.params["e"], es)
    own = [time_step(scene.replace(e=float(e)), NUMERICS,
                     float(jnp.min(member(states, i).particles.diameter)))
           for i, e in enumerate(sweep.params["e"])]
    assert len(set(own)) > 2  # the members' own steps differ
    assert sweep.dt == pytest.approx(min(own), rel=1e-12)
    i = int(np.argmax(own))  # the member whose own step is the largest
    sol = js.simulate(scene.replace(e=float(sweep.params["e"][i])), member(states, i), 0.2,
                      sweep.numerics, average=None, progress=False)
    np.testing.assert_allclose(member(sweep.state, i).particles.vx, sol.state.particles.vx,
                               rtol=0, atol=1e-12)


def test_an_unstable_member_is_reported_and_the_others_finish(initial):
    # member 1 starts with a non-finite velocity, members 2 and 3 in still fluid under no stress
    bad = initial.particles.vx.at[1, -1].set(jnp.nan)
    still = initial.fluid.u.at[2:].set(0.0)
    state = eqx.tree_at(lambda s: (s.particles.vx, s.fluid.u), initial, (bad, still))
    # dead_below 0.01: on this 10 d bed the jiggling grains of a bed under no stress carry a
    # flux of ±0.006 (either sign, seed to seed), the Θ = 0.3 member 0.025–0.03 after 0.5
    res = js.sweep(SCENE, NUMERICS, theta=(0.3, 0.0), seeds=SEEDS, duration=0.5,
                   save_every=0.25, progress=False, initial=state, dead_below=0.01)
    assert res.status[1] & js.ErrorCode.NON_FINITE
    assert res.status[0] == 0 and res.status[2] == 0 and res.status[3] == 0
    assert np.isnan(res.bagnold.M[1]) and np.isfinite(res.bagnold.M[0])
    assert not res.alive[1]
    assert not res.alive[2] and not res.alive[3], "Θ = 0 moves nothing: transport is dead"
    assert res.alive[0]
    assert any("member 1" in line and "non-finite" in line for line in res.problems())


def test_an_overflow_grows_the_buffers_of_all_members(initial):
    # three neighbour slots are too few for any packed bed: the first rebuild overflows
    trimmed = jax.tree.map(lambda a: a[:, :3] if a.ndim == 3 else a, initial.contacts)
    state = eqx.tree_at(lambda s: s.contacts, initial, trimmed)
    res = js.sweep(SCENE, NUMERICS, theta=THETAS, seeds=SEEDS, duration=0.5, save_every=0.25,
                   progress=False, initial=state)
    assert np.all(res.status == 0)
    assert member(res.state, 0).contacts.capacity > 3
    assert int(np.max(res.samples["n_rebuilds"])) > 0
    # the grown batch is the batch that never overflowed: the trimmed states (their springs
    # beyond slot 3 dropped) with buffers of the final size from the start
    window, capacity = member(res.state, 0).contacts.window, member(res.state, 0).contacts.capacity
    roomy = []
    for i in range(len(THETAS) * len(SEEDS)):
        one = member(state, i)
        c = one.contacts
        roomy.append(eqx.tree_at(lambda s: s.contacts, one, new_contacts(
            one.particles, c.cell_height, c.skin, 1.0, previous=c, at_least=(window, capacity))))
    ample = js.sweep(SCENE, NUMERICS, theta=THETAS, seeds=SEEDS, duration=0.5, save_every=0.25,
                     progress=False, initial=jax.tree.map(lambda *a: jnp.stack(a), *roomy))
    assert member(ample.state, 0).contacts.capacity == capacity  # never grown
    np.testing.assert_allclose(res.samples["Q"], ample.samples["Q"], rtol=0, atol=1e-12)
    np.testing.assert_allclose(res.state.particles.vx, ample.state.particles.vx, rtol=0,
                               atol=1e-12)


def test_invalid_sweep_arguments_name_the_parameter():
    with pytest.raises(ValueError, match="theta"):
        js.sweep(SCENE, NUMERICS, theta=[], duration=1.0)
    with pytest.raises(ValueError, match="duration"):
        js.sweep(SCENE, NUMERICS, theta=[0.1], duration=-1.0)
    with pytest.raises(ValueError, match="seeds"):
        js.sweep(SCENE, NUMERICS, theta=[0.1], seeds=[], duration=1.0)


SHARDED = textwrap.dedent("""
    import json, sys
    import jax, numpy as np
    import jaxsed as js
    assert len(jax.devices()) == 2, jax.devices()
    scene = js.presets.get("turbulent-bedload", length=10.0)
    from jaxsed.batch import batch_states
    thetas = [0.1, 0.2, 0.3]
    initial = batch_states([scene.replace(theta=t) for t in thetas], js.Numerics(), [0, 0, 0])
    kw = dict(theta=thetas, duration=0.5, save_every=0.25, progress=False, initial=initial)
    two = js.sweep(scene, js.Numerics(), **kw)
    one = js.sweep(scene, js.Numerics(), devices=jax.devices()[:1], vectorize=True, **kw)
    out = dict(devices=[two.devices, one.devices], size=[two.size, one.size],
               Q=[two.samples["Q"].tolist(), one.samples["Q"].tolist()],
               M=[two.bagnold.M.tolist(), one.bagnold.M.tolist()],
               z=[np.asarray(two.state.particles.z).tolist(),
                  np.asarray(one.state.particles.z).tolist()])
    json.dump(out, sys.stdout)
""")


@pytest.mark.slow  # ≈ 76 s of a worker (a subprocess that builds and compiles): the default
# suite ran 923 s with it on 2026-12-18, over 15 min; test_sharding's split run keeps the
# device split of one run in the default suite
def test_sharded_over_two_devices_equals_one_device():
    out = on_two_host_devices(SHARDED)
    assert out["devices"] == [2, 1] and out["size"] == [3, 3]  # padded to 4 on two devices
    np.testing.assert_allclose(*out["Q"], rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(*out["M"], rtol=1e-12)
    np.testing.assert_allclose(*out["z"], rtol=0, atol=1e-12)


DISTRIBUTED = textwrap.dedent("""
    import json, sys
    import jax
    rank, port = int(sys.argv[1]), sys.argv[2]
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(coordinator_address=f"127.0.0.1:{port}", num_processes=2,
                               process_id=rank)
    import jaxsed as js
    scene = js.presets.get("turbulent-bedload", length=10.0)
    res = js.sweep(scene, js.Numerics(), theta=[0.1, 0.2, 0.3], duration=0.5,
                   save_every=0.25, progress=False)
    if rank == 0:
        json.dump(dict(Q=res.samples["Q"].tolist(), M=res.bagnold.M.tolist(),
                       theta=res.params["theta"].tolist(), processes=jax.process_count()),
                  sys.stdout)
""")


@pytest.mark.slow  # ≈ 60 s: two processes that each build and compile
def test_two_processes_under_jax_distributed_equal_one_process():
    import json
    import socket

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = str(sock.getsockname()[1])
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    procs = [subprocess.Popen([sys.executable, "-c", DISTRIBUTED, str(rank), port],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
             for rank in (0, 1)]
    outputs = [p.communicate(timeout=900) for p in procs]
    for p, (_, err) in zip(procs, outputs):
        assert p.returncode == 0, err[-3000:]
    out = json.loads(outputs[0][0].strip().splitlines()[-1])
    assert out["processes"] == 2 and out["theta"] == [0.1, 0.2, 0.3]
    single = js.sweep(js.presets.get("turbulent-bedload", length=10.0), js.Numerics(),
                      theta=[0.1, 0.2, 0.3], duration=0.5, save_every=0.25, progress=False)
    np.testing.assert_allclose(out["Q"], single.samples["Q"], rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(out["M"], single.bagnold.M, rtol=1e-12)
