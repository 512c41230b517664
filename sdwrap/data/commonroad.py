"""A reader of CommonRoad 2020a scenario XML files into windowed `sdwrap.scene.Scenario`s.

What is read (with `xml.etree.ElementTree`; the `commonroad-io` package is not needed):
- `commonRoad@timeStepSize` [s] and `commonRoad@benchmarkID` (the scenario id prefix).
- `lanelet` elements: `leftBound` / `rightBound` point lists (both in driving direction),
  `successor` / `predecessor` refs, `adjacentLeft` / `adjacentRight` with `drivingDir`, and
  `laneletType`. Lanelets in the `successors*` lists of an `intersection`'s incomings are marked
  `is_intersection`.
- `dynamicObstacle` elements: `type`, and the `initialState` plus the `trajectory` states with
  `time/exact` (steps), `position/point`, `orientation/exact` [rad] (NaN if absent).
  `staticObstacle` elements stand at their `initialState` position for the whole recording.
  The `planningProblem` (the ego vehicle to be planned, whose recording the benchmark removed)
  is not an obstacle and is ignored.

Map choices:
- Lanelets whose `laneletType`s are all in `SKIPPED_LANELET_TYPES` (sidewalk, crosswalk,
  bicycleLane) are dropped; links to dropped or absent lanelets are removed.
- Centreline = midline of the left and right bounds (both resampled by arc length to the same
  count, at most 1 m apart, and averaged); width = mean over the centreline vertices of the
  distance to the left plus the distance to the right bound.
- Neighbours: only `adjacentLeft` / `adjacentRight` with `drivingDir="same"`; an adjacent
  lanelet of opposite direction is not a lane-change target.
- Drivable area = union of the lanelet polygons (left bound, then the right bound reversed).

Tracks: steps are the obstacles' `time/exact` values times `timeStepSize`. A recording at
dt = 0.1 s (the NGSIM recordings in CommonRoad are) is used as is; any other step size is
resampled to 10 Hz by linear interpolation between consecutive states (`resample_to_grid`).
Obstacle types car, truck, bus, taxi, priorityVehicle are VEHICLE and TV candidates; motorcycle
and bicycle are CYCLIST, pedestrian PEDESTRIAN, parkedVehicle VEHICLE (not a TV candidate),
everything else OTHER. Windows are cut by `sdwrap.data.recordings.cut_windows` (TV agent 0,
stride, skip reasons; see there).

Note on the real files in shared/data/commonroad_ngsim: USA_US101-4_1_T-1 has 101 steps
(10 s), USA_Lanker-1_1_T-1 only 41 steps (4 s), so the default 50-step window gives no
scenario for Lanker (every track counts as `tv_track_shorter_than_window`).

Bad input (a missing or truncated file, a wrong root element, a missing element or attribute,
a `timeStepSize` that is not a positive finite number, a bound longer than
`sources.MAX_LANE_LENGTH_M`, a time grid of more than `sources.MAX_TIME_STEPS` steps) raises
ValueError naming the file and the field.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import shapely

from sdwrap.data.recordings import (
    DT_S,
    ReadResult,
    Recording,
    check_window_args,
    cut_windows,
    lane_polygon,
    lane_width_m,
    midline_xy,
    polyline_length_m,
    resample_to_grid,
)
from sdwrap.data.sources import MAX_LANE_LENGTH_M, MAX_TIME_STEPS
from sdwrap.scene import AgentType, Lane

SKIPPED_LANELET_TYPES = ("sidewalk", "crosswalk", "bicycleLane")
TV_TYPES = ("car", "truck", "bus", "taxi", "priorityVehicle")
OBSTACLE_TYPES = {
    **{name: AgentType.VEHICLE for name in TV_TYPES},
    "parkedVehicle": AgentType.VEHICLE,
    "motorcycle": AgentType.CYCLIST,
    "bicycle": AgentType.CYCLIST,
    "pedestrian": AgentType.PEDESTRIAN,
}


def _parse(path: Path) -> ET.Element:
    if not path.is_file():
        raise ValueError(f"{path}: no such CommonRoad XML file")
    try:
        root = ET.parse(path).getroot()
    except (ET.ParseError, OSError, UnicodeDecodeError) as error:
        raise ValueError(f"{path}: not a readable CommonRoad XML file ({error})") from error
    if root.tag != "commonRoad":
        raise ValueError(f"{path}: root element is <{root.tag}>, expected <commonRoad>")
    version = root.get("commonRoadVersion")
    if version is not None and version < "2020a":
        raise ValueError(
            f"{path}: commonRoad@commonRoadVersion is {version!r}; only format 2020a (and newer "
            "files with the same lanelet and dynamicObstacle elements) can be read"
        )
    return root


def _child(element: ET.Element, tag: str, path: Path, where: str) -> ET.Element:
    child = element.find(tag)
    if child is None:
        raise ValueError(f"{path}: {where} has no <{tag}>")
    return child


def _number(element: ET.Element, tag: str, path: Path, where: str) -> float:
    text = _child(element, tag, path, where).text
    try:
        return float(text)
    except (TypeError, ValueError) as error:
        raise ValueError(f"{path}: {where}/{tag} is {text!r}, not a number") from error


def _points(bound: ET.Element, path: Path, where: str) -> np.ndarray:
    points = bound.findall("point")
    xy = np.array(
        [
            [
                _number(p, "x", path, f"{where}/point[{i}]"),
                _number(p, "y", path, f"{where}/point[{i}]"),
            ]
            for i, p in enumerate(points)
        ],
        np.float64,
    ).reshape(-1, 2)
    if len(xy) < 2:
        raise ValueError(f"{path}: {where} has {len(xy)} point(s); at least 2 are needed")
    if not np.isfinite(xy).all():
        raise ValueError(f"{path}: {where} has a coordinate that is not finite")
    length = polyline_length_m(xy)
    if length > MAX_LANE_LENGTH_M:  # the bounds are resampled at 1 m (`midline_xy`)
        raise ValueError(
            f"{path}: {where} is {length:.4g} m long, more than MAX_LANE_LENGTH_M = "
            f"{MAX_LANE_LENGTH_M:g} m (an outlier point?)"
        )
    return xy


def _ref(element: ET.Element, path: Path, where: str) -> str:
    ref = element.get("ref")
    if ref is None:
        raise ValueError(f"{path}: {where}/{element.tag} has no attribute ref")
    return ref


def read_map(root: ET.Element, path: Path) -> tuple[dict[str, Lane], shapely.Geometry]:
    """Lanes and the drivable area of a parsed CommonRoad file (see the module docstring)."""
    raw = {}
    for i, lanelet in enumerate(root.findall("lanelet")):
        lane_id = lanelet.get("id")
        if lane_id is None:
            raise ValueError(f"{path}: lanelet[{i}] has no attribute id")
        where = f"lanelet {lane_id}"
        lane_types = {(e.text or "").strip() for e in lanelet.findall("laneletType")}
        if lane_types and lane_types <= set(SKIPPED_LANELET_TYPES):
            continue
        left = _points(_child(lanelet, "leftBound", path, where), path, f"{where}/leftBound")
        right = _points(_child(lanelet, "rightBound", path, where), path, f"{where}/rightBound")
        raw[lane_id] = (lanelet, where, left, right)
    if not raw:
        raise ValueError(f"{path}: no <lanelet> elements of a drivable type")

    in_intersection = set()
    for incoming in root.iter("incoming"):
        for tag in ("successorsRight", "successorsStraight", "successorsLeft"):
            for element in incoming.findall(tag):
                in_intersection.add(_ref(element, path, "intersection/incoming"))

    def links(lanelet, tag, where) -> tuple[str, ...]:
        refs = (_ref(e, path, where) for e in lanelet.findall(tag))
        return tuple(r for r in dict.fromkeys(refs) if r in raw)

    def neighbour(lanelet, tag, where) -> str | None:
        element = lanelet.find(tag)
        if element is None:
            return None
        ref = _ref(element, path, where)
        if element.get("drivingDir", "same") != "same" or ref not in raw:
            return None
        return ref

    lanes, polygons = {}, []
    for lane_id, (lanelet, where, left, right) in raw.items():
        centre = midline_xy(left, right)
        lanes[lane_id] = Lane(
            lane_id=lane_id,
            centreline_xy=centre,
            successors=links(lanelet, "successor", where),
            predecessors=links(lanelet, "predecessor", where),
            left_neighbour=neighbour(lanelet, "adjacentLeft", where),
            right_neighbour=neighbour(lanelet, "adjacentRight", where),
            width_m=lane_width_m(centre, left, right),
            is_intersection=lane_id in in_intersection,
        )
        polygons.append(lane_polygon(left, right))
    return lanes, shapely.make_valid(shapely.union_all(polygons))


def _state(state: ET.Element, path: Path, where: str) -> tuple[int, float, float, float]:
    """(step, x, y, yaw) of one initialState or trajectory state."""
    time = _child(state, "time", path, where)
    exact = time.findtext("exact")
    if exact is None:
        raise ValueError(f"{path}: {where}/time has no <exact> (time intervals are not supported)")
    try:
        step = int(exact)
    except ValueError as error:
        raise ValueError(f"{path}: {where}/time/exact is {exact!r}, not an integer") from error
    position = _child(state, "position", path, where)
    point = position.find("point")
    if point is None:
        raise ValueError(
            f"{path}: {where}/position has no <point> (uncertain positions are not supported)"
        )
    x = _number(point, "x", path, f"{where}/position/point")
    y = _number(point, "y", path, f"{where}/position/point")
    orientation = state.find("orientation")
    yaw = np.nan
    if orientation is not None and orientation.find("exact") is not None:
        yaw = _number(orientation, "exact", path, f"{where}/orientation")
    return step, x, y, yaw


def read_recording(root: ET.Element, path: Path) -> Recording:
    """The obstacles of a parsed CommonRoad file on a 10 Hz grid (see the module docstring)."""
    dt_text = root.get("timeStepSize")
    if dt_text is None:
        raise ValueError(f"{path}: <commonRoad> has no attribute timeStepSize")
    try:
        dt_s = float(dt_text)
    except ValueError as error:
        raise ValueError(f"{path}: commonRoad@timeStepSize is {dt_text!r}, not a number") from error
    if not (dt_s > 0 and np.isfinite(dt_s)):
        raise ValueError(
            f"{path}: commonRoad@timeStepSize is {dt_s}; it must be positive and finite"
        )

    ids, types, candidates, states, static = [], [], [], [], []
    for kind in ("dynamicObstacle", "staticObstacle"):
        for i, obstacle in enumerate(root.findall(kind)):
            obstacle_id = obstacle.get("id")
            if obstacle_id is None:
                raise ValueError(f"{path}: {kind}[{i}] has no attribute id")
            where = f"{kind} {obstacle_id}"
            type_name = (_child(obstacle, "type", path, where).text or "").strip()
            rows = [
                _state(_child(obstacle, "initialState", path, where), path, where + "/initialState")
            ]
            for k, state in enumerate(obstacle.findall("trajectory/state")):
                rows.append(_state(state, path, f"{where}/trajectory/state[{k}]"))
            steps = [r[0] for r in rows]
            if len(set(steps)) != len(steps):
                raise ValueError(f"{path}: {where} has two states at the same time step")
            ids.append(obstacle_id)
            types.append(int(OBSTACLE_TYPES.get(type_name, AgentType.OTHER)))
            candidates.append(kind == "dynamicObstacle" and type_name in TV_TYPES)
            states.append(np.array(rows, np.float64))
            static.append(kind == "staticObstacle")
    if not ids:
        raise ValueError(f"{path}: no <dynamicObstacle> or <staticObstacle> elements")

    dynamic_steps = [s[:, 0] for s, is_static in zip(states, static, strict=True) if not is_static]
    all_steps = np.concatenate(dynamic_steps or [s[:, 0] for s in states]).astype(np.int64)
    first, last = int(all_steps.min()), int(all_steps.max())
    S = last - first + 1
    if S > MAX_TIME_STEPS:
        raise ValueError(
            f"{path}: the time/exact values of the obstacles span {first}..{last}, {S} steps, more "
            f"than MAX_TIME_STEPS = {MAX_TIME_STEPS}"
        )
    A = len(ids)
    xy = np.zeros((A, S, 2))
    valid = np.zeros((A, S), bool)
    heading = np.full((A, S), np.nan)
    for a, (rows, is_static) in enumerate(zip(states, static, strict=True)):
        if is_static:
            xy[a] = rows[0, 1:3]
            heading[a] = rows[0, 3]
            valid[a] = True
            continue
        t = rows[:, 0].astype(np.int64) - first
        inside = (t >= 0) & (t < S)
        xy[a, t[inside]] = rows[inside, 1:3]
        heading[a, t[inside]] = rows[inside, 3]
        valid[a, t[inside]] = True

    if abs(dt_s - DT_S) > 1e-9:
        sample_t = np.arange(S) * dt_s
        grid_steps = np.floor(sample_t[-1] / DT_S + 1e-6) + 1
        if not grid_steps <= MAX_TIME_STEPS:
            raise ValueError(
                f"{path}: commonRoad@timeStepSize {dt_s} over {S} steps gives a 10 Hz grid of "
                f"{grid_steps:.4g} steps, more than MAX_TIME_STEPS = {MAX_TIME_STEPS}"
            )
        grid_t = np.arange(int(grid_steps)) * DT_S
        xy, valid, heading = resample_to_grid(
            sample_t, xy, valid, heading, grid_t, max_gap_s=dt_s, snap_s=1e-6
        )
    return Recording(
        recording_id=root.get("benchmarkID") or path.stem,
        agent_ids=ids,
        agent_types=np.array(types, np.int32),
        xy=xy,
        valid=valid,
        heading=heading,
        tv_candidate=np.array(candidates, bool),
    )


def load_map(xml_path: str | Path) -> tuple[dict[str, Lane], shapely.Geometry]:
    """Lanes and drivable area of a CommonRoad file: (lanes by lanelet id, drivable area)."""
    path = Path(xml_path)
    return read_map(_parse(path), path)


def load_scenarios(
    xml_path: str | Path,
    *,
    num_history: int = 20,
    num_future: int = 30,
    stride_steps: int = 10,
    max_scenarios: int | None = None,
    min_displacement_m: float = 1.0,
) -> ReadResult:
    """Read a CommonRoad 2020a XML scenario and cut it into 10 Hz windows, one per TV.

    Args:
      xml_path: a CommonRoad 2020a scenario file.
      num_history: history steps including the current one (2 s: 20).
      num_future: future steps after the current one (3 s: 30).
      stride_steps: steps between the starts of consecutive windows of one TV.
      max_scenarios: keep at most this many scenarios, the earliest windows (None: all).
      min_displacement_m: a TV's net displacement over the window must be at least this.

    Returns:
      `ReadResult`: scenarios with tracks (A, num_history + num_future, 2) in the file's frame,
      the TV at agent index 0, recorded orientations as headings, `agent_ids` the obstacle ids,
      the file's lanes and drivable area; and the skip counts by reason.

    Raises:
      ValueError naming the file and the field for unreadable or malformed input.
    """
    check_window_args(num_history, num_future, stride_steps, max_scenarios)
    path = Path(xml_path)
    root = _parse(path)
    lanes, drivable = read_map(root, path)
    recording = read_recording(root, path)
    return cut_windows(
        recording,
        lanes,
        drivable,
        source="commonroad",
        num_history=num_history,
        num_future=num_future,
        stride_steps=stride_steps,
        min_displacement_m=min_displacement_m,
        max_scenarios=max_scenarios,
    )
