"""One run over several devices (Numerics.devices, jaxsed.sharding): the same trajectory as on
one device, and a clear error when the device count does not divide N."""

import json
import os
import subprocess
import sys
import textwrap

import jax
import numpy as np
import pytest

import jaxsed as js
from jaxsed.sharding import device_mesh

SPLIT = textwrap.dedent("""
    import json, sys
    from jaxsed.sharding import host_devices
    host_devices(3)
    import numpy as np
    import jaxsed as js
    from jaxsed.bed import kick

    scene = js.presets.get("turbulent-bedload", theta=0.3, length=20.0)
    base = js.Numerics(skin=0.5, bed_skin=0.15)  # a margin per grain: each device its rows'
    start = kick(js.init(scene, base, seed=0), fraction=0.1, speed=2.0, seed=1)
    out = {}
    for devices in (1, 2):
        sol = js.simulate(scene, start, 0.5, base.replace(devices=devices), progress=False,
                          average=0.25, save_every=0.25)
        p = sol.state.particles
        out[devices] = dict(
            n=p.count, rebuilds=int(sol.state.contacts.n_rebuilds),
            margin=np.asarray(sol.state.contacts.margin).tolist(),
            on_devices=len(p.z.sharding.device_set),
            z=np.asarray(p.z).tolist(), vx=np.asarray(p.vx).tolist(),
            omega=np.asarray(p.omega).tolist(), xi=np.asarray(sol.state.contacts.xi).tolist(),
            u=np.asarray(sol.state.fluid.u).tolist(),
            impulse=float(sol.state.bottom_impulse), Q=sol.samples["Q"].tolist(),
            n_contacts=sol.samples["n_contacts"].tolist(),
            phi=np.asarray(sol.profiles.phi).tolist())
        if devices == 2:
            js.save_checkpoint(sys.argv[1], sol.state, scene, base.replace(devices=2))
    try:
        js.simulate(scene, start, 0.01, base.replace(devices=3), progress=False)
    except ValueError as error:
        out["error"] = str(error)
    json.dump(out, sys.stdout)
""")


def test_a_run_split_over_devices_follows_the_one_device_run(tmp_path):
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    saved = tmp_path / "split"
    proc = subprocess.run([sys.executable, "-c", SPLIT, str(saved)], capture_output=True,
                          text=True, env=env, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    one, got = out["1"], out["2"]
    assert one["n"] % 3 != 0 and "Numerics.devices = 3 does not divide" in out["error"]
    assert one["rebuilds"] > 0  # the table was rebuilt inside the split chunks
    # with margins of every size, each device keeping its own rows' (at the last rebuild)
    assert min(one["margin"]) == 0.075 and 0.075 < max(one["margin"]) <= 0.25
    assert got["rebuilds"] == one["rebuilds"]
    np.testing.assert_allclose(got["margin"], one["margin"], rtol=0, atol=1e-9)
    assert got["on_devices"] == 1  # simulate hands the state back on one device
    # float64 rounding of sums taken in another order, grown over 0.5 time units of a sheared
    # bed (velocities ≈ 4e-12 apart after one unit, measured); a wrong row is O(0.1)
    for name in ("z", "vx", "omega", "xi", "u"):
        np.testing.assert_allclose(got[name], one[name], rtol=0, atol=1e-9, err_msg=name)
    assert got["impulse"] == pytest.approx(one["impulse"], rel=1e-10)
    np.testing.assert_allclose(got["Q"], one["Q"], rtol=1e-9, atol=1e-12)
    assert got["n_contacts"] == one["n_contacts"]
    np.testing.assert_allclose(got["phi"], one["phi"], rtol=0, atol=1e-9)
    # its checkpoint restores here, on one device, under any device count
    restored = js.load_checkpoint(saved, numerics=js.Numerics(skin=0.5, bed_skin=0.15))
    np.testing.assert_array_equal(np.asarray(restored.particles.z), got["z"])


def test_more_devices_than_jax_sees_is_a_clear_error():
    with pytest.raises(ValueError, match="Numerics.devices = .* XLA_FLAGS"):
        device_mesh(len(jax.devices()) + 1)


@pytest.mark.parametrize("devices", [0, 1.5, -2])
def test_devices_must_be_a_positive_integer(devices):
    with pytest.raises(ValueError, match="Numerics.devices"):
        js.Numerics(devices=devices)


def test_a_sweep_refuses_devices_per_run():
    with pytest.raises(ValueError, match="Numerics.devices = 2"):
        js.sweep(js.presets.get("turbulent-bedload"), js.Numerics(devices=2), theta=[0.1])


def test_cli_devices_after_jax_started_exits_naming_xla_flags(monkeypatch, capsys):
    from jaxsed.cli import main

    monkeypatch.setenv("XLA_FLAGS", os.environ.get("XLA_FLAGS", ""))  # restored afterwards
    jax.devices()  # the backend is up with the devices it has
    count = len(jax.devices()) + 1
    assert main(["run", "--devices", str(count), "--duration", "1"]) == 2
    err = capsys.readouterr().err
    assert f"--devices {count}" in err and "XLA_FLAGS" in err
