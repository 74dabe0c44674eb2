"""The native kernels (jaxsed/native/*.cc: contact slots, fluid forces, grid and drag fields)
against the XLA formulation.

Same equations in both, so on the same state they agree to rounding, for every switch of the
contact law and of the fluid forces; the native calls' derivatives, vmap and threads are
checked too, and so are the fallbacks.
"""

import functools
import warnings

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxsed as js
from jaxsed import native, neighbors
from jaxsed.bed import cast, with_fluid
from jaxsed.contacts import contact_forces
from jaxsed.coupling import _drag_fields_native, _drag_fields_xla, fluid_forces
from jaxsed.fields import bed_surface, grid_fields
from jaxsed.fluid import FluidGrid
from jaxsed.step import make_constants, scene_arrays

from conftest import BED_LENGTH
from helpers import dt_of, trajectory

pytestmark = pytest.mark.skipif(native.unavailable_reason() is not None,
                                reason=f"native kernel unavailable: {native.unavailable_reason()}")

LAWS = {
    "default": {},
    "no rotation": {"rotation": False},
    "viscous friction": {"tangential": "viscous"},
    "unclamped normal force": {"clamp_normal": False},
    "constant damping (D12)": {"duran_constant_damping": True},
}
XLA = js.Numerics(kernel="xla")


def _once_per_bed(build):
    """`build(bed, *args)` computed once per (bed, args) for the module's tests: the set-ups (a
    stirred bed, a relaxed column) are most of a test's time."""
    done = {}

    @functools.wraps(build)
    def cached(bed, *args):
        key = (id(bed), *args)
        if key not in done:
            done[key] = build(bed, *args)
        return done[key]

    return cached


def _stirred(bed, dtype="float64", **law):
    """(scene with `law`, numerics, state): a dry L = 40 d bed shaken and run 150 steps with the
    default law, contacts sticking, sliding, opening. Stirred once per dtype (a law only changes
    how the kernels read the state, not what it holds)."""
    numerics, state = _stir(bed, dtype)
    return js.Scene(fluid=False, length=BED_LENGTH, **law), numerics, state


@_once_per_bed
def _stir(bed, dtype):
    scene = js.Scene(fluid=False, length=BED_LENGTH)
    p = bed.particles
    rng = np.random.default_rng(3)
    mobile = ~np.asarray(p.fixed)
    numerics = XLA.replace(dtype=dtype)
    state = js.init_particles(scene, numerics, x=np.asarray(p.x), z=np.asarray(p.z),
                              vx=np.where(mobile, rng.normal(0.0, 0.5, p.count), 0.0),
                              vz=np.where(mobile, rng.uniform(0.0, 1.0, p.count), 0.0),
                              diameter=np.asarray(p.diameter), fixed=np.asarray(p.fixed))
    state, _, _ = trajectory(scene, numerics.replace(kernel="native"), state, 150)
    return numerics, state


def _forces(scene, numerics, state, kernel):
    numerics = numerics.replace(kernel=kernel)
    dt = jnp.asarray(dt_of(scene, numerics, state), numerics.dtype)

    @jax.jit
    def evaluate(state):
        k = make_constants(scene_arrays(scene, numerics.dtype), numerics, state.particles, dt)
        assert k.contact.kernel == kernel
        return contact_forces(k.contact, state.particles, state.contacts, k.radius, k.dt)

    return evaluate(state)


def _on_the_wall(state, seed=8):
    """`state` with every 13th mobile grain pressed into the bottom wall (overlap ≤ 0.02 d) and
    a random wall spring: the wall contact of the kernels."""
    p = state.particles
    rng = np.random.default_rng(seed)
    pick = np.flatnonzero(~np.asarray(p.fixed))[::13]
    z = np.array(p.z)
    z[pick] = 0.5 * np.asarray(p.diameter)[pick] - rng.uniform(0.0, 0.02, pick.size)
    xi_wall = np.zeros(p.count)
    xi_wall[pick] = rng.normal(0.0, 0.01, pick.size)
    dtype = p.z.dtype
    return eqx.tree_at(lambda s: (s.particles.z, s.contacts.xi_wall), state,
                       (jnp.asarray(z, dtype), jnp.asarray(xi_wall, dtype)))


@pytest.mark.parametrize("law", list(LAWS))
def test_native_forces_equal_xla_forces(dry_bed, law):
    scene, numerics, state = _stirred(dry_bed, **LAWS[law])
    state = _on_the_wall(state)
    a = _forces(scene, numerics, state, "xla")
    b = _forces(scene, numerics, state, "native")
    assert int(a.n_contacts) > 100 and int(b.n_contacts) == int(a.n_contacts)
    assert a.n_contacts.dtype == b.n_contacts.dtype  # a custom JVP needs the same dtypes
    sliding = np.abs(np.asarray(a.xi)) > 0
    assert sliding.sum() > 50 or law == "viscous friction"
    for name in ("fx", "fz", "torque", "xi", "overlap", "xi_wall"):
        x, y = np.asarray(getattr(a, name)), np.asarray(getattr(b, name))
        scale = np.max(np.abs(x))
        assert scale > 0 or (name == "xi" and law == "viscous friction")
        np.testing.assert_allclose(y, x, rtol=0, atol=1e-12 * max(scale, 1e-30), err_msg=name)


