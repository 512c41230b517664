"""The preprocessing of `sdwrap.data.shards.preprocess` as an Apache Beam pipeline.

    python -m sdwrap.data --runner=beam --source=av2 --path=DIR --output=OUT \\
        --beam_options="--runner=DirectRunner --direct_num_workers=2 \\
                        --direct_running_mode=multi_processing"

Needs the optional extra: pip install -e '.[beam]' (pinned: -c constraints-beam.txt).

Pipeline. The driver lists the units (`sources.list_units`), writes the list into a staging
folder inside the output and cuts it into shard groups of `units_per_group` consecutive units
(group g holds units g*n .. g*n+n-1). The group indices are reshuffled, so that a runner spreads
them over its workers, and each group is one DoFn call: it converts its units one after the
other with `pipeline._run_task` (the multiprocessing path's per-unit function, so a bad unit or
scenario is the same counted skip with its reason) and streams the records into a
`shards.ShardWriter` in a staging folder of its own (temporary name, fsync, SHA-256, rename;
more than one shard file if the group has more than `records_per_shard` records). No record
crosses a shuffle or waits in memory for others: a worker holds the events of one unit at a
time. Each group's tally (its shard files with count, size and SHA-256; skips by reason with
the first examples, scene mix, on-road waypoints, fallbacks) is one JSON line of a small text
file the pipeline writes. After the pipeline succeeds, the driver reads the tallies, renames the
groups' shard files into the output folder as scenes-00000.array_record, ... in group order,
merges the tallies in unit order and writes `manifest.json` last, atomically, in the format
`shards.preprocess` writes, so `ShardReader`, `read_manifest` and `format_summary` read it
unchanged and give the records in the same order (units in order, records of a unit in order).

Differences from `shards.preprocess`: shard files hold the records of whole groups, so their
record counts vary (a group with skips writes fewer, a group with more than
`records_per_shard` records writes more than one file); the summary says `runner`
('beam:DirectRunner'), and `workers` is the DirectRunner's `direct_num_workers` (0 for other
runners, which choose their own). Sources with fixed-size splits (`Source.split_size`: sumo,
whose networks are read in order until the split is full) and `max_scenarios` (the first N
scenes in unit order) are refused with a pointer to the default runner. Parallelism is at most
the number of groups: for few units with many scenarios each, pass a smaller `units_per_group`.

Failure. Any error of the pipeline or of the driver removes this run's shards and staging
folder and writes no manifest (as `preprocess` does); a killed run leaves no manifest, and the
next Beam run into the same folder removes its staging folder. Each DoFn attempt writes into a
fresh folder, so a retried or duplicated bundle never touches the files of the attempt whose
tally the pipeline committed.

Where it runs. ArrayRecord writes local paths, so every worker must see `--path` and `--output`
as the same file paths as the driver: the local disk for the DirectRunner (tested here, in
process and with multi_processing workers); an NFS or gcsfuse mount on the workers for
Dataflow, Flink or Spark, whose workers also need sdwrap installed (e.g. a container image with
it). Only the DirectRunner is tested.
"""

from __future__ import annotations

import json
import os
import shlex
import shutil
import time
import uuid
from collections.abc import Mapping, Sequence
from pathlib import Path
from types import SimpleNamespace
from typing import Any

from sdwrap.centrelines import CentrelineConfig
from sdwrap.data import pipeline, shard_writer, shards, sources
from sdwrap.scene import SceneConfig

INSTALL = "pip install -e '.[beam]'"
try:
    import apache_beam as beam
    from apache_beam.options.pipeline_options import DirectOptions, PipelineOptions, StandardOptions
except ImportError as error:  # the CLI shows this message instead of a traceback
    raise ImportError(
        f"--runner=beam needs Apache Beam, which is not installed ({error}): {INSTALL}"
    ) from error

__all__ = ["INSTALL", "PipelineFailed", "preprocess", "shard_groups"]

STAGING_PREFIX = ".beam-staging-"
UNITS = "units.json"
TALLIES = "tallies.jsonl"
DEFAULT_RUNNER = "multiprocessing"  # what the refusals point to: python -m sdwrap.data's default


class PipelineFailed(RuntimeError):
    """The Beam pipeline raised (a worker's error, which Beam reports as its type and message
    in a RuntimeError); the message names the output folder."""


