"""Contact law against analytic results: restitution, contact time, Coulomb sliding, rolling,
static friction (MODEL.md Sec. 3, 8.3 item 4)."""

import math

import numpy as np
import pytest

import jaxsed as js
from jaxsed.contact_law import MEAN_MASS, damping_ratio, overlap_duration, restitution
from helpers import dt_of, trajectory

K_N = 5000.0 * MEAN_MASS


def contact_time_unclamped(k, m_red, gamma):
    """Luding's contact time π / sqrt(k/m − (γ/2m)²) of MODEL.md 3.1, written out independently."""
    return math.pi / math.sqrt(k / m_red - (gamma / (2.0 * m_red)) ** 2)
PAIRS = {"equal": (1.0, False), "unequal": (0.8, False), "glued": (1.0, True)}


def _collide(e, pair, dt_fraction, offset=0.0, clamp=True):
    """Head-on collision, gravity off, of a d-sphere at +0.5 with a partner; returns
    (measured e, overlap duration, reduced mass, Δt)."""
    d2, glued = PAIRS[pair]
    scene = js.Scene(fluid=False, gravity=False, length=50.0, e=e, mu_c=0.0, clamp_normal=clamp)
    numerics = js.Numerics(dt_fraction=dt_fraction)
    v2 = 0.0 if glued else -0.5
    state = js.init_particles(scene, numerics, x=[10.0, 10.5 + 0.5 * d2 + 0.01 + offset],
                              z=[10.0, 10.0], vx=[0.5, v2], diameter=[1.0, d2],
                              fixed=[False, glued])
    m1, m2 = MEAN_MASS, MEAN_MASS * d2**3
    m_red = m1 if glued else m1 * m2 / (m1 + m2)
    dt = dt_of(scene, numerics, state)
    _, tr, dt = trajectory(scene, numerics, state, 60 * dt_fraction)  # ≥ 0.03 approach + 4 t_c
    v_in = v2 - 0.5
    v_out = tr["vx"][-1, 1] - tr["vx"][-1, 0]
    sep = tr["x"][:, 1] - tr["x"][:, 0] - 0.5 * (1.0 + d2)
    inside = np.nonzero(sep < 0)[0]
    i0, i1 = inside[0], inside[-1]
    assert i1 + 1 < len(sep), "collision not finished"
    t_in = (i0 - 1 + sep[i0 - 1] / (sep[i0 - 1] - sep[i0])) * dt
    t_out = (i1 + sep[i1] / (sep[i1] - sep[i1 + 1])) * dt
    return -v_out / v_in, t_out - t_in, m_red, dt


@pytest.mark.parametrize("pair", PAIRS)
@pytest.mark.parametrize("e", [0.01, 0.3, 0.9])
def test_restitution_of_binary_collision(e, pair):
    """Measured e within 1 % of the target, averaged over the phase at which the contact starts
    within a step (a single collision at Δt = t_c/100 deviates by up to ±3 % for e = 0.01)."""
    dt = _collide(e, pair, 100)[3]
    v_rel = 0.5 if PAIRS[pair][1] else 1.0
    measured = [_collide(e, pair, 100, offset=v_rel * dt * k / 8)[0] for k in range(8)]
    assert abs(np.mean(measured) / e - 1.0) < 0.01, measured
    assert max(abs(m / e - 1.0) for m in measured) < 0.05, measured


@pytest.mark.parametrize("pair", PAIRS)
@pytest.mark.parametrize("e", [0.01, 0.3, 0.9])
def test_contact_time(e, pair):
    """Overlap duration within 0.5 % of the analytic one; within 2 % of MODEL.md 3.1's Luding
    formula where that formula applies (unclamped law at any e; clamped law for e ≥ 0.3)."""
    measured, duration, m_red, _ = _collide(e, pair, 100)
    expected = float(overlap_duration(damping_ratio(e))) * math.sqrt(m_red / K_N)
    assert abs(duration / expected - 1.0) < 0.005
    gamma = 2.0 * math.sqrt(K_N * m_red) * abs(math.log(e)) / math.sqrt(math.pi**2
                                                                          + math.log(e) ** 2)
    luding = contact_time_unclamped(K_N, m_red, gamma)
    if e >= 0.3:
        assert abs(duration / luding - 1.0) < 0.02
    e_unclamped, duration_unclamped, _, _ = _collide(e, pair, 100, clamp=False)
    assert abs(duration_unclamped / luding - 1.0) < 0.02
    assert abs(e_unclamped / e - 1.0) < 0.05


