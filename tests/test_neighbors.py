"""Neighbour table against brute force; overflow detection, growth and exact re-run."""

import numpy as np
import pytest

import jaxsed as js
from jaxsed.neighbors import build_table, needs_rebuild, new_contacts
from jaxsed.driver import grow_capacity
from jaxsed.state import ErrorCode


def brute_force_pairs(x, z, diameter, fixed, length, skin, margin=None):
    """Ordered pairs (i, j) closer than R_i + R_j + skin (or + h_i + h_j, `margin` h), minimum
    image in x, no glued–glued."""
    dx = x[None, :] - x[:, None]
    dx -= length * np.round(dx / length)
    dz = z[None, :] - z[:, None]
    gap = skin if margin is None else margin[:, None] + margin[None, :]
    reach = 0.5 * (diameter[:, None] + diameter[None, :]) + gap
    close = dx * dx + dz * dz < reach * reach
    np.fill_diagonal(close, False)
    close &= ~(fixed[:, None] & fixed[None, :])
    return {(int(i), int(j)) for i, j in zip(*np.nonzero(close))}


def table_pairs(state):
    nbr = np.asarray(state.contacts.nbr).T
    n = nbr.shape[0]
    return {(i, int(j)) for i in range(n) for j in nbr[i] if j < n}


