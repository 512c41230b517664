"""Scene types: the host-side `Scenario` (world frame) and the padded `Scene` pytree (TV frame).

Shape legend used throughout sdwrap:
  A agents, T time steps (Th history incl. the current step, Tf future), L lane pieces,
  Pl points per lane piece, E drivable-area boundary edges, N centrelines, M points per
  centreline, K modes, P query points.

A `Scene` is centred on the target vehicle (TV, agent index 0) at its current step, x forward
along its heading and y to the left. World coordinates (thousands of metres in real city frames)
are centred in float64 before anything is cast to float32, and the origin is kept as a float32
hi/lo pair so that `scene_to_world` restores world coordinates to float64 precision.
"""

from __future__ import annotations

import dataclasses
import enum
from collections.abc import Mapping, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import shapely
from flax import struct

from sdwrap import checks


class AgentType(enum.IntEnum):
    VEHICLE = 0
    PEDESTRIAN = 1
    CYCLIST = 2
    OTHER = 3


@dataclasses.dataclass(frozen=True)
class Lane:
    """One lane of a lane graph, in the world frame.

    centreline_xy: (n, 2) float64 polyline in driving direction, n >= 2.
    """

    lane_id: str
    centreline_xy: np.ndarray
    successors: tuple[str, ...] = ()
    predecessors: tuple[str, ...] = ()
    left_neighbour: str | None = None
    right_neighbour: str | None = None
    width_m: float = 3.5
    is_intersection: bool = False

    def validate(self, where: str = "") -> None:
        """Raise `sdwrap.checks.InputError` naming the field: a finite polyline of at least two
        distinct points, links that are lane ids (str), a positive finite width. Links to lanes
        missing from the map are allowed (a cropped map has them); `build_scene` drops them."""
        name = f"{where}lane {self.lane_id}"
        checks.validate_polyline(f"{name} centreline_xy", self.centreline_xy)
        for field in ("successors", "predecessors"):
            links = getattr(self, field)
            if not isinstance(links, tuple | list) or not all(isinstance(x, str) for x in links):
                raise checks.InputError(
                    f"{name} {field} is {links!r}: expected a tuple of lane ids"
                )
        for field in ("left_neighbour", "right_neighbour"):
            other = getattr(self, field)
            if other is not None and not isinstance(other, str):
                raise checks.InputError(f"{name} {field} is {other!r}: expected a lane id or None")
        checks.check_positive(f"{name} width_m", self.width_m)


