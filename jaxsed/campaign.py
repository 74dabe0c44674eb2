"""Campaigns: many steady runs from one spec, resumable point by point (`jaxsed campaign`).

A spec (TOML or JSON) names the conditions, their Θ ladders, the seeds, the domain and the
schedule::

    name = "threshold of turbulent bedload"
    length = 200.0          # d (every key of this block may be overridden per condition)
    seeds = 2               # 0 … N−1, or a list [0, 3]
    dtype = "float32"
    average = 100.0         # time units averaged once steady
    max_spinup = 300.0      # give up ("not steady") after this spin-up
    window = 5.0            # SteadyCriteria.window
    windows = 6             # SteadyCriteria.windows
    numerics = {}           # Numerics fields (stiffness: js.presets.impact_stiffness if absent)
    average_inertia = 0.01  # the fluid's inertia factor while averaging (1 = the model's)
    settle_friction = 0.0   # contact friction while the bed is deposited (js.init)
    ignite = {theta = 0.03, time = 50.0}  # optional: points below Θ = 0.03 start from a cloud
                            # grown at 0.03 for 50 units (a cessation threshold's protocol)

    [[condition]]
    preset = "turbulent-bedload"   # optional base scene; any Scene field overrides it
    e = 0.9
    theta = [0.06, 0.08, 0.1, 0.14, 0.2]

Every point (condition, Θ, seed) is a `js.run_to_steady` from `js.init(scene, seed=seed)`,
checkpointed after every window in ``DIR/work/…`` and written, when done, as one small JSON file
``DIR/points/<condition>/theta<Θ>-L<L>-seed<seed>.json`` (atomically: written beside and
renamed), with the averaged profiles beside it (``.npz``, float32, up to 40 d above z_r) and,
since 2026-12-22, the run's series of Q (``series_t``, ``series_Q``, ``series_phase``).
Its "run_info" says what the point cost, summed over every process that ran a part of it:
"wall_s" (the steady run, wall clock), "cpu_s" (its process CPU time, every thread's),
"build_s" and "build_cpu_s" (its bed's building, not in the other two).
With ``--batch`` the points of each condition and domain run together as one
`js.run_to_steady_batch` (one vmapped program on an accelerator), each member checkpointing
and finishing as a point of its own. A rerun skips finished points and resumes a started one
from its last checkpoint; the physics of a resumed point equals an uninterrupted one (the state
is restored exactly). A point whose run stops on an overlap beyond `Numerics.max_overlap`
resumes from its last checkpoint at twice the stiffness (`STIFFENING`; its result file's
"stiffened" says where). Split across
machines with ``--shard i/n`` (point k belongs to shard k mod n: a SLURM job array, or any batch
system), across the cores of one machine with ``--jobs`` (one process per core by default:
`default_jobs`). `collect` pools the seeds of each
(condition, Θ) into ``results.json``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import datetime
import json
import logging
import math
import os
import shutil
import subprocess
import time
from pathlib import Path

import numpy as np

from .bed import default_kick_speed, init, kick
from .checkpoint import Manager, field_values
from .diagnostics import BagnoldInterface, bed_top
from .driver import simulate
from .parking import park, parked_meta, parked_path, unpark
from .presets import get as preset_scene
from .presets import numerics_for
from .scene import LIGHT_FLUID, Numerics, Scene
from .batch import batch_states, member
from .steady import (SteadyCriteria, SteadyProgress, batch_stderr, load_progress, run_to_steady,
                     save_progress)
from .steady_batch import run_to_steady_batch
from .state import ErrorCode, SimulationError
from .step import time_step
from .transport_threshold import threshold

__all__ = ["Spec", "Point", "load_spec", "points", "run_point", "run_campaign", "collect",
           "commit_point", "park_started", "outcome", "status", "CampaignError", "PointBusy",
           "RUN_KEYS"]

log = logging.getLogger("jaxsed")

RUN_KEYS = {"length": 200.0, "seeds": 2, "dtype": "float64", "average": 100.0,
            "max_spinup": 300.0, "window": 5.0, "windows": 6, "numerics": {}, "kick": None,
            "average_inertia": LIGHT_FLUID, "settle_friction": 0.0, "ignite": None}
"""The keys of a spec's run block, with their defaults (each may be overridden per condition)."""

PROFILE_FIELDS = ("z", "dz", "phi", "vx", "ux", "P_zz", "P_zx", "Pt_zz", "gamma_dot", "mu",
                  "tau_f_fluid", "production_ii", "coll_ii", "drag_ii")
"""Averaged profiles written beside each point's result (the paper's Fig. 2 needs these)."""
PROFILE_HEIGHT = 40.0
"""Height above z_r (d) up to which a point's profiles are written."""
SERIES_FIELDS = ("t", "Q", "phase")
"""The run's samples written beside its profiles as ``series_<field>`` (t, Q, and phase: 0 spin-up,
1 averaged), over the whole run, resumes included: what Q's correlation time and the drift test
can be recomputed from without rerunning (docs/model-notes.md 30)."""


@dataclasses.dataclass(frozen=True)
class Point:
    """One run of a campaign: a condition at one Θ and one seed."""

    condition: str
    """The condition's label (its `name`, else s-Ga-e)."""
    theta: float
    seed: int
    scene: Scene
    numerics: Numerics
    average: float
    criteria: SteadyCriteria
    kick: float
    average_inertia: float = LIGHT_FLUID
    """The fluid's inertia factor while averaging (`run_to_steady`; 1 = the model's)."""
    settle_friction: float = 0.0
    """Contact friction while the bed is deposited (`js.init`; 0: frictionless, then the
    scene's friction, docs/model-notes.md 4)."""
    ignite: tuple[float, float] | None = None
    """(Θ_i, time): the kicked bed first runs `time` units at the higher Θ_i (light fluid),
    and the point's run starts from the transport grown there (None: from the kicked bed).
    Saltation near its threshold does not grow from a kick but lives once grown: the
    threshold measured is the cessation one (docs/model-notes.md 29)."""

    @property
    def key(self) -> str:
        """condition/theta…-L…-seed…: the point's file name under points/ and work/."""
        return f"{self.condition}/theta{self.theta:g}-L{float(self.scene.length):g}-seed{self.seed}"


