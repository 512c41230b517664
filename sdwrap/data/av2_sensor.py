"""A reader of Argoverse 2 sensor-dataset logs (annotations, ego poses, map) into `Scenario`s.

A log folder `<log_id>/` holds
- `annotations.feather` (or `annotations_with_ego.feather`): one row per cuboid and lidar
  sweep, columns timestamp_ns, track_uuid, category, tx_m, ty_m, tz_m (the cuboid centre) and
  qw, qx, qy, qz (its rotation, scalar first), all in the EGO frame of that sweep;
- `city_SE3_egovehicle.feather`: ego poses (timestamp_ns, qw, qx, qy, qz, tx_m, ty_m, tz_m) that
  map the ego frame to the city frame, at (at least) every annotated sweep;
- `map/log_map_archive_*.json`: the log's vector map. Unlike the motion-forecasting archives its
  lane segments have no `centerline`: the centreline is the midline of the left and right lane
  boundaries (`sdwrap.data.recordings.midline_xy`, as av2-api's `compute_midpoint_line`).
Read with pyarrow and json only; the av2-api package is not needed.

Frames and time: each cuboid centre is mapped to the city frame with the ego pose of its own
timestamp (in 3D, then x, y kept); the heading is the yaw of the composed rotation
city_R_ego @ ego_R_cuboid. Annotations come at the lidar rate, about 10 Hz with a few ms of
jitter; the tracks are linearly interpolated onto an exact 10 Hz grid starting at the first
sweep (`resample_to_grid`; gaps longer than 1.5 sweep intervals are never bridged). When the
annotations have no EGO_VEHICLE rows (`annotations.feather`), the ego vehicle is added as track
"ego" from its poses at the annotated sweeps, so both kinds of file give the same agents.

Agents: categories REGULAR_VEHICLE, LARGE_VEHICLE, BUS, BOX_TRUCK, TRUCK, TRUCK_CAB, SCHOOL_BUS,
ARTICULATED_BUS, EGO_VEHICLE are VEHICLE and TV candidates; VEHICULAR_TRAILER and
RAILED_VEHICLE are VEHICLE but never TVs; PEDESTRIAN, OFFICIAL_SIGNALER, STROLLER, WHEELCHAIR
are PEDESTRIAN; BICYCLIST, MOTORCYCLIST, WHEELED_RIDER are CYCLIST (their BICYCLE, MOTORCYCLE,
WHEELED_DEVICE boxes, ridden or parked, are OTHER, as AV2 forecasting's riderless_bicycle);
everything else (bollards, cones, signs, animals, ...) OTHER. Windows are cut by
`sdwrap.data.recordings.cut_windows` (TV agent 0, stride, skip reasons; see there).

Map: as `sdwrap.data.av2`: VEHICLE and BUS lane segments (links to other lanes removed), the
width from the boundaries, the drivable area the union of `drivable_areas`; heights ignored.

Bad input (missing files, an unreadable or truncated feather, missing columns or map fields, an
annotated sweep without ego pose) raises ValueError naming the file and the field.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.feather as feather
import shapely

from sdwrap.data import av2
from sdwrap.data.av2 import find_file
from sdwrap.data.recordings import (
    DT_S,
    ReadResult,
    Recording,
    check_window_args,
    cut_windows,
    resample_to_grid,
)
from sdwrap.scene import AgentType, Lane

TV_CATEGORIES = (
    "REGULAR_VEHICLE",
    "LARGE_VEHICLE",
    "BUS",
    "BOX_TRUCK",
    "TRUCK",
    "TRUCK_CAB",
    "SCHOOL_BUS",
    "ARTICULATED_BUS",
    "EGO_VEHICLE",
)
CATEGORIES = {
    **{name: AgentType.VEHICLE for name in TV_CATEGORIES},
    "VEHICULAR_TRAILER": AgentType.VEHICLE,
    "RAILED_VEHICLE": AgentType.VEHICLE,
    "PEDESTRIAN": AgentType.PEDESTRIAN,
    "OFFICIAL_SIGNALER": AgentType.PEDESTRIAN,
    "STROLLER": AgentType.PEDESTRIAN,
    "WHEELCHAIR": AgentType.PEDESTRIAN,
    "BICYCLIST": AgentType.CYCLIST,
    "MOTORCYCLIST": AgentType.CYCLIST,
    "WHEELED_RIDER": AgentType.CYCLIST,
}
ANNOTATION_FILES = ("annotations.feather", "annotations_with_ego.feather")
POSE_FILE = "city_SE3_egovehicle.feather"
ANNOTATION_COLUMNS = (
    "timestamp_ns",
    "track_uuid",
    "category",
    "tx_m",
    "ty_m",
    "tz_m",
    "qw",
    "qx",
    "qy",
    "qz",
)
POSE_COLUMNS = ("timestamp_ns", "qw", "qx", "qy", "qz", "tx_m", "ty_m", "tz_m")
EGO_TRACK_ID = "ego"


def _read_feather(path: Path, columns: tuple[str, ...]) -> dict[str, np.ndarray]:
    try:
        table = feather.read_table(path)
    except (pa.ArrowException, OSError) as error:
        raise ValueError(f"{path}: not a readable feather file ({error})") from error
    missing = [c for c in columns if c not in table.column_names]
    if missing:
        raise ValueError(
            f"{path}: missing column(s) {', '.join(missing)}; needed are {', '.join(columns)}"
        )
    if table.num_rows == 0:
        raise ValueError(f"{path}: the table has no rows")
    out = {}
    for name in columns:
        column = table.column(name)
        if column.null_count:
            raise ValueError(f"{path}: column {name} has {column.null_count} null value(s)")
        values = column.to_numpy(zero_copy_only=False)
        try:
            if name == "timestamp_ns":
                values = values.astype(np.int64)
            elif name in ("track_uuid", "category"):
                values = values.astype(str)
            else:
                values = values.astype(np.float64)
        except (TypeError, ValueError) as error:
            raise ValueError(f"{path}: column {name} has values of the wrong type") from error
        if values.dtype == np.float64 and not np.isfinite(values).all():
            raise ValueError(f"{path}: column {name} has a value that is not finite")
        out[name] = values
    return out


def quaternion_to_matrix(q_wxyz: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation matrices from (..., 4) quaternions (w, x, y, z), normalised first."""
    q = np.asarray(q_wxyz, np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def _quaternions(columns: dict[str, np.ndarray], path: Path) -> np.ndarray:
    q = np.stack([columns[k] for k in ("qw", "qx", "qy", "qz")], -1)
    if (np.linalg.norm(q, axis=-1) < 1e-6).any():
        raise ValueError(f"{path}: columns qw, qx, qy, qz hold a zero quaternion")
    return q


def read_map(path: Path) -> tuple[dict[str, Lane], shapely.Geometry]:
    """Lanes (centreline = midline of the boundaries) and drivable area of a log map archive."""
    return av2.read_map(path, centreline_from_boundaries=True)


def _annotation_path(folder: Path) -> Path:
    for name in ANNOTATION_FILES:
        if (folder / name).is_file():
            return folder / name
    raise ValueError(f"{folder}: no annotation file ({' or '.join(ANNOTATION_FILES)})")


def read_recording(log_dir: str | Path) -> Recording:
    """The annotated tracks of a sensor log in the city frame on a 10 Hz grid.

    Args:
      log_dir: the log folder (see the module docstring).

    Returns:
      `Recording` with xy (A, T, 2), headings (A, T) and the categories mapped to `AgentType`.
    """
    folder = Path(log_dir)
    annotation_path = _annotation_path(folder)
    pose_path = folder / POSE_FILE
    if not pose_path.is_file():
        raise ValueError(f"{folder}: no ego-pose file {POSE_FILE}")
    boxes = _read_feather(annotation_path, ANNOTATION_COLUMNS)
    poses = _read_feather(pose_path, POSE_COLUMNS)

    pose_order = np.argsort(poses["timestamp_ns"], kind="stable")
    pose_t = poses["timestamp_ns"][pose_order]
    sweep_t = np.unique(boxes["timestamp_ns"])
    at = np.clip(np.searchsorted(pose_t, sweep_t), 0, len(pose_t) - 1)
    missing = pose_t[at] != sweep_t
    if missing.any():
        raise ValueError(
            f"{pose_path}: no ego pose at timestamp_ns {sweep_t[missing][0]} of "
            f"{annotation_path.name} ({int(missing.sum())} annotated sweep(s) without a pose)"
        )
    sweep_pose = pose_order[at]
    city_R_ego = quaternion_to_matrix(_quaternions(poses, pose_path))[sweep_pose]
    city_t_ego = np.stack([poses[k] for k in ("tx_m", "ty_m", "tz_m")], -1)[sweep_pose]

    track_ids = boxes["track_uuid"]
    categories = boxes["category"]
    ids = list(dict.fromkeys(track_ids))
    category_of = dict(zip(track_ids, categories, strict=True))
    has_ego = "EGO_VEHICLE" in category_of.values()
    if not has_ego:
        ids.append(EGO_TRACK_ID)
        category_of[EGO_TRACK_ID] = "EGO_VEHICLE"
    index = {track: a for a, track in enumerate(ids)}
    A, S = len(ids), len(sweep_t)

    sweep = np.searchsorted(sweep_t, boxes["timestamp_ns"])
    agent = np.array([index[t] for t in track_ids], np.int64)
    if len(np.unique(agent * S + sweep)) != len(agent):
        raise ValueError(f"{annotation_path}: a track_uuid has two rows at the same timestamp_ns")
    ego_xyz = np.stack([boxes[k] for k in ("tx_m", "ty_m", "tz_m")], -1)
    city_xyz = np.einsum("nij,nj->ni", city_R_ego[sweep], ego_xyz) + city_t_ego[sweep]
    city_R_box = city_R_ego[sweep] @ quaternion_to_matrix(_quaternions(boxes, annotation_path))
    xy = np.zeros((A, S, 2))
    valid = np.zeros((A, S), bool)
    heading = np.full((A, S), np.nan)
    xy[agent, sweep] = city_xyz[:, :2]
    heading[agent, sweep] = np.arctan2(city_R_box[:, 1, 0], city_R_box[:, 0, 0])
    valid[agent, sweep] = True
    if not has_ego:
        ego = index[EGO_TRACK_ID]
        xy[ego] = city_t_ego[:, :2]
        heading[ego] = np.arctan2(city_R_ego[:, 1, 0], city_R_ego[:, 0, 0])
        valid[ego] = True

    sample_t = (sweep_t - sweep_t[0]) * 1e-9
    interval_s = float(np.median(np.diff(sample_t))) if S > 1 else DT_S
    count = int(np.floor(sample_t[-1] / DT_S + 0.5)) + 1
    grid_t = np.arange(count) * DT_S
    xy, valid, heading = resample_to_grid(
        sample_t,
        xy,
        valid,
        heading,
        grid_t,
        max_gap_s=1.5 * interval_s,
        snap_s=0.3 * min(interval_s, DT_S),
    )
    types = [int(CATEGORIES.get(category_of[t], AgentType.OTHER)) for t in ids]
    return Recording(
        recording_id=folder.name,
        agent_ids=ids,
        agent_types=np.array(types, np.int32),
        xy=xy,
        valid=valid,
        heading=heading,
        tv_candidate=np.array([category_of[t] in TV_CATEGORIES for t in ids], bool),
    )


def load_log(
    log_dir: str | Path,
    *,
    num_history: int = 20,
    num_future: int = 30,
    stride_steps: int = 10,
    max_scenarios: int | None = None,
    min_displacement_m: float = 1.0,
) -> ReadResult:
    """Read an AV2 sensor log and cut it into 10 Hz windows, one per moving vehicle.

    Args:
      log_dir: a log folder with the annotations, `city_SE3_egovehicle.feather` and
        `map/log_map_archive_*.json`.
      num_history: history steps including the current one (2 s: 20).
      num_future: future steps after the current one (3 s: 30).
      stride_steps: steps between the starts of consecutive windows of one TV.
      max_scenarios: keep at most this many scenarios, the earliest windows (None: all).
      min_displacement_m: a TV's net displacement over the window must be at least this.

    Returns:
      `ReadResult`: scenarios with tracks (A, num_history + num_future, 2) in the city frame,
      the TV at agent index 0, cuboid yaws as headings, `agent_ids` the track uuids ("ego" for
      an added ego track), the log's lanes and drivable area; and the skip counts by reason.

    Raises:
      ValueError naming the file and the field for missing, unreadable or malformed input.
    """
    check_window_args(num_history, num_future, stride_steps, max_scenarios)
    folder = Path(log_dir)
    if not folder.is_dir():
        raise ValueError(f"{folder}: not a log folder (does not exist or is not a folder)")
    map_dir = folder / "map"
    if not map_dir.is_dir():
        raise ValueError(f"{folder}: no map folder with a log_map_archive_*.json")
    map_path = find_file(map_dir, "log_map_archive_*.json", "map archive JSON")
    lanes, drivable = read_map(map_path)
    recording = read_recording(folder)
    return cut_windows(
        recording,
        lanes,
        drivable,
        source="av2_sensor",
        num_history=num_history,
        num_future=num_future,
        stride_steps=stride_steps,
        min_displacement_m=min_displacement_m,
        max_scenarios=max_scenarios,
    )