def test_native_forces_in_float32(dry_bed):
    scene, numerics, state = _stirred(dry_bed, "float32")
    state = _on_the_wall(state)
    a = _forces(scene, numerics, state, "xla")
    b = _forces(scene, numerics, state, "native")
    assert int(b.n_contacts) == int(a.n_contacts)
    for name in ("fx", "fz", "torque", "xi", "xi_wall"):
        x, y = np.asarray(getattr(a, name)), np.asarray(getattr(b, name))
        np.testing.assert_allclose(y, x, rtol=0, atol=3e-5 * np.max(np.abs(x)), err_msg=name)


@pytest.mark.parametrize("dtype", ["float64", "float32"])
def test_native_forces_at_the_edge_of_touching(dtype):
    """Pairs of grains (d = 0.9 and 1.4: reach 1.15) whose centres are (reach ∓ ε) apart, ε from
    1e-6 to 3e-2, with sliding velocities, spins and carried springs: the native kernel decides
    "not touching" on |r_ij|² before the square root (contact_slots.cc), so a pair just inside
    must still touch, with XLA's forces and springs, and one just outside must not."""
    scene = js.Scene(fluid=False, length=BED_LENGTH)
    numerics = XLA.replace(dtype=dtype)
    eps = np.array([1e-6, 1e-5, 1e-4, 1e-3, 3e-2])
    gaps = np.concatenate([-eps, eps])  # separation − reach: inside, then outside
    diameter = np.tile([0.9, 1.4], gaps.size)
    left = 2.0 + 3.5 * np.arange(gaps.size)
    x = np.stack([left, left + 1.15 + gaps], axis=1).ravel()
    rng = np.random.default_rng(5)
    state = js.init_particles(scene, numerics, x=x, z=np.full(x.size, 5.0), diameter=diameter,
                              vx=rng.normal(0.0, 0.3, x.size), vz=rng.normal(0.0, 0.3, x.size),
                              omega=rng.normal(0.0, 1.0, x.size))
    filled = np.asarray(state.contacts.nbr) < x.size
    assert filled.sum() == 2 * gaps.size  # every pair is in the table, once in each row
    xi = np.where(filled, rng.normal(0.0, 1e-3, filled.shape), 0.0)
    state = eqx.tree_at(lambda s: s.contacts.xi, state, jnp.asarray(xi, state.contacts.xi.dtype))
    a = _forces(scene, numerics, state, "xla")
    b = _forces(scene, numerics, state, "native")
    assert int(a.n_contacts) == eps.size and int(b.n_contacts) == eps.size
    inside = np.repeat(gaps < 0, 2)
    assert np.all(np.asarray(b.overlap)[inside] > 0)
    assert np.all(np.asarray(b.overlap)[~inside] == 0)
    assert np.all(np.asarray(b.xi)[:, ~inside] == 0)  # an open contact's spring is 0
    assert np.all(np.asarray(b.xi)[filled & inside] != 0)
    tol = 1e-12 if dtype == "float64" else 1e-5
    for name in ("fx", "fz", "torque", "xi", "overlap"):
        x_, y_ = np.asarray(getattr(a, name)), np.asarray(getattr(b, name))
        np.testing.assert_allclose(y_, x_, rtol=0, atol=tol * np.max(np.abs(x_)), err_msg=name)


