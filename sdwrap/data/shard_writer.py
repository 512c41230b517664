"""Writing scene shards: `ShardWriter` (numbered ArrayRecord files, each written atomically),
the manifest (its configs and their hash, `config_hash`, the shards' sizes and SHA-256, the
summary, its own checksum) and `_Tally`, which writes the records of one run and counts its
summary. The format and the integrity rules: `sdwrap.data.shards`.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import os
import shutil
import time
from collections import Counter
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from sdwrap.centrelines import CentrelineConfig
from sdwrap.data import sources
from sdwrap.data.labels import CATEGORIES, LABELS_VERSION, MixConfig
from sdwrap.data.records import Record, _flat_spec, decode_record, encode_record
from sdwrap.disk import NoSpaceError, free_space, is_no_space, megabytes
from sdwrap.scene import SceneConfig

FORMAT = "sdwrap-scene-shards"
FORMAT_VERSION = 2  # 2: the manifest carries its own checksum
MANIFEST_NAME = "manifest.json"
SHARD_PREFIX = "scenes-"
SHARD_SUFFIX = ".array_record"
WRITER_OPTIONS = "group_size:1,zstd:3"
SHAPE_MISMATCH = "shape mismatch"


# ----------------------------------------------------------------------------------------------
# Writing.


def _canonical(obj) -> Any:
    return json.loads(json.dumps(obj, sort_keys=True, default=str))


def config_hash(
    scene_config: SceneConfig = SceneConfig(),
    centreline_config: CentrelineConfig = CentrelineConfig(),
    mix_config: MixConfig = MixConfig(),
) -> str:
    """16 hex digits of the SHA-256 of the format and labels versions and the three configs."""
    text = json.dumps(_configs_json(scene_config, centreline_config, mix_config), sort_keys=True)
    versions = f"{FORMAT}/{FORMAT_VERSION}/labels-{LABELS_VERSION}"
    return hashlib.sha256(f"{versions}/{text}".encode()).hexdigest()[:16]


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
