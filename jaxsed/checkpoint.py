"""Checkpoints of a run (orbax-checkpoint): the whole `SimState`, the profile sums, the scene and
the numerics, written atomically (orbax writes into a temporary folder and renames it).

    js.save_checkpoint(path, state, scene, numerics, sums=None)   # one checkpoint folder
    state = js.load_checkpoint(path, scene=None, numerics=None)  # the SimState (API.md)
    ckpt = js.checkpoint.read_checkpoint(path)                   # Checkpoint(state, scene, …)
    manager = js.checkpoint.Manager(folder, keep=3)              # numbered, last K kept

Arrays go through orbax's standard handler; the static part of the pytrees (shapes, grids,
capacities) and the scene/numerics go into a JSON item beside them, so a checkpoint restores
without the user rebuilding anything. `load_checkpoint(…, scene=, numerics=)` refuses a
checkpoint made with another scene or numerics, naming the field.
"""

from __future__ import annotations

import base64
import dataclasses
import pickle
from pathlib import Path

import equinox as eqx
import jax
import numpy as np
import orbax.checkpoint as ocp

from .neighbors import _slot_constants
from .scene import EXECUTION_FIELDS, Numerics, PhysicalScales, Scene
from .sharding import on_one_device
from .state import Contacts, SimState

__all__ = ["Checkpoint", "save_checkpoint", "load_checkpoint", "read_checkpoint", "Manager",
           "CheckpointMismatch", "field_values"]

FORMAT = 4
"""Checkpoint layout version (2 since SimState lost its unused PRNG key, 2026-12-18; 3 since
the neighbour table keeps a margin per grain, 2026-12-21; 4 since the table's slot constants
are recomputed on restore instead of saved, 2026-12-21). Layouts 2 and 3 still restore
(`_from_layout_2`; a layout-3 checkpoint holds its slot constants)."""

_DERIVED = ("reach", "sqrt_m_red")
"""`Contacts` arrays that follow from the table and the grains (`neighbors._slot_constants`):
not saved (two [K, N] arrays, a third of a saltation bed's checkpoint), recomputed on restore,
bit for bit."""


class CheckpointMismatch(ValueError):
    """A checkpoint does not belong to the scene / numerics it is loaded for."""


@dataclasses.dataclass
class Checkpoint:
    state: SimState
    scene: Scene
    numerics: Numerics
    sums: object = None
    """`diagnostics.ProfileSums` saved with the state (None if there were none)."""
    extra: dict = dataclasses.field(default_factory=dict)
    """JSON-able run bookkeeping saved with it (e.g. the CLI's schedule)."""


def field_values(module) -> dict:
    """JSON-able field values of a Scene / Numerics (arrays as floats, dataclasses as dicts)."""
    def plain(value):
        if isinstance(value, (jax.Array, np.ndarray)):
            return float(value)
        return dataclasses.asdict(value) if dataclasses.is_dataclass(value) else value

    return {name: plain(getattr(module, name)) for name in module.__dataclass_fields__}


def _items(state: SimState, scene: Scene, numerics: Numerics, sums, extra):
    # saved from one device, so that a run split over devices restores under any device count
    state = eqx.tree_at(lambda s: [getattr(s.contacts, k) for k in _DERIVED], state,
                        [None] * len(_DERIVED))
    tree = on_one_device({"state": state, "sums": sums})
    abstract = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), tree)
    meta = dict(format=FORMAT, scene=field_values(scene), numerics=field_values(numerics),
                t=float(state.t), particles=int(state.particles.count), extra=extra or {},
                skeleton=base64.b64encode(pickle.dumps(abstract)).decode("ascii"))
    return ocp.args.Composite(arrays=ocp.args.StandardSave(tree),
                              meta=ocp.args.JsonSave(meta))


_LAYOUT_2_CONTACT_ARRAYS = ("nbr", "xi", "reach", "sqrt_m_red", "xi_wall", "travel",
                            "n_rebuilds")


def _layout_2_skeleton(abstract: dict) -> tuple[dict, object]:
    """(the skeleton of a layout-2 checkpoint made restorable, its old `Contacts`): the contacts
    (unpickled without the fields they did not have) become the dict of the arrays they saved."""
    state = abstract["state"]
    old = state.contacts
    object.__setattr__(state, "contacts",
                       {name: getattr(old, name) for name in _LAYOUT_2_CONTACT_ARRAYS})
    return abstract, old


def _from_layout_2(tree: dict, old) -> dict:
    """A layout-2 state in today's layout: the one skin of its table as every grain's margin
    (h = skin/2, the same table) and its travel, a displacement bound in d, as the share of h it
    used (`old`: the skeleton's contacts, whose static fields are right)."""
    import jax.numpy as jnp

    state = tree["state"]
    arrays = state.contacts
    half = 0.5 * old.skin
    contacts = Contacts(**{**arrays, "travel": arrays["travel"] / half},
                        margin=jnp.full(arrays["xi_wall"].shape, half, arrays["xi_wall"].dtype),
                        window=old.window, cell_height=old.cell_height, skin=old.skin,
                        bed_skin=old.skin)
    return {**tree, "state": dataclasses.replace(state, contacts=contacts)}


