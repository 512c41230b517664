"""Labelling of one scenario's record: its scene and centrelines built, the scene-mix category of
the TV's ground-truth future (`classify_tv_future`: the one taxonomy of every source, the
benchmark's tables by category) and which TV ground-truth waypoints lie on the drivable area
(`tv_future_on_road`: the one on-road check), put together by `make_record`.

Lane-change caveat: a TV that leaves the lane graph path it started on without a lateral lane
change (say, straight on from a turn-only lane whose straight neighbour was not its start lane)
also counts as lane_change.

Scene mix (`classify_tv_future`, thresholds in `MixConfig`), from the TV's valid ground-truth
future in the TV frame, prefixed by its current position:
  unknown     fewer than 2 valid future steps;
  stationary  the future stays within `stationary_max_m` (2 m: slower than ~0.7 m/s on
              average over 3 s) of the current position, so its heading is noise. (Up to
              `LABELS_VERSION` 1 the rule was a path shorter than 2 m, which the tracking noise
              of a standing SUMO TV, 0.1 m per axis and step, takes past 2 m over 30 steps;
              the real samples in ../shared/data get the same labels by both rules.)
  left_turn / right_turn  the heading change |dpsi| >= `turn_min_deg` (30 deg), left for
              dpsi > 0. dpsi is the end heading (the chord over the last `end_chord_m` = 2 m of
              the path, at most half of it) minus the TV's current heading
              (`scene.agent_heading[0, -1]`). Any 30 deg change counts, at an intersection or on
              a bend;
  lane_change the TV ends at least `lane_change_min_m` (1.5 m, 0.4 of a 3.5 m lane) sideways of
              where it started relative to EVERY centreline found from its current lane (the
              change of the signed lateral offset from the first to the last path point), so it
              follows none of them; needs found centrelines (not the fallback);
  curve       `curve_min_deg` (15 deg) <= |dpsi| < 30 deg;
  straight    everything else.
The first rule that matches wins, in the order listed.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from sdwrap.centrelines import CentrelineConfig, Centrelines, find_centrelines
from sdwrap.data.records import Example, Record
from sdwrap.scene import Scenario, Scene, SceneConfig, build_scene

CATEGORIES = (
    "straight",
    "left_turn",
    "right_turn",
    "curve",
    "lane_change",
    "stationary",
    "unknown",
)
SCENE_ERROR = "scene error"
CENTRELINE_ERROR = "centreline error"


class _StageError(ValueError):
    """A scenario that `make_record` cannot use; `reason` names the stage that failed."""

    def __init__(self, reason: str, error: Exception):
        super().__init__(f"{reason}: {error}")
        self.reason = reason


LABELS_VERSION = 2  # bump with every change of the labels; part of the shard cache's key


@dataclasses.dataclass(frozen=True)
class MixConfig:
    """Thresholds of the scene-mix classification (see the module docstring)."""

    turn_min_deg: float = 30.0
    curve_min_deg: float = 15.0
    lane_change_min_m: float = 1.5
    stationary_max_m: float = 2.0
    end_chord_m: float = 2.0


# ----------------------------------------------------------------------------------------------
# Scene mix and on-road waypoints.


def _wrap(angle: float) -> float:
    return float((angle + math.pi) % (2 * math.pi) - math.pi)


def _signed_offsets(points: np.ndarray, line: np.ndarray) -> np.ndarray:
    """(P,) signed lateral offsets [m] (> 0: left) of (P, 2) points from an (n, 2) polyline."""
    a, b = line[:-1][None], line[1:][None]
    ab = b - a
    ap = points[:, None] - a
    t = np.clip(np.sum(ap * ab, -1) / np.maximum(np.sum(ab * ab, -1), 1e-18), 0.0, 1.0)
    rel = ap - t[..., None] * ab
    dist = np.linalg.norm(rel, axis=-1)
    seg = np.argmin(dist, axis=1)
    rows = np.arange(len(points))
    cross = ab[0, seg, 0] * rel[rows, seg, 1] - ab[0, seg, 1] * rel[rows, seg, 0]
    return np.where(cross >= 0, 1.0, -1.0) * dist[rows, seg]


def classify_tv_future(
    scene: Scene, centrelines: Centrelines | None = None, config: MixConfig = MixConfig()
) -> str:
    """The scene-mix category of one scene's TV ground-truth future (see the module docstring).

    Args:
      scene: one Cartesian TV-frame `Scene` (no batch axis).
      centrelines: its `find_centrelines` output (N, M, 2), for the lane-change rule; None or a
        fallback skips that rule.
      config: thresholds.

    Returns:
      One of `CATEGORIES`.
    """
    future = np.asarray(scene.future_xy, np.float64)[0]
    valid = np.asarray(scene.future_valid, bool)[0]
    if valid.sum() < 2:
        return "unknown"
    now = np.asarray(scene.agent_xy, np.float64)[0, -1]
    path = np.concatenate([now[None], future[valid]])
    steps = np.linalg.norm(np.diff(path, axis=0), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(steps)])
    length_m = float(arc[-1])
    if np.max(np.linalg.norm(path - now, axis=1)) < config.stationary_max_m:
        return "stationary"
    chord_m = min(config.end_chord_m, length_m / 2)
    back = np.array(
        [
            np.interp(length_m - chord_m, arc, path[:, 0]),
            np.interp(length_m - chord_m, arc, path[:, 1]),
        ]
    )
    end = path[-1] - back
    start_yaw = float(np.asarray(scene.agent_heading)[0, -1])
    dpsi = _wrap(math.atan2(end[1], end[0]) - start_yaw)
    if abs(dpsi) >= math.radians(config.turn_min_deg):
        return "left_turn" if dpsi > 0 else "right_turn"
    if centrelines is not None and not bool(np.asarray(centrelines.is_fallback)):
        xy = np.asarray(centrelines.xy, np.float64)
        point_mask = np.asarray(centrelines.point_mask, bool)
        shifts = []
        for n in np.flatnonzero(np.asarray(centrelines.mask, bool)):
            line = xy[n][point_mask[n]]
            if len(line) >= 2:
                d = _signed_offsets(path[[0, -1]], line)
                shifts.append(abs(d[1] - d[0]))
        if shifts and min(shifts) >= config.lane_change_min_m:
            return "lane_change"
    if abs(dpsi) >= math.radians(config.curve_min_deg):
        return "curve"
    return "straight"


def tv_future_on_road(scenario: Scenario, num_future: int) -> np.ndarray:
    """(Tf,) bool: each valid TV ground-truth waypoint on the scenario's drivable area (exact)."""
    from sdwrap.metrics import on_drivable_area_exact

    tv, th = scenario.tv_index, scenario.num_history
    xy = scenario.tracks_xy[tv, th : th + num_future]
    valid = scenario.tracks_valid[tv, th : th + num_future].astype(bool)
    on = on_drivable_area_exact(xy, scenario.drivable_area) & valid
    out = np.zeros(num_future, bool)
    out[: len(on)] = on
    return out


