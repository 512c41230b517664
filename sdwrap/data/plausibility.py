"""Plausibility (`implausible`, applied by `sdwrap.data.sources.load_unit` to every scenario the
reader of a recorded dataset yields: av2, commonroad, av1, av2_sensor, the sources with
`plausible_only`): a scenario with a non-finite valid position, an agent faster than
`MAX_SPEED_MPS` between consecutive valid steps, no drivable area within
`MAX_TV_DRIVABLE_DISTANCE_M` of the TV's current position, or a lane that reaches farther than
`MAX_MAP_EXTENT_M` from the TV or is longer than `MAX_LANE_LENGTH_M` is skipped as
`IMPLAUSIBLE`, with the reason. The readers also cap the sizes they derive from data
(`MAX_LANE_LENGTH_M` for resampled boundaries, `MAX_TIME_STEPS` for time grids), raising
`ValueError` naming the file and field. All the limits are here, in one place.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import shapely

from sdwrap.scene import Scenario

IMPLAUSIBLE = "implausible scene"
"""Skip reason of a scenario that fails a plausibility check (`implausible`)."""

# Limits on what data can claim, in one place. Each is far beyond real data (the shared samples:
# agents at most 19 m/s, lanes at most 372 m from the TV, the TV at most 10.4 m off the drivable
# area, recordings of 101 steps) and far below what makes the pipeline misbehave.
MAX_SPEED_MPS = 100.0
"""360 km/h between two consecutive valid steps: faster than any road vehicle in traffic; faster
steps are a tracking error, an id switch or a corrupt coordinate (an agent at x = 1e7 m)."""
MAX_MAP_EXTENT_M = 10_000.0
"""A lane vertex farther than 10 km from the TV's current position: the local maps of these
datasets span at most a few km, and a far outlier vertex (x = 1e9) would make the lane
resampling at 1 m allocate gigabytes."""
MAX_LANE_LENGTH_M = 20_000.0
"""One lane (or lane boundary) longer than 20 km: real lane segments are at most a few hundred
metres; this bounds the points of a lane resampled at 1 m to 20 000."""
MAX_TIME_STEPS = 100_000
"""A time grid of more than 100 000 steps (2.8 h at 10 Hz): real recordings have minutes; a huge
`time/exact` or `timeStepSize` would otherwise allocate tens of GiB."""
MAX_TV_DRIVABLE_DISTANCE_M = 50.0
"""No drivable area within 50 m of the TV's current position (or none at all) means the map does
not cover the scene: every waypoint would count as off-road. Real TVs are within about 10 m."""


_LANE_CACHE: list = []  # [(lanes, stacked)] of the last lane map: a unit's scenarios share it


def _lane_points(lanes: Mapping) -> tuple[list, np.ndarray, np.ndarray, np.ndarray]:
    """(ids, (P, 2) all centreline vertices, (P,) lane index of each, (L,) lane lengths)."""
    if _LANE_CACHE and _LANE_CACHE[0][0] is lanes:
        return _LANE_CACHE[0][1]
    ids = list(lanes)
    lines = [np.asarray(lanes[i].centreline_xy, np.float64).reshape(-1, 2) for i in ids]
    points = np.concatenate(lines) if lines else np.zeros((0, 2))
    owner = np.repeat(np.arange(len(lines)), [len(line) for line in lines])
    lengths = np.array(
        [np.linalg.norm(np.diff(line, axis=0), axis=-1).sum() for line in lines], np.float64
    )
    stacked = (ids, points, owner, lengths)
    _LANE_CACHE[:] = [(lanes, stacked)]
    return stacked


def implausible(scenario: Scenario) -> str:
    """Why a scenario is not plausible ('' if it is): see the module docstring for the checks."""
    xy = np.asarray(scenario.tracks_xy, np.float64)
    valid = np.asarray(scenario.tracks_valid, bool)
    ids = list(scenario.agent_ids) if scenario.agent_ids is not None else list(range(len(xy)))
    bad = valid & ~np.isfinite(xy).all(-1)
    if bad.any():
        agent, step = np.argwhere(bad)[0]
        return f"agent {ids[agent]} has a non-finite position at step {step}"
    agent, step = np.nonzero(valid)  # sorted by agent, then step
    same = np.diff(agent) == 0
    if same.any():
        gap_m = np.linalg.norm(np.diff(xy[agent, step], axis=0), axis=-1)
        speed = np.where(same, gap_m / (np.maximum(np.diff(step), 1) * float(scenario.dt_s)), 0.0)
        k = int(np.argmax(speed))
        if speed[k] > MAX_SPEED_MPS:
            return (
                f"agent {ids[agent[k]]} moves {speed[k]:.4g} m/s between steps {step[k]} and "
                f"{step[k + 1]} (limit MAX_SPEED_MPS = {MAX_SPEED_MPS:g} m/s)"
            )
    tv = int(scenario.tv_index)
    current = xy[tv, int(scenario.num_history) - 1]
    area = scenario.drivable_area
    if area is None or shapely.is_empty(area) or not shapely.area(area) > 0:
        return "the drivable area is empty or degenerate (no area)"
    distance = float(shapely.distance(area, shapely.Point(current)))
    if not distance <= MAX_TV_DRIVABLE_DISTANCE_M:
        return (
            f"no drivable area within {MAX_TV_DRIVABLE_DISTANCE_M:g} m of the TV (nearest "
            f"{distance:.4g} m; limit MAX_TV_DRIVABLE_DISTANCE_M)"
        )
    lane_ids, points, owner, lengths = _lane_points(scenario.lanes)
    if len(lane_ids):
        reach = np.linalg.norm(points - current, axis=-1)
        k = int(np.argmax(reach))
        if not reach[k] <= MAX_MAP_EXTENT_M:
            return (
                f"lane {lane_ids[owner[k]]} reaches {reach[k]:.4g} m from the TV (limit "
                f"MAX_MAP_EXTENT_M = {MAX_MAP_EXTENT_M:g} m)"
            )
        k = int(np.argmax(lengths))
        if not lengths[k] <= MAX_LANE_LENGTH_M:
            return (
                f"lane {lane_ids[k]} is {lengths[k]:.4g} m long (limit MAX_LANE_LENGTH_M = "
                f"{MAX_LANE_LENGTH_M:g} m)"
            )
    return ""
