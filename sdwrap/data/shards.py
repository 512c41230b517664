"""Preprocessed scene shards: built once from any source, streamed by training and benchmarks.

Shape legend (as in `sdwrap.scene` and `sdwrap.centrelines`): B batch, A agents, Th history
steps, Tf future steps, N centrelines, M points per centreline.

What a shard holds. One record per usable scenario: the padded TV-frame `Scene` of
`build_scene(scenario, scene_config)`, the `Centrelines` of `find_centrelines(scene,
centreline_config)`, the scene-mix category of the TV's ground-truth future
(`classify_tv_future`),
per future step whether that TV waypoint lies on the scenario's drivable area (exactly, with
shapely: `sdwrap.metrics.on_drivable_area_exact` on the world-frame polygon), the scenario id and
the source. Training and the benchmarks therefore never redo the host-side work.

Format. A shard directory holds `scenes-00000.array_record`, `scenes-00001.array_record`, ...
(ArrayRecord files, Google's random-access record format that Grain reads; written with
`WRITER_OPTIONS`: one record per chunk, so a record is read without its neighbours, zstd
compressed) and `manifest.json`. A record is `b"SDS1"`, the CRC-32 of the payload (4 bytes,
little endian) and the payload: a msgpack map (`flax.serialization.msgpack_serialize`, numpy
arrays as typed binary, no pickle) with scenario_id, source and example (the `Example` fields,
scene and centrelines as maps of their fields). The manifest records the format version, the
configs (`SceneConfig`, `CentrelineConfig`, `MixConfig`) and their hash (`config_hash`), the
shape and dtype of every array (`spec`), the source, path and options, every shard's record
count, byte size and SHA-256, the preprocessing summary (counts, skips by reason, scene mix,
on-road waypoints) and its own `checksum` (the SHA-256 of the canonical JSON of all the rest;
format version 2, so version-1 manifests, which have none, are refused and rebuilt). One dataset
has one config: every record has the `spec` shapes.

Why ArrayRecord + Grain: random access per record lets `grain.MapDataset.shuffle` give a global,
seeded, per-epoch permutation without holding the dataset in memory (records are read on
demand, decoded and stacked into fixed-size batches in prefetch threads or processes), and the
iterator state is checkpointable (`get_state` / `set_state`).

`sdwrap.data.beam_pipeline` writes the same directory with an Apache Beam pipeline (`python -m
sdwrap.data --runner=beam`); its shards hold whole groups of units, so their counts vary.

Integrity. Shards are written under a temporary name (`.scenes-00000.array_record.tmp`), closed,
hashed, fsynced and renamed; the manifest is written the same way, last. A run stopped by an
error or Ctrl-C deletes its temporary file and the shards it finished; a killed run can leave
complete shards and a `.tmp` file but never a manifest, and never an incomplete file under a
shard name. A reader only opens a directory with a manifest, and only the shards it lists (a
new run in the same directory first deletes leftovers). On open, each shard's size must match
the manifest (a truncated shard is named in a `ShardError`); `verify_checksums=True` also
compares SHA-256; every record carries a CRC-32 that is checked when it is decoded. An edited
manifest (its checksum differs, or it lists a shard twice) is a `ShardError` naming it; every
error about damaged data says which directory to delete to rebuild it. A full disk while writing
is one `NoSpaceError` (an `OSError`, ENOSPC) naming the directory, the space the run needs and
the space free, raised after the run's files are deleted.

Lane-change caveat: a TV that leaves the lane graph path it started on without a lateral lane
change (say, straight on from a turn-only lane whose straight neighbour was not its start lane)
also counts as lane_change.

Scene mix (`classify_tv_future`, thresholds in `MixConfig`), from the TV's valid ground-truth
future in the TV frame, prefixed by its current position:
  unknown     fewer than 2 valid future steps;
  stationary  the future path is shorter than `stationary_max_m` (2 m: slower than ~0.7 m/s on
              average over 3 s), so its heading is noise;
  left_turn / right_turn  the heading change |dpsi| >= `turn_min_deg` (30 deg), left for
              dpsi > 0. dpsi is the end heading (the chord over the last `end_chord_m` = 2 m of
              the path, at most half of it) minus the TV's current heading
              (`scene.agent_heading[0, -1]`). Any 30 deg change counts, at an intersection or on
              a bend;
  lane_change the TV ends at least `lane_change_min_m` (1.5 m, 0.4 of a 3.5 m lane) sideways of
              where it started relative to EVERY centreline found from its current lane (the
              change of the signed lateral offset from the first to the last path point), so it
              follows none of them; needs found centrelines (not the fallback);
  curve       `curve_min_deg` (15 deg) <= |dpsi| < 30 deg;
  straight    everything else.
The first rule that matches wins, in the order listed.
"""

from __future__ import annotations

import bisect
import concurrent.futures
import contextlib
import dataclasses
import hashlib
import json
import math
import multiprocessing
import os
import shutil
import threading
import time
import zlib
from collections import Counter, deque
from collections.abc import Iterable, Iterator, Mapping, Sequence, Sized
from pathlib import Path
from typing import Any

import jax
import numpy as np
from flax import serialization, struct

from sdwrap.centrelines import CentrelineConfig, Centrelines, find_centrelines
from sdwrap.data import sources
from sdwrap.disk import NoSpaceError, free_space, is_no_space, megabytes
from sdwrap.scene import Scenario, Scene, SceneConfig, build_scene

__all__ = [
    "CATEGORIES",
    "FORMAT",
    "FORMAT_VERSION",
    "MANIFEST_NAME",
    "Batch",
    "Example",
    "MixConfig",
    "NoSpaceError",
    "Record",
    "ShardError",
    "ShardReader",
    "ShardWriter",
    "batches",
    "classify_tv_future",
    "config_hash",
    "decode_record",
    "encode_record",
    "format_summary",
    "make_record",
    "preprocess",
    "read_manifest",
    "scene_dataset",
    "stack_records",
    "tv_future_on_road",
    "write_shards",
]

FORMAT = "sdwrap-scene-shards"
FORMAT_VERSION = 2  # 2: the manifest carries its own checksum
MANIFEST_NAME = "manifest.json"
SHARD_PREFIX = "scenes-"
SHARD_SUFFIX = ".array_record"
WRITER_OPTIONS = "group_size:1,zstd:3"
READER_OPTIONS = "readahead_buffer_size:0"
CATEGORIES = (
    "straight",
    "left_turn",
    "right_turn",
    "curve",
    "lane_change",
    "stationary",
    "unknown",
)
SCENE_ERROR = "scene error"
CENTRELINE_ERROR = "centreline error"
SHAPE_MISMATCH = "shape mismatch"
_MAGIC = b"SDS1"


class ShardError(ValueError):
    """A shard directory, shard file or record that cannot be read; the message names it."""