@dataclasses.dataclass(frozen=True)
class Spec:
    name: str
    conditions: list
    """[{run keys…, scene fields…, "theta": [...]}] with the run block's defaults filled in."""


def load_spec(path_or_dict) -> Spec:
    """Read a TOML / JSON spec (module docstring), or take one as a dict; ValueError naming what
    is wrong."""
    if isinstance(path_or_dict, dict):
        raw = dict(path_or_dict)
    else:
        path = Path(path_or_dict)
        text = path.read_text()
        if path.suffix == ".json":
            raw = json.loads(text)
        else:
            import tomllib

            raw = tomllib.loads(text)
    conditions = raw.pop("condition", None)
    name = raw.pop("name", "campaign")
    unknown = set(raw) - set(RUN_KEYS)
    if unknown:
        raise ValueError(f"campaign spec: unknown key(s) {sorted(unknown)}: the run block takes "
                         f"{sorted(RUN_KEYS)} and [[condition]] tables")
    if not conditions:
        raise ValueError("campaign spec: no [[condition]] table")
    base = {**RUN_KEYS, **raw}
    filled = []
    for i, cond in enumerate(conditions):
        cond = {**base, **cond}
        theta = cond.get("theta")
        if not isinstance(theta, list) or not theta or not all(
                isinstance(t, (int, float)) and t > 0 for t in theta):
            raise ValueError(f"campaign spec: condition {i}: theta must be a list of Θ > 0, "
                             f"got {theta!r}")
        filled.append(cond)
    spec = Spec(name, filled)
    labels = [p.key for p in points(spec)]  # builds every scene: bad fields fail here
    if len(set(labels)) != len(labels):
        raise ValueError("campaign spec: two points share a name: give the conditions distinct "
                         "`name`s")
    return spec


def points(spec: Spec) -> list[Point]:
    """Every point of `spec`, in a fixed order (condition, Θ, seed)."""
    out = []
    for cond in spec.conditions:
        run = {k: cond[k] for k in RUN_KEYS}
        fields = {k: v for k, v in cond.items() if k not in RUN_KEYS
                  and k not in ("theta", "preset", "name")}
        seeds = (list(range(run["seeds"])) if isinstance(run["seeds"], int)
                 else [int(s) for s in run["seeds"]])
        for theta in cond["theta"]:
            params = dict(fields, theta=float(theta), length=float(run["length"]))
            scene = (preset_scene(cond["preset"], **params) if "preset" in cond
                     else Scene(**params))
            numerics = Numerics(dtype=run["dtype"], **run["numerics"])
            # the stiffness and skins of the scene's flights, each unless the spec sets it
            numerics = numerics_for(scene, numerics).replace(
                **{k: getattr(numerics, k) for k in ("stiffness", "skin", "bed_skin")
                   if k in run["numerics"]})
            label = cond.get("name") or (f"s{float(scene.s):g}-Ga{float(scene.Ga):g}-"
                                         f"e{float(scene.e):g}")
            speed = default_kick_speed(scene) if run["kick"] is None else float(run["kick"])
            criteria = SteadyCriteria(window=float(run["window"]), windows=int(run["windows"]),
                                      max_time=float(run["max_spinup"]))
            ignite = _ignition(run["ignite"], scene, numerics, label)
            for seed in seeds:
                out.append(Point(label, float(theta), seed, scene, numerics,
                                 float(run["average"]), criteria, speed,
                                 float(run["average_inertia"]),
                                 float(run["settle_friction"]), ignite))
    return out


def _ignition(ignite, scene: Scene, numerics: Numerics, label: str):
    """A point's `Point.ignite` from its spec's {"theta", "time"} (None where it has none, or
    where its Θ is not below the ignition's); ValueError naming what is wrong."""
    if ignite is None:
        return None
    if not (isinstance(ignite, dict) and set(ignite) == {"theta", "time"} and all(
            isinstance(ignite[k], (int, float)) and math.isfinite(ignite[k]) and ignite[k] > 0
            for k in ("theta", "time"))):
        raise ValueError(f"campaign spec: condition {label!r}: ignite = {ignite!r} is invalid: "
                         "allowed is {theta = Θ_i > 0, time = T > 0}")
    theta_i = float(ignite["theta"])
    if float(scene.theta) >= theta_i:
        return None
    needed = numerics_for(scene.replace(theta=theta_i)).stiffness
    if needed > numerics.stiffness:
        raise ValueError(f"campaign spec: condition {label!r}: ignite at Θ = {theta_i:g} needs "
                         f"a stiffness of {needed:g} (js.presets.impact_stiffness), its points "
                         f"below it run at {numerics.stiffness:g}: ignite lower, or set "
                         "numerics.stiffness")
    return theta_i, float(ignite["time"])


def shard_points(spec: Spec, shard: tuple[int, int] = (0, 1)) -> list[Point]:
    """The points k of `points(spec)` with k mod n = i, shard = (i, n) (a job array's share)."""
    index, count = shard
    if not (count >= 1 and 0 <= index < count):
        raise ValueError(f"shard = {shard!r}: allowed is (i, n) with 0 <= i < n")
    return [p for k, p in enumerate(points(spec)) if k % count == index]


def point_load(point: Point) -> float:
    """L/Δt of a point: its cost per time unit up to a constant (its grains ∝ L, its steps
    ∝ 1/Δt, Δt of its stiffness and smallest grain, 1 − polydispersity): what times a point by
    the finished ones of its condition on another domain or stiffness (`--status`)."""
    scene = point.scene
    return float(scene.length) / time_step(scene, point.numerics,
                                           1.0 - float(scene.polydispersity))


def select(chosen: list[Point], only: list[str] | None) -> list[Point]:
    """The points of `chosen` whose key (`Point.key`, e.g. "viscous-saltation-e0.9/theta0.3-
    L1181-seed0") matches one of the shell patterns `only` (fnmatch: *, ?, [..]), ordered by
    the first pattern each matches, then as in `chosen`: a queue in the order given. None: all,
    as they are. ValueError naming a pattern that matches no point."""
    if only is None:
        return chosen
    import fnmatch

    rank = {}
    for i, pattern in enumerate(only):
        hits = [p.key for p in chosen if fnmatch.fnmatchcase(p.key, pattern)]
        if not hits:
            keys = ", ".join(p.key for p in chosen[:3])
            raise ValueError(f"only: the pattern {pattern!r} matches no point (keys look like "
                             f"{keys}{', …' if len(chosen) > 3 else ''})")
        for key in hits:
            rank.setdefault(key, i)
    picked = [p for p in chosen if p.key in rank]
    return sorted(picked, key=lambda p: rank[p.key])  # stable: the spec's order within a rank


