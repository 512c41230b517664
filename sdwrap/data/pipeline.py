"""The one preprocessing pipeline: any source's units read and turned into records in worker
processes (`_run_task`, the per-unit boundary where every error becomes a counted skip), written
in unit order (`preprocess`), or records made in code written as shards (`write_shards`), and
the summary of a manifest (`format_summary`). The Apache Beam runner
(`sdwrap.data.beam_pipeline`) runs the same `_run_task` per unit.
"""

from __future__ import annotations

import concurrent.futures
import json
import multiprocessing
import time
from collections import deque
from collections.abc import Iterable, Iterator, Mapping, Sequence, Sized
from pathlib import Path
from typing import Any

import numpy as np

from sdwrap.centrelines import CentrelineConfig
from sdwrap.data import sources
from sdwrap.data.labels import MixConfig, _StageError, make_record
from sdwrap.data.records import Record
from sdwrap.data.shard_writer import (
    CATEGORIES,
    ShardWriter,
    _atomic_write_text,
    _prepare_output,
    _record_event,
    _removed_if_failed,
    _Tally,
)
from sdwrap.scene import SceneConfig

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
