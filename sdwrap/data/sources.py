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
imported here too.
"""

from __future__ import annotations

import dataclasses
import functools
import importlib
import json
from collections.abc import Callable, Iterable, Iterator, Mapping
from pathlib import Path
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


@dataclasses.dataclass(frozen=True)
class Source:
    """A registered dataset.

    units: (path, options) -> the work units (paths as str), in a fixed order.
    load: (path, unit, options) -> `ReadResult`.
    plausible_only: skip the scenarios that fail `implausible` (the readers of recorded data
      files; not the simulated sumo data, nor scenarios built in code).
    unit_hint: what one unit looks like on disk, for the error when a path holds none.
    split_size: options -> the number of scenes of the split they name, for a generated source
      whose splits have a fixed size (sumo): its units are read in order until it has that
      many; None for a dataset of files, read whole.
    cache_key: options -> what a generated source's scenes depend on besides its units (the
      generator's config and version), for the key of the shard cache; None: nothing.
    needs_path: False for a source that reads no files (sumo).
    """

    name: str
    description: str
    units: Callable[[str, Mapping[str, Any]], list[str]]
    load: Callable[[str, str, Mapping[str, Any]], ReadResult | Iterable[Scenario]]
    plausible_only: bool = False
    unit_hint: str = ""
    split_size: Callable[[Mapping[str, Any]], int] | None = None
    cache_key: Callable[[Mapping[str, Any]], Any] | None = None
    needs_path: bool = True


# ----------------------------------------------------------------------------------------------
# Lazily imported readers.


def _reader(source: str, module: str, *functions: str) -> Callable:
    """The first of `functions` in `sdwrap.data.<module>`, or `SourceNotAvailable`."""
    qualified = f"sdwrap.data.{module}"
    try:
        mod = importlib.import_module(qualified)
    except ModuleNotFoundError as error:
        if error.name == qualified:
            raise SourceNotAvailable(
                f"source {source!r} is not available yet: {qualified} (sdwrap/data/{module}.py) "
                "does not exist"
            ) from None
        raise SourceNotAvailable(
            f"source {source!r} is not available: {qualified} needs the missing package "
            f"{error.name!r}"
        ) from error
    for name in functions:
        function = getattr(mod, name, None)
        if callable(function):
            return function
    raise SourceNotAvailable(
        f"source {source!r} is not available yet: {qualified} has no function "
        f"{' or '.join(functions)}"
    )


_LAZY_ENTRY_POINTS = {
    "sumo": ("sumo", ("load_network",)),
    "commonroad": ("commonroad", ("load_scenarios",)),
    "av1": ("av1", ("load_sequence",)),
    "av2_sensor": ("av2_sensor", ("load_log",)),
}


def _entry_point(source: str) -> Callable:
    module, functions = _LAZY_ENTRY_POINTS[source]
    return _reader(source, module, *functions)


# ----------------------------------------------------------------------------------------------
# Units of each source.


def _existing(path: str) -> Path:
    folder = Path(path)
    if not folder.exists():
        raise FileNotFoundError(f"{folder}: does not exist")
    return folder


def _av2_units(path: str, options: Mapping[str, Any]) -> list[str]:
    """One scenario folder, or every sub-folder of a directory (broken ones become skips)."""
    del options
    folder = _existing(path)
    if not folder.is_dir():
        raise NotADirectoryError(f"{folder}: an av2 path must be a directory")
    if any(folder.glob("scenario_*.parquet")):
        return [str(folder)]
    return [str(d) for d in sorted(folder.iterdir()) if d.is_dir()]


def _av2_load(path: str, unit: str, options: Mapping[str, Any]) -> ReadResult:
    del path
    from sdwrap.data.av2 import load_scenario

    kwargs = {k: int(options[k]) for k in ("num_history", "num_future") if k in options}
    return ReadResult([load_scenario(unit, **kwargs)])


def _files(path: str, suffix: str) -> list[str]:
    folder = _existing(path)
    if folder.is_file():
        return [str(folder)]
    return [str(p) for p in sorted(folder.rglob(f"*{suffix}")) if p.is_file()]


def _commonroad_units(path: str, options: Mapping[str, Any]) -> list[str]:
    del options
    return _files(path, ".xml")


def _av1_map_dir(path: str, options: Mapping[str, Any]) -> Path:
    if options.get("map_dir"):
        return Path(options["map_dir"])
    folder = Path(path) if Path(path).is_dir() else Path(path).parent
    for candidate in (folder / "map_files", folder.parent / "map_files"):
        if candidate.is_dir():
            return candidate
    raise FileNotFoundError(
        f"source 'av1': no map_files folder in or next to {path}; pass --option=map_dir=DIR "
        "(the argoverse-api map_files folder)"
    )


def _av1_units(path: str, options: Mapping[str, Any]) -> list[str]:
    _av1_map_dir(path, options)
    return _files(path, ".csv")


def _csv_city(path: str) -> str:
    """CITY_NAME of the first row of an Argoverse 1 sequence CSV."""
    try:
        with open(path) as file:
            header = file.readline().strip().split(",")
            first = file.readline().strip().split(",")
        return first[header.index("CITY_NAME")].strip()
    except (OSError, UnicodeDecodeError, ValueError, IndexError) as error:
        raise ValueError(f"{path}: no CITY_NAME in the first row ({error!r})") from None


@functools.lru_cache(maxsize=4)
def _av1_city_map(map_dir: str, city: str):
    from sdwrap.data.av1_map import load_city_map

    return load_city_map(map_dir, city)


def _av1_load(path: str, unit: str, options: Mapping[str, Any]):
    load_sequence = _entry_point("av1")
    city_map = _av1_city_map(str(_av1_map_dir(path, options)), _csv_city(unit))
    kwargs = {k: v for k, v in options.items() if k != "map_dir"}
    return ReadResult([load_sequence(unit, city_map, **kwargs)])  # one window per CSV


def _av2_sensor_units(path: str, options: Mapping[str, Any]) -> list[str]:
    """One log directory (with a city_SE3_egovehicle.feather), or every log below `path`."""
    del options
    folder = _existing(path)
    if (folder / "city_SE3_egovehicle.feather").exists():
        return [str(folder)]
    return [str(d) for d in sorted(folder.iterdir()) if d.is_dir()]


def _lazy_load(source: str) -> Callable:
    """A `Source.load` calling the lazily imported entry point of `source` on the unit."""

    def load(path: str, unit: str, options: Mapping[str, Any]):
        del path
        return _entry_point(source)(unit, **dict(options))

    load.__name__ = f"_{source}_load"
    return load


def _sumo(function: str) -> Callable:
    """`sdwrap.data.sumo.<function>(options)`, imported when the source is first used."""

    def call(*args):
        _entry_point("sumo")  # SourceNotAvailable if the module is missing
        from sdwrap.data import sumo

        return getattr(sumo, function)(args[-1])

    call.__name__ = f"_sumo_{function}"
    return call


SOURCES: dict[str, Source] = {
    s.name: s
    for s in (
        Source(
            "av2",
            "Argoverse 2 motion-forecasting scenario folders",
            _av2_units,
            _av2_load,
            plausible_only=True,
            unit_hint="a folder with scenario_<id>.parquet and log_map_archive_<id>.json",
        ),
        Source(
            "sumo",
            "SUMO-simulated default dataset (no path; simulated on first use)",
            _sumo("network_units"),
            _lazy_load("sumo"),
            unit_hint="a simulated network, <split>/<index>; is the split empty?",
            split_size=_sumo("split_size"),
            cache_key=_sumo("cache_key"),
            needs_path=False,
        ),
        Source(
            "commonroad",
            "CommonRoad scenario XML files",
            _commonroad_units,
            _lazy_load("commonroad"),
            plausible_only=True,
            unit_hint="a CommonRoad scenario file, <name>.xml",
        ),
        Source(
            "av1",
            "Argoverse 1 forecasting CSV files",
            _av1_units,
            _av1_load,
            plausible_only=True,
            unit_hint="a sequence file, <id>.csv, with the argoverse-api map_files folder beside",
        ),
        Source(
            "av2_sensor",
            "Argoverse 2 sensor logs",
            _av2_sensor_units,
            _lazy_load("av2_sensor"),
            plausible_only=True,
            unit_hint=(
                "a log folder with city_SE3_egovehicle.feather, annotations.feather and "
                "map/log_map_archive_*.json"
            ),
        ),
    )
}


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
    if _get(source).name in _LAZY_ENTRY_POINTS:
        _entry_point(source)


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
