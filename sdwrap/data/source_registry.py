"""The registered sources: each one's units, how one unit is read, and what it may skip.

`sdwrap.data.sources` is the API over this table (`iter_scenarios`, `list_units`, `load_unit`);
its docstring says what each source's path and options are. Readers are imported when their
source is first used, so a missing module or package is `SourceNotAvailable` for that source
alone.
"""

from __future__ import annotations

import dataclasses
import functools
import importlib
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Any

from sdwrap.data.reading import ReadResult, SourceNotAvailable
from sdwrap.scene import Scenario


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
    path_option: the reader option a PATH sets for such a source (sumo: its preset), None for
      a source whose PATH is where its files are.
    default_path: () -> the PATH that an empty one stands for (sumo: its default preset), so
      that 'sumo:' and 'sumo:<that preset>' are one dataset with one cache; None: no default.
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
    path_option: str | None = None
    default_path: Callable[[], str] | None = None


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


def import_reader(source: str) -> None:
    """Import a lazily imported source's reader now (`SourceNotAvailable` if it cannot be)."""
    if source in _LAZY_ENTRY_POINTS:
        _entry_point(source)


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


def _sumo_default_preset() -> str:
    _entry_point("sumo")
    from sdwrap.data import sumo

    return sumo.DEFAULT_PRESET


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
            "SUMO-simulated default dataset (simulated on first use; no path, or a preset: "
            "city, the default, or free_flow)",
            _sumo("network_units"),
            _lazy_load("sumo"),
            unit_hint="a simulated network, <split>/<index>; is the split empty?",
            split_size=_sumo("split_size"),
            cache_key=_sumo("cache_key"),
            needs_path=False,
            path_option="preset",
            default_path=_sumo_default_preset,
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