def _paths(out: Path, point: Point):
    stem = out / "points" / point.key  # not with_suffix: "theta0.3-…" has a dot
    return (stem.parent / (stem.name + ".json"), stem.parent / (stem.name + ".npz"),
            out / "work" / point.key)


def _git_commit() -> str | None:
    try:
        here = Path(__file__).resolve().parent
        return subprocess.run(["git", "rev-parse", "HEAD"], cwd=here, capture_output=True,
                              text=True, timeout=10, check=True).stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        return None


def outcome(steady: bool, died_at: float | None) -> str:
    """How a finished point ended, in a word: "steady", "died" or "NOT steady"."""
    return "steady" if steady else ("died" if died_at is not None else "NOT steady")


def say_now(line: str) -> None:
    """A progress line, printed at once (a campaign's log is a file someone tails: a buffered
    print would hold its lines for minutes)."""
    print(line, flush=True)


def commit_point(out, result: dict, say=say_now) -> bool:
    """Commit a finished point's files (``DIR/points/<key>.json`` and ``.npz``, and the removal
    of its parked checkpoint) in the git repository that holds `out`, those files only
    (whatever else is staged stays staged), so that a campaign of days lands point by point;
    returns whether it did."""
    stem = Path(out) / "points" / result["key"]
    files = [f for f in (stem.parent / (stem.name + ".json"), stem.parent / (stem.name + ".npz"))
             if f.exists()]
    parked = parked_path(out, result["key"])
    if parked.exists() or _git(out, "ls-files", "--error-unmatch", "--", str(parked)) is None:
        files.append(parked)  # its removal, when it was committed
    steady = result["steady"]
    message = (f"campaign: {result['key']} ({outcome(steady['reached'], steady['died_at'])}, "
               f"{result['run_info']['wall_s']:.0f} s)")
    return commit_files(out, files if any(f.exists() for f in files) else [], message, say)


def commit_files(out, files: list, message: str, say=say_now) -> bool:
    """Commit `files` (present or removed) in the git repository that holds `out`, those files
    only; returns whether it did. Concurrent commits of the same repository (another shard,
    the user) are waited out for up to a minute; a folder outside a repository, or a failing
    git, is said and skipped — the files stay."""
    files = [str(Path(f).absolute()) for f in files]  # git runs in `out`, not here
    failure = "no files"
    for _ in range(60 if files else 0):
        try:
            failure = (_git(out, "add", "--", *files)
                       or _git(out, "commit", "-q", "-m", message, "--", *files))
        except (OSError, subprocess.SubprocessError) as error:
            failure = str(error)
            break
        if failure is None:
            return True
        if "index.lock" not in failure:  # not another commit under way: waiting won't help
            break
        time.sleep(1.0)
    say(f"campaign: {message.split(':', 1)[-1].strip()} not committed: {failure}")
    return False


def park_point(point: Point, out, commit: bool = False, say=say_now) -> dict | None:
    """Pack a started point's newest checkpoint into ``DIR/parked/<key>.tar.xz``
    (`jaxsed.parking`; committed with `commit`): the point then resumes there on another
    machine, from a fresh clone. Returns {"key", "t", "bytes", "committed"}, None when the
    point has no checkpoint."""
    _, _, work = _paths(Path(out), point)
    target = parked_path(out, point.key)
    if park(work, target) is None:
        return None
    t = float(parked_meta(target)["t"])  # from the archive: the run may have dropped the folder
    row = dict(key=point.key, t=t, bytes=target.stat().st_size, committed=False)
    say(f"{point.key}: parked at t = {t:.4g} ({row['bytes'] / 1e6:.1f} MB, {target})")
    if commit:
        row["committed"] = commit_files(out, [target], f"campaign: park {point.key} at "
                                        f"t = {t:.4g}", say)
    return row


def park_started(spec: Spec, out, shard: tuple[int, int] = (0, 1),
                 only: list[str] | None = None, commit: bool = False, say=say_now) -> list[dict]:
    """`park_point` every unfinished point of `spec` in `shard` (of those, `only`'s) that has
    a checkpoint — running or not: a checkpoint folder is whole once it has its name — so that
    the campaign resumes on another machine. Returns park_point's rows."""
    rows = []
    for point in select(shard_points(spec, shard), only):
        if not _paths(Path(out), point)[0].exists():
            row = park_point(point, out, commit, say)
            if row is not None:
                rows.append(row)
    return rows


def _git(folder, *args) -> str | None:
    """Run ``git -C folder args``: None when it succeeds, else what it said."""
    done = subprocess.run(["git", "-C", str(folder), *args], capture_output=True, text=True,
                          timeout=60)
    if done.returncode == 0:
        return None
    return (done.stderr or done.stdout).strip() or f"git exited with {done.returncode}"


def _json(obj) -> str:
    """Strict JSON: NaN and infinities (no value: a field not averaged, an error bar from one
    batch) as null."""
    def plain(x):
        if isinstance(x, dict):
            return {k: plain(v) for k, v in x.items()}
        if isinstance(x, (list, tuple)):
            return [plain(v) for v in x]
        if isinstance(x, (float, np.floating)):
            return float(x) if math.isfinite(x) else None
        if isinstance(x, np.integer):
            return int(x)
        return x

    return json.dumps(plain(obj), indent=1, allow_nan=False)


def _write_atomic(path: Path, write) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    partial = path.with_name(path.name + ".partial")
    write(partial)
    os.replace(partial, path)


class PointBusy(RuntimeError):
    """Another process holds the point's lock (it is running it now)."""


@contextlib.contextmanager
def _point_lock(work: Path):
    """Hold ``<work>.lock`` (an exclusive `fcntl.flock`, released when the process dies) while a
    point runs: a second campaign on the same directory (a repeated command, overlapping
    shards) skips the point instead of writing the same checkpoints. The file stays (in the
    ignored work/ folder): unlinking it would let a process that opened it before the unlink
    and one that creates it anew both hold "the" lock."""
    import fcntl

    path = work.with_name(work.name + ".lock")
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w") as handle:
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise PointBusy(f"{work.name} is being run by another process (lock {path})") from None
        yield