@dataclasses.dataclass
class Scenario:
    """A recorded or simulated traffic scenario in the world frame (host side, numpy).

    tracks_xy: (A, T, 2) float64 world positions; tracks_valid: (A, T) bool.
    tracks_heading: (A, T) float64 yaw [rad] when the source records it, else None (derived
      from motion when a `Scene` is built).
    labels: per-scene labels a reader knows (str -> bool, int, float or str; e.g. the SUMO
      generator's selection labels), carried into the scene's shard record (`Record.labels`).
    """

    scenario_id: str
    tracks_xy: np.ndarray
    tracks_valid: np.ndarray
    agent_types: np.ndarray
    tv_index: int
    lanes: Mapping[str, Lane]
    drivable_area: shapely.Geometry
    num_history: int = 20
    dt_s: float = 0.1
    tracks_heading: np.ndarray | None = None
    agent_ids: Sequence[str] | None = None
    source: str = ""
    labels: Mapping[str, Any] | None = None

    @property
    def num_future(self) -> int:
        return self.tracks_xy.shape[1] - self.num_history

    @property
    def current_step(self) -> int:
        return self.num_history - 1

    def validate(self) -> None:
        """Raise `sdwrap.checks.InputError` naming the field and index of the first problem:
        shapes, a TV index and history length in range, a positive finite `dt_s`, finite
        positions (and headings) wherever valid, known agent types, usable lanes and a shapely
        drivable area."""
        where = f"scenario {self.scenario_id}: "
        xy = np.asarray(self.tracks_xy)
        valid = np.asarray(self.tracks_valid, bool)
        if xy.ndim != 3 or xy.shape[-1] != 2:
            raise checks.InputError(f"{where}tracks_xy has shape {xy.shape}; expected (A, T, 2)")
        if valid.shape != xy.shape[:2]:
            raise checks.InputError(
                f"{where}tracks_valid has shape {valid.shape}; expected {xy.shape[:2]}"
            )
        checks.check_index(f"{where}tv_index", self.tv_index, xy.shape[0], "an agent")
        if isinstance(self.num_history, bool) or not isinstance(self.num_history, int | np.integer):
            raise checks.InputError(f"{where}num_history is {self.num_history!r}: expected an int")
        if not 0 < self.num_history <= xy.shape[1]:
            raise checks.InputError(
                f"{where}num_history {self.num_history} out of range 1..{xy.shape[1]}"
            )
        checks.check_positive(f"{where}dt_s", self.dt_s)
        checks.check_finite(f"{where}tracks_xy", xy, valid)
        if self.tracks_heading is not None:
            heading = np.asarray(self.tracks_heading)
            if heading.shape != valid.shape:
                raise checks.InputError(
                    f"{where}tracks_heading has shape {heading.shape}; expected {valid.shape}"
                )
            checks.check_finite(f"{where}tracks_heading", heading, valid)
        types = np.asarray(self.agent_types)
        if types.shape != (xy.shape[0],):
            raise checks.InputError(
                f"{where}agent_types has shape {types.shape}; expected ({xy.shape[0]},)"
            )
        checks.check_members(f"{where}agent_types", types, AgentType)
        for lane_id, lane in self.lanes.items():
            if lane.lane_id != lane_id:
                raise checks.InputError(f"{where}lanes[{lane_id!r}] holds lane {lane.lane_id!r}")
            lane.validate(where)
        if not isinstance(self.drivable_area, shapely.Geometry):
            raise checks.InputError(f"{where}drivable_area is not a shapely geometry")


@dataclasses.dataclass(frozen=True)
class SceneConfig:
    """Fixed shapes and crop settings of a `Scene`.

    max_drivable_edge_m: boundary edges longer than this are split into equal parts (None: keep
      the polygons' own edges). A scene attack (`sdwrap.attack`) bends the map by moving edge end
      points, so a long straight edge would stay straight across a bend; at 2 m, the lane
      spacing, the chord of the sharpest attack (curvature 0.18 / m) is off the bent boundary
      by at most 0.18 * 2^2 / 8 = 9 cm. The budget `max_drivable_edges` comes first: where the
      split edges would not fit, the limit is raised just enough that they do (the longest
      edges are split the most); only raw edges beyond the budget are an error. With 2 m the
      SUMO scenes need at most about 1900 edges and the Argoverse 2 sample 639.
    """

    max_agents: int = 64
    max_lanes: int = 256
    lane_points: int = 11
    lane_spacing_m: float = 2.0
    max_lane_links: int = 4
    max_drivable_edges: int = 2048
    max_drivable_edge_m: float | None = 2.0
    crop_radius_m: float = 150.0
    agent_radius_m: float = 100.0


