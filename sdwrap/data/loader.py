"""Reading scene shards: `read_manifest`, `ShardReader` (random access to the records of a shard
directory, every check of the integrity rules of `sdwrap.data.shards` on open and on read) and
the Grain datasets and batches over it (`scene_dataset`, `pad_to_multiple`, `batches`).
"""

from __future__ import annotations

import bisect
import dataclasses
import json
import threading
from collections import Counter
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from sdwrap.centrelines import CentrelineConfig
from sdwrap.data.labels import MixConfig
from sdwrap.data.records import (
    Record,
    ShardError,
    _flat_spec,
    _spec_mismatch,
    decode_record,
    stack_records,
)
from sdwrap.data.shard_writer import (
    FORMAT,
    FORMAT_VERSION,
    MANIFEST_NAME,
    _canonical,
    _file_digest,
    _manifest_checksum,
)
from sdwrap.scene import SceneConfig

READER_OPTIONS = "readahead_buffer_size:0"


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
    batch_fn: Callable = stack_records,
    start_batch: int = 0,
    **reader_kwargs,
):
    """Stream fixed-size `Batch`es from a shard directory (a `grain.IterDataset`): the one batch
    iterator over shards (training's `sdwrap.training.data.epoch_batches` is this one with its
    seed per epoch and model graphs).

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
      batch_fn: records -> batch (default `stack_records`, a `Batch`).
      start_batch: skip the batches before this one (a resumed epoch), without reading them.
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
    ds = ds.batch(batch_size, drop_remainder=drop_remainder, batch_fn=batch_fn)
    if start_batch:
        ds = ds[start_batch:]
    options = grain.ReadOptions(num_threads=num_threads, prefetch_buffer_size=prefetch_batches)
    out = ds.to_iter_dataset(options)
    if worker_count > 0:
        out = out.mp_prefetch(grain.MultiprocessingOptions(num_workers=worker_count))
    return out
