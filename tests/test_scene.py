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