@struct.dataclass
class Scene:
    """Padded arrays with masks, in the TV frame (or, after `scene_to_frenet`, a Frenet frame).

    Agents (TV at index 0):
      agent_xy (A, Th, 2), agent_valid (A, Th), agent_heading (A, Th) [rad],
      agent_velocity (A, Th, 2) [m/s], agent_type (A,) int32, agent_mask (A,).
      future_xy (A, Tf, 2), future_valid (A, Tf): ground truth when known (else all invalid).
    Map (lane pieces of at most Pl points resampled at `lane_spacing_m`):
      lane_xy (L, Pl, 2), lane_point_mask (L, Pl), lane_mask (L,),
      lane_orientation (L, Pl): the lane tangent's yaw [rad] in a Cartesian scene, its signed
        curvature [1/m] in a Frenet scene (the paper replaces map yaw by curvature),
      lane_successors / lane_predecessors (L, max_lane_links) int32, -1 padded,
      lane_left / lane_right (L,) int32, -1 where none.
      drivable_edges (E, 2, 2): boundary segments of the drivable area, drivable_edge_mask (E,).
    Frame:
      origin_hi, origin_lo (2,) float32: world position of the TV (hi + lo in float64),
      yaw (): world heading of the TV x axis.
    """

    agent_xy: jax.Array
    agent_valid: jax.Array
    agent_heading: jax.Array
    agent_velocity: jax.Array
    agent_type: jax.Array
    agent_mask: jax.Array
    future_xy: jax.Array
    future_valid: jax.Array
    lane_xy: jax.Array
    lane_point_mask: jax.Array
    lane_mask: jax.Array
    lane_orientation: jax.Array
    lane_successors: jax.Array
    lane_predecessors: jax.Array
    lane_left: jax.Array
    lane_right: jax.Array
    drivable_edges: jax.Array
    drivable_edge_mask: jax.Array
    origin_hi: jax.Array
    origin_lo: jax.Array
    yaw: jax.Array

    def validate(self) -> None:
        """Raise `sdwrap.checks.InputError` naming the field and index of the first problem in
        ONE scene (no batch axis): a valid TV at index 0 and the current step, finite values
        wherever the masks say valid, a finite frame (origin, yaw), known agent types and lane
        links that are -1 or a lane index."""
        a = np.asarray(self.agent_xy)
        if a.ndim != 3:
            raise checks.InputError(
                f"scene.agent_xy has shape {a.shape}; validate one scene, not a batch"
            )
        if not bool(np.asarray(self.agent_mask)[0]) or not bool(
            np.asarray(self.agent_valid)[0, -1]
        ):
            raise checks.InputError("scene has no valid TV at agent index 0 and the current step")
        checks.check_finite("scene.agent_xy", self.agent_xy, self.agent_valid)
        checks.check_finite("scene.agent_velocity", self.agent_velocity, self.agent_valid)
        checks.check_finite("scene.agent_heading", self.agent_heading, self.agent_valid)
        checks.check_finite("scene.future_xy", self.future_xy, self.future_valid)
        checks.check_finite("scene.lane_xy", self.lane_xy, self.lane_point_mask)
        checks.check_finite("scene.lane_orientation", self.lane_orientation, self.lane_point_mask)
        checks.check_finite("scene.drivable_edges", self.drivable_edges, self.drivable_edge_mask)
        for name in ("origin_hi", "origin_lo", "yaw"):
            checks.check_finite(f"scene.{name}", np.atleast_1d(getattr(self, name)))
        checks.check_members("scene.agent_type", self.agent_type, AgentType, self.agent_mask)
        num_lanes = np.asarray(self.lane_mask).shape[0]
        for name in ("lane_successors", "lane_predecessors", "lane_left", "lane_right"):
            checks.check_links(f"scene.{name}", getattr(self, name), num_lanes, self.lane_mask)

    @property
    def tv_history(self) -> jax.Array:
        """(Th, 2) TV history."""
        return self.agent_xy[..., 0, :, :]

    @property
    def tv_future(self) -> jax.Array:
        """(Tf, 2) TV ground-truth future."""
        return self.future_xy[..., 0, :, :]


@struct.dataclass
class Prediction:
    """K trajectories with probabilities, in the frame of the scene that was fed in.

    trajectories (K, Tf, 2), probabilities (K,) summing to 1 over valid modes, mode_mask (K,).
    """

    trajectories: jax.Array
    probabilities: jax.Array
    mode_mask: jax.Array


# ----------------------------------------------------------------------------------------------
# Geometry helpers (host side, numpy).


def resample_polyline(xy: np.ndarray, spacing_m: float) -> np.ndarray:
    """Resample an (n, 2) polyline at uniform arc length; keeps both end points."""
    xy = np.asarray(xy, dtype=np.float64)
    step = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    keep = np.concatenate([[True], step > 1e-9])
    xy, step = xy[keep], step[step > 1e-9]
    if len(xy) < 2:
        return xy
    arc = np.concatenate([[0.0], np.cumsum(step)])
    count = max(int(np.ceil(arc[-1] / spacing_m)), 1) + 1
    targets = np.linspace(0.0, arc[-1], count)
    return np.stack([np.interp(targets, arc, xy[:, 0]), np.interp(targets, arc, xy[:, 1])], -1)