def run_point(point: Point, out, progress: bool | None = False, say=say_now,
              park_every: float | None = None, commit: bool = False) -> dict:
    """Run (or resume, or skip when finished) one point; returns its result dict. Raises
    `PointBusy` when another process is running it. Every `park_every` seconds of its run
    (None: never) its newest checkpoint is parked (`park_point`; committed with `commit`)."""
    out = Path(out)
    result_path, _, work = _paths(out, point)
    if result_path.exists():
        return json.loads(result_path.read_text())
    with _point_lock(work):
        if result_path.exists():  # finished by the process that held the lock
            return json.loads(result_path.read_text())
        return _run_locked(point, out, progress, say, park_every, commit)


STIFFENING = 2.0
"""Factor on a point's contact stiffness each time its run stops on an overlap beyond
`Numerics.max_overlap` (an impact faster than its stiffness was chosen for: `run_point`
resumes it from its last checkpoint at STIFFENING × k_n, the same impact then overlapping
1/√2 as deep). The stiffness is a numerical choice, the campaign's ladders already use 5 000 to
373 000 for results that do not depend on it (docs/model-notes.md 19); a point's hours of run
are worth more than one window at the softer k_n."""

MAX_STIFFENINGS = 3
"""Stiffenings of one point before its overlap stop is raised (8 × its stiffness)."""


def _run_locked(point: Point, out: Path, progress, say, park_every, commit) -> dict:
    wall, cpu = time.perf_counter(), time.process_time()
    state, resume, numerics, stiffened = _start(point, out, say)
    resumed_at = None if resume is None else float(resume.state.t)  # resume moves on as it runs
    if resume is None:  # a fresh start: its bed's building is timed into its checkpoints
        resume = SteadyProgress(state, [], [], [], setup_wall=time.perf_counter() - wall,
                                setup_cpu=time.process_time() - cpu)
    _, _, work = _paths(out, point)
    while True:
        saver = _saver(point, out, park_every, commit, say, numerics, stiffened)
        try:
            run = run_to_steady(point.scene, None, numerics, average=point.average,
                                criteria=point.criteria, average_inertia=point.average_inertia,
                                progress=progress, on_window=_reporter(point, say),
                                resume=resume, on_progress=saver)
            break
        except SimulationError as error:
            if error.code != ErrorCode.OVERLAP or len(stiffened) >= MAX_STIFFENINGS:
                raise
            # from the last checkpoint (or the start), the lost window's time still counted
            lost_wall, lost_cpu = saver.since_saved()
            resume = load_progress(work, point.scene, numerics) or resume
            resume = dataclasses.replace(resume, wall=resume.wall + lost_wall,
                                         cpu=resume.cpu + lost_cpu)
            numerics = numerics.replace(stiffness=STIFFENING * numerics.stiffness)
            stiffened = stiffened + [dict(t=float(resume.state.t), stopped_at=error.time,
                                          particle=error.particle,
                                          stiffness=numerics.stiffness)]
            say(f"{point.key}: stopped at t = {error.time:.4g} on an overlap beyond "
                f"{numerics.max_overlap:g} d (particle {error.particle}); resuming at "
                f"t = {float(resume.state.t):.4g} with the stiffness ×{STIFFENING:g}, k_n = "
                f"{numerics.stiffness:.4g}")
    return _finish(point, out, run, resumed_at, say, numerics=numerics, stiffened=stiffened)


def _saver(point: Point, out: Path, park_every: float | None, commit: bool, say,
           numerics: Numerics | None = None, stiffened: list | None = None):
    """A running point's checkpoint writer (`on_progress`): `save_progress` after every window
    (with `numerics`, default the point's, and the `stiffened` record in its "extra") and,
    once `park_every` seconds have passed since the run began or last parked (None: never),
    `park_point`. Its `since_saved()` gives the (wall, CPU) seconds since its last save."""
    _, _, work = _paths(out, point)
    numerics = point.numerics if numerics is None else numerics
    extra = {"stiffened": stiffened} if stiffened else None
    last = time.monotonic()
    saved = [time.perf_counter(), time.process_time()]

    def save(progress):
        nonlocal last
        save_progress(work, progress, point.scene, numerics, extra=extra)
        saved[:] = time.perf_counter(), time.process_time()
        if park_every is not None and time.monotonic() - last >= park_every:
            park_point(point, out, commit, say)
            last = time.monotonic()

    save.since_saved = lambda: (time.perf_counter() - saved[0], time.process_time() - saved[1])
    return save


def _stiffened_numerics(point: Point, work: Path) -> tuple[Numerics, list]:
    """The numerics a started point runs with, and its stiffenings: its own, or those of its
    checkpoint where `run_point` raised the stiffness on an overlap stop (the same numerics but
    a stiffer k_n, recorded in the checkpoint's "stiffened"). Anything else in the checkpoint
    is checked against the point by `load_progress`."""
    if not work.exists():
        return point.numerics, []
    manager = Manager(work)
    try:
        meta = manager.meta() if manager.latest() is not None else None
    finally:
        manager.close()
    stiffened = [] if meta is None else list(meta.get("extra", {}).get("stiffened") or [])
    if not stiffened:
        return point.numerics, []
    return point.numerics.replace(stiffness=float(stiffened[-1]["stiffness"])), stiffened


def _start(point: Point, out: Path, say, fresh=True):
    """(state, None, numerics, []) of a point not started (its bed built unless `fresh` is
    False: then state is None), or (None, its SteadyProgress, numerics, stiffenings) from its
    last checkpoint (a parked one, `jaxsed.parking`, when work/ holds none), the numerics
    stiffened where `run_point` stiffened them (`_stiffened_numerics`)."""
    _, _, work = _paths(out, point)
    if unpark(parked_path(out, point.key), work):
        say(f"{point.key}: unparked {parked_path(out, point.key)}")
    numerics, stiffened = _stiffened_numerics(point, work)
    resume = load_progress(work, point.scene, numerics)
    state = None
    if resume is None and fresh:
        say(f"{point.key}: building its bed (L = {float(point.scene.length):g} d; minutes at "
            "1 181 d)")
        tic = time.perf_counter()
        state = init(point.scene, point.numerics, seed=point.seed,
                     settle_friction=point.settle_friction)
        if point.kick > 0:
            state = kick(state, fraction=0.05, speed=point.kick, seed=point.seed)
        if point.ignite is not None:
            state = _ignite(point, state, say)
        say(f"{point.key}: started ({state.particles.count} grains, bed built in "
            f"{time.perf_counter() - tic:.0f} s)")
    if resume is not None:
        stiffer = (f" (k_n = {numerics.stiffness:.4g}, stiffened {len(stiffened)} time(s))"
                   if stiffened else "")
        say(f"{point.key}: resumed at t = {float(resume.state.t):.4g}{stiffer}")
    return state, resume, numerics, stiffened


