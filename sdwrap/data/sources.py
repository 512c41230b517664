"""One registry from a dataset name to a stream of `sdwrap.scene.Scenario`s.

Switching dataset is one flag: every consumer (preprocessing into shards, `sdwrap.data.show`,
evaluation) calls `iter_scenarios(source, path, **options)`.

Sources and what `path` is:
  av2         a directory of Argoverse 2 motion-forecasting scenario folders, or one folder
              (`sdwrap.data.av2.load_scenario`; options: num_history, num_future).
  sumo        the SUMO-simulated default dataset; no path (''). Options: split (default
              'train') and any `SumoConfig` field, e.g. seed, num_train. Its units are the
              networks of the split, each simulated when read (`sdwrap.data.sumo.load_network`);
              a split has exactly `SumoConfig.size(split)` scenes (`Source.split_size`).
  commonroad  a CommonRoad scenario XML file or a directory of them
              (`sdwrap.data.commonroad.load_scenarios(xml_path) -> ReadResult`).
  av1         an Argoverse 1 forecasting CSV file or a directory of them (searched
              recursively; `sdwrap.data.av1.load_sequence(csv_path, city_map)`; options:
              map_dir, the argoverse-api `map_files` folder, by default `map_files` in or next
              to the path; each city map is read once per process), and load_sequence's
              options (num_history, num_future, map_margin_m, tolerance_m).
  av2_sensor  an Argoverse 2 sensor log directory, or a directory of logs
              (`sdwrap.data.av2_sensor.load_log(log_dir) -> ReadResult`).

The readers of sumo, commonroad, av1 and av2_sensor are imported lazily when the source is
first used; if the module or its entry point is missing, `SourceNotAvailable` says so.

Work units: a source lists its units (one scenario folder, XML file, CSV file, log or
simulated network) and loads each separately, so `sdwrap.data.shards.preprocess` can hand
units to worker processes.
A reader that raises `ValueError` for a unit makes it a counted and logged skip (`SkipCounter`),
never a silent drop; skips a reader reports itself (a `ReadResult`'s `skipped`) are counted too.
Any other exception of one unit (a shapely `GEOSException`, a `TypeError` on a malformed field,
an `OverflowError`) is also a counted skip, under `UNEXPECTED_ERROR`, with the exception type,
message and the line that raised it, so that one bad file never ends a run and a bug of sdwrap
still shows up in the summary. Only `SourceNotAvailable` (a missing reader) propagates.

The reader contract (`ReadResult`, `SkipCounter`, the skip reasons) is `sdwrap.data.reading`;
the plausibility checks and their limits are `sdwrap.data.plausibility`. Their names are
imported here too. The table of sources itself (each one's units and reader) is
`sdwrap.data.source_registry`.
"""

from __future__ import annotations

import json
from collections.abc import Iterator, Mapping
from typing import Any

from sdwrap.data.plausibility import (
    IMPLAUSIBLE,
    MAX_LANE_LENGTH_M,
    MAX_MAP_EXTENT_M,
    MAX_SPEED_MPS,
    MAX_TIME_STEPS,
    MAX_TV_DRIVABLE_DISTANCE_M,
    implausible,
)
from sdwrap.data.reading import (
    READ_ERROR,
    UNEXPECTED_ERROR,
    ReadResult,
    SkipCounter,
    SourceNotAvailable,
    describe_error,
)
from sdwrap.data.source_registry import SOURCES, Source, import_reader
from sdwrap.scene import Scenario

__all__ = [
    "IMPLAUSIBLE",
    "MAX_LANE_LENGTH_M",
    "MAX_MAP_EXTENT_M",
    "MAX_SPEED_MPS",
    "MAX_TIME_STEPS",
    "MAX_TV_DRIVABLE_DISTANCE_M",
    "READ_ERROR",
    "UNEXPECTED_ERROR",
    "ReadResult",
    "SOURCES",
    "ScenarioStream",
    "SkipCounter",
    "Source",
    "SourceNotAvailable",
    "check_available",
    "describe_error",
    "describe_sources",
    "implausible",
    "iter_scenarios",
    "list_units",
    "load_unit",
    "parse_option",
    "source_names",
]


def source_names() -> tuple[str, ...]:
    return tuple(SOURCES)


def describe_sources() -> str:
    """'av2 (Argoverse 2 motion-forecasting scenario folders), sumo (...), ...', for --help."""
    return ", ".join(f"{s.name} ({s.description})" for s in SOURCES.values())


def _get(source: str) -> Source:
    if source not in SOURCES:
        raise ValueError(f"unknown source {source!r}; choose from {', '.join(SOURCES)}")
    return SOURCES[source]


def check_available(source: str) -> None:
    """Raise `SourceNotAvailable` now if the source's reader cannot be imported."""
    import_reader(_get(source).name)