def test_table_values_of_model_3_1():
    """The γ_n and t_c of MODEL.md 3.1 (two d-spheres, e = 0.9, unclamped formula)."""
    m_red = MEAN_MASS / 2
    gamma = 2 * math.sqrt(K_N * m_red) * float(damping_ratio(0.9, clamped=False))
    assert gamma / MEAN_MASS == pytest.approx(3.35, abs=0.01)
    assert contact_time_unclamped(K_N, m_red, gamma) == pytest.approx(0.0314, abs=1e-4)


@pytest.mark.parametrize("clamped", [True, False])
@pytest.mark.parametrize("e", [0.01, 0.135, 0.3, 0.9, 0.999])
def test_damping_ratio_inverts_restitution(e, clamped):
    assert float(restitution(damping_ratio(e, clamped), clamped)) == pytest.approx(e, rel=1e-9)


def _on_wall(vx, rotation, duration, mu_c=0.5):
    scene = js.Scene(fluid=False, length=20.0, e=0.5, mu_c=mu_c, rotation=rotation)
    numerics = js.Numerics()
    z0 = 0.5 - MEAN_MASS / K_N  # static overlap under the buoyant weight
    state = js.init_particles(scene, numerics, x=[5.0], z=[z0], vx=[vx])
    dt = dt_of(scene, numerics, state)
    return trajectory(scene, numerics, state, int(duration / dt), every=10)


def test_coulomb_sliding_deceleration():
    """Without rotation a sliding sphere decelerates at μ_c g̃ (within 2 %)."""
    _, tr, dt = _on_wall(1.0, rotation=False, duration=2.5)
    t = (np.arange(len(tr["vx"])) + 1) * 10 * dt
    sliding = (tr["vx"][:, 0] > 0.2) & (t > 0.05)
    slope = np.polyfit(t[sliding], tr["vx"][sliding, 0], 1)[0]
    assert abs(-slope / 0.5 - 1.0) < 0.02
    assert abs(tr["vx"][-1, 0]) < 1e-3  # then it stops (static friction)


def test_sliding_sphere_ends_rolling_at_five_sevenths():
    _, tr, _ = _on_wall(1.0, rotation=True, duration=1.0)
    v, omega = tr["vx"][-1, 0], tr["omega"][-1, 0]
    assert abs(v / (5.0 / 7.0) - 1.0) < 0.02
    assert abs(omega * 0.5 / v - 1.0) < 0.02


def _resting(positions, diameters, angle_tan=None, tangential="spring", rotation=True,
             duration=20.0):
    scene = js.Scene(fluid=False, length=30.0, e=0.5, tangential=tangential, rotation=rotation)
    numerics = js.Numerics()
    x, z = zip(*positions)
    fixed = [True] * (len(x) - 1) + [False]
    state = js.init_particles(scene, numerics, x=x, z=z, diameter=diameters, fixed=fixed)
    dt = dt_of(scene, numerics, state)
    return trajectory(scene, numerics, state, int(duration / dt), every=200)[1]


