"""Training data: preprocessed scene shards, cached per dataset and config, and the batches a
run reads from them in an order fixed by (seed, epoch), so a resumed run reads what an
uninterrupted one would have.

Shape legend: B batch.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import numpy as np
from flax import struct

from sdwrap.centrelines import CentrelineConfig
from sdwrap.data import shards, sources, splits
from sdwrap.data.shards import Example, ShardReader
from sdwrap.data.splits import SplitConfig
from sdwrap.models.base import no_graph
from sdwrap.scene import SceneConfig


@struct.dataclass
class ModelBatch:
    """What a jitted step receives: B examples, their host-side model graphs (or None) and the
    batch's static sizes for a model that runs it whole (`Model.batch_sizes`; None: scene by
    scene). The sizes are part of the pytree's structure, so a step compiles once per value."""

    example: Example
    graph: Any
    sizes: Any = struct.field(pytree_node=False, default=None)


def cache_root() -> Path:
    """The one cache root of sdwrap: `$SDWRAP_CACHE`, else `~/.cache/sdwrap`. It holds the
    shard caches of `prepared_shards` (`shards/`), the generated SUMO splits among them
    (nothing else is cached; `XDG_CACHE_HOME` is not read)."""
    return Path(os.environ.get("SDWRAP_CACHE", Path.home() / ".cache" / "sdwrap"))


def parse_data(data: str) -> tuple[str, str]:
    """'SOURCE:PATH' -> (source, path), an empty PATH replaced by the source's default
    (`Source.default_path`: 'sumo:' is 'sumo:city'); a ValueError naming the known
    sources otherwise."""
    source, _, path = data.partition(":")
    if source not in sources.source_names():
        raise ValueError(
            f"data {data!r}: unknown source {source!r}; "
            f"available: {', '.join(sources.source_names())}"
        )
    default = sources.SOURCES[source].default_path
    return source, path or (default() if default else "")


def canonical_data(data: str) -> str:
    """'SOURCE:PATH' with the default PATH filled in: the name of one dataset however it was
    spelled (what a run records it was trained on)."""
    return ":".join(parse_data(data))


def _split_source(source: str, path: str, split: str, split_config: SplitConfig):
    """(path to read, units to read or None for all, a line saying what the split holds)."""
    if sources.SOURCES[source].split_size is not None:  # the generator makes its own splits
        if split not in splits.SPLITS[:2]:
            raise ValueError(f"split {split!r}: the {source} dataset has 'train' and 'val'")
        return path, None, None
    if split == splits.WHOLE:
        return path, None, None
    if split not in splits.SPLITS:
        raise ValueError(f"split {split!r}: expected one of {', '.join(splits.SPLITS)} or all")
    folder = splits.split_folder(path, split)
    if folder is not None:
        return str(folder), None, f"{source}:{path}: split {split!r} is the folder {folder}"
    units = sources.list_units(source, path)
    chosen = splits.assign(units, split_config)
    sizes = ", ".join(f"{s} {len(u)}" for s, u in chosen.items())
    if not chosen[split]:
        raise ValueError(
            f"{source}:{path}: split {split!r} is empty ({len(units)} unit(s) by hash: {sizes}); "
            "give a folder with train/ and val/ subfolders or more logs, or --split=all to "
            "evaluate on all of it"
        )
    line = (
        f"{source}:{path}: split {split!r} holds {len(chosen[split])} of {len(units)} units "
        f"(by a hash of their names, val_fraction {split_config.val_fraction}, test_fraction "
        f"{split_config.test_fraction}: {sizes})"
    )
    return path, chosen[split], line


def source_options(source: str, split: str, path: str = "") -> dict[str, Any]:
    """The reader options of a split: for a source that generates its splits (sumo) the split
    and the preset its path names, else none (the split is a folder or a set of units)."""
    if sources.SOURCES[source].split_size is None:
        return {}
    return {"split": split} | sources.path_options(source, path)