def _group_units(units: Sequence[str], index: int, units_per_group: int) -> list[str]:
    """The units of shard group `index`: consecutive units, so group order is unit order."""
    return list(units[index * units_per_group : (index + 1) * units_per_group])


def shard_groups(units: Sequence[str], units_per_group: int) -> list[tuple[int, list[str]]]:
    """(group index, its units) for every group (`_group_units`)."""
    if units_per_group < 1:
        raise ValueError(f"units_per_group must be >= 1, got {units_per_group}")
    count = -(-len(units) // units_per_group)
    return [(g, _group_units(units, g, units_per_group)) for g in range(count)]


class _WriteGroup(beam.DoFn):
    """One shard group: its units converted in order, its records written to shard file(s) in
    a staging folder of this attempt; yields the group's tally as a JSON line."""

    def __init__(self, settings: Mapping[str, Any], staging: str, per_group: int, per_shard: int):
        self.settings, self.staging = dict(settings), staging
        self.units_per_group, self.records_per_shard = per_group, per_shard

    def setup(self) -> None:
        # The unit list is a staging file, read once per worker: in the pipeline graph, a
        # dataset's 250k paths would exceed what a runner such as Dataflow accepts.
        self.units = json.loads((Path(self.staging) / UNITS).read_text())

    def process(self, index: int):
        units = _group_units(self.units, index, self.units_per_group)
        # A fresh folder per attempt: a retry never writes into the files of another attempt.
        folder = Path(self.staging) / f"group-{index:06d}-{uuid.uuid4().hex[:8]}"
        # ShardWriter deletes this attempt's files if anything below raises.
        with shards.ShardWriter(folder, self.records_per_shard) as writer:
            tally = shard_writer._Tally(writer, sources.SkipCounter())
            for done, unit in enumerate(units, 1):
                for event in pipeline._run_task(("unit", unit, 0), self.settings):
                    tally.take(event)
                writer.progress = done / len(units)  # for the space a NoSpaceError names
            writer.close()
        yield json.dumps(
            {"group": index, "folder": folder.name, "shards": writer.shards, **tally.counts()}
        )


def _runner_and_workers(options: PipelineOptions) -> tuple[str, int]:
    """The runner's name and, for the DirectRunner, its worker count (others choose theirs)."""
    runner = options.view_as(StandardOptions).runner or "DirectRunner"
    name = runner if isinstance(runner, str) else type(runner).__name__
    if "Direct" not in name:
        return name, 0
    workers = options.view_as(DirectOptions).direct_num_workers
    return name, workers if workers else (os.cpu_count() or 1)  # 0: one per core


def _run_pipeline(options: PipelineOptions, groups: int, write: _WriteGroup, staging: Path) -> None:
    """Group indices -> reshuffle -> convert and write each group -> one text file of tallies."""
    with beam.Pipeline(options=options) as pipeline:  # runs and waits on leaving the block
        _ = (
            pipeline
            | "Groups" >> beam.Create(range(groups))
            # Create makes few bundles; a reshuffle lets the runner spread the groups.
            | "Distribute" >> beam.Reshuffle()
            | "ConvertAndWrite" >> beam.ParDo(write)
            | "Tallies"
            >> beam.io.WriteToText(
                str(staging / "tallies"),
                file_name_suffix=".jsonl",  # = TALLIES, with the two options below
                num_shards=1,
                shard_name_template="",
            )
        )


def _read_tallies(staging: Path, groups: list) -> list[dict]:
    """The committed tally of every group, in group order; an error names a missing group."""
    path = staging / TALLIES
    tallies: dict[int, dict] = {}
    for line in path.read_text().splitlines():
        tally = json.loads(line)
        tallies.setdefault(tally["group"], tally)
    missing = [g for g, _ in groups if g not in tallies]
    if missing:
        raise RuntimeError(f"{path}: the pipeline returned no tally for shard group(s) {missing}")
    return [tallies[g] for g, _ in groups]


def _gather(
    out: Path, staging: Path, groups: list, tallies: list, moved: list
) -> shard_writer._Tally:
    """Rename the groups' shards into `out` as one numbered sequence and merge their tallies,
    both in group order; `moved` lists the renamed files as it goes, for the caller's cleanup."""
    # `_Tally.manifest` reads the shard entries from `writer.shards`; nothing is written here.
    merged = shard_writer._Tally(SimpleNamespace(shards=[]), sources.SkipCounter())
    for (index, units), tally in zip(groups, tallies, strict=True):
        merged.absorb(tally, where=f"shard group {index} ({units[0]} .. {units[-1]})")
        for entry in tally["shards"]:
            name = f"{shards.SHARD_PREFIX}{len(merged.writer.shards):05d}{shards.SHARD_SUFFIX}"
            os.replace(staging / tally["folder"] / entry["file"], out / name)
            moved.append(out / name)
            merged.writer.shards.append({**entry, "file": name})
    return merged


def _remove_staging(out: Path) -> None:
    for folder in out.glob(f"{STAGING_PREFIX}*"):  # also what a killed run left
        shutil.rmtree(folder, ignore_errors=True)


def preprocess(
    source: str,
    path: str,
    output: str | Path,
    *,
    options: Mapping[str, Any] | None = None,
    scene_config: SceneConfig = SceneConfig(),
    centreline_config: CentrelineConfig = CentrelineConfig(),
    mix_config: shards.MixConfig = shards.MixConfig(),
    beam_options: str = "",
    units_per_group: int | None = None,
    records_per_shard: int = 1024,
    max_scenarios: int = 0,
    overwrite: bool = False,
    units: Sequence[str] | None = None,
) -> dict[str, Any]:
    """`shards.preprocess` as a Beam pipeline (see the module docstring); returns the manifest.

    Args:
      source, path, options, units, scene_config, centreline_config, mix_config, overwrite,
        records_per_shard: as for `shards.preprocess`.
      beam_options: Beam pipeline flags in one string (e.g. '--runner=DirectRunner
        --direct_num_workers=2 --direct_running_mode=multi_processing'); '': the DirectRunner.
      units_per_group: consecutive units per shard group (default `records_per_shard`: one
        shard per group when a unit has one scenario, as an Argoverse 2 folder has).
      max_scenarios: must be 0; the default runner takes the first N scenes.

    Raises:
      ValueError for a source with fixed-size splits, `max_scenarios`, or nothing usable;
      FileExistsError, `SourceNotAvailable` as `shards.preprocess`; `PipelineFailed` if the
      pipeline did (a full disk, say). On any error this run's shards are removed and no
      manifest is written.
    """
    started = time.time()
    options = dict(options or {})
    sources.check_available(source)
    if sources.SOURCES[source].split_size is not None:
        raise ValueError(
            f"source {source!r} has splits of a fixed size, read in unit order until full, "
            f"which the Beam runner's independent groups cannot stop at; use "
            f"--runner={DEFAULT_RUNNER}"
        )
    if max_scenarios:
        raise ValueError(
            f"--max_scenarios (the first {max_scenarios} scenes in unit order) is not supported "
            f"by the Beam runner; use --runner={DEFAULT_RUNNER}"
        )
    units = list(sources.list_units(source, path, **options) if units is None else units)
    per_group = units_per_group or records_per_shard
    groups = shard_groups(units, per_group)
    pipeline_options = PipelineOptions(shlex.split(beam_options))
    runner, workers = _runner_and_workers(pipeline_options)
    configs = (scene_config, centreline_config, mix_config)
    settings = pipeline._worker_settings(source, path, options, configs)
    out = Path(output)
    with shard_writer._removed_if_failed(out):
        manifest_path = shard_writer._prepare_output(out, overwrite)
        _remove_staging(out)
        staging = out / f"{STAGING_PREFIX}{uuid.uuid4().hex[:12]}"
        write = _WriteGroup(settings, str(staging), per_group, records_per_shard)
        moved: list[Path] = []
        try:
            staging.mkdir()
            (staging / UNITS).write_text(json.dumps(units))
            try:
                _run_pipeline(pipeline_options, len(groups), write, staging)
            except Exception as error:  # by the time the caller sees it, the cleanup is done
                raise PipelineFailed(
                    f"{out}: the Beam pipeline failed ({error}); no manifest was written and "
                    "this run's shards were removed"
                ) from error
            tally = _gather(out, staging, groups, _read_tallies(staging, groups), moved)
            manifest = tally.manifest(
                source=source, path=path, options=options, configs=configs, units=len(units),
                workers=workers, started=started, runner=f"beam:{runner}",
            )  # fmt: skip
            shard_writer._atomic_write_text(manifest_path, json.dumps(manifest, indent=1))
        except BaseException:
            for shard in moved:  # the manifest is not written: no shard of this run stays
                shard.unlink(missing_ok=True)
            raise
        finally:
            shutil.rmtree(staging, ignore_errors=True)
    return manifest