def make_record(
    scenario: Scenario,
    scene_config: SceneConfig = SceneConfig(),
    centreline_config: CentrelineConfig = CentrelineConfig(),
    mix_config: MixConfig = MixConfig(),
) -> Record:
    """Build the scene, centrelines, category and on-road flags of one scenario.

    Raises `ValueError` (from `build_scene` / `find_centrelines`) for an unusable scenario; its
    `reason` attribute is `SCENE_ERROR` or `CENTRELINE_ERROR`.
    """
    try:
        scene = build_scene(scenario, scene_config)
    except ValueError as error:
        raise _StageError(SCENE_ERROR, error) from error
    try:
        lines = find_centrelines(scene, centreline_config)
    except ValueError as error:
        raise _StageError(CENTRELINE_ERROR, error) from error
    category = classify_tv_future(scene, lines, mix_config)
    on_road = tv_future_on_road(scenario, np.asarray(scene.future_valid).shape[1])
    example = Example(
        scene=scene,
        centrelines=lines,
        category=np.asarray(CATEGORIES.index(category), np.int32),
        tv_future_on_road=on_road & np.asarray(scene.future_valid, bool)[0],
        mask=np.asarray(True),
    )
    labels = dict(scenario.labels or {})
    return Record(example, str(scenario.scenario_id), str(scenario.source), labels)