def shard_directory(
    data: str,
    split: str = "train",
    *,
    scene_config: SceneConfig = SceneConfig(),
    centreline_config: CentrelineConfig = CentrelineConfig(),
    max_scenarios: int = 0,
    split_config: SplitConfig = SplitConfig(),
    sample_seed: int | None = None,
) -> Path:
    """Where `prepared_shards` caches `data` ('SOURCE:PATH'). The key covers the source, path,
    split (and how it is drawn), `max_scenarios` (and the seed of its sample), the shard config
    hash and, for a generated source, what its scenes depend on (`Source.cache_key`: for sumo
    the `SumoConfig`, `GENERATOR_VERSION` and the SUMO version), so a changed setting or
    generator gives a new directory."""
    source, path = parse_data(data)
    config_hash = shards.config_hash(scene_config, centreline_config, shards.MixConfig())
    src = sources.SOURCES[source]
    where = str(Path(path).resolve()) if path and not src.path_option else path  # a preset
    key = [source, where, {"split": split}, max_scenarios]
    if max_scenarios and sample_seed is not None:
        key.append({"sample_seed": sample_seed})
    key.append(config_hash)
    if src.cache_key is not None:
        # Without it, shards built by an older generator would be served after a change.
        key.append(src.cache_key(source_options(source, split, path)))
    elif split in splits.SPLITS:
        key.append(dataclasses.asdict(split_config))
    digest = hashlib.sha256(json.dumps(key).encode()).hexdigest()[:16]
    return cache_root() / "shards" / f"{source}-{split}-{digest}"


def prepared_shards(
    data: str,
    split: str = "train",
    *,
    scene_config: SceneConfig = SceneConfig(),
    centreline_config: CentrelineConfig = CentrelineConfig(),
    max_scenarios: int = 0,
    split_config: SplitConfig = SplitConfig(),
    sample_seed: int | None = None,
    workers: int = 2,
    progress: bool = True,
) -> Path:
    """The shard directory of one split of `data` ('SOURCE:PATH', see `shard_directory`),
    preprocessed on first use and cached. `split`: train, val or test (`sdwrap.data.splits`:
    the train/ val/ test/ folders of a dataset laid out that way, else a hash split of its units
    drawn by `split_config`; the SUMO dataset has train and val of its own), or all, the whole
    source. The split's size is printed. `max_scenarios` keeps that many scenes: the first ones,
    or with `sample_seed` a sample drawn across the split's units, the only ones preprocessed
    (`shards.preprocess`). A directory without a manifest (an interrupted run), or
    one that fails the cheap checks of opening it (manifest checksum, shards present with their
    sizes), is rebuilt with a message on stderr; damage only found while reading records is a
    `ShardError` saying to delete it.
    """
    source, path = parse_data(data)
    read_path, units, line = _split_source(source, path, split, split_config)
    options = source_options(source, split, path)
    directory = shard_directory(
        data, split, scene_config=scene_config, centreline_config=centreline_config,
        max_scenarios=max_scenarios, split_config=split_config, sample_seed=sample_seed,
    )  # fmt: skip
    if line:
        print(line, file=sys.stderr, flush=True)
    if (directory / shards.MANIFEST_NAME).exists():
        try:
            # Reads the manifest and stats the shards, but no shard bytes: cheap on every run.
            ShardReader(directory, scene_config=scene_config, centreline_config=centreline_config)
            return directory
        except shards.ShardError as error:
            reason = str(error).removesuffix(f"; delete {directory} to rebuild it")  # we do
            print(f"rebuilding the shard cache {directory}: {reason}", file=sys.stderr, flush=True)
    shards.preprocess(
        source,
        read_path,
        directory,
        options=options,
        scene_config=scene_config,
        centreline_config=centreline_config,
        workers=workers,
        max_scenarios=max_scenarios,
        overwrite=True,
        progress=progress,
        units=units,
        sample_seed=sample_seed,
    )
    return directory


def evaluation_shards(
    data: str, split: str, max_scenes: int, sample_seed: int = 0, progress: bool = True
) -> Path:
    """The shards a benchmark evaluates `max_scenes` scenes of (0: all) from. A source read in
    units (files, logs) gets a sample drawn across them by `sample_seed`, and only that sample
    is preprocessed; a generated source with fixed-size splits (sumo, cached whole once) is
    prepared whole and the benchmark takes its first `max_scenes`."""
    source, _ = parse_data(data)
    if not max_scenes or sources.SOURCES[source].split_size is not None:
        return prepared_shards(data, split, progress=progress)
    return prepared_shards(
        data, split, max_scenarios=max_scenes, sample_seed=sample_seed, progress=progress
    )


