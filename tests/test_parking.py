"""Parked checkpoints (jaxsed.parking): the newest checkpoint folder packed whole, never
half-written, and unpacked only where it is later than what work/ holds."""

import json
import tarfile

import pytest

from jaxsed import parking


def _checkpoint(work, step, t, payload=b"arrays"):
    """A stand-in for an orbax step folder: its meta item (what parking reads) and a blob."""
    folder = work / str(step)
    (folder / "meta").mkdir(parents=True)
    (folder / "meta" / "metadata").write_text(json.dumps({"t": t, "extra": {}}))
    (folder / "arrays").mkdir()
    (folder / "arrays" / "d").write_bytes(payload)
    return folder


def test_park_packs_the_newest_finished_checkpoint_and_unpark_the_later_one(tmp_path):
    work, target = tmp_path / "work", parking.parked_path(tmp_path, "c/theta0.3-L10-seed0")
    assert target == tmp_path / "parked" / "c" / "theta0.3-L10-seed0.tar.xz"
    assert parking.park(work, target) is None and not target.exists()  # nothing to park
    _checkpoint(work, 9, 45.0)
    _checkpoint(work, 10, 50.0, b"newest")
    (work / "11.orbax-checkpoint-tmp-1").mkdir()  # one being written: not a checkpoint yet
    assert parking.park(work, target).name == "10"
    assert parking.parked_meta(target)["t"] == 50.0
    with tarfile.open(target, "r:xz") as archive:
        assert {n.split("/")[0] for n in archive.getnames()} == {"10"}
    assert not target.with_name(target.name + ".partial").exists()

    assert not parking.unpark(target, work)  # work/ holds the same time: it stays
    fresh = tmp_path / "clone" / "work"
    assert parking.unpark(target, fresh)  # a fresh clone: unpacked
    assert (fresh / "10" / "arrays" / "d").read_bytes() == b"newest"
    assert parking.latest_step(fresh).name == "10"
    stale = tmp_path / "stale"
    _checkpoint(stale, 3, 15.0)
    assert parking.unpark(target, stale)  # older checkpoints give way to the later park
    assert sorted(p.name for p in stale.iterdir()) == ["10"]
    ahead = tmp_path / "ahead"
    _checkpoint(ahead, 12, 60.0)
    assert not parking.unpark(target, ahead)  # later than the park: kept
    assert not parking.unpark(tmp_path / "none.tar.xz", tmp_path / "w")


def test_unpark_refuses_an_archive_that_would_write_outside_its_folder(tmp_path):
    evil = tmp_path / "evil.tar.xz"
    outside = tmp_path / "x"
    outside.write_text("{}")
    with tarfile.open(evil, "w:xz") as archive:
        archive.add(outside, arcname="../x")
    with pytest.raises(ValueError, match="not a parked checkpoint"):
        parking.unpark(evil, tmp_path / "work")


@pytest.mark.parametrize("minutes", ["0", "-5", "soon"])
def test_park_every_takes_positive_minutes(minutes, tmp_path, capsys):
    from jaxsed.cli import main

    with pytest.raises(SystemExit) as exit_:
        main(["campaign", str(tmp_path / "spec.toml"), "--out", str(tmp_path),
              "--park-every", minutes])
    assert exit_.value.code == 2 and "--park-every" in capsys.readouterr().err
