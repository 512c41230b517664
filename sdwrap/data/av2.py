"""A minimal reader of Argoverse 2 motion-forecasting scenarios into `sdwrap.scene.Scenario`.

A scenario folder holds `scenario_<id>.parquet` (one row per track and timestep: 110 timesteps
at 10 Hz, the first 50 observed) and `log_map_archive_<id>.json` (the local vector map). Read
with pyarrow and json only; the av2-api package is not needed.

Time window: sdwrap uses the paper's Argoverse-1 setting of 2 s history and 3 s future, so the
window is the AV2 timesteps [50 - num_history, 50 + num_future), by default 30..79. The last
history step is AV2's last observed step, index 49, which becomes the scene's current step
(`Scenario.current_step`); AV2's native 5 s + 6 s is `num_history=50, num_future=60`. Every
track with at least one valid step in the window is kept; the TV is the scenario's
`focal_track_id`.

Agents: AV2 `object_type` maps to `AgentType` as vehicle, bus -> VEHICLE; pedestrian ->
PEDESTRIAN; cyclist, motorcyclist -> CYCLIST; everything else (riderless_bicycle, static,
background, construction, unknown) -> OTHER. Headings are the recorded `heading` column (NaN
where a track has no row).

Map: lane segments of lane_type VEHICLE and BUS are kept and BIKE lanes dropped (the TV is a
vehicle; a bus lane is drivable for lane following). Links (successors, predecessors, left and
right neighbours) to dropped or absent lanes are removed. A lane's width is the mean, over its
centreline vertices, of the distance to the left plus the distance to the right boundary. The
drivable area is the union (`shapely.unary_union`) of the `drivable_areas` polygons (made valid
first). Heights (z) are ignored.

Bad input (missing files, an unreadable or truncated parquet, missing columns or map fields,
a non-finite map coordinate, a link that is not a list of ids, a lane or boundary longer than
`sources.MAX_LANE_LENGTH_M`, a track with two rows at one timestep) raises ValueError naming the
file and the field.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import shapely

from sdwrap.data.recordings import lane_width_m, midline_xy, polyline_length_m
from sdwrap.data.sources import MAX_LANE_LENGTH_M
from sdwrap.scene import AgentType, Lane, Scenario

AV2_NUM_OBSERVED = 50
AV2_DT_S = 0.1
KEPT_LANE_TYPES = ("VEHICLE", "BUS")
OBJECT_TYPES = {
    "vehicle": AgentType.VEHICLE,
    "bus": AgentType.VEHICLE,
    "pedestrian": AgentType.PEDESTRIAN,
    "cyclist": AgentType.CYCLIST,
    "motorcyclist": AgentType.CYCLIST,
}
TRACK_COLUMNS = (
    "track_id",
    "object_type",
    "timestep",
    "position_x",
    "position_y",
    "heading",
    "focal_track_id",
)


def find_file(folder: Path, pattern: str, what: str) -> Path:
    matches = sorted(folder.glob(pattern))
    preferred = [p for p in matches if folder.name in p.name]
    if len(preferred) == 1:
        return preferred[0]
    if len(matches) != 1:
        found = "none" if not matches else ", ".join(p.name for p in matches)
        raise ValueError(
            f"{folder}: expected exactly one {what} file matching {pattern!r}, found {found}"
        )
    return matches[0]


def _read_tracks(path: Path) -> dict[str, np.ndarray]:
    try:
        schema = pq.read_schema(path)
    except (pa.ArrowException, OSError) as error:
        raise ValueError(f"{path}: not a readable parquet file ({error})") from error
    missing = [c for c in TRACK_COLUMNS if c not in schema.names]
    if missing:
        raise ValueError(
            f"{path}: missing column(s) {', '.join(missing)}; an AV2 scenario needs "
            f"{', '.join(TRACK_COLUMNS)}"
        )
    try:
        table = pq.read_table(path, columns=list(TRACK_COLUMNS))
    except (pa.ArrowException, OSError) as error:
        raise ValueError(f"{path}: not a readable parquet file ({error})") from error
    columns = {}
    for name in TRACK_COLUMNS:
        column = table.column(name)
        if column.null_count:
            raise ValueError(f"{path}: column {name} has {column.null_count} null value(s)")
        columns[name] = column.to_numpy(zero_copy_only=False)
    for name in ("position_x", "position_y", "heading"):
        try:
            columns[name] = columns[name].astype(np.float64)
        except (TypeError, ValueError) as error:
            raise ValueError(f"{path}: column {name} is not numeric") from error
    try:
        columns["timestep"] = columns["timestep"].astype(np.int64)
    except (TypeError, ValueError) as error:
        raise ValueError(f"{path}: column timestep is not an integer column") from error
    if len(columns["timestep"]) == 0:
        raise ValueError(f"{path}: the scenario has no rows")
    _, track = np.unique(columns["track_id"].astype(str), return_inverse=True)
    order = np.lexsort((columns["timestep"], track))
    same = (np.diff(track[order]) == 0) & (np.diff(columns["timestep"][order]) == 0)
    if same.any():
        row = order[np.flatnonzero(same)[0]]
        raise ValueError(
            f"{path}: track {columns['track_id'][row]} has two rows at timestep "
            f"{columns['timestep'][row]} (columns track_id, timestep)"
        )
    return columns


def _xy(points, path: Path, field: str) -> np.ndarray:
    try:
        xy = np.array([[float(p["x"]), float(p["y"])] for p in points], np.float64)
    except (KeyError, TypeError, ValueError) as error:
        raise ValueError(f"{path}: {field} must be a list of {{x, y, z}} points") from error
    if xy.ndim != 2 or len(xy) < 2:
        raise ValueError(f"{path}: {field} has {len(xy)} point(s); at least 2 are needed")
    if not np.isfinite(xy).all():
        raise ValueError(f"{path}: {field} has a coordinate that is not finite")
    return xy


def _lane_xy(points, path: Path, field: str) -> np.ndarray:
    """`_xy` of a lane polyline, refused beyond `MAX_LANE_LENGTH_M` (it is resampled at 1 m)."""
    xy = _xy(points, path, field)
    length = polyline_length_m(xy)
    if length > MAX_LANE_LENGTH_M:
        raise ValueError(
            f"{path}: {field} is {length:.4g} m long, more than MAX_LANE_LENGTH_M = "
            f"{MAX_LANE_LENGTH_M:g} m (an outlier vertex?)"
        )
    return xy


def _field(record: dict, key: str, path: Path, where: str):
    if not isinstance(record, dict):
        raise ValueError(f"{path}: {where} is a {type(record).__name__}, not a JSON object")
    if key not in record:
        raise ValueError(f"{path}: {where} has no field {key!r}")
    return record[key]


def read_map(
    path: Path, *, centreline_from_boundaries: bool = False
) -> tuple[dict[str, Lane], shapely.Geometry]:
    """Lanes and drivable area of a log map archive JSON.

    centreline_from_boundaries: where a lane segment has no `centerline` (sensor-log maps), use
    the midline of its boundaries; otherwise a missing `centerline` is an error.
    """
    try:
        with open(path) as file:
            archive = json.load(file)
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise ValueError(f"{path}: not a readable JSON map archive ({error})") from error
    if not isinstance(archive, dict):
        raise ValueError(f"{path}: the map archive is not a JSON object")
    segments = _field(archive, "lane_segments", path, "the map archive")
    areas = _field(archive, "drivable_areas", path, "the map archive")
    if not isinstance(segments, dict) or not isinstance(areas, dict):
        raise ValueError(f"{path}: lane_segments and drivable_areas must be JSON objects")

    kept = {}
    for key, segment in segments.items():
        where = f"lane_segments[{key}]"
        lane_type = _field(segment, "lane_type", path, where)
        if lane_type in KEPT_LANE_TYPES:
            kept[str(_field(segment, "id", path, where))] = (where, segment)

    def links(ids, field: str) -> tuple[str, ...]:
        if ids is None:
            return ()
        if not isinstance(ids, list) or not all(isinstance(i, int | str) for i in ids):
            raise ValueError(f"{path}: {field} is {ids!r:.80}, not a list of lane ids")
        return tuple(str(i) for i in ids if str(i) in kept)

    def neighbour(lane_id, field: str) -> str | None:
        if lane_id is not None and not isinstance(lane_id, int | str):
            raise ValueError(f"{path}: {field} is {lane_id!r:.80}, not a lane id")
        return str(lane_id) if lane_id is not None and str(lane_id) in kept else None

    lanes = {}
    for lane_id, (where, segment) in kept.items():
        left = _lane_xy(
            _field(segment, "left_lane_boundary", path, where), path, f"{where}.left_lane_boundary"
        )
        right = _lane_xy(
            _field(segment, "right_lane_boundary", path, where),
            path,
            f"{where}.right_lane_boundary",
        )
        if centreline_from_boundaries and "centerline" not in segment:
            centre = midline_xy(left, right)
        else:
            field = _field(segment, "centerline", path, where)
            centre = _lane_xy(field, path, f"{where}.centerline")
        lanes[lane_id] = Lane(
            lane_id=lane_id,
            centreline_xy=centre,
            successors=links(_field(segment, "successors", path, where), f"{where}.successors"),
            predecessors=links(
                _field(segment, "predecessors", path, where), f"{where}.predecessors"
            ),
            left_neighbour=neighbour(segment.get("left_neighbor_id"), f"{where}.left_neighbor_id"),
            right_neighbour=neighbour(
                segment.get("right_neighbor_id"), f"{where}.right_neighbor_id"
            ),
            width_m=lane_width_m(centre, left, right),
            is_intersection=bool(_field(segment, "is_intersection", path, where)),
        )

    polygons = []
    for key, area in areas.items():
        where = f"drivable_areas[{key}]"
        ring = _xy(_field(area, "area_boundary", path, where), path, f"{where}.area_boundary")
        if len(ring) < 3:
            raise ValueError(f"{path}: {where}.area_boundary has fewer than 3 points")
        polygons.append(shapely.make_valid(shapely.Polygon(ring)))
    drivable = shapely.unary_union(polygons) if polygons else shapely.Polygon()
    return lanes, drivable


def load_scenario(
    scenario_dir: str | Path, *, num_history: int = 20, num_future: int = 30
) -> Scenario:
    """Read one AV2 motion-forecasting scenario folder into a world-frame `Scenario`.

    Args:
      scenario_dir: folder with `scenario_<id>.parquet` and `log_map_archive_<id>.json`.
      num_history: history steps including the current one, ending at AV2 step 49 (<= 50).
      num_future: future steps after it, from AV2 step 50 (<= 60 for 110 timesteps).

    Returns:
      `Scenario` with tracks (A, num_history + num_future, 2) over AV2 timesteps
      [50 - num_history, 50 + num_future), the focal track as TV, VEHICLE and BUS lanes, the
      union of the drivable areas, recorded headings, `agent_ids` the AV2 track ids.

    Raises:
      ValueError naming the file and the field for missing files, unreadable parquet or JSON,
      missing columns or map fields, and a window that the scenario does not cover.
    """
    folder = Path(scenario_dir)
    if not folder.is_dir():
        raise ValueError(f"{folder}: not a scenario folder (does not exist or is not a folder)")
    if not 0 < num_history <= AV2_NUM_OBSERVED:
        raise ValueError(f"num_history={num_history}: must be in 1..{AV2_NUM_OBSERVED}")
    if num_future < 0:
        raise ValueError(f"num_future={num_future}: must be >= 0")
    parquet_path = find_file(folder, "scenario_*.parquet", "scenario parquet")
    map_path = find_file(folder, "log_map_archive_*.json", "map archive JSON")
    columns = _read_tracks(parquet_path)
    lanes, drivable = read_map(map_path)

    focal = np.unique(columns["focal_track_id"])
    if len(focal) != 1:
        raise ValueError(f"{parquet_path}: column focal_track_id has {len(focal)} distinct values")
    first = AV2_NUM_OBSERVED - num_history
    stop = AV2_NUM_OBSERVED + num_future
    last_step = int(columns["timestep"].max())
    if last_step < stop - 1:
        raise ValueError(
            f"{parquet_path}: column timestep ends at {last_step}; the window {first}..{stop - 1} "
            f"(num_future={num_future}) needs timesteps up to {stop - 1}"
        )
    in_window = (columns["timestep"] >= first) & (columns["timestep"] < stop)
    track_ids = columns["track_id"].astype(str)
    ids = list(dict.fromkeys(track_ids[in_window]))  # order of first appearance
    focal_id = str(focal[0])
    if focal_id not in ids:
        raise ValueError(f"{parquet_path}: focal_track_id {focal_id} has no rows in the window")
    index = {track: a for a, track in enumerate(ids)}

    A, T = len(ids), num_history + num_future
    xy = np.zeros((A, T, 2))
    valid = np.zeros((A, T), bool)
    heading = np.full((A, T), np.nan)
    agent_types = np.full(A, int(AgentType.OTHER), np.int32)
    rows = np.flatnonzero(in_window)
    a = np.array([index[t] for t in track_ids[rows]], np.int64)
    t = columns["timestep"][rows] - first
    xy[a, t, 0] = columns["position_x"][rows]
    xy[a, t, 1] = columns["position_y"][rows]
    heading[a, t] = columns["heading"][rows]
    valid[a, t] = True
    object_types = columns["object_type"].astype(str)
    for row, agent in zip(rows, a, strict=True):
        agent_types[agent] = int(OBJECT_TYPES.get(object_types[row], AgentType.OTHER))
    tv = index[focal_id]
    if not valid[tv, num_history - 1]:
        raise ValueError(
            f"{parquet_path}: focal track {focal_id} has no row at timestep "
            f"{AV2_NUM_OBSERVED - 1}, the current step"
        )
    bad = valid & ~(np.isfinite(xy).all(-1))
    if bad.any():
        agent, step = np.argwhere(bad)[0]
        raise ValueError(
            f"{parquet_path}: position_x/position_y of track {ids[agent]} at timestep "
            f"{first + step} is not finite"
        )
    return Scenario(
        scenario_id=parquet_path.stem.removeprefix("scenario_"),
        tracks_xy=xy,
        tracks_valid=valid,
        agent_types=agent_types,
        tv_index=tv,
        lanes=lanes,
        drivable_area=drivable,
        num_history=num_history,
        dt_s=AV2_DT_S,
        tracks_heading=heading,
        agent_ids=ids,
        source="av2",
    )
