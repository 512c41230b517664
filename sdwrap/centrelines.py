"""Identification of the relevant centrelines: a host-side walk over a scene's lane graph.

Shape legend: N centrelines (`max_centrelines`, the paper's N_max), M points per centreline,
L lane pieces, Pl points per lane piece, Tf future steps, K pieces per centreline.

The paper ("Identification of Relevant Centrelines") takes "the closest lane with an orientation
offset below pi/4 as the current lane", extends it to 110 m and, "at intersections and forks",
duplicates the centreline and follows each successor. `find_centrelines` does this on the numpy
arrays of one TV-frame `Scene` (TV at the origin, heading along +x), so it also works on a scene
whose `lane_xy` were perturbed (scene attack): only the arrays are read, never the `Scenario`.

Algorithm:
1. Start piece. For every valid lane piece, project the TV position (0, 0) onto its polyline.
   A piece qualifies if that distance is at most `max_start_distance_m` and the tangent at the
   projection (the direction of the nearest segment) is within `heading_gate_rad` of the TV
   heading `scene.agent_heading[0, -1]`. The closest qualifying piece is the start; pieces within
   1 mm of the closest distance count as tied and then a piece the TV projects into (not onto its
   first vertex) wins, then the lower index. This makes a TV just before a fork start on the
   incoming piece, so every branch of the fork is found.
2. Forward walk. From the projection, a depth-first search over `scene.lane_successors` until the
   sequence reaches `ahead_m` ahead of the TV. At a fork the sequence is duplicated, one per
   successor, at every level (forks within forks multiply). A piece already in the sequence is
   never entered again, so cycles (ring roads) terminate. A branch that ends early (a dead end,
   the edge of the cropped map, or only visited successors left) is extended straight along its
   last segment direction to `ahead_m`.
3. Backward extension. Each sequence is extended over `scene.lane_predecessors` until it covers
   the TV's history path length (sum of the valid 0.1 s steps of `scene.agent_xy[0]`) plus
   `behind_margin_m` behind the TV. Where a piece has several predecessors (a merge), the one
   with the smallest mean distance to the valid TV history points is taken (ties: lower index);
   without a usable predecessor the sequence is extended straight backwards along its first
   segment direction.
4. Resampling. The chained polyline from `behind` to `ahead_m` is resampled uniformly in arc
   length at a spacing of at most `spacing_m` (both ends kept), then lightly smoothed:
   `smoothing_passes` passes of a 3-point moving average on the interior points, the two end
   points fixed. At 1 m spacing one pass moves a point on a 10 m radius bend by about 3 cm and
   removes the kinks at joints between pieces. If a sequence would need more than M points, the
   part behind the TV is shortened first, then the far part ahead.

Ordering (deterministic): at every fork the successors are visited in order of increasing
absolute turning angle (the heading change from the end of the current piece to the end of the
successor piece, rounded to 0.001 rad), ties broken by the lower piece index. The output lists
the sequences in that depth-first order, so the straightest sequence comes first. If more than
N sequences are found, the first N are kept and `num_found` reports how many there were (the
search itself stops after `max_search_sequences`).

Fallback: when no lane piece qualifies (the TV off the map, reversing against the lane, standing
on a crossing lane), the single reference line is the TV's own extrapolated path: a straight
line through the TV along its current heading from -(history path length + `behind_margin_m`) to
+`ahead_m`, flagged with `is_fallback=True` (`num_found` is 0, `mask[0]` is True).

`training_centreline` chooses the training frame C*: the valid centreline with minimal average
displacement to the ground-truth future (paper, "Learning"); it is pure JAX.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from sdwrap.checks import check_finite
from sdwrap.frenet import to_frenet
from sdwrap.scene import Scene

_TIE_DISTANCE_M = 1e-3
_TURN_ROUNDING_RAD = 1e-3
_MIN_STEP_M = 1e-6
# How much farther than `max_start_distance_m` the padded-array bound of `_LaneGraph.near_origin`
# looks: it measures to segments that `_drop_repeats` may merge (by at most `_MIN_STEP_M` per
# dropped point), so a piece the exact test accepts is never left out.
_NEAR_SLACK_M = 1e-3


@dataclasses.dataclass(frozen=True)
class CentrelineConfig:
    """Settings of the lane-graph walk and the padded output.

    max_centrelines: N, the most centrelines kept; points: M, points per centreline;
    spacing_m: the largest distance between resampled points; ahead_m: length ahead of the TV;
    heading_gate_rad: the largest heading offset between the TV and its start lane;
    max_start_distance_m: a lane farther than this from the TV does not qualify as start lane;
    behind_margin_m: covered behind the TV in addition to its history path length;
    smoothing_passes: 3-point moving-average passes after resampling (0: none);
    max_pieces: K, lane pieces recorded per centreline; max_search_sequences: the walk stops
      after finding this many sequences (bounds the search in dense lane graphs).
    """

    max_centrelines: int = 8
    points: int = 200
    spacing_m: float = 1.0
    ahead_m: float = 110.0
    heading_gate_rad: float = math.pi / 4
    max_start_distance_m: float = 5.0
    behind_margin_m: float = 10.0
    smoothing_passes: int = 1
    max_pieces: int = 64
    max_search_sequences: int = 1024

    def __post_init__(self):
        positive = {
            "max_centrelines": self.max_centrelines,
            "spacing_m": self.spacing_m,
            "ahead_m": self.ahead_m,
            "heading_gate_rad": self.heading_gate_rad,
            "max_pieces": self.max_pieces,
            "max_search_sequences": self.max_search_sequences,
        }
        for name, value in positive.items():
            if not value > 0:
                raise ValueError(f"CentrelineConfig.{name} must be positive, got {value}")
        if self.points < 2:
            raise ValueError(f"CentrelineConfig.points must be at least 2, got {self.points}")
        for name in ("max_start_distance_m", "behind_margin_m", "smoothing_passes"):
            if getattr(self, name) < 0:
                raise ValueError(f"CentrelineConfig.{name} must be >= 0, got {getattr(self, name)}")


@struct.dataclass
class Centrelines:
    """Padded reference lines of one scene (a leading batch axis B when stacked).

    xy (N, M, 2) float32: points in the scene frame, in driving direction;
    point_mask (N, M) bool: valid points, always a prefix;
    mask (N,) bool: valid centrelines, always a prefix;
    lane_pieces (N, K) int32: the scene lane pieces each centreline follows in driving order,
      -1 padded (all -1 for the fallback line);
    is_fallback () bool: the single line is the TV's extrapolated path, no lane qualified;
    num_found () int32: lane sequences found before truncation to N (0 for the fallback).
    """

    xy: jax.Array
    point_mask: jax.Array
    mask: jax.Array
    lane_pieces: jax.Array
    is_fallback: jax.Array
    num_found: jax.Array


# ----------------------------------------------------------------------------------------------
# Polyline helpers (host side, numpy, float64).


def _wrap(angle):
    return (angle + np.pi) % (2 * np.pi) - np.pi


def _project_point(point: np.ndarray, poly: np.ndarray) -> tuple[float, float, int]:
    """Distance, arc length of the foot point and nearest segment of `point` on (n, 2) `poly`."""
    a, b = poly[:-1], poly[1:]
    ab = b - a
    length2 = np.einsum("ij,ij->i", ab, ab)
    t = np.clip(np.einsum("ij,ij->i", point - a, ab) / np.maximum(length2, 1e-18), 0.0, 1.0)
    foot = a + t[:, None] * ab
    dist = np.linalg.norm(point - foot, axis=1)
    seg = int(np.argmin(dist))
    arc = np.concatenate([[0.0], np.cumsum(np.sqrt(length2))])
    return float(dist[seg]), float(arc[seg] + t[seg] * np.sqrt(length2[seg])), seg


def _distance_to_polyline(points: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """(P,) distances of (P, 2) points to an (n, 2) polyline."""
    a, b = poly[:-1][None], poly[1:][None]
    ab = b - a
    ap = points[:, None] - a
    t = np.clip(np.sum(ap * ab, -1) / np.maximum(np.sum(ab * ab, -1), 1e-18), 0.0, 1.0)
    return np.min(np.linalg.norm(ap - t[..., None] * ab, axis=-1), axis=1)


def _yaw(v: np.ndarray) -> float:
    return float(np.arctan2(v[1], v[0]))


def _arc(poly: np.ndarray) -> np.ndarray:
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(poly, axis=0), axis=1))])


def _drop_repeats(poly: np.ndarray) -> np.ndarray:
    step = np.linalg.norm(np.diff(poly, axis=0), axis=1)
    return poly[np.concatenate([[True], step > _MIN_STEP_M])]


def _smooth(xy: np.ndarray, passes: int) -> np.ndarray:
    """3-point moving average of the interior points, end points fixed."""
    for _ in range(passes):
        if len(xy) < 3:
            break
        inner = (xy[:-2] + xy[1:-1] + xy[2:]) / 3.0
        xy = np.concatenate([xy[:1], inner, xy[-1:]])
    return xy


# ----------------------------------------------------------------------------------------------
# The lane graph of one scene.


class _LaneGraph:
    """Per-piece polylines (float64, repeats dropped; None for a piece with fewer than two
    distinct points), lengths and validated links of one scene.

    The tables come from one numpy pass over the padded (L, Pl) arrays: a perturbed map is
    searched once (54 times per scene in the benchmark), and building pieces one by one in
    Python was most of a search's time. A piece whose valid points are not a prefix of its
    row, or that has repeated points to drop, is built on its own, as `_polyline` says.
    """

    def __init__(self, lane_xy, lane_point_mask, lane_mask, successors, predecessors):
        self.lane_xy, self.lane_point_mask, self.lane_mask = lane_xy, lane_point_mask, lane_mask
        self.count = lane_xy.shape[0]
        self._tables = {"successors": successors, "predecessors": predecessors}
        self._polylines: dict[int, np.ndarray | None] = {}
        self._lengths: dict[int, float] = {}
        self._links: dict[tuple[str, int], list[int]] = {}
        # Only the valid pieces (a third of the padded rows on the embedded data).
        rows = np.flatnonzero(lane_mask)
        valid = lane_point_mask[rows]
        count = valid.sum(1)
        prefix = ~np.any(valid[:, 1:] > valid[:, :-1], axis=1)
        xy = lane_xy[rows]
        # |step| as np.linalg.norm computes it (x^2 + y^2, then the root), without its
        # reduction over a length-2 axis, which costs 5x more on these small arrays.
        dx, dy = np.diff(xy[..., 0], axis=1), np.diff(xy[..., 1], axis=1)
        step = np.sqrt(dx * dx + dy * dy)  # (rows, Pl - 1)
        inner = np.arange(step.shape[1])[None] < (count - 1)[:, None]
        repeats = np.any(inner & (step <= _MIN_STEP_M), axis=1)
        # The common piece: its valid points lead its row and none repeats, so its polyline is
        # that prefix and its length the running sum of the steps along it, as `_arc` adds them.
        plain = prefix & ~repeats & (count >= 2)
        if step.shape[1]:
            arc = np.cumsum(np.where(inner, step, 0.0), axis=1)
            lengths = arc[np.arange(len(rows)), np.maximum(count - 2, 0)]
        else:
            lengths = np.zeros(len(rows))
        # The plain pieces' point counts, and their lengths as the first entries of the cache.
        self._plain = dict(zip(rows[plain].tolist(), count[plain].tolist(), strict=True))
        self._lengths.update(zip(rows[plain].tolist(), lengths[plain].tolist(), strict=True))
        self._rows, self._valid, self._xy = rows, valid, xy

    def polyline(self, j: int) -> np.ndarray | None:
        if j not in self._polylines:
            if j in self._plain:
                self._polylines[j] = self.lane_xy[j, : self._plain[j]]
            else:
                self._polylines[j] = self._polyline(j)
        return self._polylines[j]

    def _polyline(self, j: int) -> np.ndarray | None:
        if not self.lane_mask[j]:
            return None
        pts = self.lane_xy[j][self.lane_point_mask[j]].astype(np.float64)
        pts = _drop_repeats(pts) if len(pts) else pts  # a valid piece with no valid point
        return pts if len(pts) >= 2 else None

    def is_piece(self, j: int) -> bool:
        return j in self._plain or self.polyline(j) is not None

    def links(self, table: str, j: int) -> list[int]:
        """The valid pieces of `table` ("successors" / "predecessors") of piece j, in order."""
        key = (table, j)
        if key not in self._links:
            if not self.is_piece(j):
                self._links[key] = []
            else:
                row = [int(k) for k in self._tables[table][j] if 0 <= k < self.count]
                self._links[key] = list(dict.fromkeys(k for k in row if self.is_piece(k)))
        return self._links[key]

    def near_origin(self, radius: float) -> np.ndarray:
        """Indices of the valid pieces that may pass within `radius` of the origin (a cheap,
        generous bound over the padded arrays; the exact test is `_project_point`'s)."""
        reach = radius + _NEAR_SLACK_M
        valid, xy = self._valid, self._xy  # the valid pieces' rows
        # First by the box around each piece's valid points, which holds all its segments:
        # most pieces of a map are far from the TV.
        x, y = xy[..., 0], xy[..., 1]
        gap_x = np.maximum(np.where(valid, x, np.inf).min(1), -np.where(valid, x, -np.inf).max(1))
        gap_y = np.maximum(np.where(valid, y, np.inf).min(1), -np.where(valid, y, -np.inf).max(1))
        gap_x, gap_y = np.maximum(gap_x, 0.0), np.maximum(gap_y, 0.0)
        near = gap_x * gap_x + gap_y * gap_y <= reach * reach
        rows, valid, xy = self._rows[near], valid[near], xy[near]
        # The valid points of each piece first, in order, as `_polyline` chains them.
        if np.any(valid[:, 1:] > valid[:, :-1]):  # not prefixes (rare): compact them
            order = np.argsort(~valid, axis=1, kind="stable")
            valid = np.take_along_axis(valid, order, 1)
            xy = np.take_along_axis(xy, order[..., None], 1)
        xy = np.where(valid[..., None], xy, 0.0)
        a, b = xy[:, :-1], xy[:, 1:]
        ab = b - a
        t = np.clip(
            -np.einsum("lpi,lpi->lp", a, ab) / np.maximum(np.einsum("lpi,lpi->lp", ab, ab), 1e-18),
            0.0,
            1.0,
        )
        dist = np.linalg.norm(a + t[..., None] * ab, axis=-1)
        # A segment between two valid points; a one-point piece (which `_polyline` rejects
        # anyway) by its point's distance.
        dist = np.where(valid[:, :-1] & valid[:, 1:], dist, np.inf)
        point = np.where(valid, np.linalg.norm(xy, axis=-1), np.inf)
        nearest = np.minimum(dist.min(1, initial=np.inf), point.min(1))
        return rows[nearest <= reach]

    def length(self, j: int) -> float:
        if j not in self._lengths:
            self._lengths[j] = float(_arc(self.polyline(j))[-1])
        return self._lengths[j]

    def end_yaw(self, j: int) -> float:
        poly = self.polyline(j)
        return _yaw(poly[-1] - poly[-2])


@dataclasses.dataclass
class _Sequence:
    """A chain of lane pieces, the start piece at `start_pos`, and its straight extensions."""

    pieces: list[int]
    start_pos: int
    straight_behind_m: float = 0.0
    straight_ahead_m: float = 0.0


def _find_start(graph: _LaneGraph, heading: float, cfg: CentrelineConfig):
    """(piece, arc length of the TV's projection) of the start piece, or None."""
    origin = np.zeros(2)
    candidates = []
    for j in graph.near_origin(cfg.max_start_distance_m):
        j = int(j)
        poly = graph.polyline(j)
        if poly is None:
            continue
        dist, arc, seg = _project_point(origin, poly)
        if dist > cfg.max_start_distance_m:
            continue
        if abs(_wrap(_yaw(poly[seg + 1] - poly[seg]) - heading)) >= cfg.heading_gate_rad:
            continue
        candidates.append((dist, arc, j))
    if not candidates:
        return None
    closest = min(c[0] for c in candidates)
    tied = [c for c in candidates if c[0] <= closest + _TIE_DISTANCE_M]
    dist, arc, j = min(tied, key=lambda c: (c[1] <= _MIN_STEP_M, c[2]))
    return j, arc


def _successor_order(graph: _LaneGraph, j: int, candidates: list[int]) -> list[int]:
    yaw = graph.end_yaw(j)

    def key(k):
        turn = abs(_wrap(graph.end_yaw(k) - yaw))
        return (round(turn / _TURN_ROUNDING_RAD), k)

    return sorted(candidates, key=key)


def _walk_forward(graph: _LaneGraph, start: int, ahead0: float, cfg) -> list[_Sequence]:
    """Depth-first search over successors; one `_Sequence` per branch, straightest first."""
    found: list[_Sequence] = []

    def visit(path: list[int], ahead: float) -> None:
        if len(found) >= cfg.max_search_sequences:
            return
        if ahead >= cfg.ahead_m:
            found.append(_Sequence(list(path), 0))
            return
        nxt = [k for k in graph.links("successors", path[-1]) if k not in path]
        if not nxt:
            found.append(_Sequence(list(path), 0, straight_ahead_m=cfg.ahead_m - ahead))
            return
        for k in _successor_order(graph, path[-1], nxt):
            path.append(k)
            visit(path, ahead + graph.length(k))
            path.pop()

    visit([start], ahead0)
    return found


def _extend_backward(
    graph: _LaneGraph, seq: _Sequence, behind0: float, needed_m: float, history: np.ndarray
) -> None:
    """Prepend predecessors (closest to the TV history at merges) until `needed_m` is covered."""
    behind = behind0
    while behind < needed_m:
        first = seq.pieces[0]
        preds = [k for k in graph.links("predecessors", first) if k not in seq.pieces]
        if not preds:
            seq.straight_behind_m = needed_m - behind
            return
        if len(preds) > 1 and len(history):
            score = {
                k: float(np.mean(_distance_to_polyline(history, graph.polyline(k)))) for k in preds
            }
            preds = sorted(preds, key=lambda k: (score[k], k))
        else:
            preds = sorted(preds)
        seq.pieces.insert(0, preds[0])
        seq.start_pos += 1
        behind += graph.length(preds[0])


def _chain(graph: _LaneGraph, seq: _Sequence, start_arc: float):
    """Concatenate a sequence into one polyline.

    Returns the (n, 2) polyline, the arc length of the TV's projection on it, and per piece its
    (arc start, arc end) on the polyline.
    """
    parts, spans, offset = [], [], 0.0
    first = graph.polyline(seq.pieces[0])
    if seq.straight_behind_m > 0:
        direction = first[1] - first[0]
        direction /= np.linalg.norm(direction)
        parts.append((first[0] - seq.straight_behind_m * direction)[None])
    tv_arc = 0.0
    for pos, j in enumerate(seq.pieces):
        poly = graph.polyline(j)
        if parts and np.linalg.norm(parts[-1][-1] - poly[0]) <= _MIN_STEP_M:
            poly_part = poly[1:]
        else:
            poly_part = poly
            if parts:
                # After the straight extension behind, or across a gap between pieces (a
                # perturbed scene): the joint is a straight segment.
                offset += float(np.linalg.norm(poly[0] - parts[-1][-1]))
        length = graph.length(j)
        if pos == seq.start_pos:
            tv_arc = offset + start_arc
        spans.append((offset, offset + length))
        offset += length
        parts.append(poly_part)
    if seq.straight_ahead_m > 0:
        last = graph.polyline(seq.pieces[-1])
        direction = last[-1] - last[-2]
        direction /= np.linalg.norm(direction)
        parts.append((last[-1] + seq.straight_ahead_m * direction)[None])
    return np.concatenate(parts), tv_arc, spans


def _resample_window(poly: np.ndarray, tv_arc: float, behind_m: float, ahead_m: float, cfg):
    """Points from `behind_m` behind to `ahead_m` ahead of the TV's projection, shortened to M."""
    poly = _drop_repeats(poly)
    arc = _arc(poly)
    behind_m = min(behind_m, tv_arc)
    ahead_m = min(ahead_m, arc[-1] - tv_arc)
    budget = (cfg.points - 1) * cfg.spacing_m
    behind_m = max(0.0, min(behind_m, budget - ahead_m))  # trim behind first,
    ahead_m = min(ahead_m, budget - behind_m)  # then the far part ahead
    lo, hi = tv_arc - behind_m, tv_arc + ahead_m
    count = min(cfg.points, int(math.ceil((hi - lo) / cfg.spacing_m - 1e-9)) + 1)
    targets = np.linspace(lo, hi, max(count, 2))
    xy = np.stack([np.interp(targets, arc, poly[:, 0]), np.interp(targets, arc, poly[:, 1])], -1)
    return _smooth(xy, cfg.smoothing_passes), lo, hi


def _history(scene_agent_xy, scene_agent_valid) -> tuple[np.ndarray, float]:
    """Valid TV history points (H, 2) and the path length over consecutive valid steps [m]."""
    xy = np.asarray(scene_agent_xy[0], np.float64)
    valid = np.asarray(scene_agent_valid[0], bool)
    both = valid[1:] & valid[:-1]
    steps = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    return xy[valid], float(np.sum(steps[both]))


def _check_scene(scene: Scene) -> None:
    agent_xy = np.asarray(scene.agent_xy)
    if agent_xy.ndim != 3:
        raise ValueError(
            f"scene.agent_xy has shape {agent_xy.shape}; find_centrelines takes one scene "
            "(A, Th, 2), call it per scene of a batch"
        )
    if not bool(np.asarray(scene.agent_mask)[0]):
        raise ValueError("scene.agent_mask[0] is False: the scene has no TV at agent index 0")
    if not bool(np.asarray(scene.agent_valid)[0, -1]):
        raise ValueError(
            "scene.agent_valid[0, -1] is False: the TV has no position at the current step"
        )
    check_finite("scene.agent_xy[0]", agent_xy[0], np.asarray(scene.agent_valid)[0])
    heading = float(np.asarray(scene.agent_heading)[0, -1])
    if not np.isfinite(heading):
        raise ValueError(f"scene.agent_heading[0, -1] is {heading}: the TV heading must be finite")
    check_finite("scene.lane_xy", scene.lane_xy, scene.lane_point_mask)


def search_inputs(scene: Scene) -> Scene:
    """The part of a scene (any leading dims) that `find_centrelines` reads: the TV alone
    (agent 0) and the lanes' points and links, without the other agents, the lane
    orientations and the drivable area. The same search result for a third of the bytes, for
    a caller that ships scenes to worker processes."""
    tv = {
        f: np.asarray(getattr(scene, f))[..., :1, :, :]
        for f in ("agent_xy", "agent_velocity", "future_xy")
    }
    tv |= {
        f: np.asarray(getattr(scene, f))[..., :1, :]
        for f in ("agent_valid", "agent_heading", "future_valid")
    }
    tv |= {f: np.asarray(getattr(scene, f))[..., :1] for f in ("agent_type", "agent_mask")}
    edges = np.asarray(scene.drivable_edges)
    return scene.replace(
        **tv,
        lane_orientation=np.asarray(scene.lane_orientation)[..., :0],
        drivable_edges=edges[..., :0, :, :],
        drivable_edge_mask=np.asarray(scene.drivable_edge_mask)[..., :0],
    )


def find_centrelines(scene: Scene, config: CentrelineConfig = CentrelineConfig()) -> Centrelines:
    """Find the reference lines the TV could follow in one Cartesian TV-frame scene.

    Args:
      scene: one `Scene` (no batch axis) with numpy or jax leaves: the TV at agent index 0 and
        its current position at the origin; lane pieces `lane_xy` (L, Pl, 2) with
        `lane_point_mask`, `lane_mask` and the link tables `lane_successors` /
        `lane_predecessors` (L, S), -1 padded.
      config: walk and output settings.

    Returns:
      `Centrelines` with numpy leaves (see the module docstring for the rules).

    Raises:
      ValueError naming the field when the scene is batched, has no valid TV at the current step
      or has non-finite valid coordinates.
    """
    cfg = config
    _check_scene(scene)
    heading = float(np.asarray(scene.agent_heading)[0, -1])
    history, history_length_m = _history(scene.agent_xy, scene.agent_valid)
    tv = np.asarray(scene.agent_xy, np.float64)[0, -1]
    history = history - tv  # the walk works relative to the TV (the origin of a TV-frame scene)
    behind_needed_m = history_length_m + cfg.behind_margin_m
    graph = _LaneGraph(
        np.asarray(scene.lane_xy, np.float64) - tv,
        np.asarray(scene.lane_point_mask, bool),
        np.asarray(scene.lane_mask, bool),
        np.asarray(scene.lane_successors),
        np.asarray(scene.lane_predecessors),
    )

    N, M, K = cfg.max_centrelines, cfg.points, cfg.max_pieces
    xy_out = np.zeros((N, M, 2), np.float32)
    point_mask = np.zeros((N, M), bool)
    mask = np.zeros((N,), bool)
    pieces_out = np.full((N, K), -1, np.int32)

    start = _find_start(graph, heading, cfg)
    if start is None:
        direction = np.array([np.cos(heading), np.sin(heading)])
        line = np.stack([-behind_needed_m * direction, cfg.ahead_m * direction])
        xy, _, _ = _resample_window(line, behind_needed_m, behind_needed_m, cfg.ahead_m, cfg)
        xy_out[0, : len(xy)] = xy + tv
        point_mask[0, : len(xy)] = True
        mask[0] = True
        return Centrelines(
            xy=xy_out,
            point_mask=point_mask,
            mask=mask,
            lane_pieces=pieces_out,
            is_fallback=np.asarray(True),
            num_found=np.asarray(0, np.int32),
        )

    start_piece, start_arc = start
    ahead0 = graph.length(start_piece) - start_arc
    sequences = _walk_forward(graph, start_piece, ahead0, cfg)
    for n, seq in enumerate(sequences[:N]):
        _extend_backward(graph, seq, start_arc, behind_needed_m, history)
        poly, tv_arc, spans = _chain(graph, seq, start_arc)
        xy, lo, hi = _resample_window(poly, tv_arc, behind_needed_m, cfg.ahead_m, cfg)
        xy_out[n, : len(xy)] = xy + tv
        point_mask[n, : len(xy)] = True
        mask[n] = True
        used = [j for j, (a, b) in zip(seq.pieces, spans, strict=True) if b > lo and a < hi]
        used = used[-K:]  # more pieces than K: drop the ones farthest behind
        pieces_out[n, : len(used)] = used
    return Centrelines(
        xy=xy_out,
        point_mask=point_mask,
        mask=mask,
        lane_pieces=pieces_out,
        is_fallback=np.asarray(False),
        num_found=np.asarray(len(sequences), np.int32),
    )


@jax.jit
def average_displacement(
    centrelines: Centrelines, future_xy: jax.Array, future_valid: jax.Array
) -> jax.Array:
    """(N,) mean over valid future steps of |d|, the distance of the future to each centreline.

    Args:
      centrelines: one scene's `Centrelines` (N, M, 2).
      future_xy: (Tf, 2) ground-truth future in the scene frame.
      future_valid: (Tf,) bool.

    Returns:
      (N,) float32; +inf for invalid centrelines; 0 where no future step is valid.
    """
    future_xy = jnp.asarray(future_xy, jnp.float32)
    valid = jnp.asarray(future_valid, bool)

    def one(xy, point_mask):
        d = jnp.abs(to_frenet(future_xy, xy, point_mask)[:, 1])
        d = jnp.where(valid, d, 0.0)
        return jnp.sum(d) / jnp.maximum(jnp.sum(valid), 1)

    mean_d = jax.vmap(one)(jnp.asarray(centrelines.xy), jnp.asarray(centrelines.point_mask))
    usable = jnp.asarray(centrelines.mask) & jnp.isfinite(mean_d)
    return jnp.where(usable, mean_d, jnp.inf)


@jax.jit
def training_centreline(
    centrelines: Centrelines, future_xy: jax.Array, future_valid: jax.Array
) -> jax.Array:
    """C*: index () int32 of the valid centreline with minimal average displacement.

    Jitted; vmappable over scenes (`jax.vmap(training_centreline)` on stacked `Centrelines`
    (B, N, M, 2), futures (B, Tf, 2) and masks (B, Tf)). The displacement of a future step is
    |d| from `sdwrap.frenet.to_frenet`, the lateral distance to the centreline (beyond the ends
    of the line, to its straight extension). Ties go to the lower index (the straighter line).

    Args:
      centrelines: one scene's `Centrelines` (N, M, 2).
      future_xy: (Tf, 2) ground-truth future in the scene frame.
      future_valid: (Tf,) bool.
    """
    return jnp.argmin(average_displacement(centrelines, future_xy, future_valid)).astype(jnp.int32)
