"""The record codec of scene shards: `Example` (one preprocessed scene, all leaves arrays),
`Record` (an example with its scenario id, source and reader labels), `Batch`, and the bytes of
one record.

Shape legend (as in `sdwrap.scene` and `sdwrap.centrelines`): B batch, A agents, Th history
steps, Tf future steps, N centrelines, M points per centreline.

A record is `b"SDS1"`, the CRC-32 of the payload (4 bytes, little endian) and the payload: a
msgpack map (`flax.serialization.msgpack_serialize`, numpy arrays as typed binary, no pickle)
with scenario_id, source, example (the `Example` fields, scene and centrelines as maps of their
fields) and, only when the reader gave any, labels. The shard format around the records:
`sdwrap.data.shards`.
"""

from __future__ import annotations

import dataclasses
import zlib
from collections.abc import Mapping, Sequence
from typing import Any

import jax
import numpy as np
from flax import serialization, struct

from sdwrap.centrelines import Centrelines
from sdwrap.scene import Scene

_MAGIC = b"SDS1"


class ShardError(ValueError):
    """A shard directory, shard file or record that cannot be read; the message names it."""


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