def _ignite(point: Point, state, say):
    """`state` run `point.ignite`'s time at its Θ_i, the fluid light as in a spin-up (its
    clock goes on: the point's windows start at t = that time)."""
    theta_i, duration = point.ignite
    sol = simulate(point.scene.replace(theta=theta_i), state, duration,
                   point.numerics.light_fluid(LIGHT_FLUID), save_every=min(duration, 1.0),
                   average=0.0, progress=False)
    say(f"{point.key}: ignited at Θ = {theta_i:g} for {duration:g} units (Q = "
        f"{float(sol.samples['Q'][-1]):.4g} at its end)")
    return sol.state


def _reporter(point: Point, say):
    def report(phase, window, verdict):
        say(f"  {point.key} {phase} t = {window.t0:.1f}-{window.t1:.1f}: Q = {window.Q:.4g}, "
            f"M = {window.M:.4g}, bottom stress {window.bottom_stress / point.theta:.3f} theta")

    return report


def _finish(point: Point, out: Path, run, resumed_at, say, batch_members: int = 1,
            numerics: Numerics | None = None, stiffened: list | None = None) -> dict:
    """Write the point's result file and profiles (atomically), drop its checkpoints; returns
    the result. In a batch of `batch_members` the member's wall time is its share of the
    batch's (`wall_s`; the whole in `batch_wall_s`). `numerics`: what the run ended with (the
    point's, or stiffened on an overlap stop: then "stiffened" lists each raise {"t" (where it
    resumed), "stopped_at", "particle", "stiffness"} and "numerics" gives the last)."""
    import jax

    result_path, profile_path, work = _paths(out, point)
    summary = run.summary()
    share = run.wall_time / batch_members
    # a batch's beds are built together, untimed (setup 0): their build is not said; a run
    # resumed from a checkpoint of before 2026-12-21 says null (NaN: not timed)
    build = (dict(build_s=run.setup_wall, build_cpu_s=run.setup_cpu) if run.setup_wall != 0
             else {})
    result = dict(
        key=point.key, condition=point.condition, theta=point.theta, seed=point.seed,
        length=float(point.scene.length), scene=field_values(point.scene),
        numerics=field_values(point.numerics if numerics is None else numerics),
        **({"stiffened": stiffened} if stiffened else {}),
        schedule=dict(average=point.average, criteria=dataclasses.asdict(point.criteria),
                      kick=point.kick, average_inertia=point.average_inertia,
                      settle_friction=point.settle_friction,
                      ignite=(None if point.ignite is None
                              else dict(theta=point.ignite[0], time=point.ignite[1]))),
        steady=summary["steady"], bagnold=summary["bagnold"],
        bagnold_stderr=summary["bagnold_stderr"], batches=summary["batches"],
        batch_length=summary["batch_length"], batch_values=run.batch_values,
        correlation_time_Q=summary["correlation_time_Q"],
        averaged_time=summary["averaged_time"], slides=summary["slides"],
        averaged_from=summary["averaged_from"], particles=int(run.state.particles.count),
        largest_overlap=largest_overlap(run.samples),
        run_info=dict(finished=datetime.datetime.now().isoformat(timespec="seconds"),
                      wall_s=share, cpu_s=run.cpu_time / batch_members, **build,
                      particle_steps_per_second=run.particle_steps_per_second * batch_members,
                      resumed_at=resumed_at,
                      commit=_git_commit(), jax=jax.__version__,
                      backend=jax.default_backend(),
                      **(dict(batch_members=batch_members, batch_wall_s=run.wall_time)
                         if batch_members > 1 else {})))
    arrays = {f"series_{f}": np.asarray(run.samples[f], np.float64 if f == "t" else np.float32)
              for f in SERIES_FIELDS if f in run.samples}
    if run.sums is not None:
        prof = run.profiles(point.scene)
        keep = np.asarray(prof.z) <= float(run.bagnold.z_r) + PROFILE_HEIGHT
        arrays.update({f: np.asarray(getattr(prof, f))[keep].astype(np.float32)
                       for f in PROFILE_FIELDS})
    if arrays:
        def write_arrays(path):
            with open(path, "wb") as handle:
                np.savez_compressed(handle, **arrays)

        _write_atomic(profile_path, write_arrays)
    _write_atomic(result_path, lambda p: p.write_text(_json(result)))
    shutil.rmtree(work, ignore_errors=True)
    parked_path(out, point.key).unlink(missing_ok=True)
    say(f"{point.key}: {'STEADY' if run.steady else 'NOT STEADY'}: {run.reason} "
        f"({share:.0f} s)")
    return result


def largest_overlap(samples: dict) -> float | None:
    """The largest contact overlap of a whole run (d; its samples' "max_overlap", each the
    largest since the sample before): what tells whether the point's stiffness held its
    impacts, against `Numerics.max_overlap`'s stop and `presets.IMPACT_OVERLAP`'s aim (None
    without samples)."""
    overlaps = np.asarray(samples.get("max_overlap", []), float)
    overlaps = overlaps[np.isfinite(overlaps)]
    return float(overlaps.max()) if overlaps.size else None


def _batch_key(point: Point):
    """What the points run as one `run_to_steady_batch` share: all but Θ and the seed."""
    scene = {k: v for k, v in field_values(point.scene).items() if k != "theta"}
    return (point.condition, point.numerics, point.average, _json(dataclasses.asdict(
        point.criteria)), point.kick, point.average_inertia, point.settle_friction, _json(scene))