def test_sphere_on_two_touching_glued_spheres_stays_put():
    """Unequal touching glued spheres (1.2 d and 0.8 d) make an asymmetric seat; the sphere sinks
    into it by its elastic overlap and then does not move."""
    d1, d2, d3 = 1.2, 0.8, 1.0
    p1 = np.array([10.0, 0.5 * d1])
    p2 = p1 + [math.sqrt((0.5 * (d1 + d2)) ** 2 - (0.5 * (d1 - d2)) ** 2), 0.5 * (d2 - d1)]
    # the seat: intersection of circles of radii (d1+d3)/2 and (d2+d3)/2 about the glued centres
    a, b = 0.5 * (d1 + d3), 0.5 * (d2 + d3)
    base = np.linalg.norm(p2 - p1)
    along = (a * a - b * b + base * base) / (2 * base)
    unit = (p2 - p1) / base
    seat = p1 + along * unit + math.sqrt(a * a - along * along) * np.array([-unit[1], unit[0]])
    tr = _resting([tuple(p1), tuple(p2), (seat[0], seat[1] + 1e-3)], [d1, d2, d3])
    half = len(tr["x"]) // 2
    drift = np.hypot(tr["x"][-1, 2] - tr["x"][half, 2], tr["z"][-1, 2] - tr["z"][half, 2])
    assert drift < 1e-6
    assert abs(tr["x"][-1, 2] - seat[0]) < 1e-2
    assert abs(tr["vx"][-1, 2]) < 1e-6


@pytest.mark.parametrize("tilt, holds", [(0.3, True), (0.7, False)])
def test_static_friction_on_a_tilted_contact(tilt, holds):
    """A non-rotating sphere on top of one glued sphere, its contact tilted by tan θ: the
    Cundall–Strack spring holds it for tan θ < μ_c = 0.5 and lets it slide for tan θ > μ_c."""
    theta = math.atan(tilt)
    x3, z3 = 10.0 + math.sin(theta), 0.5 + math.cos(theta) - 1e-4
    tr = _resting([(10.0, 0.5), (x3, z3)], [1.0, 1.0], rotation=False, duration=5.0)
    moved = abs(tr["x"][-1, 1] - x3)
    assert (moved < 1e-3) if holds else (moved > 0.2)


def test_viscous_friction_creeps_where_the_spring_holds():
    theta = math.atan(0.3)
    x3, z3 = 10.0 + math.sin(theta), 0.5 + math.cos(theta) - 1e-4
    tr = _resting([(10.0, 0.5), (x3, z3)], [1.0, 1.0], rotation=False, tangential="viscous",
                  duration=5.0)
    assert abs(tr["x"][-1, 1] - x3) > 1e-2


def test_static_friction_survives_neighbour_rebuilds():
    """The tilted contact of the previous test keeps holding while a fast grain far above forces
    a rebuild every few steps: the spring is carried across every rebuild (a reset would let the
    grain slip a little at each one)."""
    theta = math.atan(0.45)
    x3, z3 = 10.0 + math.sin(theta), 0.5 + math.cos(theta) - 1e-4
    scene = js.Scene(fluid=False, length=30.0, e=0.5, rotation=False)
    numerics = js.Numerics()
    state = js.init_particles(scene, numerics, x=[10.0, x3, 20.0], z=[0.5, z3, 400.0],
                              vx=[0.0, 0.0, 20.0], vz=[0.0, 0.0, 5.0], diameter=[1.0, 1.0, 1.0],
                              fixed=[True, False, False])
    before = int(state.contacts.n_rebuilds)
    end, tr, _ = trajectory(scene, numerics, state, 4000, every=100)
    assert int(end.contacts.n_rebuilds) - before > 200
    assert abs(tr["x"][-1, 1] - x3) < 1e-3


def _head_on(e, numerics, offset):
    """Free head-on pair (d 1.0 and 0.8) at relative speed 1.2, gravity off: measured e."""
    scene = js.Scene(fluid=False, gravity=False, length=50.0, e=e, mu_c=0.0)
    state = js.init_particles(scene, numerics, x=[10.0, 10.91 + offset], z=[10.0, 10.0],
                              vx=[0.6, -0.6], diameter=[1.0, 0.8])
    n = int(0.2 / dt_of(scene, numerics, state))
    _, tr, _ = trajectory(scene, numerics, state, n, every=n)
    return (tr["vx"][-1, 1] - tr["vx"][-1, 0]) / 1.2


