"""A reader of Argoverse 1 motion-forecasting sequences (CSV) and city maps into `Scenario`s.

For users who have the paper's own dataset (Argoverse 1.1 forecasting and the argoverse-api map
files). No real Argoverse 1 data can be had in this project's environment: the reader is tested
on a small synthetic fixture written in the documented formats (tests/fixtures/av1/, a tiny
city "PIT" with a fork, a drivable-area raster and one sequence; see its README.md).

Sequence CSV (`<n>.csv`): columns TIMESTAMP [s], TRACK_ID, OBJECT_TYPE (AGENT, AV or OTHERS),
X, Y [m, city frame], CITY_NAME (PIT or MIA); one row per track and 10 Hz sweep, 50 sweeps in
the train and val splits (20 observed + 30 future), 20 in the test split (use num_future=0).
Sweeps become steps by rounding (TIMESTAMP - first TIMESTAMP) / 0.1 s (the sweep jitter is a
few ms); the window is the first num_history + num_future steps. The AGENT is the TV (agent
index 0), then the AV, then the OTHERS in order of first appearance. AGENT and AV are VEHICLE;
OTHERS have no class in Argoverse 1 and get `others_type` (default OTHER). Argoverse 1 records
no headings (`tracks_heading` is None).

The city map and its raster-to-polygons step are `sdwrap.data.av1_map`.

Bad input (a missing or truncated file, missing columns, tags or attributes, a map of another
city, positions spanning more than `sources.MAX_MAP_EXTENT_M`, which would crop a whole city
map) raises ValueError naming the file and the field. In `load_sequences` a sequence that is
well formed but cannot be used (fewer sweeps than the window, an AGENT not tracked for the whole
window) is skipped with its reason counted (`SequenceSkipped`).
"""

from __future__ import annotations

import csv
import dataclasses
import math
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from sdwrap.data.av1_map import CityMap, load_city_map
from sdwrap.data.plausibility import MAX_MAP_EXTENT_M
from sdwrap.data.recordings import ReadResult
from sdwrap.scene import AgentType, Scenario

DT_S = 0.1
CSV_COLUMNS = ("TIMESTAMP", "TRACK_ID", "OBJECT_TYPE", "X", "Y", "CITY_NAME")
OBJECT_TYPES = ("AGENT", "AV", "OTHERS")
SKIP_REASONS = ("too_few_timestamps", "agent_not_tracked_for_window")
_TIMESTAMP_SLACK_S = 0.03


class SequenceSkipped(ValueError):
    """A well-formed sequence that cannot give a scenario; `reason` is one of SKIP_REASONS."""

    def __init__(self, message: str, reason: str):
        super().__init__(message)
        self.reason = reason


# ----------------------------------------------------------------------------------------------
# Sequences.


@dataclasses.dataclass
class _Rows:
    timestamp: np.ndarray
    track_id: list[str]
    object_type: list[str]
    xy: np.ndarray
    city: str


def _read_csv(path: Path) -> _Rows:
    if not path.is_file():
        raise ValueError(f"{path}: no such sequence CSV file")
    try:
        with open(path, newline="") as file:
            lines = list(csv.reader(file))
    except (OSError, UnicodeDecodeError, csv.Error) as error:
        raise ValueError(f"{path}: not a readable CSV file ({error})") from error
    if not lines:
        raise ValueError(f"{path}: the file is empty (no header)")
    header = [h.strip() for h in lines[0]]
    missing = [c for c in CSV_COLUMNS if c not in header]
    if missing:
        raise ValueError(
            f"{path}: missing column(s) {', '.join(missing)}; an Argoverse 1 sequence needs "
            f"{', '.join(CSV_COLUMNS)}"
        )
    col = {c: header.index(c) for c in CSV_COLUMNS}
    body = [(n, row) for n, row in enumerate(lines[1:], start=2) if row]
    if not body:
        raise ValueError(f"{path}: the sequence has no rows")
    timestamp, xy, track_id, object_type, cities = [], [], [], [], set()
    for n, row in body:
        if len(row) != len(header):
            raise ValueError(
                f"{path}: line {n} has {len(row)} field(s), expected {len(header)} "
                "(a truncated file?)"
            )
        for name in ("TIMESTAMP", "X", "Y"):
            try:
                value = float(row[col[name]])
            except ValueError as error:
                raise ValueError(
                    f"{path}: line {n} column {name} is {row[col[name]]!r}, not a number"
                ) from error
            if not math.isfinite(value):
                raise ValueError(f"{path}: line {n} column {name} is not finite")
        kind = row[col["OBJECT_TYPE"]]
        if kind not in OBJECT_TYPES:
            raise ValueError(
                f"{path}: line {n} column OBJECT_TYPE is {kind!r}; expected one of "
                f"{', '.join(OBJECT_TYPES)}"
            )
        timestamp.append(float(row[col["TIMESTAMP"]]))
        xy.append((float(row[col["X"]]), float(row[col["Y"]])))
        track_id.append(row[col["TRACK_ID"]])
        object_type.append(kind)
        cities.add(row[col["CITY_NAME"]])
    if len(cities) != 1:
        raise ValueError(
            f"{path}: column CITY_NAME has several values: {', '.join(sorted(cities))}"
        )
    return _Rows(np.array(timestamp), track_id, object_type, np.array(xy), cities.pop())