def run_points_batched(todo: list[Point], out, say=say_now, vectorize: bool | None = None,
                       devices=None, on_result=None, park_every: float | None = None,
                       commit: bool = False) -> list[dict]:
    """Run the unfinished points of `todo` as `js.run_to_steady_batch`es, one per group of
    points that differ in Θ and the seed only (a condition on one domain): the points not
    started get their beds together (`batch_states`: one fluid grid, one program), started ones
    resume from their checkpoints (as groups of their own grids). Every member checkpoints after
    each window and writes its result file as it finishes, as `run_point` does; results are
    those of run_point's files (a point another process holds is skipped: {"key", "busy"}; a
    member that went unstable: {"key", "error"}), each also given to `on_result` as it lands
    (its file written the moment the member is done). `park_every`, `commit`: as in
    `run_point`, for each member."""
    out = Path(out)
    groups: dict = {}
    for point in todo:
        groups.setdefault(_batch_key(point), []).append(point)
    results = []
    for group in groups.values():
        with contextlib.ExitStack() as locks:
            members, resumes = [], []
            for point in group:
                result_path, _, work = _paths(out, point)
                if result_path.exists():  # finished by another process since
                    results.append(json.loads(result_path.read_text()))
                    if on_result is not None:
                        on_result(results[-1])
                    continue
                try:
                    locks.enter_context(_point_lock(work))
                except PointBusy as busy:
                    results.append({"key": point.key, "busy": str(busy)})
                    if on_result is not None:
                        on_result(results[-1])
                    continue
                _, resume, numerics, stiffened = _start(point, out, say, fresh=False)
                if stiffened:  # its own stiffness now: it cannot share the group's program
                    raise ValueError(
                        f"{point.key} was stiffened on an overlap stop (k_n = "
                        f"{numerics.stiffness:g}, its spec's {point.numerics.stiffness:g}): "
                        "run it without --batch")
                members.append(point)
                resumes.append(resume)
            resumed_at = [None if r is None else float(r.state.t) for r in resumes]
            if not members:
                continue
            states = [None] * len(members)
            fresh = [i for i, r in enumerate(resumes) if r is None]
            ignited = [members[i].key for i in fresh if members[i].ignite is not None]
            if ignited:
                raise ValueError(f"{', '.join(ignited)}: an ignited start (`ignite`) is built "
                                 "point by point: run these without --batch")
            if fresh:
                first = members[fresh[0]]
                built = batch_states([members[i].scene for i in fresh], first.numerics,
                                     [members[i].seed for i in fresh], kick_speed=first.kick,
                                     settle_friction=first.settle_friction)
                for k, i in enumerate(fresh):
                    states[i] = member(built, k)
                    say(f"{members[i].key}: started (a batch of {len(fresh)})")
            first = members[0]
            reporters = [_reporter(p, say) for p in members]
            savers = [_saver(p, out, park_every, commit, say) for p in members]

            def finished(i, run, members=members, resumed_at=resumed_at):
                point = members[i]
                if isinstance(run, Exception):
                    log.error("jaxsed campaign: point %s failed: %s", point.key, run)
                    result = {"key": point.key, "error": f"{type(run).__name__}: {run}"}
                else:
                    result = _finish(point, out, run, resumed_at[i], say, len(members))
                results.append(result)
                if on_result is not None:
                    on_result(result)

            run_to_steady_batch(
                [p.scene for p in members], states, first.numerics, average=first.average,
                criteria=first.criteria, average_inertia=first.average_inertia,
                resumes=resumes, vectorize=vectorize, devices=devices,
                on_window=lambda i, *args, r=reporters: r[i](*args),
                on_progress=lambda i, p, w=savers: w[i](p),
                on_done=finished)
    return results


def _guarded(point: Point, out, say=say_now, park_every=None, commit=False) -> dict:
    """run_point, an exception returned as {"key", "error"}: one point that fails (a bug, a full
    disk) does not stop the others; its checkpoint stays for a rerun."""
    try:
        return run_point(point, out, say=say, park_every=park_every, commit=commit)
    except PointBusy as busy:
        return {"key": point.key, "busy": str(busy)}
    except Exception as error:  # noqa: BLE001 — reported by run_campaign, never swallowed
        log.exception("jaxsed campaign: point %s failed", point.key)
        return {"key": point.key, "error": f"{type(error).__name__}: {error}"}


def _run_one(args):
    """A worker process's entry (spawned: picklable arguments)."""
    point, out, park_every, commit = args
    return _guarded(point, out, say_now, park_every, commit)


def _die_with_parent(parent: int) -> None:
    """Worker initializer: on Linux, have the kernel SIGTERM this worker when the campaign
    process that spawned it dies (prctl PR_SET_PDEATHSIG), however it dies — a killed campaign
    leaves no orphan running its points (elsewhere the point locks keep a rerun off them)."""
    import ctypes
    import signal

    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, int(signal.SIGTERM), 0, 0, 0)  # 1 = PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        return
    if os.getppid() != parent:  # the parent died before the call
        os._exit(1)


def default_jobs() -> int:
    """Points a campaign runs at once by default: one per core this process may use (the
    machine's most particle-steps per second for small beds, ×2.00 with two at 4 002 grains:
    benchmarks/many_runs.py; at 14 999 one run keeps both cores busy and a second adds nothing,
    0.99×: benchmarks/grain_order.py; figures in benchmarks/RESULTS.md)."""
    cores = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else None
    return len(cores) if cores else (os.cpu_count() or 1)