@pytest.mark.parametrize("e", [0.01, 0.05, 0.3, 0.9])
def test_single_collision_restitution_at_every_phase(e):
    """Each single collision (not the average over phases): within 1 % of e under the
    "accurate" preset and within 0.01 at the default step, whatever the phase at which the
    contact starts within a step. Without the dashpot's onset correction (contacts._pair_law)
    the accurate preset is off by 2.7 % at e = 0.05 and 4.4 % at e = 0.01."""
    for numerics, tolerance in ((js.Numerics.preset("accurate"), 0.01 * e),
                                (js.Numerics(), 0.01)):
        dt = dt_of(js.Scene(fluid=False, gravity=False, length=50.0, e=e), numerics,
                   js.init_particles(js.Scene(fluid=False, length=50.0), numerics, x=[1.0],
                                     z=[5.0], diameter=[0.8]))
        measured = [_head_on(e, numerics, 1.2 * dt * k / 5) for k in range(5)]
        assert max(abs(m - e) for m in measured) < tolerance, measured


def test_impact_stiffness_holds_the_fastest_impact_at_its_overlap():
    """js.presets.impact_stiffness: a head-on pair of the turbulent-saltation scene at Θ = 0.3
    meeting at the expected fastest impact speed (6 u*, u* = sqrt(s Θ)) overlaps by
    IMPACT_OVERLAP = 0.25 d at most (the undamped v sqrt(m_red/k); the e = 0.9 dashpot takes a
    few %); the default stiffness would let it overlap by 1.47 d, through the grain."""
    scene = js.presets.get("turbulent-saltation", theta=0.3).replace(
        fluid=False, gravity=False, length=50.0, mu_c=0.0)
    numerics = js.presets.numerics_for(scene)
    speed = js.presets.IMPACT_SPEED_PER_U_STAR * math.sqrt(float(scene.s) * float(scene.theta))
    assert numerics.stiffness == pytest.approx(0.5 * (speed / 0.25) ** 2)
    state = js.init_particles(scene, numerics, x=[10.0, 11.01], z=[10.0, 10.0],
                              vx=[0.5 * speed, -0.5 * speed])
    _, tr, _ = trajectory(scene, numerics, state, 150)
    overlap = -np.min(tr["x"][:, 1] - tr["x"][:, 0] - 1.0)
    assert 0.9 * js.presets.IMPACT_OVERLAP < overlap <= js.presets.IMPACT_OVERLAP, overlap
    for name in ("viscous-bedload", "turbulent-bedload"):
        assert js.presets.impact_stiffness(js.presets.get(name, theta=1.0)) == 5000.0
        assert js.presets.numerics_for(js.presets.get(name, theta=1.0)).skin == 0.15
    # viscous saltation: the default up to Θ ≈ 0.2, then k_n = 8 (0.6 s Ga Θ²)² and the wide skin
    viscous = [js.presets.numerics_for(js.presets.get("viscous-saltation", theta=t))
               for t in (0.2, 0.45)]
    assert (viscous[0].stiffness, viscous[0].skin) == (5000.0, 0.15)
    assert viscous[1].stiffness == pytest.approx(8 * (0.6 * 2000 * 0.5 * 0.45 ** 2) ** 2)
    assert viscous[1].skin == js.presets.FLIGHT_SKIN
    # the grains that make the impacts fast cross the default skin in a few steps
    assert numerics.skin == js.presets.FLIGHT_SKIN
    assert js.presets.numerics_for(scene, js.Numerics(skin=1.5)).skin == 1.5
    # ... while the grains at rest keep the skin they had (a skin per grain), unless it is set
    assert numerics.bed_skin == 0.15 and viscous[1].bed_skin == 0.15
    assert viscous[0].bed_skin is None  # one skin where it is not raised
    assert js.presets.numerics_for(scene, js.Numerics(bed_skin=0.1)).bed_skin == 0.1
    # below Θ = 0.1 the fastest impacts stay as fast (a 200 d run at Θ = 0.03 passed 8.4 u*)
    low, floor = (js.presets.impact_stiffness(js.presets.get("turbulent-saltation", theta=t))
                  for t in (0.03, 0.1))
    assert low == floor == pytest.approx(288 * 2000 * 0.1)