class _StageError(ValueError):
    """A scenario that `make_record` cannot use; `reason` names the stage that failed."""

    def __init__(self, reason: str, error: Exception):
        super().__init__(f"{reason}: {error}")
        self.reason = reason


@dataclasses.dataclass(frozen=True)
class MixConfig:
    """Thresholds of the scene-mix classification (see the module docstring)."""

    turn_min_deg: float = 30.0
    curve_min_deg: float = 15.0
    lane_change_min_m: float = 1.5
    stationary_max_m: float = 2.0
    end_chord_m: float = 2.0


# ----------------------------------------------------------------------------------------------
# Records.


@struct.dataclass
class Example:
    """One preprocessed scene, all leaves arrays (a leading batch axis B in a `Batch`).

    scene: the `Scene`; centrelines: its `Centrelines` (N, M, 2);
    category () int32: index into `CATEGORIES` of the TV's ground-truth future;
    tv_future_on_road (Tf,) bool: TV ground-truth waypoint on the drivable area (exact, shapely),
      False where `scene.future_valid[0]` is False;
    mask () bool: False for the copies that pad a final batch (`batches(pad_remainder=True)`).
    """

    scene: Scene
    centrelines: Centrelines
    category: jax.Array
    tv_future_on_road: jax.Array
    mask: jax.Array


@dataclasses.dataclass(frozen=True)
class Record:
    """One record of a shard: the jittable `Example` plus its scenario id, source and the
    labels its reader gave the scenario (`Scenario.labels`: str -> bool, int, float or str;
    empty for most sources, the selection labels for sumo)."""

    example: Example
    scenario_id: str
    source: str = ""
    labels: Mapping[str, Any] = dataclasses.field(default_factory=dict)


@dataclasses.dataclass(frozen=True)
class Batch:
    """B stacked records: `example` leaves have a leading axis B; scenario_id (B,) str
    ('' for padding copies, whose `example.mask` is False)."""

    example: Example
    scenario_id: np.ndarray


def _fields(obj) -> dict[str, np.ndarray]:
    return {f.name: np.asarray(getattr(obj, f.name)) for f in dataclasses.fields(obj)}


def _flat_spec(example: Example) -> dict[str, list]:
    """{'scene.agent_xy': [shape, dtype], ...} of an example."""
    spec = {}
    for group in ("scene", "centrelines"):
        for name, value in _fields(getattr(example, group)).items():
            spec[f"{group}.{name}"] = [list(value.shape), str(value.dtype)]
    for name in ("category", "tv_future_on_road", "mask"):
        value = np.asarray(getattr(example, name))
        spec[name] = [list(value.shape), str(value.dtype)]
    return spec


def _leaves(example: Example):
    """(key, array) of every leaf, keyed as in `_flat_spec`."""
    for group in ("scene", "centrelines"):
        obj = getattr(example, group)
        for f in dataclasses.fields(obj):
            yield f"{group}.{f.name}", getattr(obj, f.name)
    for name in ("category", "tv_future_on_road", "mask"):
        yield name, getattr(example, name)


def _spec_mismatch(example: Example, spec: Mapping[str, tuple]) -> str | None:
    """The first key whose shape or dtype differs from `spec` ({key: (shape, np.dtype)}), or
    None. Per record on every read: attribute comparisons only (no string formatting)."""
    seen = 0
    for key, value in _leaves(example):
        want = spec.get(key)
        value = np.asarray(value)
        if want is None or value.shape != want[0] or value.dtype != want[1]:
            return key
        seen += 1
    return None if seen == len(spec) else next(k for k in spec if k not in dict(_leaves(example)))


def encode_record(record: Record) -> bytes:
    """Serialise a `Record` (magic, CRC-32, msgpack payload; see the module docstring)."""
    ex = record.example
    tree = {
        "scenario_id": record.scenario_id,
        "source": record.source,
        "example": {
            "scene": _fields(ex.scene),
            "centrelines": _fields(ex.centrelines),
            "category": np.asarray(ex.category, np.int32),
            "tv_future_on_road": np.asarray(ex.tv_future_on_road, bool),
            "mask": np.asarray(ex.mask, bool),
        },
    }
    if record.labels:  # only then: the records of a source without labels stay as they were
        tree["labels"] = dict(record.labels)
    payload = serialization.msgpack_serialize(tree)
    return _MAGIC + zlib.crc32(payload).to_bytes(4, "little") + payload


def decode_record(data: bytes, where: str = "record") -> Record:
    """Inverse of `encode_record`; a `ShardError` naming `where` if the bytes are damaged."""
    if len(data) < 8 or data[:4] != _MAGIC:
        raise ShardError(f"{where}: not an sdwrap scene record (bad header)")
    payload = data[8:]
    if zlib.crc32(payload) != int.from_bytes(data[4:8], "little"):
        raise ShardError(f"{where}: corrupt record (CRC-32 mismatch)")
    try:
        tree = serialization.msgpack_restore(payload)
        ex = tree["example"]
        example = Example(
            scene=Scene(**ex["scene"]),
            centrelines=Centrelines(**ex["centrelines"]),
            category=ex["category"],
            tv_future_on_road=ex["tv_future_on_road"],
            mask=ex["mask"],
        )
        labels = dict(tree.get("labels", {}))
        return Record(example, str(tree["scenario_id"]), str(tree.get("source", "")), labels)
    except (KeyError, TypeError, ValueError) as error:
        raise ShardError(f"{where}: undecodable record ({error!r})") from error


def stack_records(records: Sequence[Record]) -> Batch:
    """Stack records of one dataset into a `Batch` (leaves (B, ...))."""
    example = jax.tree_util.tree_map(lambda *x: np.stack(x), *[r.example for r in records])
    return Batch(example, np.array([r.scenario_id for r in records], dtype=str))


# ----------------------------------------------------------------------------------------------
# Scene mix and on-road waypoints.


def _wrap(angle: float) -> float:
    return float((angle + math.pi) % (2 * math.pi) - math.pi)


def _signed_offsets(points: np.ndarray, line: np.ndarray) -> np.ndarray:
    """(P,) signed lateral offsets [m] (> 0: left) of (P, 2) points from an (n, 2) polyline."""
    a, b = line[:-1][None], line[1:][None]
    ab = b - a
    ap = points[:, None] - a
    t = np.clip(np.sum(ap * ab, -1) / np.maximum(np.sum(ab * ab, -1), 1e-18), 0.0, 1.0)
    rel = ap - t[..., None] * ab
    dist = np.linalg.norm(rel, axis=-1)
    seg = np.argmin(dist, axis=1)
    rows = np.arange(len(points))
    cross = ab[0, seg, 0] * rel[rows, seg, 1] - ab[0, seg, 1] * rel[rows, seg, 0]
    return np.where(cross >= 0, 1.0, -1.0) * dist[rows, seg]