def run_campaign(spec: Spec, out, shard: tuple[int, int] = (0, 1), jobs: int = 1,
                 say=say_now, batch: bool = False, vectorize: bool | None = None,
                 on_point=None, only: list[str] | None = None,
                 park_every: float | None = None, commit_parked: bool = False) -> list[dict]:
    """Run every unfinished point of `spec` in shard (i, n) (points k with k mod n = i; with
    `only`, those of them whose keys match its patterns, in its order: `select`),
    `jobs` at a time (one process each; one per core gives the machine's most particle-steps
    per second, `default_jobs`), or with `batch` each condition's points together as one
    vmapped program in this process (`run_points_batched`: an accelerator's way; `vectorize`
    as in `js.run_to_steady_batch`); returns the shard's results. Progress: one line per
    point started, window and point finished, with the points left and an estimate of the time
    they need. `on_point(result)` is called in this process as each point's files land (e.g.
    `commit_point`; the CLI's ``--commit``). Every `park_every` seconds of a point's run its
    newest checkpoint is parked in ``DIR/parked/`` (`park_point`, committed with
    `commit_parked`), for a campaign that outlives its machine (None: never)."""
    if jobs < 1:
        raise ValueError(f"jobs = {jobs!r}: allowed is an integer >= 1")
    if park_every is not None and not park_every > 0:
        raise ValueError(f"park_every = {park_every!r}: allowed is seconds > 0, or None")
    if batch and jobs > 1:
        raise ValueError(f"jobs = {jobs} with batch: a batch runs its points in one process "
                         "(its vmapped program fills the device): allowed is jobs = 1")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    mine = select(shard_points(spec, shard), only)
    todo = [p for p in mine if not _paths(out, p)[0].exists()]
    jobs = min(jobs, max(1, len(todo)))  # no idle worker processes
    say(f"campaign {spec.name!r}: {len(mine)} points in shard {shard[0]}/{shard[1]}, "
        f"{len(mine) - len(todo)} done, {len(todo)} to run ({jobs} at a time)")
    tic, finished = time.perf_counter(), 0

    failed = []

    def done(result):
        nonlocal finished
        finished += 1
        if "error" in result:
            failed.append(result)
            say(f"campaign: {result['key']} FAILED: {result['error']} (its checkpoint is kept: "
                f"rerun to resume it)")
        if "busy" in result:
            say(f"campaign: {result['key']} skipped: {result['busy']}")
        if on_point is not None and "error" not in result and "busy" not in result:
            on_point(result)
        left = len(todo) - finished
        rate = (time.perf_counter() - tic) / finished
        say(f"campaign: {finished}/{len(todo)} run, {left} left (≈ {left * rate / 60:.0f} "
            f"min more at this pace)")

    if batch:
        run_points_batched(todo, out, say, vectorize, on_result=done, park_every=park_every,
                           commit=commit_parked)
    elif jobs == 1:
        for point in todo:
            done(_guarded(point, out, say, park_every, commit_parked))
    else:
        import concurrent.futures
        import multiprocessing

        context = multiprocessing.get_context("spawn")  # JAX does not survive a fork
        with concurrent.futures.ProcessPoolExecutor(jobs, mp_context=context,
                                                    initializer=_die_with_parent,
                                                    initargs=(os.getpid(),)) as pool:
            running = [pool.submit(_run_one, (p, out, park_every, commit_parked))
                       for p in todo]
            for finished_point in concurrent.futures.as_completed(running):
                done(finished_point.result())  # as each lands, not in the spec's order
    if failed:
        raise CampaignError(f"{len(failed)} point(s) failed: " + "; ".join(
            f"{f['key']}: {f['error']}" for f in failed))
    return [json.loads(path.read_text()) for path in (_paths(out, p)[0] for p in mine)
            if path.exists()]  # a point another process runs has no file yet


def status(spec: Spec, out, shard: tuple[int, int] = (0, 1),
           only: list[str] | None = None) -> list[dict]:
    """Where every point of `spec` in `shard` (of those, `only`'s, as in `run_campaign`)
    stands, without running anything: {"key", "state": "done" | "running" (another process
    holds its lock) | "started" (a checkpoint, nobody on it) | "parked" (a parked checkpoint
    only: `park_point`; it resumes from it) | "to run", "t" (the checkpoint's
    time, or the run's end), "wall_s" (so far), "averaged" (time averaged so far), "length"
    (its domain, d), "longest"
    (the time a run may take at most: its spin-up bound plus its average), "load" (its cost
    per time unit up to a constant: L/Δt, its grains ∝ L and its steps ∝ 1/Δt at its stiffness
    and smallest grain, `point_load`), and for a finished point "steady", "died_at",
    "finished" (its ISO end time) and "cpu_s" (its run's process CPU time; both None in files
    without one)}."""
    import fcntl

    out = Path(out)
    rows = []
    for point in select(shard_points(spec, shard), only):
        result_path, _, work = _paths(out, point)
        row = dict(key=point.key, state="to run", t=None, wall_s=0.0, averaged=0.0,
                   longest=point.criteria.max_time + point.average, load=point_load(point),
                   length=float(point.scene.length))
        if result_path.exists():
            r = json.loads(result_path.read_text())
            row.update(state="done", steady=r["steady"]["reached"], died_at=r["steady"]["died_at"],
                       wall_s=r["run_info"]["wall_s"], averaged=r["averaged_time"],
                       t=_run_end(r), finished=r["run_info"].get("finished"),
                       cpu_s=r["run_info"].get("cpu_s"))
            rows.append(row)
            continue
        lock = work.with_name(work.name + ".lock")
        if lock.exists():
            with open(lock) as handle:
                try:
                    fcntl.flock(handle, fcntl.LOCK_SH | fcntl.LOCK_NB)
                    fcntl.flock(handle, fcntl.LOCK_UN)
                except BlockingIOError:
                    row["state"] = "running"
        meta = None
        if work.exists():
            manager = Manager(work)
            try:
                if manager.latest() is not None:
                    meta = manager.meta()
                    if row["state"] == "to run":
                        row["state"] = "started"
            finally:
                manager.close()
        parked = parked_path(out, point.key)
        if meta is None and parked.exists():
            meta = parked_meta(parked)
            if row["state"] == "to run":
                row["state"] = "parked"
        if meta is not None:
            progress = meta["extra"]["steady_progress"]
            row.update(t=float(meta["t"]), wall_s=float(progress["wall"]),
                       averaged=sum(w["t1"] - w["t0"] for w in progress["averaged"]))
        rows.append(row)
    return rows


def _run_end(result: dict) -> float:
    """The time a finished point's run ended: its average's start (or, where nothing was
    averaged, the end of its spin-up) plus the time averaged."""
    start = result["averaged_from"]
    if start is None:
        start = result["steady"].get("spinup_time") or 0.0
    return float(start) + result["averaged_time"]


class CampaignError(RuntimeError):
    """Some points of a campaign failed (the others ran); the message names each and why."""


def _number(value) -> float:
    """A result file's number (null: NaN)."""
    return math.nan if value is None else float(value)


