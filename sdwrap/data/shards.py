"""Preprocessed scene shards: built once from any source, streamed by training and benchmarks.

Shape legend (as in `sdwrap.scene` and `sdwrap.centrelines`): B batch, A agents, Th history
steps, Tf future steps, N centrelines, M points per centreline.

What a shard holds. One record per usable scenario: the padded TV-frame `Scene` of
`build_scene(scenario, scene_config)`, the `Centrelines` of `find_centrelines(scene,
centreline_config)`, the scene-mix category of the TV's ground-truth future
(`classify_tv_future`), per future step whether that TV waypoint lies on the scenario's
drivable area (exactly, with shapely: `sdwrap.metrics.on_drivable_area_exact` on the
world-frame polygon), the scenario id, the source and the labels its reader gave it
(`Scenario.labels`, e.g. the SUMO generator's selection labels). Training and the benchmarks
therefore never redo the host-side work.

Format. A shard directory holds `scenes-00000.array_record`, `scenes-00001.array_record`, ...
(ArrayRecord files, Google's random-access record format that Grain reads; written with
`WRITER_OPTIONS`: one record per chunk, so a record is read without its neighbours, zstd
compressed) and `manifest.json`. A record is `b"SDS1"`, the CRC-32 of the payload (4 bytes,
little endian) and the payload: a msgpack map (`flax.serialization.msgpack_serialize`, numpy
arrays as typed binary, no pickle) with scenario_id, source and example (the `Example` fields,
scene and centrelines as maps of their fields), and labels only where the reader gave any (so
the records of the other sources are byte for byte what they were). The manifest records the
format version, the configs (`SceneConfig`, `CentrelineConfig`, `MixConfig`) and their hash
(`config_hash`), the shape and dtype of every array (`spec`), the source, path and options,
every shard's record count, byte size and SHA-256, the preprocessing summary (counts, skips by
reason, scene mix, on-road waypoints) and its own `checksum` (the SHA-256 of the canonical JSON
of all the rest; format version 2, so version-1 manifests, which have none, are refused and
rebuilt). One dataset has one config: every record has the `spec` shapes.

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

The modules, one job each: `sdwrap.data.records` (the record codec), `sdwrap.data.labels`
(scene, centrelines, scene-mix category and on-road flags of one scenario: `make_record`),
`sdwrap.data.shard_writer` (shard files and the manifest), `sdwrap.data.pipeline` (the
parallel preprocessing of any source) and `sdwrap.data.loader` (reading, datasets, batches).
This module gathers their public names, so `from sdwrap.data import shards` reads them all.
"""

from __future__ import annotations

from sdwrap.data.labels import (
    CATEGORIES,
    CENTRELINE_ERROR,
    SCENE_ERROR,
    MixConfig,
    classify_tv_future,
    make_record,
    tv_future_on_road,
)
from sdwrap.data.loader import (
    READER_OPTIONS,
    ShardReader,
    batches,
    pad_to_multiple,
    read_manifest,
    scene_dataset,
)
from sdwrap.data.pipeline import (
    format_summary,
    preprocess,
    sampled_units,
    spread_indices,
    write_shards,
)
from sdwrap.data.records import (
    Batch,
    Example,
    Record,
    ShardError,
    decode_record,
    encode_record,
    stack_records,
)
from sdwrap.data.shard_writer import (
    FORMAT,
    FORMAT_VERSION,
    MANIFEST_NAME,
    SHAPE_MISMATCH,
    SHARD_PREFIX,
    SHARD_SUFFIX,
    WRITER_OPTIONS,
    ShardWriter,
    config_hash,
)
from sdwrap.disk import NoSpaceError

__all__ = [
    "CATEGORIES",
    "CENTRELINE_ERROR",
    "FORMAT",
    "FORMAT_VERSION",
    "MANIFEST_NAME",
    "READER_OPTIONS",
    "SCENE_ERROR",
    "SHAPE_MISMATCH",
    "SHARD_PREFIX",
    "SHARD_SUFFIX",
    "WRITER_OPTIONS",
    "Batch",
    "batches",
    "classify_tv_future",
    "config_hash",
    "decode_record",
    "encode_record",
    "Example",
    "format_summary",
    "make_record",
    "MixConfig",
    "NoSpaceError",
    "pad_to_multiple",
    "preprocess",
    "read_manifest",
    "Record",
    "sampled_units",
    "scene_dataset",
    "ShardError",
    "ShardReader",
    "ShardWriter",
    "spread_indices",
    "stack_records",
    "tv_future_on_road",
    "write_shards",
]