def _stack_padded(*leaves) -> np.ndarray:
    shape = np.max([np.shape(x) for x in leaves], axis=0)
    out = np.zeros((len(leaves), *shape), np.result_type(*leaves))
    for i, x in enumerate(leaves):
        out[(i, *(slice(0, d) for d in np.shape(x)))] = x
    return out


def stack_graphs(graphs: list) -> Any:
    """Scenes' graphs stacked into a batch (None for models without a graph). A leaf whose
    shape differs between scenes (a larger bucket of LaneGCN's extra edges) is zero-padded to
    the largest: graphs mark padding with zeros (False masks), so that changes no output."""
    if all(g is None for g in graphs):
        return None
    return jax.tree.map(_stack_padded, *graphs)


GRAPH_INPUTS = (
    "lane_xy", "lane_point_mask", "lane_mask", "lane_successors", "lane_predecessors",
    "lane_left", "lane_right", "agent_xy",
)  # fmt: skip


def scene_digest(scene) -> bytes:
    """A digest of everything a host-side graph may read (map geometry, topology, agents)."""
    h = hashlib.blake2b(digest_size=16)
    for name in GRAPH_INPUTS:
        a = np.ascontiguousarray(getattr(scene, name))
        h.update(str(a.shape).encode())
        h.update(a.tobytes())
    return h.digest()


class GraphCache:
    """Host-side model graphs by scene content, so that epochs after the first (and every
    evaluation after the first) read them instead of rebuilding them: LaneGCN's graph costs
    about as much CPU as its training step. Keyed by `scene_digest`, not by scenario id, so two
    windows of one log can never share a graph; at most `max_entries` are kept."""

    def __init__(self, graph_fn: Callable, max_entries: int = 50_000):
        self.graph_fn, self.max_entries = graph_fn, max_entries
        self._graphs: dict[bytes, Any] = {}

    def __call__(self, scene):
        key = scene_digest(scene)
        graph = self._graphs.get(key)
        if graph is None:
            graph = self.graph_fn(scene)
            if len(self._graphs) < self.max_entries:
                self._graphs[key] = graph
        return graph

    def __len__(self) -> int:
        return len(self._graphs)


class _BatchWithGraph:
    """Grain batch_fn: stacks records and the model graphs of their scenes, and sizes the batch
    with `sizes_fn(examples, graphs)` if given (a task's `batch_sizes`)."""

    def __init__(self, graph_fn: Callable, sizes_fn: Callable | None = None):
        self.graph_fn = graph_fn
        self.sizes_fn = sizes_fn

    def __call__(self, records) -> ModelBatch:
        batch = shards.stack_records(records)
        graph = None
        if self.graph_fn is not no_graph:
            graph = stack_graphs([self.graph_fn(r.example.scene) for r in records])
        sizes = None if self.sizes_fn is None else self.sizes_fn(batch.example, graph)
        return ModelBatch(batch.example, graph, sizes)


def epoch_seed(seed: int, epoch: int) -> int:
    return (seed * 1_000_003 + epoch) % 2**32


def epoch_batches(
    reader: ShardReader,
    batch_size: int,
    *,
    seed: int = 0,
    epoch: int = 0,
    start_batch: int = 0,
    shuffle: bool = True,
    pad_remainder: bool = False,
    graph_fn: Callable = no_graph,
    num_threads: int = 2,
    sizes_fn: Callable | None = None,
):
    """The `ModelBatch`es of one epoch, from batch `start_batch` on (sized by `sizes_fn`, a
    task's `batch_sizes`, if given).

    Training (`shuffle`, no padding): a permutation drawn from (seed, epoch), whole batches only.
    Evaluation (`pad_remainder`): every record once, the last batch filled with copies whose
    `example.mask` is False.
    """
    return shards.batches(
        reader, batch_size, shuffle=shuffle, seed=epoch_seed(seed, epoch),
        pad_remainder=pad_remainder, num_threads=num_threads,
        batch_fn=_BatchWithGraph(graph_fn, sizes_fn), start_batch=start_batch,
    )  # fmt: skip


def batches_per_epoch(reader: ShardReader, batch_size: int) -> int:
    return len(reader) // batch_size