def random_configuration(rng, n, length, height, high=0):
    """Polydisperse grains, dense near the bottom, some across the periodic edge, some very high."""
    x = rng.uniform(0, length, n)
    x[: n // 10] = rng.uniform(-0.6, 0.6, n // 10) % length  # straddle the periodic edge
    z = rng.uniform(0.6, height, n)
    if high:
        z[-high:] = rng.uniform(480.0, 520.0, high)
        x[-high:] = rng.uniform(0, 3.0, high)
    d = rng.uniform(0.8, 1.2, n)
    fixed = rng.uniform(size=n) < 0.1
    return x, z, d, fixed


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("length, n, high", [(20.0, 200, 0), (7.0, 60, 0), (50.0, 400, 40)])
def test_pair_set_equals_brute_force(seed, length, n, high):
    rng = np.random.default_rng(seed)
    x, z, d, fixed = random_configuration(rng, n, length, 12.0, high)
    scene = js.Scene(fluid=False, length=length)
    numerics = js.Numerics()
    state = js.init_particles(scene, numerics, x=x, z=z, diameter=d, fixed=fixed)
    expected = brute_force_pairs(x % length, z, d, fixed, length, numerics.skin)
    assert table_pairs(state) == expected
    assert len(expected) > n  # the test is not vacuous


@pytest.mark.parametrize("seed", [0, 1])
def test_pair_set_with_a_skin_per_grain_equals_brute_force(seed):
    """With `Numerics.bed_skin` each grain's margin is (skin/2)·|v|/max|v| within [bed_skin/2,
    skin/2]; the table holds exactly the pairs closer than R_i + R_j + h_i + h_j."""
    rng = np.random.default_rng(seed)
    length, n = 30.0, 300
    x, z, d, fixed = random_configuration(rng, n, length, 12.0, high=20)
    speed = np.where(fixed, 0.0, 10.0 * rng.uniform(0.0, 1.0, n) ** 2)
    angle = rng.uniform(0, 2 * np.pi, n)
    vx, vz = speed * np.cos(angle), speed * np.sin(angle)
    scene = js.Scene(fluid=False, length=length)
    numerics = js.Numerics(skin=0.6, bed_skin=0.1)
    state = js.init_particles(scene, numerics, x=x, z=z, vx=vx, vz=vz, diameter=d, fixed=fixed)
    margin = np.clip(0.3 * speed / speed.max(), 0.05, 0.3)
    np.testing.assert_allclose(np.asarray(state.contacts.margin), margin, rtol=1e-12)
    between = np.mean((margin > 0.05) & (margin < 0.3))
    assert np.mean(margin == 0.05) > 0.1 and between > 0.3, between  # margins of every kind
    expected = brute_force_pairs(x % length, z, d, fixed, length, None, margin)
    assert table_pairs(state) == expected
    wide = brute_force_pairs(x % length, z, d, fixed, length, numerics.skin)
    narrow = brute_force_pairs(x % length, z, d, fixed, length, numerics.bed_skin)
    assert narrow < expected < wide  # neither skin alone


def test_overflow_bits_are_set_not_silent():
    rng = np.random.default_rng(3)
    x, z, d, fixed = random_configuration(rng, 300, 20.0, 10.0)
    scene = js.Scene(fluid=False, length=20.0)
    state = js.init_particles(scene, js.Numerics(), x=x, z=z, diameter=d, fixed=fixed)
    c = state.contacts
    _, window, count = build_table(state.particles, c.cell_height, c.margin, 2, 2)
    assert int(window) > 2 and int(count) > 2


def _bed(length=12.0, dtype="float64"):
    scene = js.Scene(fluid=False, length=length, bed_layers=6.0)
    numerics = js.Numerics(dtype=dtype)
    return scene, numerics, js.init(scene, numerics, seed=1)


def _kicked(scene, numerics, state, seed=0):
    """The bed with random upward kicks so that contacts change and rebuilds happen."""
    rng = np.random.default_rng(seed)
    p = state.particles
    vx = np.where(np.asarray(p.fixed), 0.0, rng.normal(0, 1.0, p.count))
    vz = np.where(np.asarray(p.fixed), 0.0, rng.uniform(0, 2.0, p.count))
    return js.init_particles(scene, numerics, x=np.asarray(p.x), z=np.asarray(p.z), vx=vx, vz=vz,
                             diameter=np.asarray(p.diameter), fixed=np.asarray(p.fixed))


def _shrunk(state, window, capacity):
    """The same state with neighbour buffers too small for what is coming."""
    import equinox as eqx

    c = state.contacts
    small = js.Contacts(nbr=c.nbr[:capacity], xi=c.xi[:capacity], reach=c.reach[:capacity],
                        sqrt_m_red=c.sqrt_m_red[:capacity], xi_wall=c.xi_wall, margin=c.margin,
                        travel=c.travel,
                        n_rebuilds=c.n_rebuilds, window=window, cell_height=c.cell_height,
                        skin=c.skin, bed_skin=c.bed_skin)
    return eqx.tree_at(lambda s: s.contacts, state, small)


def _raining(length=12.0):
    """Grains released from a loose lattice onto a glued row: they pack, and neighbours grow."""
    scene = js.Scene(fluid=False, length=length)
    numerics = js.Numerics()
    rng = np.random.default_rng(4)
    xg = np.arange(0.5, length, 1.0)
    xm, zm = np.meshgrid(np.arange(0.3, length, 1.5), np.arange(2.0, 12.0, 1.5))
    x = np.concatenate([xg, xm.ravel() + rng.uniform(-0.05, 0.05, xm.size)])
    z = np.concatenate([np.full(xg.size, 0.5), zm.ravel()])
    fixed = np.arange(x.size) < xg.size
    d = np.where(fixed, 1.0, rng.uniform(0.8, 1.2, x.size))
    return scene, numerics, js.init_particles(scene, numerics, x=x, z=z, diameter=d, fixed=fixed)


def test_overflow_is_grown_and_rerun_gives_the_never_overflowed_result(caplog):
    import equinox as eqx

    scene, numerics, state = _raining()
    c = state.contacts
    ample = eqx.tree_at(lambda s: s.contacts, state, new_contacts(
        state.particles, c.cell_height, c.skin, 1.0, previous=c, at_least=(16, 12)))
    reference = js.simulate(scene, ample, 3.0, numerics, save_every=0.5, average=0)
    assert reference.state.contacts.capacity == 12  # ample from the start: never grown
    packed = int(np.max(np.sum(np.asarray(reference.state.contacts.nbr) < state.particles.count,
                               axis=0)))
    loose = int(np.max(np.sum(np.asarray(state.contacts.nbr) < state.particles.count, axis=0)))
    assert packed > loose
    small = _shrunk(state, state.contacts.window, max(loose, 1))
    with caplog.at_level("INFO", logger="jaxsed"):
        grown = js.simulate(scene, small, 3.0, numerics, save_every=0.5, average=0)
    assert "grown" in caplog.text
    assert grown.state.contacts.capacity >= packed
    for field in ("x", "z", "vx", "vz", "omega"):
        np.testing.assert_allclose(getattr(grown.state.particles, field),
                                   getattr(reference.state.particles, field), rtol=0, atol=1e-9)


def test_a_wider_skin_rebuilds_less_and_moves_the_grains_the_same():
    """The skin decides when the table is rebuilt, never which contacts act: grains raining onto
    a bed at the flight skin (js.presets.FLIGHT_SKIN, one for all) follow the 0.15 d run to
    round-off."""
    scene, numerics, state = _raining()
    p = state.particles
    wide_numerics = numerics.replace(skin=js.presets.FLIGHT_SKIN)
    wide = js.init_particles(scene, wide_numerics, x=np.asarray(p.x), z=np.asarray(p.z),
                             diameter=np.asarray(p.diameter), fixed=np.asarray(p.fixed))
    assert wide.contacts.skin == js.presets.FLIGHT_SKIN
    assert wide.contacts.cell_height > state.contacts.cell_height
    narrow_run = js.simulate(scene, state, 3.0, numerics, save_every=0.5, average=0)
    wide_run = js.simulate(scene, wide, 3.0, wide_numerics, save_every=0.5, average=0)
    rebuilds = [int(r.state.contacts.n_rebuilds) for r in (narrow_run, wide_run)]
    assert rebuilds[1] < 0.5 * rebuilds[0], rebuilds
    # the slots' order sums the forces in another order: 1.3e-9 apart after 3 units of packing
    for field in ("x", "z", "vx", "vz", "omega"):
        np.testing.assert_allclose(getattr(wide_run.state.particles, field),
                                   getattr(narrow_run.state.particles, field), rtol=0, atol=1e-7)


def test_a_skin_per_grain_narrows_the_table_and_moves_the_grains_the_same():
    """A skin per grain (skin 0.5 for the fastest, `bed_skin` 0.15 at rest) changes which pairs
    are tested, never a force: grains raining onto a bed follow the one-skin 0.15 d run to
    round-off, with fewer rebuilds than it, and a table narrower than the 0.5 d skin's."""
    scene, numerics, state = _raining()
    p = state.particles
    runs = {}
    for skin, bed_skin in ((0.15, None), (0.5, None), (0.5, 0.15)):
        nums = numerics.replace(skin=skin, bed_skin=bed_skin)
        start = js.init_particles(scene, nums, x=np.asarray(p.x), z=np.asarray(p.z),
                                  diameter=np.asarray(p.diameter), fixed=np.asarray(p.fixed))
        runs[skin, bed_skin] = js.simulate(scene, start, 3.0, nums, save_every=0.5, average=0)
    one, wide, per_grain = (runs[key].state.contacts for key in runs)
    listed = [int(np.sum(np.asarray(c.nbr) < p.count)) for c in (one, wide, per_grain)]
    assert per_grain.bed_skin == 0.15 and listed[2] < 0.8 * listed[1], listed
    assert int(per_grain.n_rebuilds) < 0.8 * int(one.n_rebuilds), (
        int(one.n_rebuilds), int(per_grain.n_rebuilds))
    assert float(np.min(per_grain.margin)) == 0.075 and float(np.max(per_grain.margin)) <= 0.25
    for field in ("x", "z", "vx", "vz", "omega"):
        np.testing.assert_allclose(getattr(runs[0.5, 0.15].state.particles, field),
                                   getattr(runs[0.15, None].state.particles, field),
                                   rtol=0, atol=1e-7)


@pytest.mark.parametrize("kernel", ["auto", "xla"])
def test_fast_grains_fired_into_a_bed_hit_it_as_with_one_narrow_skin(kernel):
    """Saltation's case for a skin per grain: grains at ≈ 30 √(g̃ d) fired into a bed at rest,
    which they kick into motion (grains with a bed margin that speed up at once). With skins
    1.0 / 0.15 they follow the one-skin 0.15 d run to round-off, with fewer rebuilds (native
    kernels where they build, and the XLA formulation)."""
    scene, _, bed = _bed()
    p = bed.particles
    top = float(np.max(np.asarray(p.z)))
    x = np.concatenate([np.asarray(p.x), [1.0, 4.0, 7.0, 10.0]])
    z = np.concatenate([np.asarray(p.z), [top + 3.0, top + 4.5, top + 3.0, top + 4.5]])
    vx = np.concatenate([np.zeros(p.count), [25.0, 28.0, 22.0, 30.0]])
    vz = np.concatenate([np.zeros(p.count), [-15.0, -18.0, -12.0, -16.0]])
    d = np.concatenate([np.asarray(p.diameter), [1.0, 1.1, 0.9, 1.0]])
    fixed = np.concatenate([np.asarray(p.fixed), np.zeros(4, bool)])
    runs = {}
    for skin, bed_skin in ((0.15, None), (1.0, 0.15)):
        nums = js.Numerics(stiffness=20000.0, skin=skin, bed_skin=bed_skin, kernel=kernel)
        start = js.init_particles(scene, nums, x=x, z=z, vx=vx, vz=vz, diameter=d, fixed=fixed)
        runs[skin] = js.simulate(scene, start, 1.0, nums, save_every=0.25, average=0)
    narrow, per_grain = (runs[key].state for key in (0.15, 1.0))
    kicked = np.abs(np.asarray(narrow.particles.vx[: p.count])) > 0.5
    assert kicked.sum() >= 4  # the impacts set bed grains moving
    rebuilds = [int(s.contacts.n_rebuilds) for s in (narrow, per_grain)]
    assert rebuilds[1] < 0.7 * rebuilds[0], rebuilds
    for field in ("x", "z", "vx", "vz", "omega"):
        np.testing.assert_allclose(getattr(per_grain.particles, field),
                                   getattr(narrow.particles, field), rtol=0, atol=1e-7,
                                   err_msg=field)


def test_a_run_adopts_the_numerics_bed_skin():
    """`js.simulate` rebuilds a state's table for its numerics' bed_skin (an execution choice:
    a checkpoint resumes under any value), keeping the springs."""
    scene, numerics, bed = _bed()
    wide = numerics.replace(skin=0.5)
    state = js.init_particles(scene, wide, x=np.asarray(bed.particles.x),
                              z=np.asarray(bed.particles.z),
                              diameter=np.asarray(bed.particles.diameter),
                              fixed=np.asarray(bed.particles.fixed))
    assert state.contacts.bed_skin == 0.5
    sol = js.simulate(scene, state, 0.2, wide.replace(bed_skin=0.2), average=0)
    assert sol.state.contacts.bed_skin == 0.2
    assert float(np.max(sol.state.contacts.margin)) <= 0.25
    with pytest.raises(ValueError, match="bed_skin"):
        js.Numerics(skin=0.5, bed_skin=0.6)
    with pytest.raises(ValueError, match="bed_skin"):
        js.Numerics(bed_skin=0.001)


def test_window_overflow_is_grown_and_rerun_gives_the_never_overflowed_result():
    import equinox as eqx

    scene, numerics, state = _raining()
    c = state.contacts
    ample = eqx.tree_at(lambda s: s.contacts, state, new_contacts(
        state.particles, c.cell_height, c.skin, 1.0, previous=c, at_least=(16, 12)))
    reference = js.simulate(scene, ample, 3.0, numerics, save_every=0.5, average=0)
    assert reference.state.contacts.window == ample.contacts.window  # never grown
    sol = js.simulate(scene, _shrunk(state, 1, 12), 3.0, numerics, save_every=0.5, average=0)
    assert sol.status == 0 and sol.state.contacts.window > 1
    for field in ("x", "z", "vx", "vz", "omega"):
        np.testing.assert_allclose(getattr(sol.state.particles, field),
                                   getattr(reference.state.particles, field), rtol=0, atol=1e-9)


def test_grow_capacity_keeps_the_springs():
    scene, numerics, bed = _bed()
    grown = grow_capacity(bed, numerics, ErrorCode.NEIGHBOR_OVERFLOW)
    before = {pair: xi for pair, xi in _springs(bed).items()}
    after = _springs(grown)
    assert before and all(after[pair] == xi for pair, xi in before.items())


def _springs(state):
    nbr, xi = np.asarray(state.contacts.nbr).T, np.asarray(state.contacts.xi).T
    n = nbr.shape[0]
    return {(i, int(j)): float(xi[i, k]) for i in range(n) for k, j in enumerate(nbr[i])
            if j < n and xi[i, k] != 0.0}


def test_settled_bed_does_not_need_rebuilds():
    scene, numerics, bed = _bed()
    sol = js.simulate(scene, bed, 5.0, numerics, average=0)
    assert not bool(needs_rebuild(sol.state.contacts))
    assert int(sol.samples["n_rebuilds"][-1]) == int(bed.contacts.n_rebuilds)
