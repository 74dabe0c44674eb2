"""js.run_to_steady_batch: steady runs in step, member by member the runs run_to_steady makes."""

import textwrap

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import pytest

import jaxsed as js
from jaxsed.batch import member
from jaxsed.steady import SteadyCriteria

from helpers import on_two_host_devices

CRITERIA = SteadyCriteria(window=1.0, windows=3, max_time=4.0, dead_after=1.0)


@pytest.fixture(scope="module")
def pair():
    """Two members of one condition on a shared fluid grid: Θ = 0.2 and 0.3 on 10 d."""
    numerics = js.Numerics(dtype="float32")
    scenes = [js.Scene(s=2.65, Ga=20.0, theta=theta, e=0.9, length=10.0) for theta in (0.2, 0.3)]
    state = js.batch_states(scenes, numerics, seeds=[0, 1])
    return scenes, numerics, [member(state, i) for i in range(2)]


def _same_run(a, b):
    assert a.steady == b.steady and a.reason == b.reason
    assert a.spinup_time == b.spinup_time and a.averaged_time == b.averaged_time
    for name in ("t", "Q", "bottom_stress", "phase"):
        np.testing.assert_array_equal(a.samples[name], b.samples[name])
    if a.bagnold is None:
        assert b.bagnold is None
        return
    for name in ("z_r", "M", "mu_b", "Q"):
        assert float(getattr(a.bagnold, name)) == float(getattr(b.bagnold, name)), name
    assert a.bagnold_stderr == b.bagnold_stderr


def test_each_member_is_the_run_run_to_steady_makes(pair):
    """The batch (one member's chunks after the other's, as on a CPU) against each member's own
    run_to_steady from the same state: the same samples, verdicts and Bagnold fields, bit for
    bit; the progress hooks are called per member."""
    scenes, numerics, states = pair
    seen, done = [], []
    batch = js.run_to_steady_batch(scenes, states, numerics, average=2.0, criteria=CRITERIA,
                                   vectorize=False,
                                   on_window=lambda i, phase, w, v: seen.append((i, phase)),
                                   on_done=lambda i, run: done.append((i, run)))
    assert sorted(i for i, _ in done) == [0, 1] and all(batch[i] is run for i, run in done)
    for k, (scene, state, run) in enumerate(zip(scenes, states, batch)):
        own = []
        alone = js.run_to_steady(scene, state, numerics, average=2.0, criteria=CRITERIA,
                                 on_window=lambda phase, w, v, own=own: own.append(phase))
        _same_run(run, alone)
        assert [phase for i, phase in seen if i == k] == own


def test_a_vmapped_batch_runs_the_same_windows(pair):
    """vectorize=True: the one vmapped program an accelerator runs. Its float32 sums may round
    apart from the single-run program's (a reduction in another order), so the runs are compared
    by their windows' times, their first samples and their mean Q within the noise."""
    scenes, numerics, states = pair
    vmapped = js.run_to_steady_batch(scenes, states, numerics, average=2.0, criteria=CRITERIA,
                                     vectorize=True)
    looped = js.run_to_steady_batch(scenes, states, numerics, average=2.0, criteria=CRITERIA,
                                    vectorize=False)
    for a, b in zip(vmapped, looped):
        np.testing.assert_allclose(a.samples["t"], b.samples["t"])
        assert np.mean(a.samples["Q"]) == pytest.approx(np.mean(b.samples["Q"]), rel=0.3)
        # the first samples agree to rounding before the grains' chaos parts them (Q[2] of the
        # Θ = 0.2 member: 0.07554 vmapped, 0.07530 looped)
        np.testing.assert_allclose(a.samples["Q"][:3], b.samples["Q"][:3], rtol=0.01)


def test_an_unstable_member_stops_alone(pair):
    """A NaN velocity in member 1: it gets its SimulationError (which grain, when), member 0
    runs on to the end as if alone."""
    scenes, numerics, states = pair
    broken = eqx.tree_at(lambda s: s.particles.vx, states[1],
                         states[1].particles.vx.at[5].set(jnp.nan))
    good, bad = js.run_to_steady_batch(scenes, [states[0], broken], numerics, average=2.0,
                                       criteria=CRITERIA, vectorize=False)
    assert isinstance(bad, js.SimulationError)
    _same_run(good, js.run_to_steady(scenes[0], states[0], numerics, average=2.0,
                                     criteria=CRITERIA))


def test_bad_input_is_refused(pair):
    scenes, numerics, states = pair
    with pytest.raises(ValueError, match="one of each per member"):
        js.run_to_steady_batch(scenes, states[:1], numerics)
    with pytest.raises(ValueError, match="neither a state nor a resume"):
        js.run_to_steady_batch(scenes, [states[0], None], numerics)
    with pytest.raises(ValueError, match="average"):
        js.run_to_steady_batch(scenes, states, numerics, average=-1.0)


SHARDED = textwrap.dedent("""
    import json, sys
    import jax, numpy as np
    import jaxsed as js
    from jaxsed.batch import member
    from jaxsed.steady import SteadyCriteria
    assert len(jax.devices()) == 2, jax.devices()
    numerics = js.Numerics(dtype="float32")
    scenes = [js.Scene(s=2.65, Ga=20.0, theta=t, e=0.9, length=10.0) for t in (0.2, 0.3, 0.4)]
    state = js.batch_states(scenes, numerics, seeds=[0, 0, 0])
    states = [member(state, i) for i in range(3)]
    kw = dict(average=1.0, criteria=SteadyCriteria(window=1.0, windows=3, max_time=3.0),
              vectorize=True)
    two = js.run_to_steady_batch(scenes, states, numerics, **kw)
    one = js.run_to_steady_batch(scenes, states, numerics, devices=jax.devices()[:1], **kw)
    json.dump(dict(Q=[[r.samples["Q"].tolist() for r in runs] for runs in (two, one)],
                   reason=[[r.reason for r in runs] for runs in (two, one)]), sys.stdout)
""")


@pytest.mark.slow  # a subprocess that builds and compiles for two host devices (≈ 1-2 min)
def test_sharded_over_two_devices_equals_one_device():
    """Three members over two (host) devices, padded to four, against the same batch on one
    device: jax.sharding splits the batch axis without changing any member's run."""
    out = on_two_host_devices(SHARDED)
    for two, one in zip(*out["Q"]):
        np.testing.assert_allclose(two, one, rtol=1e-6, atol=1e-9)
    assert out["reason"][0] == out["reason"][1]