def load_sequence(
    csv_path: str | Path,
    city_map: CityMap | str | Path,
    *,
    num_history: int = 20,
    num_future: int = 30,
    map_margin_m: float = 160.0,
    tolerance_m: float = 0.5,
    others_type: AgentType = AgentType.OTHER,
) -> Scenario:
    """Read one Argoverse 1 forecasting sequence into a world-frame `Scenario`.

    Args:
      csv_path: the sequence CSV (see the module docstring).
      city_map: the `CityMap` of the sequence's CITY_NAME, or the `map_files` folder to read it
        from (reading a real city map takes seconds: pass a `CityMap` for many sequences).
      num_history: history steps including the current one (20 observed sweeps).
      num_future: future steps after it (30; 0 for the test split).
      map_margin_m: lanes and drivable area are kept within this distance of the bounding box
        of all positions of the sequence.
      tolerance_m: boundary tolerance of the drivable polygons (`raster_to_polygons`).
      others_type: the `AgentType` of OTHERS tracks.

    Returns:
      `Scenario` with tracks (A, num_history + num_future, 2), the AGENT as TV at index 0,
      `agent_ids` the TRACK_IDs, no headings, the cropped lanes and drivable area.

    Raises:
      SequenceSkipped (a ValueError with a `reason`) for a well-formed sequence that has fewer
      sweeps than the window or whose AGENT is not tracked for all of it; ValueError naming the
      file and the field for any malformed input.
    """
    path = Path(csv_path)
    rows = _read_csv(path)
    if not isinstance(city_map, CityMap):
        city_map = load_city_map(city_map, rows.city)
    return _scenario(
        path,
        rows,
        city_map,
        num_history=num_history,
        num_future=num_future,
        map_margin_m=map_margin_m,
        tolerance_m=tolerance_m,
        others_type=others_type,
    )