def classify_tv_future(
    scene: Scene, centrelines: Centrelines | None = None, config: MixConfig = MixConfig()
) -> str:
    """The scene-mix category of one scene's TV ground-truth future (see the module docstring).

    Args:
      scene: one Cartesian TV-frame `Scene` (no batch axis).
      centrelines: its `find_centrelines` output (N, M, 2), for the lane-change rule; None or a
        fallback skips that rule.
      config: thresholds.

    Returns:
      One of `CATEGORIES`.
    """
    future = np.asarray(scene.future_xy, np.float64)[0]
    valid = np.asarray(scene.future_valid, bool)[0]
    if valid.sum() < 2:
        return "unknown"
    now = np.asarray(scene.agent_xy, np.float64)[0, -1]
    path = np.concatenate([now[None], future[valid]])
    steps = np.linalg.norm(np.diff(path, axis=0), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(steps)])
    length_m = float(arc[-1])
    if length_m < config.stationary_max_m:
        return "stationary"
    chord_m = min(config.end_chord_m, length_m / 2)
    back = np.array(
        [
            np.interp(length_m - chord_m, arc, path[:, 0]),
            np.interp(length_m - chord_m, arc, path[:, 1]),
        ]
    )
    end = path[-1] - back
    start_yaw = float(np.asarray(scene.agent_heading)[0, -1])
    dpsi = _wrap(math.atan2(end[1], end[0]) - start_yaw)
    if abs(dpsi) >= math.radians(config.turn_min_deg):
        return "left_turn" if dpsi > 0 else "right_turn"
    if centrelines is not None and not bool(np.asarray(centrelines.is_fallback)):
        xy = np.asarray(centrelines.xy, np.float64)
        point_mask = np.asarray(centrelines.point_mask, bool)
        shifts = []
        for n in np.flatnonzero(np.asarray(centrelines.mask, bool)):
            line = xy[n][point_mask[n]]
            if len(line) >= 2:
                d = _signed_offsets(path[[0, -1]], line)
                shifts.append(abs(d[1] - d[0]))
        if shifts and min(shifts) >= config.lane_change_min_m:
            return "lane_change"
    if abs(dpsi) >= math.radians(config.curve_min_deg):
        return "curve"
    return "straight"


def tv_future_on_road(scenario: Scenario, num_future: int) -> np.ndarray:
    """(Tf,) bool: each valid TV ground-truth waypoint on the scenario's drivable area (exact)."""
    from sdwrap.metrics import on_drivable_area_exact

    tv, th = scenario.tv_index, scenario.num_history
    xy = scenario.tracks_xy[tv, th : th + num_future]
    valid = scenario.tracks_valid[tv, th : th + num_future].astype(bool)
    on = on_drivable_area_exact(xy, scenario.drivable_area) & valid
    out = np.zeros(num_future, bool)
    out[: len(on)] = on
    return out


def make_record(
    scenario: Scenario,
    scene_config: SceneConfig = SceneConfig(),
    centreline_config: CentrelineConfig = CentrelineConfig(),
    mix_config: MixConfig = MixConfig(),
) -> Record:
    """Build the scene, centrelines, category and on-road flags of one scenario.

    Raises `ValueError` (from `build_scene` / `find_centrelines`) for an unusable scenario; its
    `reason` attribute is `SCENE_ERROR` or `CENTRELINE_ERROR`.
    """
    try:
        scene = build_scene(scenario, scene_config)
    except ValueError as error:
        raise _StageError(SCENE_ERROR, error) from error
    try:
        lines = find_centrelines(scene, centreline_config)
    except ValueError as error:
        raise _StageError(CENTRELINE_ERROR, error) from error
    category = classify_tv_future(scene, lines, mix_config)
    on_road = tv_future_on_road(scenario, np.asarray(scene.future_valid).shape[1])
    example = Example(
        scene=scene,
        centrelines=lines,
        category=np.asarray(CATEGORIES.index(category), np.int32),
        tv_future_on_road=on_road & np.asarray(scene.future_valid, bool)[0],
        mask=np.asarray(True),
    )
    labels = dict(scenario.labels or {})
    return Record(example, str(scenario.scenario_id), str(scenario.source), labels)


# ----------------------------------------------------------------------------------------------
# Writing.


def _canonical(obj) -> Any:
    return json.loads(json.dumps(obj, sort_keys=True, default=str))


def config_hash(
    scene_config: SceneConfig = SceneConfig(),
    centreline_config: CentrelineConfig = CentrelineConfig(),
    mix_config: MixConfig = MixConfig(),
) -> str:
    """16 hex digits of the SHA-256 of the format version and the three configs."""
    text = json.dumps(_configs_json(scene_config, centreline_config, mix_config), sort_keys=True)
    return hashlib.sha256(f"{FORMAT}/{FORMAT_VERSION}/{text}".encode()).hexdigest()[:16]


def _configs_json(scene_config, centreline_config, mix_config) -> dict:
    return _canonical(
        {
            "scene_config": dataclasses.asdict(scene_config),
            "centreline_config": dataclasses.asdict(centreline_config),
            "mix_config": dataclasses.asdict(mix_config),
        }
    )


def _file_digest(path: Path) -> tuple[int, str]:
    """(byte size, SHA-256 hex) of a file, fsynced."""
    digest = hashlib.sha256()
    with open(path, "rb") as file:
        for block in iter(lambda: file.read(1 << 20), b""):
            digest.update(block)
        os.fsync(file.fileno())
    return path.stat().st_size, digest.hexdigest()