@pytest.mark.parametrize("dtype", ["float64", "float32"])
def test_native_step_end_equals_xla_step_end(dtype):
    """The final kick, the error bits with the first culprit, and the step's reductions of the
    native call against `_step_end_xla`: healthy, then with one grain of each error kind planted
    in different thread blocks; its JVP is the XLA one's (same dtypes)."""
    from jaxsed.contacts import ContactResult
    from jaxsed.step import _step_end_native, _step_end_xla

    n, columns = 10_000, 100  # a lattice of grains: three thread blocks of the kernel
    scene, numerics = js.Scene(fluid=False, length=1.1 * columns), js.Numerics(dtype=dtype)
    i, zero = np.arange(n), jnp.zeros(n, dtype)
    p = js.Particles(cell=jnp.asarray(i % columns, jnp.int32), x_local=zero + 0.55,
                     z=jnp.asarray(1.1 * (i // columns) + 0.6, dtype), vx=zero, vz=zero,
                     omega=zero, ax=zero, az=zero, alpha=zero, diameter=zero + 1.0,
                     fixed=jnp.asarray(i < columns), cell_width=1.1, n_cells=columns)
    rng = np.random.default_rng(5)

    def rows(scale=1.0):
        return jnp.asarray(rng.normal(0.0, scale, n), dtype)

    res = ContactResult(fx=rows(), fz=rows(), torque=rows(), xi=None, xi_wall=None,
                        overlap=jnp.asarray(rng.uniform(0.0, 0.01, n), dtype), n_contacts=None)
    half_kicked, bx, bz = (rows(), rows(), rows()), rows(0.1), rows(0.1) - 0.5
    top = float(jnp.max(p.z)) + 1.0
    margin = jnp.asarray(rng.uniform(0.01, 0.25, n), dtype)  # h per grain

    @functools.partial(jax.jit, static_argnums=(0, 5, 6))
    def end(kernel, p, half_kicked, res, bx, top, jvp=False):
        k = make_constants(scene_arrays(scene, dtype), numerics, p, jnp.asarray(1e-3, dtype))
        f = _step_end_native if kernel == "native" else _step_end_xla
        if jvp:  # the derivative in bx: a_x changes by 1/m_eff
            _, t = jax.jvp(lambda b: f(k, p, half_kicked, res, b, bz, top, margin), (bx,),
                           (jnp.ones_like(bx),))
            return t.ax, k.inv_mass
        return f(k, p, half_kicked, res, bx, bz, top, margin)

    def both(p, res, half_kicked, top):
        ends = [end(kernel, p, half_kicked, res, bx, top) for kernel in ("xla", "native")]
        for name in ("vx", "vz", "omega", "ax", "az", "alpha", "raised", "culprit", "pace2",
                     "overlap"):
            x, y = (np.asarray(getattr(end, name)) for end in ends)
            assert x.dtype == y.dtype, name  # a custom JVP needs the same dtypes
            if name != "pace2":
                np.testing.assert_array_equal(y, x, err_msg=name)
        # |v|²/h²: XLA may round the division by h² otherwise (1 ulp in float32, measured)
        np.testing.assert_allclose(ends[1].pace2, ends[0].pace2, rtol=4 * np.finfo(dtype).eps)
        np.testing.assert_allclose(ends[1].bottom, ends[0].bottom, rtol=1e-12)
        return ends[1]

    healthy = both(p, res, half_kicked, top)
    assert int(healthy.raised) == 0 and int(healthy.culprit) == 0
    assert float(healthy.bottom) != 0.0 and float(healthy.overlap) > 0.009

    mobile = np.flatnonzero(~np.asarray(p.fixed))
    nan_at, deep_at, below_at, high_at = mobile[[9000, 8500, 5000, 4500]]  # last blocks first
    vx = half_kicked[0].at[nan_at].set(jnp.nan)
    overlap = res.overlap.at[deep_at].set(1.0)
    z = p.z.at[below_at].set(-0.01).at[high_at].set(top)
    ill = both(eqx.tree_at(lambda q: q.z, p, z), eqx.tree_at(lambda r: r.overlap, res, overlap),
               (vx, *half_kicked[1:]), top)
    codes = js.ErrorCode
    assert int(ill.raised) == (codes.NON_FINITE | codes.OVERLAP | codes.BELOW_WALL
                               | codes.FLUID_TOP)
    assert int(ill.culprit) == min(nan_at, deep_at, below_at, high_at)
    assert int(end("native", p, half_kicked, res, bx, None).raised) == 0  # no fluid: no top
    for kernel in ("xla", "native"):
        t_ax, inv_mass = end(kernel, p, half_kicked, res, bx, top, jvp=True)
        np.testing.assert_allclose(t_ax, inv_mass, rtol=1e-6)


def _ends_of_both_kernels(scene, numerics, state, n_steps, atol):
    """The states after `n_steps` with each kernel; asserts their grains agree within atol."""
    ends = [trajectory(scene, numerics.replace(kernel=kernel), state, n_steps)[0]
            for kernel in ("xla", "native")]
    for name in ("z", "vx", "vz", "omega"):
        x, y = (np.asarray(getattr(end.particles, name), float) for end in ends)
        print(f"{name}: largest difference {np.abs(y - x).max():.2e}")
        np.testing.assert_allclose(y, x, rtol=0, atol=atol, err_msg=name)
    return ends


TRAJECTORY_ATOL = {"float64": 1e-9, "float32": 1e-4}
"""Agreement of 200 steps: float64 to rounding; float32's rounding (sums in another order)
grows through the contacts, measured ≤ 3e-5 (velocities) under every law."""


@pytest.mark.parametrize("dtype", ["float64", "float32"])
@pytest.mark.parametrize("law", list(LAWS))
def test_native_trajectory_equals_xla_trajectory(dry_bed, law, dtype):
    """200 steps with rebuilds, both kernels from the same stirred state, under each contact
    law and in both precisions."""
    scene, numerics, state = _stirred(dry_bed, dtype, **LAWS[law])
    ends = _ends_of_both_kernels(scene, numerics, state, 200, atol=TRAJECTORY_ATOL[dtype])
    np.testing.assert_allclose(ends[1].contacts.xi, ends[0].contacts.xi, rtol=0,
                               atol=1e-12 if dtype == "float64" else 1e-5)


def test_native_derivatives_are_the_xla_ones(dry_bed):
    """grad of a force sum with respect to the stiffness, the restitution's damping ratio and the
    velocities: the native call's custom JVP gives the XLA formulation's derivatives."""
    scene, numerics, state = _stirred(dry_bed)
    dt = jnp.asarray(dt_of(scene, numerics, state), jnp.float64)

    def loss(kernel, k_n, zeta, vx):
        n = numerics.replace(kernel=kernel)
        k = make_constants(scene_arrays(scene, "float64"), n, state.particles, dt)
        cp = k.contact.__class__(**{**vars(k.contact), "k_n": k_n, "zeta": zeta})
        res = contact_forces(cp, state.particles.__class__(**{**vars(state.particles), "vx": vx}),
                             state.contacts, k.radius, k.dt)
        return jnp.sum(res.fx**2) + jnp.sum(res.torque * res.fz) + jnp.sum(res.xi)

    k = make_constants(scene_arrays(scene, "float64"), numerics, state.particles, dt)
    args = (k.contact.k_n, k.contact.zeta, state.particles.vx)
    grads = [jax.jit(jax.grad(lambda *a, kernel=kernel: loss(kernel, *a), argnums=(0, 1, 2)))(*args)
             for kernel in ("xla", "native")]
    for x, y in zip(*grads):
        np.testing.assert_allclose(np.asarray(y), np.asarray(x), rtol=1e-10,
                                   atol=1e-10 * float(np.max(np.abs(np.asarray(x)))))
    assert float(jnp.abs(grads[0][0])) > 0


def test_native_kernel_under_vmap(dry_bed):
    """Two members with different velocities in one vmapped call equal two single calls."""
    scene, numerics, state = _stirred(dry_bed)
    numerics = numerics.replace(kernel="native")
    dt = jnp.asarray(dt_of(scene, numerics, state), jnp.float64)

    def fx(vx):
        p = state.particles.__class__(**{**vars(state.particles), "vx": vx})
        k = make_constants(scene_arrays(scene, "float64"), numerics, p, dt)
        return contact_forces(k.contact, p, state.contacts, k.radius, k.dt).fx

    vxs = jnp.stack([state.particles.vx, 1.5 * state.particles.vx])
    batched = jax.jit(jax.vmap(fx))(vxs)
    for member in range(2):
        np.testing.assert_array_equal(batched[member], jax.jit(fx)(vxs[member]))


@pytest.mark.parametrize("dtype", ["float64", "float32"])
def test_native_neighbor_table_equals_xla_table(dry_bed, dtype):
    """The rebuilt table slot for slot, the springs carried to their new slots and the largest
    window and count, on a stirred bed with grains flung up and across the periodic seam, with
    one margin for all and with a margin per grain; also with a window and a table too small
    (the overflow counts)."""
    scene, numerics, state = _stirred(dry_bed, dtype)
    p, c = state.particles, state.contacts
    rng = np.random.default_rng(4)
    lifted = np.array(p.z)
    lifted[::11] += rng.uniform(0.0, 30.0, lifted[::11].size)
    p = eqx.tree_at(lambda q: q.z, p, jnp.asarray(lifted, dtype))
    springs = jnp.where(c.nbr < p.count, jnp.asarray(rng.normal(0, 1, c.nbr.shape), dtype), 0)
    c = eqx.tree_at(lambda q: q.xi, c, springs)
    small_window = c.__class__(**{**vars(c), "window": 3})
    small_table = eqx.tree_at(lambda q: (q.nbr, q.xi), c, (c.nbr[:3], c.xi[:3]))
    per_grain = jnp.asarray(rng.uniform(0.005, 0.5 * c.skin, p.count), dtype)
    tables = []
    for contacts, margin in ((c, c.margin), (small_window, c.margin), (small_table, c.margin),
                             (c, per_grain)):
        xla = jax.jit(neighbors._table_xla)(p, contacts, margin)
        ours = jax.jit(neighbors._table_native)(p, contacts, margin)
        for x, y, name in zip(xla, ours, ("table", "springs", "window", "count")):
            np.testing.assert_array_equal(y, x, err_msg=name)
            assert x.dtype == y.dtype, name  # a custom JVP needs the same dtypes
        tables.append(ours)
    assert int(tables[1][2]) > 3 and int(tables[2][3]) > 3  # the small sizes overflow
    assert int(jnp.sum(tables[0][0] < p.count)) > 1000
    assert np.count_nonzero(np.asarray(tables[0][1])) > 100  # springs followed their pairs
    # smaller margins, fewer pairs (each pair listed in its partner's row too)
    listed = [int(jnp.sum(t[0] < p.count)) for t in (tables[0], tables[3])]
    assert listed[1] < listed[0]
    table = np.asarray(tables[3][0])
    slot, row = np.nonzero(table < p.count)
    pairs = set(zip(row.tolist(), table[slot, row].tolist()))
    assert pairs == {(j, i) for i, j in pairs}


SCATTERED = js.Scene(fluid=False, length=150.0)


def _scattered(n=6000, seed=11):
    """`n` grains scattered at random over a 150 d × 40 d box (SCATTERED), moving, the first
    300 glued at the bottom: more grains than a block of the native kernels (2 048)."""
    rng = np.random.default_rng(seed)
    z = np.concatenate([rng.uniform(0.5, 1.0, 300), rng.uniform(0.5, 40.0, n - 300)])
    fixed = np.arange(n) < 300
    return rng, js.init_particles(SCATTERED, XLA, x=rng.uniform(0.0, 150.0, n), z=z,
                                  vx=np.where(fixed, 0.0, rng.normal(0.0, 1.0, n)),
                                  vz=np.where(fixed, 0.0, rng.normal(0.0, 1.0, n)),
                                  diameter=rng.uniform(0.8, 1.2, n), fixed=fixed)


def test_native_neighbor_table_equals_xla_table_over_several_blocks():
    """The same on 6 000 scattered grains with a margin per grain: the native pass walks the
    grains in (column, z-cell) order in blocks of 2 048, so blocks begin inside a column and
    the windows of its first grain are searched while the others' are advanced; the overflow
    counts stay exact across blocks."""
    rng, state = _scattered()
    p, c = state.particles, state.contacts
    n = p.count
    springs = jnp.where(c.nbr < n, jnp.asarray(rng.normal(0, 1, c.nbr.shape)), 0)
    c = eqx.tree_at(lambda q: q.xi, c, springs.astype(c.xi.dtype))
    margin = jnp.asarray(rng.uniform(0.005, 0.5 * c.skin, n), p.z.dtype)
    small_table = eqx.tree_at(lambda q: (q.nbr, q.xi), c, (c.nbr[:2], c.xi[:2]))
    for contacts in (c, small_table):
        xla = jax.jit(neighbors._table_xla)(p, contacts, margin)
        ours = jax.jit(neighbors._table_native)(p, contacts, margin)
        for x, y, name in zip(xla, ours, ("table", "springs", "window", "count")):
            np.testing.assert_array_equal(y, x, err_msg=name)
    assert int(jnp.sum(ours[0] < n)) > 2000 and int(ours[3]) > 2  # pairs found; overflow seen


def test_native_forces_equal_xla_forces_over_several_blocks():
    """The contact forces of 6 000 scattered grains (three blocks of the kernel, each of 32
    tiles), springs set at random: the same per grain, and the touching pairs counted across
    the blocks."""
    rng, state = _scattered(seed=12)
    c = state.contacts
    springs = jnp.where(c.nbr < c.nbr.shape[1], jnp.asarray(rng.normal(0, 0.01, c.nbr.shape)), 0)
    state = eqx.tree_at(lambda s: s.contacts.xi, state, springs.astype(c.xi.dtype))
    a = _forces(SCATTERED, XLA, state, "xla")
    b = _forces(SCATTERED, XLA, state, "native")
    assert int(a.n_contacts) > 2000 and int(b.n_contacts) == int(a.n_contacts)
    for name in ("fx", "fz", "torque", "xi", "overlap", "xi_wall"):
        x, y = np.asarray(getattr(a, name)), np.asarray(getattr(b, name))
        np.testing.assert_allclose(y, x, rtol=0, atol=1e-12 * max(np.max(np.abs(x)), 1e-30),
                                   err_msg=name)


def test_native_sizing_and_new_buffers_equal_xla_ones(dry_bed):
    """`required_capacity` and `new_contacts` (fresh, and grown with the springs carried over)
    by the native call equal XLA's: the same window and count, table and springs."""
    scene, numerics, state = _stirred(dry_bed)
    p, c = state.particles, state.contacts
    lifted = np.array(p.z)
    lifted[::9] += np.random.default_rng(6).uniform(0.0, 20.0, lifted[::9].size)
    p = eqx.tree_at(lambda q: q.z, p, jnp.asarray(lifted))
    sizes = [neighbors.required_capacity(p, c.cell_height, c.skin, kernel)
             for kernel in ("xla", "native")]
    assert sizes[0] == sizes[1] and sizes[0][1] > 3
    for previous, at_least in ((None, (0, 0)), (c, (c.window + 2, c.capacity + 3))):
        made = [neighbors.new_contacts(p, c.cell_height, c.skin, 1.3, previous, at_least, kernel)
                for kernel in ("xla", "native")]
        assert (made[0].window, made[0].capacity) == (made[1].window, made[1].capacity)
        for name in ("nbr", "xi", "reach", "sqrt_m_red"):
            np.testing.assert_array_equal(getattr(made[1], name), getattr(made[0], name),
                                          err_msg=name)
    assert np.count_nonzero(np.asarray(made[1].xi)) > 100  # the springs were carried over


def _fluid_forces(scene, numerics, state, kernel, vx, vz):
    numerics = numerics.replace(kernel=kernel)
    dt = jnp.asarray(dt_of(scene, numerics, state), numerics.dtype)

    @jax.jit
    def evaluate(state, vx, vz):
        p = state.particles
        k = make_constants(scene_arrays(scene, numerics.dtype), numerics, p, dt)
        assert k.fluid.kernel == kernel
        return fluid_forces(k.fluid, state.fluid, p.z, vx, vz, p.diameter, k.mass)

    return evaluate(state, vx, vz)


def _lifted(dry_bed, dtype, stretch, added_mass=True):
    """(scene, numerics, state, vx, vz): a bed under a relaxed turbulent column, every 7th grain
    lifted to a random height up to the column's top, random velocities. Built once per
    (dtype, stretch) for the module's tests (the relaxation is most of a test's time)."""
    scene, numerics, state, vx, vz = _build_lifted(dry_bed, dtype, stretch)
    return scene.replace(added_mass=added_mass), numerics, state, vx, vz


@_once_per_bed
def _build_lifted(dry_bed, dtype, stretch):
    scene = js.presets.get("turbulent-bedload", length=BED_LENGTH)
    numerics = XLA.replace(dtype=dtype, fluid_stretch=stretch, fluid_height=12.0)
    state = with_fluid(scene, numerics, cast(dry_bed, numerics), bed_surface(dry_bed, BED_LENGTH),
                       relax=True)
    state = eqx.tree_at(lambda s: s.fluid.du_dt, state,
                        0.1 * jnp.sin(jnp.arange(state.fluid.grid.n_cells, dtype=dtype)))
    top = state.fluid.grid.top
    rng = np.random.default_rng(5)
    n = state.particles.count
    z = np.array(state.particles.z)
    z[::7] = rng.uniform(0.0, top - 0.6, z[::7].size)
    state = eqx.tree_at(lambda s: s.particles.z, state, jnp.asarray(z, dtype))
    vx, vz = (jnp.asarray(rng.normal(0.0, 1.0, n), dtype) for _ in range(2))
    return scene, numerics, state, vx, vz


@pytest.mark.parametrize("dtype", ["float64", "float32"])
@pytest.mark.parametrize("added_mass", [True, False])
@pytest.mark.parametrize("stretch", [1.05, 1.0])
def test_native_fluid_forces_equal_xla_forces(dry_bed, dtype, added_mass, stretch):
    """Drag, F_A and added mass of every grain of a bed under a relaxed turbulent column moving
    at random velocities, some grains lifted through the column up to its top."""
    scene, numerics, state, vx, vz = _lifted(dry_bed, dtype, stretch, added_mass)
    a = _fluid_forces(scene, numerics, state, "xla", vx, vz)
    b = _fluid_forces(scene, numerics, state, "native", vx, vz)
    tol = 1e-12 if dtype == "float64" else 2e-6
    for x, y, name in zip(a, b, ("fx", "fz")):
        x, y = np.asarray(x), np.asarray(y)
        assert np.max(np.abs(x)) > 0
        np.testing.assert_allclose(y, x, rtol=0, atol=tol * np.max(np.abs(x)), err_msg=name)


@pytest.mark.parametrize("dtype", ["float64", "float32"])
@pytest.mark.parametrize("stretch", [1.05, 1.0])
def test_native_drag_fields_equal_xla_fields(dry_bed, dtype, stretch):
    """φ, β and the drag density of the fluid update (one call computing the drag factors and
    the fields) against the XLA formulation on the lifted bed; derivatives and vmap."""
    scene, numerics, state, vx, vz = _lifted(dry_bed, dtype, stretch)
    p = state.particles
    dt = jnp.asarray(dt_of(scene, numerics, state), dtype)
    k = make_constants(scene_arrays(scene, dtype), numerics.replace(kernel="native"), p, dt)

    def fields(drag_fields):
        return jax.jit(lambda vx, vz: drag_fields(k.fluid, state.fluid, p.z, vx, vz, p.diameter,
                                                  k.mass))

    xla, ours = (fields(f)(vx, vz) for f in (_drag_fields_xla, _drag_fields_native))
    assert float(jnp.max(xla[0])) > 0.3 and float(jnp.min(xla[2])) < 0.0  # not trivial
    tol = 1e-9 if dtype == "float64" else 2e-6
    for row, name in enumerate(("phi", "beta", "drag")):
        scale = float(jnp.max(jnp.abs(xla[row])))
        np.testing.assert_allclose(ours[row], xla[row], rtol=0, atol=tol * scale, err_msg=name)

    probe = jnp.asarray(np.random.default_rng(2).normal(0, 1, xla.shape), dtype)
    g_x, g_n = (jax.jit(jax.grad(lambda vx, f=f: jnp.sum(probe * f(k.fluid, state.fluid, p.z, vx,
                                                                   vz, p.diameter, k.mass))))(vx)
                for f in (_drag_fields_xla, _drag_fields_native))
    np.testing.assert_allclose(g_n, g_x, rtol=0, atol=(1e-8 if dtype == "float64" else 1e-5)
                               * float(jnp.max(jnp.abs(g_x))))
    batched = jax.vmap(fields(_drag_fields_native))(jnp.stack([vx, 2 * vx]), jnp.stack([vz, vz]))
    np.testing.assert_array_equal(batched[1], fields(_drag_fields_native)(2 * vx, vz))


def test_native_coupled_trajectory_equals_xla_trajectory(dry_bed):
    """100 coupled steps (drag, F_A, added mass, 10 fluid updates), both kernels, float64."""
    scene = js.presets.get("turbulent-bedload", length=BED_LENGTH, theta=0.3)
    state = with_fluid(scene, XLA, dry_bed, bed_surface(dry_bed, BED_LENGTH), relax=True)
    ends = _ends_of_both_kernels(scene, XLA, state, 100, atol=1e-10)
    np.testing.assert_allclose(ends[1].fluid.u, ends[0].fluid.u, rtol=0, atol=1e-10)
    assert float(jnp.max(jnp.abs(ends[0].fluid.u - state.fluid.u))) > 1e-6


@pytest.mark.parametrize("dtype", ["float64", "float32"])
@pytest.mark.parametrize("stretch", [1.05, 1.0])
def test_native_grid_fields_equal_xla_fields(dtype, stretch):
    """φ-like, β-like and signed fields of 3 000 grains spread over a fluid grid, grains cut by
    the wall, lying on faces, reaching and passing the top face; their derivatives (the XLA
    formulation's) and vmap."""
    grid = FluidGrid.covering(0.05, 5.0, 20.0, stretch)
    rng = np.random.default_rng(3)
    n = 3000
    edges = [0.2, 0.5 + 0.05 * 7, grid.faces[-3], grid.top - 0.3, grid.top + 0.7, 25.0]
    z = jnp.asarray(np.concatenate([rng.uniform(-0.1, 19.0, n - len(edges)), edges]), dtype)
    radius = jnp.asarray(rng.uniform(0.35, 0.6, n), dtype)
    weights = jnp.asarray(np.stack([np.ones(n), rng.uniform(0.5, 2.0, n), rng.normal(0, 1, n)]),
                          dtype)

    def fields(kernel):
        return jax.jit(lambda z, r, w: grid_fields(grid, z, r, w, 40.0, kernel))

    xla, ours = fields("xla")(z, radius, weights), fields("native")(z, radius, weights)
    scale = float(jnp.max(jnp.abs(xla)))
    np.testing.assert_allclose(ours, xla, rtol=0, atol=1e-9 * scale)
    assert float(jnp.max(xla[0])) > 0.3 and float(jnp.min(xla[2])) < 0.0  # not trivial

    probe = jnp.asarray(rng.normal(0, 1, xla.shape), dtype)

    def loss(kernel, *args):
        return jnp.sum(probe * grid_fields(grid, *args, 40.0, kernel))

    grads = [jax.jit(jax.grad(loss, argnums=(1, 2, 3)), static_argnums=0)(kernel, z, radius,
                                                                          weights)
             for kernel in ("xla", "native")]
    for g_x, g_n in zip(*grads):  # with respect to the heights, the radii and the weights
        # the same function, compiled in two programs: rounding (float64 cubics cancel to ≈ 1e-10)
        tolerance = (1e-8 if dtype == "float64" else 1e-5) * float(jnp.max(jnp.abs(g_x)))
        np.testing.assert_allclose(g_n, g_x, rtol=0, atol=tolerance)

    batched = jax.vmap(fields("native"), in_axes=(0, None, None))(jnp.stack([z, z + 0.1]),
                                                                  radius, weights)
    np.testing.assert_array_equal(batched[1], fields("native")(z + 0.1, radius, weights))
    np.testing.assert_array_equal(fields("native")(z[:0], radius[:0], weights[:, :0]),
                                  jnp.zeros_like(xla))  # no grains
    many = jnp.concatenate([weights, weights[:2]])  # more rows than the native call takes: XLA
    assert many.shape[0] > native.MAX_FIELDS
    np.testing.assert_array_equal(fields("native")(z, radius, many), fields("xla")(z, radius, many))


@pytest.mark.parametrize("dtype", ["float64", "float32"])
def test_native_contact_sample_equals_xla_sample(dry_bed, dtype):
    """The contact rows of a profile sample (diagnostics._contact_rows_*) of a shaken bed with a
    grain above the bins' top: the eight stress and flux rows, the four collisional ones; their
    derivatives (the XLA formulation's) and vmap."""
    from jaxsed.contacts import pair_forces
    from jaxsed.diagnostics import _contact_rows_native, _contact_rows_xla

    scene = js.Scene(fluid=False, length=BED_LENGTH)
    numerics = js.Numerics(dtype=dtype, kernel="xla")
    state = cast(dry_bed, numerics)
    rng = np.random.default_rng(2)
    p = state.particles
    mobile = ~np.asarray(p.fixed)
    state = eqx.tree_at(lambda s: (s.particles.vx, s.particles.vz), state, (
        p.vx + jnp.asarray(np.where(mobile, rng.normal(0, 0.3, p.count), 0.0), p.vx.dtype),
        p.vz + jnp.asarray(np.where(mobile, rng.normal(0, 0.3, p.count), 0.0), p.vz.dtype)))
    k = make_constants(scene_arrays(scene, dtype), numerics, state.particles,
                       dt_of(scene, numerics, state))
    pf = pair_forces(k.contact, state.particles, state.contacts, k.radius)
    bins = FluidGrid.covering(0.025, 6.0, 8.0, 1.05)  # the top grains lie above the last bin
    f64 = lambda a: jnp.asarray(a, jnp.float64)
    z, vx, vz = (f64(getattr(state.particles, n)) for n in ("z", "vx", "vz"))
    assert float(jnp.max(z)) > bins.top
    args = (z, vx, vz, pf.partner, pf.fx, pf.fz, pf.dx, pf.dz, pf.wall_fx, pf.wall_fz)
    xla = jax.jit(functools.partial(_contact_rows_xla, bins))(*args)
    ours = jax.jit(functools.partial(_contact_rows_native, bins))(*args)
    for a, b in zip(ours, xla):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-10 * float(jnp.max(jnp.abs(b))))
        assert float(jnp.max(jnp.abs(b))) > 0
    # ten copies of the bed side by side (5 080 grains): the kernel's blocks of ≥ 2 048 grains,
    # each summed into its own rows and added at the end, against XLA and ten times one copy
    n, copies = p.count, 10
    partner = jnp.concatenate([jnp.where(pf.partner < n, pf.partner + c * n, copies * n)
                               for c in range(copies)], axis=1)
    tiled = (*(jnp.tile(a, copies) for a in (z, vx, vz)), partner,
             *(jnp.tile(a, (1, copies)) for a in (pf.fx, pf.fz, pf.dx, pf.dz)),
             jnp.tile(pf.wall_fx, copies), jnp.tile(pf.wall_fz, copies))
    many = jax.jit(functools.partial(_contact_rows_native, bins))(*tiled)
    many_xla = jax.jit(functools.partial(_contact_rows_xla, bins))(*tiled)
    for a, b, one in zip(many, many_xla, ours):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-10 * float(jnp.max(jnp.abs(b))))
        np.testing.assert_allclose(a, copies * one, rtol=0,
                                   atol=1e-10 * float(jnp.max(jnp.abs(b))))

    probe = [jnp.asarray(rng.normal(0, 1, r.shape)) for r in xla]

    def loss(rows, *a):
        return sum(jnp.sum(q * r) for q, r in zip(probe, rows(bins, *a)))

    wrt = (0, 1, 2, 4, 5)  # heights, velocities, forces
    g_x, g_n = (jax.grad(lambda *a, rows=rows: loss(rows, *a), argnums=wrt)(*args)
                for rows in (_contact_rows_xla, _contact_rows_native))
    for a, b in zip(g_n, g_x):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-9 * float(jnp.max(jnp.abs(b))))
    batched = jax.vmap(functools.partial(_contact_rows_native, bins),
                       in_axes=(0,) + (None,) * 9)(jnp.stack([z, z + 0.01]), *args[1:])
    np.testing.assert_array_equal(batched[0][1], _contact_rows_native(bins, z + 0.01,
                                                                      *args[1:])[0])