def _with_slot_constants(tree: dict) -> dict:
    """The restored tree with the `_DERIVED` arrays its layout-4 checkpoint did not hold."""
    state = tree["state"]
    c = state.contacts
    reach, sqrt_m_red = _slot_constants(state.particles, c.nbr)
    contacts = dataclasses.replace(c, reach=reach, sqrt_m_red=sqrt_m_red)
    return {**tree, "state": dataclasses.replace(state, contacts=contacts)}


def _restore(meta: dict, read_arrays) -> Checkpoint:
    layout = meta.get("format")
    if layout not in (2, 3, FORMAT):
        raise CheckpointMismatch(f"checkpoint format {layout!r} is not {FORMAT} (nor 2 or 3)")
    abstract = pickle.loads(base64.b64decode(meta["skeleton"]))
    if layout == 2:
        abstract, old = _layout_2_skeleton(abstract)
    tree = read_arrays(abstract)
    if layout == 2:
        tree = _from_layout_2(tree, old)
    elif layout == FORMAT:
        tree = _with_slot_constants(tree)
    scene = dict(meta["scene"])
    if scene.get("scales") is not None:
        scene["scales"] = PhysicalScales(**scene["scales"])
    return Checkpoint(state=tree["state"], scene=Scene(**scene),
                      numerics=Numerics(**meta["numerics"]), sums=tree["sums"],
                      extra=meta.get("extra", {}))


def _check(ckpt: Checkpoint, scene: Scene | None, numerics: Numerics | None, where) -> None:
    for label, given, saved in (("Scene", scene, ckpt.scene), ("Numerics", numerics,
                                                                ckpt.numerics)):
        if given is None:
            continue
        theirs, ours = field_values(saved), field_values(given)
        for name in ours:
            if label == "Numerics" and name in EXECUTION_FIELDS:
                continue
            if theirs.get(name) != ours[name]:
                raise CheckpointMismatch(
                    f"checkpoint {where} was made with {label}.{name} = {theirs.get(name)!r}, "
                    f"not {ours[name]!r}: resume with the checkpoint's own {label.lower()} "
                    f"(or start a new run)")


def save_checkpoint(path, state: SimState, scene: Scene, numerics: Numerics, sums=None,
                    extra: dict | None = None) -> Path:
    """Write one checkpoint folder at `path` (must not exist); atomic: a crash leaves either
    nothing or a complete checkpoint."""
    path = Path(path).absolute()
    with ocp.Checkpointer(ocp.CompositeCheckpointHandler()) as checkpointer:
        checkpointer.save(path, _items(state, scene, numerics, sums, extra))
    return path


def load_checkpoint(path, scene: Scene | None = None,
                    numerics: Numerics | None = None) -> SimState:
    """The `SimState` of a checkpoint (see `read_checkpoint`)."""
    return read_checkpoint(path, scene, numerics).state


def read_checkpoint(path, scene: Scene | None = None,
                    numerics: Numerics | None = None) -> Checkpoint:
    """Read a checkpoint folder (or a `Manager` folder: its latest checkpoint). With `scene` /
    `numerics`, raises `CheckpointMismatch` (a ValueError) naming the first field that differs."""
    path = Path(path).absolute()
    if not (path / "meta").exists():
        manager = Manager(path)
        if manager.latest() is None:
            raise FileNotFoundError(f"no checkpoint in {path}")
        return manager.restore(scene=scene, numerics=numerics)
    with ocp.Checkpointer(ocp.CompositeCheckpointHandler()) as checkpointer:
        meta = checkpointer.restore(path, ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"]
        ckpt = _restore(meta, lambda target: checkpointer.restore(path, ocp.args.Composite(
            arrays=ocp.args.StandardRestore(target)))["arrays"])
    _check(ckpt, scene, numerics, path)
    return ckpt


class Manager:
    """Numbered checkpoints in `folder` (orbax CheckpointManager), the last `keep` kept."""

    def __init__(self, folder, keep: int = 3):
        if keep < 1:
            raise ValueError(f"keep = {keep!r} is invalid: allowed is keep >= 1")
        self.folder = Path(folder).absolute()
        self._manager = ocp.CheckpointManager(
            self.folder, options=ocp.CheckpointManagerOptions(max_to_keep=keep, create=True),
            item_names=("arrays", "meta"))

    def latest(self) -> int | None:
        return self._manager.latest_step()

    def save(self, step: int, state: SimState, scene: Scene, numerics: Numerics, sums=None,
             extra: dict | None = None) -> None:
        self._manager.save(step, args=_items(state, scene, numerics, sums, extra), force=True)
        self._manager.wait_until_finished()

    def restore(self, step: int | None = None, scene: Scene | None = None,
                numerics: Numerics | None = None) -> Checkpoint:
        step = self.latest() if step is None else step
        meta = self.meta(step)
        ckpt = _restore(meta, lambda target: self._manager.restore(step, args=ocp.args.Composite(
            arrays=ocp.args.StandardRestore(target)))["arrays"])
        _check(ckpt, scene, numerics, self.folder / str(step))
        return ckpt

    def meta(self, step: int | None = None) -> dict:
        """The JSON part of checkpoint `step` (default the latest): t, the scene, the numerics
        and `extra`, without reading the arrays."""
        step = self.latest() if step is None else step
        return self._manager.restore(step, args=ocp.args.Composite(
            meta=ocp.args.JsonRestore()))["meta"]

    def close(self) -> None:
        self._manager.close()
