"""Scene / Numerics validation and presets."""

import math

import pytest

import jaxsed as js


@pytest.mark.parametrize("field, value", [
    ("s", 1.0), ("s", 0.5), ("Ga", 0.0), ("Ga", -1.0), ("theta", -0.1), ("e", 0.0), ("e", 1.5),
    ("mu_c", -0.1), ("s", math.nan), ("Ga", math.inf), ("theta", math.nan), ("length", 3.0),
    ("bed_layers", 0.5), ("polydispersity", 0.6), ("gamma_t_ratio", -1.0), ("tangential", "x"),
])
def test_bad_scene_raises_naming_the_field(field, value):
    with pytest.raises(ValueError, match=rf"Scene\.{field}"):
        js.Scene(**{field: value})


def test_replace_validates_and_keeps_the_rest():
    scene = js.Scene(theta=0.1, length=100.0)
    assert scene.replace(theta=0.2).theta == 0.2
    assert scene.replace(theta=0.2).length == 100.0
    with pytest.raises(ValueError, match="Scene.e"):
        scene.replace(e=2.0)
    with pytest.raises(ValueError, match="no field"):
        scene.replace(thetaa=0.2)


@pytest.mark.parametrize("field, value", [
    ("dtype", "float16"), ("dt", -1.0), ("dt", math.nan), ("dt_fraction", 1.0),
    ("stiffness", 0.0), ("skin", 0.0), ("capacity_safety", 0.5), ("max_overlap", 1.5)])
def test_bad_numerics_raises_naming_the_field(field, value):
    with pytest.raises(ValueError, match=rf"Numerics\.{field}"):
        js.Numerics(**{field: value})


def test_length_too_short_for_the_stencil_with_the_skin():
    with pytest.raises(ValueError, match="Scene.length"):
        js.init_particles(js.Scene(fluid=False, length=5.0), js.Numerics(skin=0.6), x=[1.0],
                          z=[1.0], diameter=[1.2])


def test_derived_units():
    scene = js.Scene(s=2.65, Ga=20.0, theta=0.1)
    assert scene.nu == pytest.approx(0.0814, abs=1e-4)        # MODEL.md 1.2
    assert scene.u_star == pytest.approx(0.515, abs=1e-3)
    assert scene.u_star / scene.nu == pytest.approx(math.sqrt(0.1) * 20.0)  # Re* = sqrt(Θ) Ga


def test_presets():
    assert set(js.presets.names()) >= {"viscous-bedload", "turbulent-bedload",
                                       "viscous-saltation", "turbulent-saltation"}
    scene = js.presets.get("turbulent-saltation", theta=0.05)
    assert (scene.s, scene.Ga, scene.theta) == (2000.0, 5.0, 0.05)
    assert js.presets.get("viscous-bedload").Ga == 0.1
    with pytest.raises(ValueError, match="unknown preset"):
        js.presets.get("sand-in-honey")


def test_from_physical_gives_the_dimensionless_numbers_and_remembers_the_units():
    """Sand (0.2 mm, 2650 kg/m³) in water (ν = 1e-6 m²/s) at u* = 2 cm/s."""
    scene = js.Scene.from_physical(d=2e-4, rho_p=2650.0, rho_f=1000.0, nu=1e-6, u_star=0.02,
                                   length=40.0)
    g_tilde = 1.65 / 2.65 * 9.81
    assert float(scene.s) == pytest.approx(2.65)
    assert float(scene.Ga) == pytest.approx((1.65 * 9.81 * 8e-12) ** 0.5 / 1e-6)
    assert float(scene.theta) == pytest.approx(1000 * 0.02**2 / (1650 * 9.81 * 2e-4))
    assert scene.scales.velocity == pytest.approx((g_tilde * 2e-4) ** 0.5)
    assert scene.length == 40.0 and scene.replace(theta=0.2).scales == scene.scales
    # tau instead of u*, and the way back: u* = sqrt(s Θ) sqrt(g̃ d)
    same = js.Scene.from_physical(d=2e-4, rho_p=2650.0, rho_f=1000.0, nu=1e-6, tau=0.4)
    assert float(same.theta) == pytest.approx(float(scene.theta))
    assert float(scene.u_star) * scene.scales.velocity == pytest.approx(0.02)


def test_from_physical_rejects_bad_input_by_name():
    with pytest.raises(ValueError, match="nu = -1"):
        js.Scene.from_physical(d=2e-4, rho_p=2650.0, rho_f=1000.0, nu=-1.0, u_star=0.02)
    with pytest.raises(ValueError, match="exactly one of u_star"):
        js.Scene.from_physical(d=2e-4, rho_p=2650.0, rho_f=1000.0, nu=1e-6)
    with pytest.raises(ValueError, match="must exceed rho_f"):
        js.Scene.from_physical(d=2e-4, rho_p=900.0, rho_f=1000.0, nu=1e-6, tau=0.1)


def test_numerics_presets_are_named_trades_with_overrides():
    from jaxsed.scene import NUMERICS_PRESETS

    assert list(NUMERICS_PRESETS) == ["fast", "default", "accurate"]
    assert js.Numerics.preset("default") == js.Numerics()
    fast, accurate = js.Numerics.preset("fast"), js.Numerics.preset("accurate")
    # the fast preset takes fewer steps per contact time than the default, the accurate more
    assert fast.dt_fraction < js.Numerics().dt_fraction < accurate.dt_fraction
    assert js.Numerics.preset("fast", dtype="float64").dtype == "float64"
    with pytest.raises(ValueError, match="unknown name 'quick'"):
        js.Numerics.preset("quick")
    with pytest.raises(ValueError, match="Numerics.dt_fraction"):
        js.Numerics.preset("fast", dt_fraction=1.0)