def _manifest_checksum(manifest: Mapping[str, Any]) -> str:
    """SHA-256 of the canonical JSON of everything in a manifest but its checksum."""
    rest = {key: value for key, value in manifest.items() if key != "checksum"}
    text = json.dumps(_canonical(rest), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()


def _atomic_write_text(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        with open(tmp, "w") as file:
            file.write(text)
            file.flush()
            os.fsync(file.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)  # a full disk must not leave half a manifest behind
        raise


class ShardWriter:
    """Writes encoded records into numbered ArrayRecord shards, each one atomically.

    Records go to `.scenes-KKKKK.array_record.tmp`; when a shard is full (or on `close`) it is
    closed, hashed, fsynced and renamed to `scenes-KKKKK.array_record`. `abort` (and leaving a
    `with` block by an exception) deletes the open temporary file and the shards this writer
    finished. `shards` lists the finished shards as manifest entries. If the disk fills up, the
    `with` block deletes the same files and raises one `NoSpaceError`; `progress` (the share of
    the run done, 0..1, when the caller knows it) lets it say how much space the run needs.
    """

    def __init__(self, directory: str | Path, records_per_shard: int = 1024):
        if records_per_shard < 1:
            raise ValueError(f"records_per_shard must be >= 1, got {records_per_shard}")
        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)
        self.records_per_shard = records_per_shard
        self.shards: list[dict[str, Any]] = []
        self._writer = None
        self._tmp: Path | None = None
        self._count = 0
        self.progress = 0.0  # 0: unknown
        self._bytes_in = self._bytes_in_finished = 0  # record bytes given, in all / in shards

    def _open(self) -> None:
        from array_record.python.array_record_module import ArrayRecordWriter

        name = f"{SHARD_PREFIX}{len(self.shards):05d}{SHARD_SUFFIX}"
        self._tmp = self.directory / f".{name}.tmp"
        self._writer = ArrayRecordWriter(str(self._tmp), WRITER_OPTIONS)
        self._count = 0

    def write(self, data: bytes) -> None:
        if self._writer is None:
            self._open()
        self._bytes_in += len(data)
        self._writer.write(data)
        self._count += 1
        if self._count >= self.records_per_shard:
            self._finish()

    def _finish(self) -> None:
        if self._writer is None:
            return
        self._writer.close()
        self._writer = None
        tmp = self._tmp
        final = tmp.with_name(tmp.name[1:].removesuffix(".tmp"))
        size, sha256 = _file_digest(tmp)
        os.replace(tmp, final)
        self._tmp = None  # only now: until renamed, `abort` must delete it
        self.shards.append(
            {"file": final.name, "num_records": self._count, "bytes": size, "sha256": sha256}
        )
        self._bytes_in_finished = self._bytes_in

    def close(self) -> list[dict[str, Any]]:
        self._finish()
        return self.shards

    def abort(self) -> None:
        """Close and delete the open temporary file and every shard this writer finished."""
        writer, self._writer = self._writer, None
        if writer is not None:
            # A writer whose write failed (a full disk) fails its close again; its file goes
            # anyway, and that second error would only hide the first.
            with contextlib.suppress(RuntimeError, OSError):
                writer.close()
        if self._tmp is not None:
            self._tmp.unlink(missing_ok=True)
            self._tmp = None
        for shard in self.shards:
            (self.directory / shard["file"]).unlink(missing_ok=True)
        self.shards = []

    def __enter__(self) -> ShardWriter:
        return self

    def __exit__(self, kind, value, traceback) -> None:
        if kind is None:
            try:
                self.close()
            except BaseException as error:
                self._fail(error)
                raise
        else:
            self._fail(value)

    def _fail(self, error: BaseException) -> None:
        """Delete this run's files; a full disk becomes one `NoSpaceError` with the sizes."""
        # The shard bytes of the records given so far, at zstd's ratio on the finished shards (1
        # before the first): a full disk leaves an unknown part of the open shard unwritten.
        finished = sum(shard["bytes"] for shard in self.shards)
        ratio = finished / self._bytes_in_finished if self._bytes_in_finished else 1.0
        made = self._bytes_in * ratio
        self.abort()
        if not is_no_space(error) or isinstance(error, NoSpaceError):
            return
        free = free_space(self.directory)  # after deleting this run's files
        if self.progress:
            need = f"needs about {megabytes(made / self.progress)}, {free} free"
        else:
            need = f"needs more than the {megabytes(made)} made before the disk filled, {free} free"
        # `from None`: the low-level error says nothing more, and a second traceback would bury
        # the message.
        raise NoSpaceError(
            f"no space left on device writing shards to {self.directory}: {need} (this run's "
            "shards were deleted)"
        ) from None


# ----------------------------------------------------------------------------------------------
# Parallel preprocessing.

_WORKER: dict[str, Any] = {}


def _init_worker(settings: dict[str, Any]) -> None:
    _WORKER.clear()
    _WORKER.update(settings)


class _EventSkips(sources.SkipCounter):
    """A worker's skip counter: records each skip as an event, in order, without logging."""

    def __init__(self, events: list) -> None:
        super().__init__()
        self.events = events

    def add(
        self, reason: str, where: str, message: str = "", *, count: int = 1, log: bool = True
    ) -> None:
        del log
        if count > 0:
            self.events.append(("skip", reason, where, message, count))


def _worker_settings(source: str, path: str, options: Mapping[str, Any], configs) -> dict:
    """What `_run_task` needs besides its task: the source, its path and options, the configs."""
    scene_config, centreline_config, mix_config = configs
    return {
        "source": source,
        "path": path,
        "options": dict(options),
        "scene_config": scene_config,
        "centreline_config": centreline_config,
        "mix_config": mix_config,
    }


def _run_task(task: tuple, settings: Mapping[str, Any] | None = None) -> list[tuple]:
    """Run one task in a worker, returning its events in order.

    A task is ('unit', unit, limit[, spread]): read a unit of the source in the worker. It
    stops after `limit` records (0: no limit); with `spread` a unit's `limit` scenarios are
    spread evenly over all of its scenarios instead of being its first ones (a sample of a long
    log, not its first seconds). Events: ('skip', reason, where, message, count) for skipped
    scenarios, and
    ('record', bytes, spec, category, on-road waypoints, valid waypoints, fallback).

    This is the per-unit boundary: whatever one unit or scenario raises (a `ValueError` of its
    reader or of `make_record`, or any other exception: `sources.UNEXPECTED_ERROR`, with the
    exception type and the line that raised it) becomes a skip event with its reason, and the
    records built before it stay.

    `settings` (source, path, options, configs) default to this worker's `_init_worker` ones;
    the Beam runner passes its own (`sdwrap.data.beam_pipeline`).
    """
    kind, unit, limit, *spread = task
    if kind != "unit":
        raise ValueError(f"unknown task kind {kind!r}")
    cfg = _WORKER if settings is None else settings
    events: list[tuple] = []
    skips = _EventSkips(events)
    scenarios = sources.load_unit(cfg["source"], cfg["path"], unit, skips, **cfg["options"])
    if limit and spread and spread[0]:
        # Reading a unit is cheap beside building its scenes: build only the chosen ones.
        scenarios = list(scenarios)
        scenarios = [scenarios[i] for i in spread_indices(len(scenarios), limit)]
    written = 0
    for scenario in scenarios:
        if limit and written >= limit:
            break
        sid = str(scenario.scenario_id)
        try:
            record = make_record(
                scenario, cfg["scene_config"], cfg["centreline_config"], cfg["mix_config"]
            )
        except _StageError as error:
            events.append(("skip", error.reason, sid, str(error.__cause__), 1))
            continue
        except Exception as error:  # e.g. a shapely GEOSException: a skip, not the end of the run
            where = f"{unit} (scenario {sid})"
            message = sources.describe_error(error)
            events.append(("skip", sources.UNEXPECTED_ERROR, where, message, 1))
            continue
        written += 1
        events.append(_record_event(record))
    return events


def spread_indices(count: int, limit: int) -> list[int]:
    """`min(count, limit)` indices spread evenly over range(count), first and last included."""
    if count <= limit:
        return list(range(count))
    return sorted({round(i * (count - 1) / max(limit - 1, 1)) for i in range(limit)})


def sampled_units(units: Sequence[str], max_scenarios: int, seed: int) -> tuple[list[str], int]:
    """The units to read for a sample of about `max_scenarios` scenes drawn across all of
    them, and the scenes to take from each: every unit (in an order shuffled by `seed`) gives
    an equal share, spread over its length, while it has that many."""
    order = np.random.default_rng(seed).permutation(len(units))
    share = -(-max_scenarios // max(len(units), 1))
    return [units[i] for i in order], share


def _ordered_results(tasks: Iterator[tuple], workers: int, settings: dict) -> Iterator[list]:
    """Run tasks in `workers` spawned processes (inline for workers <= 1), results in order,
    at most 2 * workers tasks in flight."""
    if workers <= 1:
        _init_worker(settings)
        for task in tasks:
            yield _run_task(task)
        return
    context = multiprocessing.get_context("spawn")  # fork is unsafe once JAX threads exist
    with concurrent.futures.ProcessPoolExecutor(
        workers, mp_context=context, initializer=_init_worker, initargs=(settings,)
    ) as pool:
        pending: deque[concurrent.futures.Future] = deque()
        try:
            for task in tasks:
                pending.append(pool.submit(_run_task, task))
                if len(pending) >= 2 * workers:
                    yield pending.popleft().result()
            while pending:
                yield pending.popleft().result()
        finally:
            for future in pending:
                future.cancel()


class _Tally:
    """Writes records of one dataset and counts what goes into the manifest summary."""

    def __init__(self, writer: ShardWriter, skips: sources.SkipCounter):
        self.writer, self.skips = writer, skips
        self.mix: Counter[str] = Counter()
        self.on_road = self.waypoints = self.fallbacks = self.scenarios_read = 0
        self.spec_key: str | None = None

    @property
    def written(self) -> int:
        return sum(self.mix.values())

    def skip(self, reason: str, where: str, message: str, count: int) -> None:
        self.skips.add(reason, where, message, count=count)
        self.scenarios_read += count

    def record(self, data, spec, category, on_road, waypoints, fallback) -> None:
        self.scenarios_read += 1
        if self.spec_key is None:
            self.spec_key = spec
        elif spec != self.spec_key:
            self.skips.add(SHAPE_MISMATCH, decode_record(data).scenario_id, spec)
            return
        self.writer.write(data)
        self.mix[category] += 1
        self.on_road += on_road
        self.waypoints += waypoints
        self.fallbacks += fallback

    def take(self, event: tuple) -> None:
        """Count, and write if it is a record, one event of `_run_task`."""
        if event[0] == "skip":
            self.skip(*event[1:])
        else:
            self.record(*event[1:])

    def counts(self) -> dict[str, Any]:
        """The counts of this tally (not its shards), for another process's `absorb`."""
        return {
            "skipped": self.skips.to_json(),
            "mix": dict(self.mix),
            "on_road": self.on_road,
            "waypoints": self.waypoints,
            "fallbacks": self.fallbacks,
            "scenarios_read": self.scenarios_read,
            "spec_key": self.spec_key,
        }

    def absorb(self, counts: Mapping[str, Any], where: str) -> None:
        """Add the `counts` of a tally over the units that follow this one's: skips (the first
        examples of each reason stay the first met), mix, on-road waypoints, fallbacks."""
        spec = counts["spec_key"]
        if spec is not None and self.spec_key is not None and spec != self.spec_key:
            # One tally skips such records as SHAPE_MISMATCH; across tallies it is an error.
            raise ValueError(f"{where}: record shapes {spec} differ from {self.spec_key}")
        self.spec_key = self.spec_key or spec
        self.skips.merge(sources.SkipCounter.from_json(counts["skipped"]))
        self.mix.update(counts["mix"])
        self.on_road += counts["on_road"]
        self.waypoints += counts["waypoints"]
        self.fallbacks += counts["fallbacks"]
        self.scenarios_read += counts["scenarios_read"]

    def manifest(
        self, *, source, path, options, configs, units, workers, started, sample=None, runner=None
    ) -> dict:
        if not self.written:
            raise ValueError(
                f"no usable scenario in {source} {path}: {units} unit(s), skipped "
                f"{self.skips.format()}; first errors: {json.dumps(self.skips.examples)[:2000]}"
            )
        manifest = {
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "config_hash": config_hash(*configs),
            "config": _configs_json(*configs),
            "categories": list(CATEGORIES),
            "source": source,
            "path": str(path),
            "options": _canonical(options),
            "writer_options": WRITER_OPTIONS,
            "spec": json.loads(self.spec_key),
            "num_records": self.written,
            "shards": self.writer.shards,
            "summary": {
                "units": units,
                "scenarios_read": self.scenarios_read,
                "written": self.written,
                "skipped": self.skips.to_json(),
                "mix": {c: self.mix[c] for c in CATEGORIES},
                "tv_future_on_road": [self.on_road, self.waypoints],
                "centreline_fallbacks": self.fallbacks,
                "workers": workers,
                "seconds": round(time.time() - started, 3),
                # How the scenes were drawn: None, the first ones in unit order.
                "sample": sample,
                # Only the Beam runner says which runner wrote the shards ('beam:DirectRunner').
                **({"runner": runner} if runner else {}),
            },
            "created_unix_s": round(time.time(), 3),
        }
        manifest["checksum"] = _manifest_checksum(manifest)  # so an edited manifest is refused
        return manifest


def _record_event(record: Record) -> tuple:
    ex = record.example
    return (
        "record",
        encode_record(record),
        json.dumps(_flat_spec(ex), sort_keys=True),
        CATEGORIES[int(ex.category)],
        int(np.sum(ex.tv_future_on_road)),
        int(np.sum(np.asarray(ex.scene.future_valid)[0])),
        bool(np.asarray(ex.centrelines.is_fallback)),
    )


@contextlib.contextmanager
def _removed_if_failed(out: Path) -> Iterator[None]:
    """Remove `out` if this block created it and then failed: no empty output folder is left."""
    created = not out.exists()
    try:
        yield
    except BaseException:
        if created:
            shutil.rmtree(out, ignore_errors=True)
        raise


def _prepare_output(out: Path, overwrite: bool) -> Path:
    """Create `out`; refuse (or with `overwrite` remove) a finished dataset there; remove
    shards an unfinished run left."""
    manifest_path = out / MANIFEST_NAME
    if manifest_path.exists():
        if not overwrite:
            raise FileExistsError(
                f"{manifest_path} exists; pass --overwrite (overwrite=True) to replace it"
            )
        manifest_path.unlink()
    out.mkdir(parents=True, exist_ok=True)
    for stale in out.glob(f"{SHARD_PREFIX}*{SHARD_SUFFIX}"):
        stale.unlink()
    for stale in out.glob(f".{SHARD_PREFIX}*{SHARD_SUFFIX}.tmp"):
        stale.unlink()
    return manifest_path


def write_shards(
    records: Iterable[Record],
    output: str | Path,
    *,
    scene_config: SceneConfig = SceneConfig(),
    centreline_config: CentrelineConfig = CentrelineConfig(),
    mix_config: MixConfig = MixConfig(),
    source: str = "",
    path: str = "",
    records_per_shard: int = 1024,
    overwrite: bool = False,
) -> dict[str, Any]:
    """Write `Record`s (e.g. of `make_record`, or perturbed scenes) as a shard directory.

    The configs are recorded in the manifest as the ones the records were built with. Like
    `preprocess`, if `records` raises, the shards of this run are deleted and no manifest is
    written. Returns the manifest.
    """
    started = time.time()
    out = Path(output)
    manifest_path = _prepare_output(out, overwrite)
    configs = (scene_config, centreline_config, mix_config)
    total = len(records) if isinstance(records, Sized) else 0
    # The manifest is written inside the block, so that an error there deletes the shards too.
    with ShardWriter(out, records_per_shard) as writer:
        tally = _Tally(writer, sources.SkipCounter())
        for k, record in enumerate(records, 1):
            tally.record(*_record_event(record)[1:])
            writer.progress = k / total if total else 0.0
        writer.close()
        manifest = tally.manifest(
            source=source, path=path, options={}, configs=configs, units=0, workers=1,
            started=started,
        )  # fmt: skip
        _atomic_write_text(manifest_path, json.dumps(manifest, indent=1))
    return manifest


def preprocess(
    source: str,
    path: str,
    output: str | Path,
    *,
    options: Mapping[str, Any] | None = None,
    scene_config: SceneConfig = SceneConfig(),
    centreline_config: CentrelineConfig = CentrelineConfig(),
    mix_config: MixConfig = MixConfig(),
    workers: int = 2,
    max_scenarios: int = 0,
    records_per_shard: int = 1024,
    overwrite: bool = False,
    progress: bool = True,
    units: Sequence[str] | None = None,
    sample_seed: int | None = None,
) -> dict[str, Any]:
    """Read a dataset, build scenes and centrelines in parallel, write shards and a manifest.

    Args:
      source, path, options: what to read (`sdwrap.data.sources.iter_scenarios`).
      units: read only these units of the source (a split, `sdwrap.data.splits`); default all.
      output: the shard directory (created; must not hold a manifest unless `overwrite`).
      scene_config, centreline_config, mix_config: the one config of this dataset.
      workers: worker processes (<= 1: in this process). The shards do not depend on it:
        results are written in the order of the units.
      max_scenarios: stop after writing this many scenes (0: all). The skips met on the way are
        counted, including all those a reader reported for a unit it was stopped in. A source
        with fixed-size splits (`Source.split_size`: sumo) stops at its split's size (or
        `max_scenarios` if smaller), its units read in order; if they run out first, that is
        a ValueError, and the manifest's `units` counts the units read.
      sample_seed: with `max_scenarios`, draw the scenes across the units instead of taking
        the first ones (`sampled_units`: units in a shuffled order, an equal share of each,
        spread over its length), building only those; None: the first `max_scenarios`.
      records_per_shard: records per ArrayRecord file.
      overwrite: replace an existing shard directory (its shards are deleted first).
      progress: show a tqdm progress bar.

    Returns:
      The manifest (also written to `output/manifest.json`); `format_summary` prints it.

    Raises:
      FileExistsError if `output` has a manifest and not `overwrite`; ValueError if nothing
      usable was read; `SourceNotAvailable` for a missing reader; `NoSpaceError` if the disk
      fills up. On any such error (or Ctrl-C) the shards of this run are deleted and no manifest
      is written. An error of one unit or scenario is not one of them: it is a counted skip
      with its reason (`_run_task`), and the run goes on.
    """
    from tqdm import tqdm

    started = time.time()
    options = dict(options or {})
    sources.check_available(source)
    src = sources.SOURCES[source]
    limit = int(max_scenarios)
    size = src.split_size(options) if src.split_size else None
    if size is not None:
        # A generated split: its networks in order until it has its size.
        if units is not None or sample_seed is not None:
            raise ValueError(
                f"source {source!r} generates splits of a fixed size; it takes no `units` or "
                "`sample_seed` (its first max_scenarios scenes are the sample)"
            )
        limit = min(limit, size) if limit else size
    if units is None:
        units = sources.list_units(source, path, **options)
    units = list(units)
    out = Path(output)
    with _removed_if_failed(out):
        manifest_path = _prepare_output(out, overwrite)
        configs = (scene_config, centreline_config, mix_config)
        settings = _worker_settings(source, path, options, configs)
        skips = sources.SkipCounter()
        sample = None

        if limit and sample_seed is not None:
            units, share = sampled_units(units, limit, sample_seed)
            sample = {"seed": sample_seed, "per_unit": share}
            tasks = (("unit", unit, share, True) for unit in units)
        else:
            tasks = (("unit", unit, limit) for unit in units)
        if size is None:
            total, unit_name = len(units), "unit"
        else:
            total, unit_name = limit, "scene"

        bar = tqdm(total=total, desc=f"preprocess {source}", unit=unit_name, disable=not progress)
        # The bar is closed first, so that an error message starts on a line of its own; the
        # manifest is written inside the block, so that an error there deletes the shards too.
        with bar, ShardWriter(out, records_per_shard) as writer:
            tally = _Tally(writer, skips)
            done = 0
            for done, events in enumerate(_ordered_results(tasks, workers, settings), 1):
                for event in events:
                    if limit and tally.written >= limit:
                        break
                    tally.take(event)
                bar.update(1 if size is None else tally.written - bar.n)
                bar.set_postfix(written=tally.written, skipped=skips.total, refresh=False)
                # The share of the run done, for the space a `NoSpaceError` says the run needs.
                writer.progress = max(
                    tally.written / limit if limit else 0.0,
                    done / len(units) if size is None and units else 0.0,
                )
                if limit and tally.written >= limit:
                    break
            if size is not None and tally.written < limit:
                raise ValueError(
                    f"{source} {options.get('split', '')}: {tally.written} of the split's "
                    f"{limit} scenes from all its {len(units)} units; skipped {skips.format()}; "
                    f"first errors: {json.dumps(skips.examples)[:2000]}"
                )
            writer.close()
            manifest = tally.manifest(
                source=source, path=path, options=options, configs=configs,
                units=len(units) if size is None else done,
                workers=workers, started=started, sample=sample,
            )  # fmt: skip
            _atomic_write_text(manifest_path, json.dumps(manifest, indent=1))
        return manifest


def format_summary(manifest: Mapping[str, Any], output: str | Path = "") -> str:
    """The human-readable summary of a manifest: counts, skips, scene mix, on-road share."""
    s = manifest["summary"]
    n = max(s["written"], 1)
    skips = sources.SkipCounter.from_json(s["skipped"])
    size_mb = sum(sh["bytes"] for sh in manifest["shards"]) / 1e6
    on, total = s["tv_future_on_road"]
    lines = [
        f"{manifest['source']} {manifest['path']} -> {output or '(shards)'} "
        f"(config {manifest['config_hash']})",
        f"  units {s['units']}, scenarios read {s['scenarios_read']}, scenes written "
        f"{s['written']} in {len(manifest['shards'])} shard(s), {size_mb:.2f} MB, "
        f"{s['seconds']:.1f} s {_ran_on(s)}",
        f"  skipped {skips.format()}",
    ]
    for reason, examples in sorted(skips.examples.items()):
        for example in examples[:2]:
            lines.append(f"    {reason}: {example[:300]}")
    lines.append("  scene mix (TV ground-truth future):")
    for category in manifest.get("categories", CATEGORIES):
        count = s["mix"].get(category, 0)
        lines.append(f"    {category:<12} {count:>7}  {100 * count / n:5.1f}%")
    lines.append(
        f"  TV ground-truth waypoints on the drivable area (exact): {on} of {total} "
        f"({100 * on / max(total, 1):.2f}%), off: {total - on}"
    )
    lines.append(
        f"  centreline fallbacks (no start lane): {s['centreline_fallbacks']} of {s['written']} "
        f"({100 * s['centreline_fallbacks'] / n:.1f}%)"
    )
    return "\n".join(lines)


def _ran_on(summary: Mapping[str, Any]) -> str:
    """'with 2 worker(s)', or for the Beam runner 'on beam:DirectRunner' (its own workers)."""
    workers = f"with {summary['workers']} worker(s)"
    runner = summary.get("runner")
    if not runner:
        return workers
    return f"on {runner}" + (f" {workers}" if summary["workers"] else "")


# ----------------------------------------------------------------------------------------------
# Reading.


def read_manifest(directory: str | Path) -> dict[str, Any]:
    """The manifest of a shard directory; `ShardError` if missing, unreadable or foreign."""
    path = Path(directory) / MANIFEST_NAME
    if not path.exists():
        raise ShardError(
            f"{path}: no manifest; {directory} is not a finished shard directory (an interrupted "
            "preprocessing run leaves none; rerun python -m sdwrap.data)"
        )
    try:
        manifest = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise ShardError(f"{path}: unreadable manifest ({error})") from error
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
        raise ShardError(f"{path}: not an {FORMAT} manifest")
    if manifest.get("format_version") != FORMAT_VERSION:
        raise ShardError(
            f"{path}: format version {manifest.get('format_version')}, this sdwrap reads "
            f"{FORMAT_VERSION}; rerun python -m sdwrap.data"
        )
    rebuild = f"delete {directory} to rebuild it"
    if manifest.get("checksum") != _manifest_checksum(manifest):
        raise ShardError(f"{path}: manifest checksum mismatch (edited or damaged); {rebuild}")
    files = Counter(shard["file"] for shard in manifest["shards"])
    twice = sorted(file for file, count in files.items() if count > 1)
    if twice:  # a valid checksum over an edited manifest, say; its records would be read twice
        raise ShardError(f"{path}: shard(s) listed more than once: {', '.join(twice)}; {rebuild}")
    return manifest


class ShardReader:
    """Random access to the records of a shard directory (a Grain `RandomAccessDataSource`).

    `reader[i]` reads, checks and decodes record i (0 <= i < len(reader)) into a `Record`;
    iterating reads all records in order. ArrayRecord readers open lazily per process, so the
    reader pickles into Grain worker processes.

    Args:
      directory: a shard directory written by `preprocess`.
      scene_config, centreline_config, mix_config: if given, the manifest's configs must equal
        them (the shards were built for this setting), else `ShardError` says which field differs.
      verify_checksums: also compare every shard's SHA-256 with the manifest (reads all bytes).

    Raises:
      ShardError naming the manifest or the shard file: missing, truncated (size differs from
      the manifest), checksum mismatch, unreadable or corrupt record; for damaged data it says
      to delete the directory to rebuild it.
    """

    def __init__(
        self,
        directory: str | Path,
        *,
        scene_config: SceneConfig | None = None,
        centreline_config: CentrelineConfig | None = None,
        mix_config: MixConfig | None = None,
        verify_checksums: bool = False,
    ):
        self.directory = Path(directory)
        self.manifest = read_manifest(self.directory)
        self._check_configs(scene_config, centreline_config, mix_config)
        self.paths = [self.directory / shard["file"] for shard in self.manifest["shards"]]
        counts = [int(shard["num_records"]) for shard in self.manifest["shards"]]
        self._starts = np.concatenate([[0], np.cumsum(counts)]).astype(int).tolist()
        for shard, path in zip(self.manifest["shards"], self.paths, strict=True):
            if not path.exists():
                raise self._damaged(f"{path}: shard listed in the manifest is missing")
            size = path.stat().st_size
            if size != shard["bytes"]:
                raise self._damaged(
                    f"{path}: truncated or changed shard: {size} bytes, the manifest says "
                    f"{shard['bytes']}"
                )
            if verify_checksums and _file_digest(path)[1] != shard["sha256"]:
                raise self._damaged(f"{path}: corrupt shard (SHA-256 differs from the manifest)")
        self._spec = {k: (tuple(v[0]), np.dtype(v[1])) for k, v in self.manifest["spec"].items()}
        self._readers: dict[int, Any] = {}
        self._lock = threading.Lock()
        self._cache: dict[int, Record] = {}
        self._cache_limit = 0

    @property
    def record_bytes(self) -> int:
        """The bytes of one decoded record's arrays (the same for every record)."""
        return sum(int(np.prod(shape)) * dtype.itemsize for shape, dtype in self._spec.values())

    def cache_records(self, max_bytes: int) -> int:
        """Keep up to `max_bytes` of decoded records in memory from now on (the first ones read),
        so that later epochs skip reading, checking and decoding them: on a 2-core machine that
        host work competes with the training step. Returns how many records fit."""
        self._cache_limit = min(len(self), int(max_bytes) // max(self.record_bytes, 1))
        return self._cache_limit

    def _damaged(self, message: str) -> ShardError:
        # Shards are only ever rebuilt whole (a cache of `prepared_shards` on its next use).
        return ShardError(f"{message}; delete {self.directory} to rebuild it")

    def _check_configs(self, scene_config, centreline_config, mix_config) -> None:
        wanted = {
            "scene_config": scene_config,
            "centreline_config": centreline_config,
            "mix_config": mix_config,
        }
        for key, config in wanted.items():
            if config is None:
                continue
            have = self.manifest["config"][key]
            want = _canonical(dataclasses.asdict(config))
            diff = [f"{k}={have.get(k)} (wanted {v})" for k, v in want.items() if have.get(k) != v]
            if diff:
                raise ShardError(
                    f"{self.directory}: shards were built with a different {key}: "
                    f"{', '.join(diff)}; rerun python -m sdwrap.data"
                )

    @property
    def scene_config(self) -> SceneConfig:
        return SceneConfig(**self.manifest["config"]["scene_config"])

    @property
    def config_hash(self) -> str:
        return self.manifest["config_hash"]

    def __len__(self) -> int:
        return self._starts[-1]

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["_readers"], state["_lock"], state["_cache"] = {}, None, {}
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._lock = threading.Lock()

    def _reader(self, shard: int):
        reader = self._readers.get(shard)
        if reader is None:
            from array_record.python.array_record_module import ArrayRecordReader

            path = self.paths[shard]
            try:
                reader = ArrayRecordReader(str(path), READER_OPTIONS)
            except RuntimeError as error:
                raise self._damaged(f"{path}: unreadable shard ({error})") from error
            expected = self.manifest["shards"][shard]["num_records"]
            if not reader.ok() or reader.num_records() != expected:
                raise self._damaged(
                    f"{path}: damaged shard: {reader.num_records()} readable records, the "
                    f"manifest says {expected}"
                )
            self._readers[shard] = reader
        return reader

    def _read(self, shard: int, local: Sequence[int]) -> list[bytes]:
        with self._lock:
            try:
                return self._reader(shard).read(list(local))
            except RuntimeError as error:
                raise self._damaged(
                    f"{self.paths[shard]}: unreadable record(s) {local[0]}.. ({error})"
                ) from error

    def _decode(self, data: bytes, shard: int, local: int) -> Record:
        where = f"{self.paths[shard]} record {local}"
        try:
            record = decode_record(data, where)
        except ShardError as error:
            raise self._damaged(str(error)) from error.__cause__
        key = _spec_mismatch(record.example, self._spec)
        if key is not None:
            spec = _flat_spec(record.example)
            shape = list(self._spec[key][0]) if key in self._spec else None
            raise self._damaged(f"{where}: {key} is {spec.get(key)}, the manifest says {shape}")
        return record

    def __getitem__(self, index: int) -> Record:
        index = int(index)
        if not 0 <= index < len(self):
            raise IndexError(f"record {index} out of range for {len(self)} records")
        cached = self._cache.get(index)
        if cached is not None:
            return cached
        shard = bisect.bisect_right(self._starts, index) - 1
        local = index - self._starts[shard]
        record = self._decode(self._read(shard, [local])[0], shard, local)
        if len(self._cache) < self._cache_limit:
            self._cache[index] = record
        return record

    def __iter__(self) -> Iterator[Record]:
        chunk = 64
        for shard in range(len(self.paths)):
            count = self._starts[shard + 1] - self._starts[shard]
            for first in range(0, count, chunk):
                local = range(first, min(first + chunk, count))
                for k, data in zip(local, self._read(shard, local), strict=True):
                    yield self._decode(data, shard, k)

    def close(self) -> None:
        for reader in self._readers.values():
            reader.close()
        self._readers.clear()

    def __repr__(self) -> str:
        return f"ShardReader({str(self.directory)!r}, {len(self)} records)"


class _PadTo:
    """Index i -> record min(i, n - 1) of `parent`, masked out (and unnamed) for i >= n."""

    def __init__(self, parent, length: int):
        self.parent, self.length = parent, length

    def __call__(self, index: int) -> Record:
        record = self.parent[min(int(index), self.length - 1)]
        if index < self.length:
            return record
        return Record(record.example.replace(mask=np.asarray(False)), "", record.source, {})


def pad_to_multiple(ds, batch_size: int):
    """A `grain.MapDataset` of `Record`s padded to a multiple of `batch_size` with copies of the
    last record whose `example.mask` is False (evaluation: every record once, one shape)."""
    import grain

    length = len(ds)
    padded = -(-length // batch_size) * batch_size
    return grain.MapDataset.range(padded).map(_PadTo(ds, length))


def scene_dataset(
    directory: str | Path | ShardReader,
    *,
    shuffle: bool = True,
    seed: int = 0,
    num_epochs: int | None = 1,
    **reader_kwargs,
):
    """A `grain.MapDataset` of `Record`s, shuffled per epoch from `seed`.

    Args:
      directory: shard directory (or an open `ShardReader`).
      shuffle: a global seeded permutation, a different one in every epoch.
      seed: 0 <= seed < 2**32.
      num_epochs: epochs to repeat (None: forever).
      **reader_kwargs: passed to `ShardReader` (configs to check, verify_checksums).
    """
    import grain

    reader = (
        directory if isinstance(directory, ShardReader) else ShardReader(directory, **reader_kwargs)
    )
    ds = grain.MapDataset.source(reader)
    if shuffle:
        ds = ds.shuffle(seed=seed)
    if num_epochs != 1:
        ds = ds.repeat(num_epochs)
    return ds


def batches(
    directory: str | Path | ShardReader,
    batch_size: int,
    *,
    shuffle: bool = True,
    seed: int = 0,
    num_epochs: int | None = 1,
    drop_remainder: bool = True,
    pad_remainder: bool = False,
    num_threads: int = 2,
    prefetch_batches: int = 2,
    worker_count: int = 0,
    **reader_kwargs,
):
    """Stream fixed-size `Batch`es from a shard directory (a `grain.IterDataset`).

    Records are read on demand (never the whole dataset), decoded and stacked in `num_threads`
    prefetch threads (`worker_count` > 0: also in that many Grain worker processes). Iterating
    the result twice with the same arguments gives the same batches; its iterators support
    `get_state` / `set_state` for checkpointing.

    Args:
      directory: shard directory (or an open `ShardReader`).
      batch_size: B, records per batch.
      shuffle, seed, num_epochs: see `scene_dataset` (num_epochs=None: an endless stream).
      drop_remainder: drop a final batch with fewer than B records (training).
      pad_remainder: instead fill it up to B with copies of the last record whose
        `example.mask` is False and scenario_id '' (evaluation: every record once, one shape).
      num_threads, prefetch_batches: Grain read options.
      worker_count: Grain worker processes (0: none).
      **reader_kwargs: passed to `ShardReader`.
    """
    import grain

    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    ds = scene_dataset(
        directory, shuffle=shuffle, seed=seed, num_epochs=num_epochs, **reader_kwargs
    )
    if pad_remainder:
        if num_epochs is None:
            raise ValueError("pad_remainder needs a finite num_epochs")
        ds = pad_to_multiple(ds, batch_size)
        drop_remainder = True
    ds = ds.batch(batch_size, drop_remainder=drop_remainder, batch_fn=stack_records)
    options = grain.ReadOptions(num_threads=num_threads, prefetch_buffer_size=prefetch_batches)
    out = ds.to_iter_dataset(options)
    if worker_count > 0:
        out = out.mp_prefetch(grain.MultiprocessingOptions(num_workers=worker_count))
    return out