def path_options(source: str, path: str) -> dict[str, str]:
    """The reader options a PATH sets: {'preset': path} for sumo (`Source.path_option`), none
    for a source that reads its files from PATH."""
    option = _get(source).path_option
    return {option: path} if option and path else {}


def list_units(source: str, path: str, **options) -> list[str]:
    """The work units of `path` for `source`, in a fixed (sorted) order."""
    src = _get(source)
    if not path and src.needs_path:
        raise ValueError(f"source {source!r} needs a path")
    units = src.units(path or "", options)
    if not units:
        raise ValueError(
            f"no {source} input found in {path}: one {source} unit is {src.unit_hint or 'missing'}"
            f" (is --source right? the sources: {', '.join(SOURCES)})"
        )
    return units


def load_unit(
    source: str, path: str, unit: str, skips: SkipCounter, **options
) -> Iterator[Scenario]:
    """Stream the scenarios of one unit of dataset `path` (a unit of `list_units`).

    A `ValueError` of the reader ends the unit and is counted in `skips` under the error's
    `reason` attribute if it has one (e.g. av1's `SequenceSkipped`), else `READ_ERROR`
    (scenarios it yielded before stay); any other exception ends the unit the same way, counted
    as `UNEXPECTED_ERROR` with its type, message and line (`SourceNotAvailable` propagates).
    The reader returns a `ReadResult` (anything else is such an error, naming the contract); the
    skips it reports (`ReadResult.skipped`, counts by reason) are counted under its reasons;
    for a `plausible_only` source, a scenario `implausible` rejects is counted as `IMPLAUSIBLE`
    and not yielded.
    """
    src = _get(source)
    try:
        result = src.load(path, unit, options)
        if not isinstance(result, ReadResult):
            raise TypeError(
                f"the {source} reader returned a {type(result).__name__}, not a ReadResult"
            )
        for reason, count in result.skipped.items():
            skips.add(str(reason), unit, count=int(count))
        for scenario in result.scenarios:
            problem = implausible(scenario) if src.plausible_only else ""
            if problem:
                skips.add(IMPLAUSIBLE, f"{unit} (scenario {scenario.scenario_id})", problem)
                continue
            yield scenario
    except SourceNotAvailable:
        raise
    except ValueError as error:
        skips.add(getattr(error, "reason", None) or READ_ERROR, unit, str(error))
    except Exception as error:  # one bad unit must not end the run; counted with its reason
        skips.add(UNEXPECTED_ERROR, unit, describe_error(error))


class ScenarioStream(Iterator[Scenario]):
    """The iterator `iter_scenarios` returns; `skips` fills in while it is consumed."""

    def __init__(self, source: str, path: str, skips: SkipCounter, options: Mapping[str, Any]):
        self.source, self.path, self.skips = source, path, skips
        self.units = list_units(source, path, **options)
        self._options = dict(options)
        self._iterator = self._generate()

    def _generate(self) -> Iterator[Scenario]:
        src = _get(self.source)
        size = src.split_size(self._options) if src.split_size else None
        count = 0
        for unit in self.units:
            if size is not None and count >= size:
                return
            for scenario in load_unit(self.source, self.path, unit, self.skips, **self._options):
                if size is not None and count >= size:
                    return
                count += 1
                yield scenario

    def __next__(self) -> Scenario:
        return next(self._iterator)


def iter_scenarios(
    source: str, path: str, skips: SkipCounter | None = None, **options
) -> ScenarioStream:
    """Stream the scenarios of a dataset.

    Args:
      source: a name of `SOURCES` (av2, sumo, commonroad, av1, av2_sensor).
      path: what the source reads (see the module docstring).
      skips: counter to add skips to (default: a new one, the stream's `skips`).
      **options: passed to the source's reader (e.g. num_history=20 for av2, split='val' for
        sumo).

    Returns:
      A `ScenarioStream`: iterate it for `Scenario`s; `.skips` counts the units its reader
      rejected (`ValueError`), by reason, and `.units` lists the work units.

    Raises:
      ValueError for an unknown source, FileNotFoundError for a missing path,
      `SourceNotAvailable` if the source's reader is missing (raised here, not on iteration).
    """
    check_available(source)
    return ScenarioStream(source, path, SkipCounter() if skips is None else skips, options)


def parse_option(text: str) -> tuple[str, Any]:
    """'key=value' -> (key, value), the value parsed as JSON where it can be ('20' -> 20)."""
    key, sep, value = text.partition("=")
    if not sep or not key:
        raise ValueError(f"option {text!r}: expected KEY=VALUE")
    try:
        return key.strip(), json.loads(value)
    except json.JSONDecodeError:
        return key.strip(), value