def test_kernel_choices(monkeypatch):
    with pytest.raises(ValueError, match="kernel"):
        js.Numerics(kernel="fortran")
    assert native.resolve("xla") == "xla"
    assert native.resolve("auto") == "native"
    monkeypatch.setattr(native, "_loaded", lambda: "no C++ compiler found")
    native._warn_fallback.cache_clear()
    with pytest.warns(RuntimeWarning, match="no C\\+\\+ compiler found"):
        assert native.resolve("auto") == "xla"
    with pytest.raises(ValueError, match="kernel = 'native' cannot be used: no C"):
        native.resolve("native")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert native.resolve("xla") == "xla"


def test_build_errors_are_clear(monkeypatch, tmp_path):
    monkeypatch.setenv("JAXSED_CACHE", str(tmp_path))
    monkeypatch.setattr(native, "_compiler", lambda: None)
    with pytest.raises(RuntimeError, match="no C\\+\\+ compiler found"):
        native.build()
    monkeypatch.setattr(native, "_compiler", lambda: "/bin/false")
    with pytest.raises(RuntimeError, match=f"building {', '.join(native.SOURCES)} failed"):
        native.build()
    assert not list(tmp_path.iterdir())  # nothing half-written left in the cache


def test_a_gcc_without_the_tuning_flags_builds_without_them(monkeypatch, tmp_path):
    """GCC_FLAGS name GCC 12's tuning features; a compiler that rejects them still builds."""
    if "Free Software Foundation" not in native.subprocess.run(
            [native._compiler() or "false", "--version"], capture_output=True, text=True).stdout:
        pytest.skip("the GCC flags apply to GCC only")
    source = tmp_path / "src"
    source.mkdir()
    (source / "tiny.cc").write_text("extern \"C\" int jaxsed_tiny() { return 1; }\n")
    monkeypatch.setenv("JAXSED_CACHE", str(tmp_path / "cache"))
    monkeypatch.setattr(native, "SOURCE_DIR", source)
    monkeypatch.setattr(native, "SOURCES", ("tiny.cc",))
    monkeypatch.setattr(native, "HEADERS", ())
    monkeypatch.setattr(native, "GCC_FLAGS", ("-mtune-ctrl=^no_such_tuning_feature",))
    library = native.build()
    assert native.ctypes.CDLL(str(library)).jaxsed_tiny() == 1