def _pooled_error(seed_values: list[float], batch_values: list[float]) -> float:
    """The standard error of a point's seed mean: the batches' (all seeds' batches pooled),
    or, where it is larger, the seeds' own scatter std/sqrt(n) (n ≥ 2 seeds): seeds differ by
    more than their batches say where the batches are correlated beyond the batch length
    (turbulent bedload at Θ = 0.2 on 300 d: seeds 0 and 1 3σ apart in Q)."""
    error = batch_stderr(batch_values)
    finite = [v for v in seed_values if math.isfinite(v)]
    if len(finite) >= 2:
        seeds = float(np.std(finite, ddof=1) / math.sqrt(len(finite)))
        error = seeds if not math.isfinite(error) else max(error, seeds)
    return error


def _cpu_seconds(runs: list[dict]) -> float | None:
    """The seed runs' process CPU time with their beds' building, summed (None unless each has
    both: `run_info` "cpu_s" and "build_cpu_s")."""
    parts = [(r["run_info"].get("cpu_s"), r["run_info"].get("build_cpu_s")) for r in runs]
    if any(v is None for pair in parts for v in pair):
        return None
    return float(sum(a + b for a, b in parts))


def _largest_of(values: list) -> float | None:
    """The largest of the seeds' values, None where some seed has none."""
    return None if any(v is None for v in values) else float(max(values))


def _bed_top(point_file: Path) -> float:
    """`diagnostics.bed_top` of a point's saved profiles (NaN without them)."""
    saved = point_file.with_suffix(".npz")
    if not saved.exists():
        return math.nan
    with np.load(saved) as arrays:
        if "z" not in arrays:  # a run that averaged nothing: its series only
            return math.nan
        return bed_top(dataclasses.make_dataclass("Saved", ["z", "dz", "phi"])(
            arrays["z"], arrays["dz"], arrays["phi"]))


def collect(out, write: bool = True) -> dict:
    """Pool the finished points of `out` per (condition, Θ) into results.json's structure:
    {"conditions": [{"condition", "s", "Ga", "e", "theta_t", "theta_t_err" (null without a
    fit), "threshold": js.threshold's fit of every steady, live seed (or {"error"}), "points":
    [{"theta", "length", "seeds", "steady", "died_at", "averaged", "batches" (each seed's
    batches behind its errors: `SteadyRun.batches`), "wall_s" (the seeds' run times summed),
    "cpu_s" (the seeds' process CPU times, their beds' building included, summed; null unless
    every seed was timed: points finished since 2026-12-21), "largest_overlap" (the seeds'
    largest contact overlap, d; null unless every seed has one: points finished since
    2026-12-22),
    field, field_err, …, "P_zx_r", "P_zx_r_err", "z_r_above_bed" (z_r minus
    `diagnostics.bed_top` of the saved profiles, seeds' mean)}]}], "point_time_s": the sum of
    every point's wall time (beds' building not in it), "cpu_time_s": the sum of the timed points'
    "cpu_s", "cpu_timed_runs": the seed runs behind it}. A field's value is the mean over the seeds
    of each one's value from its whole average (not the mean of its batches' values: in a dilute
    saltation cloud a 45-unit batch's z_r lands in the cloud where the whole average finds the
    bed, docs/reproduction/README.md), its error the standard error over all batches (batches
    of one point are independent by construction, seeds are independent) or the seeds' own
    standard error where that is larger (`_pooled_error`); a point any of whose
    seeds was not steady is kept but marked "steady": false."""
    out = Path(out)
    groups: dict = {}
    for path in sorted((out / "points").glob("*/*.json")):
        r = json.loads(path.read_text())
        r["bed_top"] = _bed_top(path)
        groups.setdefault(r["condition"], {}).setdefault((r["theta"], r["length"]), []).append(r)
    fields = list(BagnoldInterface.__dataclass_fields__)
    conditions = []
    for label, by_theta in groups.items():
        first = next(iter(by_theta.values()))[0]["scene"]
        rows = []
        for (theta, length), runs in sorted(by_theta.items()):
            row = dict(theta=theta, length=length, seeds=sorted(r["seed"] for r in runs),
                       steady=all(r["steady"]["reached"] for r in runs),
                       died_at=[r["steady"]["died_at"] for r in runs],
                       averaged=sum(r["averaged_time"] for r in runs),
                       batches=[r["batches"] for r in runs],
                       wall_s=sum(r["run_info"]["wall_s"] for r in runs),
                       cpu_s=_cpu_seconds(runs),
                       largest_overlap=_largest_of([r.get("largest_overlap") for r in runs]))
            for f in fields:
                whole = [_number((r["bagnold"] or {}).get(f)) for r in runs]
                row[f] = float(np.mean(whole))
                row[f + "_err"] = _pooled_error(
                    whole, [_number(v) for r in runs for v in r["batch_values"].get(f, [])])
            # P_zx(z_r) = τ_f(z_r) − τ (τ_f = τ + P_zx, as `bagnold` defines τ_f(z_r)), units of Θ
            row["P_zx_r"], row["P_zx_r_err"] = row["tau_f_r"] - theta, row["tau_f_r_err"]
            row["z_r_above_bed"] = float(np.mean(
                [_number((r["bagnold"] or {}).get("z_r")) - r["bed_top"] for r in runs]))
            rows.append(row)
        members = [r for runs in by_theta.values() for r in runs]
        try:
            fit = threshold(theta=[r["theta"] for r in members],
                            M=[_number((r["bagnold"] or {}).get("M")) for r in members],
                            M_err=[_number((r.get("bagnold_stderr") or {}).get("M"))
                                   for r in members],
                            alive=[r["steady"]["died_at"] is None for r in members],
                            steady=[r["steady"]["reached"] for r in members]).to_dict()
        except ValueError as error:
            fit = {"error": str(error)}
        conditions.append(dict(condition=label, s=first["s"], Ga=first["Ga"], e=first["e"],
                               theta_t=fit.get("theta_t"), theta_t_err=fit.get("theta_t_err"),
                               threshold=fit, points=rows))
    timed = [p for c in conditions for p in c["points"] if p["cpu_s"] is not None]
    result = dict(conditions=conditions, point_time_s=sum(
        p["wall_s"] for c in conditions for p in c["points"]),
        cpu_time_s=sum(p["cpu_s"] for p in timed),
        cpu_timed_runs=sum(len(p["seeds"]) for p in timed))
    if write:
        _write_atomic(out / "results.json", lambda p: p.write_text(_json(result)))
    return result
