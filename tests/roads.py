"""Hand-built roads and one-agent scenarios for the tests (geometry in the TV's world frame)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import shapely

from sdwrap.data import sumo
from sdwrap.scene import AgentType, Lane, Scenario

SPEED_MPS = 10.0
DT_S = 0.1
NUM_HISTORY, NUM_FUTURE = 20, 30
HISTORY_M = SPEED_MPS * DT_S * (NUM_HISTORY - 1)
SHARED_DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
AV2_SAMPLE = SHARED_DATA / "av2" / "motion_forecasting" / "0a1e6f0a-1817-4a98-b02e-db8c9327d151"


def line(start, end, spacing_m: float = 1.0) -> np.ndarray:
    """(n, 2) straight polyline from `start` to `end`."""
    start, end = np.asarray(start, float), np.asarray(end, float)
    count = max(int(np.ceil(np.linalg.norm(end - start) / spacing_m)), 1) + 1
    return np.linspace(start, end, count)


def arc(start, heading_rad: float, radius_m: float, turn_rad: float) -> np.ndarray:
    """(n, 2) circular arc from `start` at `heading_rad`, turning `turn_rad` (> 0: left)."""
    start = np.asarray(start, float)
    side = 1.0 if turn_rad > 0 else -1.0
    centre = start + side * radius_m * np.array([-np.sin(heading_rad), np.cos(heading_rad)])
    count = max(int(np.ceil(abs(turn_rad) * radius_m)), 2) + 1
    phi0 = heading_rad - side * np.pi / 2
    phi = phi0 + np.linspace(0.0, turn_rad, count)
    return centre + radius_m * np.stack([np.cos(phi), np.sin(phi)], -1)


def then_straight(poly: np.ndarray, length_m: float, heading_rad: float | None = None):
    """(n, 2) straight continuation of `poly` along `heading_rad` (default: its last chord)."""
    if heading_rad is None:
        d = poly[-1] - poly[-2]
        heading_rad = math.atan2(d[1], d[0])
    direction = np.array([math.cos(heading_rad), math.sin(heading_rad)])
    return line(poly[-1], poly[-1] + length_m * direction)


def along(poly: np.ndarray, arcs_m: np.ndarray) -> np.ndarray:
    """(P, 2) points at arc lengths `arcs_m` along `poly`."""
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(poly, axis=0), axis=1))])
    return np.stack([np.interp(arcs_m, s, poly[:, 0]), np.interp(arcs_m, s, poly[:, 1])], -1)


def graph(**segments) -> dict[str, Lane]:
    """Lanes from `name=(centreline_xy, (successor names...))`; predecessors are derived."""
    preds: dict[str, list[str]] = {name: [] for name in segments}
    for name, (_, succs) in segments.items():
        for s in succs:
            preds[s].append(name)
    return {
        name: Lane(name, np.asarray(xy, float), tuple(succs), tuple(preds[name]))
        for name, (xy, succs) in segments.items()
    }


def straight_history(heading_rad: float = 0.0) -> np.ndarray:
    """(Th, 2) history at 10 m/s ending at the origin."""
    back = SPEED_MPS * DT_S * np.arange(NUM_HISTORY - 1, -1, -1)
    return -back[:, None] * np.array([np.cos(heading_rad), np.sin(heading_rad)])


def scenario(lanes, history_xy=None, future_xy=None, drivable=None) -> Scenario:
    """A one-agent scenario: the TV with the given (Th, 2) history and (Tf, 2) future."""
    history_xy = straight_history() if history_xy is None else history_xy
    if future_xy is None:
        steps = SPEED_MPS * DT_S * np.arange(1, NUM_FUTURE + 1)
        future_xy = np.stack([steps, np.zeros(NUM_FUTURE)], -1)
    tracks = np.concatenate([history_xy, future_xy])[None]
    return Scenario(
        scenario_id="hand_built",
        tracks_xy=tracks,
        tracks_valid=np.ones(tracks.shape[:2], bool),
        agent_types=np.array([AgentType.VEHICLE]),
        tv_index=0,
        lanes=lanes,
        drivable_area=shapely.Polygon() if drivable is None else drivable,
        num_history=NUM_HISTORY,
    )


def lane_area(lanes, width_m: float = 3.5) -> shapely.Geometry:
    """The drivable area of `lanes`: every centreline buffered by half the lane width."""
    return shapely.unary_union(
        [shapely.LineString(lane.centreline_xy).buffer(width_m / 2) for lane in lanes.values()]
    )


# A SUMO dataset small enough to simulate in seconds (tests/conftest.py, tests/test_sumo.py).
TINY_SUMO = sumo.SumoConfig(
    seed=3,
    num_train=60,
    num_val=20,
    num_test=20,
    scenarios_per_network=40,
    network_kinds=("grid", "intersection"),
    network_weights=(0.5, 0.5),
    warmup_s=20.0,
    sim_duration_s=60.0,
)