def polyline_yaw(xy: np.ndarray) -> np.ndarray:
    """(n,) tangent yaw at each vertex of an (n, 2) polyline (central differences)."""
    xy = np.asarray(xy)
    if len(xy) < 2:
        return np.zeros(len(xy))
    d = np.gradient(xy, axis=0)
    return np.arctan2(d[:, 1], d[:, 0])


def world_to_frame(xy: np.ndarray, origin: np.ndarray, yaw: float) -> np.ndarray:
    """World (..., 2) float64 -> frame at `origin` rotated by `yaw` (x along yaw)."""
    c, s = np.cos(yaw), np.sin(yaw)
    rel = np.asarray(xy, np.float64) - origin
    return np.stack([c * rel[..., 0] + s * rel[..., 1], -s * rel[..., 0] + c * rel[..., 1]], -1)


def frame_to_world(xy: np.ndarray, origin: np.ndarray, yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    xy = np.asarray(xy, np.float64)
    return np.stack([c * xy[..., 0] - s * xy[..., 1], s * xy[..., 0] + c * xy[..., 1]], -1) + origin


def scene_origin(scene: Scene) -> np.ndarray:
    """World position of the scene origin in float64, from its float32 hi/lo pair."""
    return np.asarray(scene.origin_hi, np.float64) + np.asarray(scene.origin_lo, np.float64)


def scene_to_world(scene: Scene, xy) -> np.ndarray:
    """Map (..., 2) points in the scene's (Cartesian, TV) frame back to world coordinates."""
    return frame_to_world(np.asarray(xy), scene_origin(scene), float(scene.yaw))


def tv_pose(scenario: Scenario) -> tuple[np.ndarray, float]:
    """World position and heading of the TV at the current step.

    The heading is taken from the recorded yaw where the source has one, otherwise from the
    displacement over the last steps of the history that moved at least 0.5 m in total, which is
    more robust to tracking noise than the last step alone.
    """
    t = scenario.current_step
    tv = scenario.tv_index
    xy = scenario.tracks_xy[tv]
    valid = scenario.tracks_valid[tv]
    if not valid[t]:
        raise ValueError(
            f"scenario {scenario.scenario_id}: the TV (agent {tv}) is not valid at the current "
            f"step {t}; a scene needs the TV's current position"
        )
    if scenario.tracks_heading is not None and np.isfinite(scenario.tracks_heading[tv, t]):
        return xy[t].copy(), float(scenario.tracks_heading[tv, t])
    for back in range(1, t + 1):
        if not valid[t - back]:
            break
        delta = xy[t] - xy[t - back]
        if np.hypot(*delta) >= 0.5:
            return xy[t].copy(), float(np.arctan2(delta[1], delta[0]))
    # A standing TV: take the heading of the closest lane.
    best, best_dist = 0.0, np.inf
    for lane in scenario.lanes.values():
        dist = np.linalg.norm(lane.centreline_xy - xy[t], axis=1)
        i = int(np.argmin(dist))
        if dist[i] < best_dist:
            best_dist, best = dist[i], float(polyline_yaw(lane.centreline_xy)[i])
    return xy[t].copy(), best


HEADING_BASELINE_M = 1.0
HEADING_MAX_STEPS = 10
VELOCITY_STEPS = 3


def _motion_heading_and_velocity(
    xy: np.ndarray, valid: np.ndarray, dt_s: float
) -> tuple[np.ndarray, np.ndarray]:
    """Per-step yaw and velocity from tracked positions (A, T, 2) with validity (A, T).

    Velocity: the backward difference over up to `VELOCITY_STEPS` valid steps (a 0.3 s baseline
    averages tracking noise); a step with no valid predecessor takes the forward difference.
    Heading: the direction of the displacement back to the latest earlier valid position at
    least `HEADING_BASELINE_M` away (at most `HEADING_MAX_STEPS` back), since with 0.1 m noise a
    single 0.1 s step of a slow agent points anywhere; failing that, forward from this step;
    failing that, the agent's previous heading. NaN where an agent never moves that far.
    """
    num_agents, num_steps, _ = xy.shape
    vel = np.zeros_like(xy)
    have = np.zeros(valid.shape, bool)
    for w in range(min(VELOCITY_STEPS, num_steps - 1), 0, -1):
        ok = valid[:, w:] & valid[:, :-w] & ~have[:, w:]
        vel[:, w:][ok] = (xy[:, w:] - xy[:, :-w])[ok] / (w * dt_s)
        have[:, w:] |= ok
    if num_steps > 1:
        forward = valid[:, :-1] & valid[:, 1:] & ~have[:, :-1]
        vel[:, :-1][forward] = ((xy[:, 1:] - xy[:, :-1]) / dt_s)[forward]

    heading = np.full(valid.shape, np.nan)
    for backward in (True, False):
        for b in range(1, min(HEADING_MAX_STEPS, num_steps - 1) + 1):
            disp = xy[:, b:] - xy[:, :-b]
            far = (
                valid[:, b:] & valid[:, :-b] & (np.linalg.norm(disp, axis=-1) >= HEADING_BASELINE_M)
            )
            target = heading[:, b:] if backward else heading[:, :-b]
            ok = far & np.isnan(target)
            target[ok] = np.arctan2(disp[ok][:, 1], disp[ok][:, 0])
    for t in range(1, num_steps):  # standing agents keep their previous heading
        keep = np.isnan(heading[:, t]) & valid[:, t]
        heading[keep, t] = heading[keep, t - 1]
    return heading, vel


def _split_lane(xy: np.ndarray, points: int) -> list[np.ndarray]:
    """Split a resampled polyline into pieces of at most `points` points sharing end points."""
    pieces, start = [], 0
    while start < len(xy) - 1:
        stop = min(start + points, len(xy))
        pieces.append(xy[start:stop])
        start = stop - 1
    return pieces


def _boundary_edges(
    area: shapely.Geometry, max_edge_m: float | None = None, max_edges: int | None = None
) -> np.ndarray:
    """(E, 2, 2) boundary segments of every ring of a polygonal geometry.

    Edges longer than `max_edge_m` are split into equal parts (see `_split_edges`); None keeps
    the rings' own edges.
    """
    if area.is_empty:
        return np.zeros((0, 2, 2))
    rings = shapely.get_rings(shapely.get_parts(area))
    edges = []
    for ring in rings:
        c = shapely.get_coordinates(ring)
        if len(c) >= 2:
            edges.append(np.stack([c[:-1], c[1:]], axis=1))
    edges = np.concatenate(edges) if edges else np.zeros((0, 2, 2))
    if max_edge_m is None or len(edges) == 0:
        return edges
    return _split_edges(edges, max_edge_m, max_edges)


def _split_edges(edges: np.ndarray, max_edge_m: float, max_edges: int | None) -> np.ndarray:
    """(E, 2, 2) edges -> (E', 2, 2), each split into ceil(length / limit) equal parts.

    The limit is `max_edge_m`, raised (by bisection) to the smallest value whose parts fit in
    `max_edges` when they would not; edges already beyond `max_edges` are returned unsplit for
    the caller to report.
    """
    if not max_edge_m > 0:
        raise ValueError(f"max_drivable_edge_m is {max_edge_m}; expected a positive length or None")
    length = np.linalg.norm(edges[:, 1] - edges[:, 0], axis=-1)

    def parts(limit: float) -> np.ndarray:
        return np.maximum(np.ceil(length / limit), 1).astype(np.int64)

    limit = float(max_edge_m)
    if max_edges is not None and parts(limit).sum() > max_edges:
        if len(edges) >= max_edges:
            return edges
        lo, hi = limit, float(length.max())  # one part per edge fits at hi
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if parts(mid).sum() > max_edges else (lo, mid)
        limit = hi
    k = parts(limit)
    edge = np.repeat(np.arange(len(edges)), k)
    step = np.arange(len(edge)) - np.repeat(np.cumsum(k) - k, k)
    # (1 - t) a + t b is exact at t = 0 and 1 and gives neighbouring parts the same shared point,
    # so the rings stay closed.
    t = np.stack([step, step + 1], -1) / k[edge, None]
    a, b = edges[edge, None, 0], edges[edge, None, 1]
    return (1.0 - t[..., None]) * a + t[..., None] * b


def _pad(array: np.ndarray, shape: tuple[int, ...], fill=0) -> np.ndarray:
    out = np.full(shape, fill, dtype=array.dtype)
    out[tuple(slice(0, s) for s in array.shape)] = array
    return out


def _split_float64(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    hi = np.asarray(x, np.float64).astype(np.float32)
    lo = (np.asarray(x, np.float64) - hi.astype(np.float64)).astype(np.float32)
    return hi, lo


def build_scene(scenario: Scenario, config: SceneConfig = SceneConfig()) -> Scene:
    """Crop, centre, resample and pad a `Scenario` into a TV-frame `Scene` (numpy leaves).

    Agents valid at the current step and within `agent_radius_m` of the TV are kept nearest
    first (the TV always at index 0). Lanes with any point within `crop_radius_m` are resampled
    at `lane_spacing_m`, split into pieces of `lane_points` points (a piece's successor is the
    next piece, a lane's last piece links to its successors' first pieces) and the nearest
    `max_lanes` pieces are kept. The drivable area is clipped to the crop box and its boundary
    edges are split to at most `max_drivable_edge_m` (within the `max_drivable_edges` budget).
    """
    scenario.validate()
    cfg = config
    origin, yaw = tv_pose(scenario)
    th, t_now = scenario.num_history, scenario.current_step
    tf = scenario.num_future

    # Agents, TV first, then by distance at the current step.
    xy_world = scenario.tracks_xy
    valid = scenario.tracks_valid.astype(bool)
    now_dist = np.linalg.norm(xy_world[:, t_now] - origin, axis=-1)
    candidates = [
        a
        for a in np.argsort(now_dist, kind="stable")
        if a != scenario.tv_index and valid[a, t_now] and now_dist[a] <= cfg.agent_radius_m
    ]
    order = [scenario.tv_index] + candidates[: cfg.max_agents - 1]
    xy_local = world_to_frame(xy_world[order], origin, yaw)
    val = valid[order]
    xy_local = np.where(val[..., None], xy_local, 0.0)
    hist_xy, hist_valid = xy_local[:, :th], val[:, :th]
    heading, velocity = _motion_heading_and_velocity(hist_xy, hist_valid, scenario.dt_s)
    if scenario.tracks_heading is not None:
        recorded = scenario.tracks_heading[order, :th] - yaw
        heading = np.where(np.isfinite(recorded), recorded, heading)
    heading = np.where(np.isfinite(heading), heading, 0.0)
    heading = np.where(hist_valid, np.angle(np.exp(1j * heading)), 0.0)
    velocity = np.where(hist_valid[..., None], velocity, 0.0)
    a_count = len(order)
    A = cfg.max_agents

    # Lanes: resample, split into pieces, keep the nearest pieces within the crop radius.
    pieces, piece_lane, piece_rank = [], [], []
    first_piece, last_piece = {}, {}
    for lane_id in sorted(scenario.lanes):
        lane = scenario.lanes[lane_id]
        local = world_to_frame(lane.centreline_xy, origin, yaw)
        if np.min(np.linalg.norm(local, axis=-1)) > cfg.crop_radius_m:
            continue
        resampled = resample_polyline(local, cfg.lane_spacing_m)
        if len(resampled) < 2:
            continue
        split = _split_lane(resampled, cfg.lane_points)
        first_piece[lane_id] = len(pieces)
        for k, piece in enumerate(split):
            pieces.append(piece)
            piece_lane.append(lane_id)
            piece_rank.append(k)
        last_piece[lane_id] = len(pieces) - 1
    piece_dist = np.array([np.min(np.linalg.norm(p, axis=-1)) for p in pieces] or [0.0])
    keep = np.argsort(piece_dist, kind="stable")[: cfg.max_lanes] if pieces else np.zeros(0, int)
    keep = np.sort(keep)
    new_index = {int(old): new for new, old in enumerate(keep)}

    L, Pl, S = cfg.max_lanes, cfg.lane_points, cfg.max_lane_links
    lane_xy = np.zeros((L, Pl, 2))
    lane_point_mask = np.zeros((L, Pl), bool)
    lane_orientation = np.zeros((L, Pl))
    succ = np.full((L, S), -1, np.int32)
    pred = np.full((L, S), -1, np.int32)
    left = np.full((L,), -1, np.int32)
    right = np.full((L,), -1, np.int32)

    def links(old: int, forward: bool) -> list[int]:
        lane_id = piece_lane[old]
        lane = scenario.lanes[lane_id]
        if forward:
            if old != last_piece[lane_id]:
                return [old + 1]
            return [first_piece[s] for s in lane.successors if s in first_piece]
        if old != first_piece[lane_id]:
            return [old - 1]
        return [last_piece[p] for p in lane.predecessors if p in last_piece]

    def neighbour(old: int, other: str | None) -> int:
        if other is None or other not in first_piece:
            return -1
        # The neighbour's piece whose midpoint is closest to this piece's midpoint.
        mid = pieces[old][len(pieces[old]) // 2]
        cands = range(first_piece[other], last_piece[other] + 1)
        best = min(cands, key=lambda j: np.linalg.norm(pieces[j][len(pieces[j]) // 2] - mid))
        return new_index.get(best, -1)

    for new, old in enumerate(keep):
        old = int(old)
        piece = pieces[old]
        lane_xy[new, : len(piece)] = piece
        lane_point_mask[new, : len(piece)] = True
        lane_orientation[new, : len(piece)] = polyline_yaw(piece)
        s_links = [new_index[j] for j in links(old, True) if j in new_index][:S]
        p_links = [new_index[j] for j in links(old, False) if j in new_index][:S]
        succ[new, : len(s_links)] = s_links
        pred[new, : len(p_links)] = p_links
        lane = scenario.lanes[piece_lane[old]]
        left[new] = neighbour(old, lane.left_neighbour)
        right[new] = neighbour(old, lane.right_neighbour)

    # Drivable area, clipped to the crop box, as boundary edges in the TV frame.
    r = cfg.crop_radius_m
    box = shapely.Polygon(
        frame_to_world(np.array([[-r, -r], [r, -r], [r, r], [-r, r]]), origin, yaw)
    )
    area = shapely.intersection(scenario.drivable_area, box)
    edges_world = _boundary_edges(area, cfg.max_drivable_edge_m, cfg.max_drivable_edges)
    edges = world_to_frame(edges_world, origin, yaw)
    if len(edges) > cfg.max_drivable_edges:
        raise ValueError(
            f"scenario {scenario.scenario_id}: drivable area has {len(edges)} boundary edges "
            f"within {r} m, more than SceneConfig.max_drivable_edges={cfg.max_drivable_edges}; "
            "raise it or simplify the polygons"
        )
    E = cfg.max_drivable_edges

    future = np.zeros((A, tf, 2))
    future_valid = np.zeros((A, tf), bool)
    future[:a_count] = xy_local[:, th:]
    future_valid[:a_count] = val[:, th:]
    origin_hi, origin_lo = _split_float64(origin)
    f32 = np.float32
    return Scene(
        agent_xy=_pad(hist_xy, (A, th, 2)).astype(f32),
        agent_valid=_pad(hist_valid, (A, th)),
        agent_heading=_pad(heading, (A, th)).astype(f32),
        agent_velocity=_pad(velocity, (A, th, 2)).astype(f32),
        agent_type=_pad(np.asarray(scenario.agent_types)[order].astype(np.int32), (A,), -1),
        agent_mask=_pad(np.ones(a_count, bool), (A,)),
        future_xy=future.astype(f32),
        future_valid=future_valid,
        lane_xy=lane_xy.astype(f32),
        lane_point_mask=lane_point_mask,
        lane_mask=lane_point_mask.any(-1),
        lane_orientation=lane_orientation.astype(f32),
        lane_successors=succ,
        lane_predecessors=pred,
        lane_left=left,
        lane_right=right,
        drivable_edges=_pad(edges, (E, 2, 2)).astype(f32),
        drivable_edge_mask=_pad(np.ones(len(edges), bool), (E,)),
        origin_hi=origin_hi,
        origin_lo=origin_lo,
        yaw=np.asarray(yaw, np.float32),
    )


def stack_scenes(scenes: Sequence[Scene]) -> Scene:
    """Stack equally configured scenes along a new leading batch axis B."""
    return jax.tree_util.tree_map(lambda *x: np.stack(x), *scenes)


def to_device(scene: Scene) -> Scene:
    return jax.tree_util.tree_map(jnp.asarray, scene)
