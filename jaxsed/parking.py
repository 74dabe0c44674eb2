"""Parked checkpoints: a started campaign point's latest checkpoint packed into one file that
is committed with the campaign, so that a point longer than a machine's lease resumes on the
next machine (a fresh clone) where the last one stopped.

    parked_path(out, key)        # DIR/parked/<condition>/<point>.tar.xz
    park(work, target)           # pack work/'s latest checkpoint into target (atomically)
    unpark(target, work)         # unpack it into work/ when work/ holds no checkpoint
    parked_meta(target)          # its JSON part (t, scene, numerics, the run's bookkeeping)

A checkpoint folder (`jaxsed.checkpoint.Manager`, numbered by the windows run) is the unit:
the newest one is packed whole (xz: a 1181 d bed of 15 000 grains with its averaged windows is
a few MB), so the resumed run restores the exact state (`jaxsed.steady.load_progress`). Of the
work/ folder's newest checkpoint and the parked one, the later in simulated time is resumed.
A finished point's parked file is dropped with its checkpoints (`jaxsed.campaign`).
"""

from __future__ import annotations

import json
import os
import shutil
import tarfile
from pathlib import Path

__all__ = ["parked_path", "latest_step", "park", "unpark", "parked_meta"]

SUFFIX = ".tar.xz"
META = ("meta", "metadata")
"""Where in a checkpoint folder its JSON part lies (`jaxsed.checkpoint.Manager`'s "meta" item)."""


def parked_path(out, key: str) -> Path:
    """Where point `key`'s parked checkpoint lives in campaign folder `out`."""
    stem = Path(out) / "parked" / key
    return stem.parent / (stem.name + SUFFIX)


def latest_step(work) -> Path | None:
    """The newest finished checkpoint folder in `work` (orbax names them by their step and
    writes each under a temporary name first), None when there is none."""
    work = Path(work)
    if not work.is_dir():
        return None
    steps = [p for p in work.iterdir() if p.is_dir() and p.name.isdigit()]
    return max(steps, key=lambda p: int(p.name)) if steps else None


def park(work, target) -> Path | None:
    """Pack `work`'s newest checkpoint into `target` (written beside it and renamed: never
    half-written); returns the checkpoint folder packed, None when `work` holds none. A
    checkpoint the run deletes while it is packed (the run went on: two newer ones landed) is
    retried on the newest."""
    target = Path(target)
    for _ in range(3):
        step = latest_step(work)
        if step is None:
            return None
        target.parent.mkdir(parents=True, exist_ok=True)
        partial = target.with_name(target.name + ".partial")
        try:
            with tarfile.open(partial, "w:xz") as archive:
                archive.add(step, arcname=step.name)
        except FileNotFoundError:
            continue
        os.replace(partial, target)
        return step
    raise RuntimeError(f"{work}: its checkpoints changed under three tries to park them")


def unpark(target, work) -> bool:
    """Unpack parked checkpoint `target` into `work` when `work` holds no checkpoint, or only
    older ones (a machine that ran the point before another one parked it further: those are
    dropped); returns whether it did."""
    target, work = Path(target), Path(work)
    if not target.exists():
        return False
    step = latest_step(work)
    if step is not None:
        here = json.loads(step.joinpath(*META).read_text())["t"]
        if here >= parked_meta(target)["t"]:
            return False
        shutil.rmtree(work)
    work.mkdir(parents=True, exist_ok=True)
    with tarfile.open(target, "r:xz") as archive:
        names = archive.getnames()
        if not names or any(Path(n).is_absolute() or ".." in Path(n).parts for n in names):
            raise ValueError(f"{target}: not a parked checkpoint (its members: {names[:3]}…)")
        if hasattr(tarfile, "data_filter"):  # Python ≥ 3.11.4 / 3.10.12
            archive.extractall(work, filter="data")
        else:
            archive.extractall(work)
    return True


def parked_meta(target) -> dict:
    """The JSON part of parked checkpoint `target` (`jaxsed.checkpoint.Manager.meta`: t, the
    scene, the numerics, `extra`), read from the archive without unpacking it."""
    with tarfile.open(target, "r:xz") as archive:
        for member in archive.getmembers():
            parts = Path(member.name).parts
            if parts[1:] == META:
                return json.loads(archive.extractfile(member).read())
    raise ValueError(f"{target}: no checkpoint metadata in it (not a parked checkpoint)")