def _scenario(
    path: Path,
    rows: _Rows,
    city_map: CityMap,
    *,
    num_history: int,
    num_future: int,
    map_margin_m: float = 160.0,
    tolerance_m: float = 0.5,
    others_type: AgentType = AgentType.OTHER,
) -> Scenario:
    if num_history < 1 or num_future < 0:
        raise ValueError(f"num_history={num_history}, num_future={num_future}: need >= 1, >= 0")
    if city_map.city != rows.city:
        raise ValueError(
            f"{path}: column CITY_NAME is {rows.city!r}, but the map is of {city_map.city!r} "
            f"({city_map.vector_map_path.name})"
        )

    offset_s = rows.timestamp - rows.timestamp.min()
    step = np.rint(offset_s / DT_S).astype(np.int64)
    worst = np.max(np.abs(offset_s - step * DT_S))
    if worst > _TIMESTAMP_SLACK_S:
        raise ValueError(
            f"{path}: column TIMESTAMP is not at 10 Hz (a value is {worst:.3f} s off the "
            "0.1 s grid)"
        )
    sweeps = np.unique(rows.timestamp)
    if len(np.unique(np.rint((sweeps - sweeps[0]) / DT_S))) != len(sweeps):
        raise ValueError(f"{path}: column TIMESTAMP has two sweeps within one 0.1 s step")
    T = num_history + num_future
    if step.max() + 1 < T:
        raise SequenceSkipped(
            f"{path}: {step.max() + 1} steps of 0.1 s, fewer than the window's {T} "
            f"(num_history={num_history}, num_future={num_future})",
            "too_few_timestamps",
        )

    agents = [t for t, k in zip(rows.track_id, rows.object_type, strict=True) if k == "AGENT"]
    if len(set(agents)) != 1:
        raise ValueError(
            f"{path}: column OBJECT_TYPE has AGENT rows of {len(set(agents))} tracks; expected 1"
        )
    kind_of: dict[str, str] = {}
    for t, k in zip(rows.track_id, rows.object_type, strict=True):
        if kind_of.setdefault(t, k) != k:
            raise ValueError(f"{path}: TRACK_ID {t} has rows of OBJECT_TYPE {kind_of[t]} and {k}")
    rank = {"AGENT": 0, "AV": 1, "OTHERS": 2}
    ids = sorted(dict.fromkeys(rows.track_id), key=lambda t: rank[kind_of[t]])
    index = {t: a for a, t in enumerate(ids)}

    A = len(ids)
    xy = np.zeros((A, T, 2))
    valid = np.zeros((A, T), bool)
    agent = np.array([index[t] for t in rows.track_id])
    inside = step < T
    keys = agent[inside] * T + step[inside]
    if len(np.unique(keys)) != len(keys):
        raise ValueError(f"{path}: a TRACK_ID has two rows at the same TIMESTAMP")
    xy[agent[inside], step[inside]] = rows.xy[inside]
    valid[agent[inside], step[inside]] = True
    if not valid[0].all():
        raise SequenceSkipped(
            f"{path}: the AGENT {ids[0]} has rows at {int(valid[0].sum())} of the {T} steps",
            "agent_not_tracked_for_window",
        )
    present = valid.any(axis=1)
    ids = [t for t, p in zip(ids, present, strict=True) if p]
    xy, valid = xy[present], valid[present]
    types = [int(AgentType.VEHICLE if kind_of[t] in ("AGENT", "AV") else others_type) for t in ids]

    points = xy[valid]
    span = points.max(0) - points.min(0)
    if not np.all(span <= MAX_MAP_EXTENT_M):  # the map crop below would cover a whole city
        raise ValueError(
            f"{path}: columns X, Y span {span[0]:.4g} m x {span[1]:.4g} m, more than "
            f"MAX_MAP_EXTENT_M = {MAX_MAP_EXTENT_M:g} m (an agent at an impossible position)"
        )
    bounds = (*(points.min(0) - map_margin_m), *(points.max(0) + map_margin_m))
    return Scenario(
        scenario_id=path.stem,
        tracks_xy=xy,
        tracks_valid=valid,
        agent_types=np.array(types, np.int32),
        tv_index=0,
        lanes=city_map.lanes_within(bounds),
        drivable_area=city_map.drivable_area_within(bounds, tolerance_m),
        num_history=num_history,
        dt_s=DT_S,
        tracks_heading=None,
        agent_ids=ids,
        source="av1",
    )


def load_sequences(
    csv_paths: Iterable[str | Path],
    map_dir: str | Path,
    *,
    num_history: int = 20,
    num_future: int = 30,
    max_scenarios: int | None = None,
    **kwargs,
) -> ReadResult:
    """Read many sequences, each city map once; unusable sequences are counted, not raised.

    Args:
      csv_paths: sequence CSV files, read in the given order.
      map_dir: the argoverse-api `map_files` folder.
      num_history, num_future: the window, as in `load_sequence`.
      max_scenarios: stop after this many scenarios (None: all); the rest count as
        `over_max_scenarios`.
      **kwargs: passed on to `load_sequence` (map_margin_m, tolerance_m, others_type).

    Returns:
      `ReadResult` with the scenarios and the count per reason (`SKIP_REASONS`).
    """
    maps: dict[str, CityMap] = {}
    scenarios: list[Scenario] = []
    skipped = dict.fromkeys((*SKIP_REASONS, "over_max_scenarios"), 0)
    for csv_path in csv_paths:
        if max_scenarios is not None and len(scenarios) >= max_scenarios:
            skipped["over_max_scenarios"] += 1
            continue
        path = Path(csv_path)
        rows = _read_csv(path)
        if rows.city not in maps:
            maps[rows.city] = load_city_map(map_dir, rows.city)
        try:
            scenarios.append(
                _scenario(
                    path,
                    rows,
                    maps[rows.city],
                    num_history=num_history,
                    num_future=num_future,
                    **kwargs,
                )
            )
        except SequenceSkipped as skip:
            skipped[skip.reason] += 1
    return ReadResult(scenarios=scenarios, skipped=skipped)
