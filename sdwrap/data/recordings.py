"""Shared pieces of the readers of continuous recordings (CommonRoad, Argoverse 2 sensor logs).

A recording is a set of tracks on one uniform 10 Hz grid (`Recording`); `cut_windows` cuts it
into `Scenario`s of `num_history + num_future` steps (by default the paper's Argoverse-1 setting,
20 + 30 = 50 steps, 2 s + 3 s), one per target vehicle (TV) and window:

- Candidates. Every agent flagged `tv_candidate` (the readers flag moving-vehicle categories:
  cars, trucks, buses). Each maximal run of consecutive valid steps of a candidate gives windows
  starting at the run's first step and then every `stride_steps` steps while the window fits in
  the run, so a TV is tracked at all steps of its windows.
- Skips, counted by reason in `ReadResult.skipped` (never silent):
  `tv_track_shorter_than_window`: a run of a candidate shorter than the window (counted once per
    run; it gives no window at all);
  `tv_not_moving`: the TV's last position in the window is less than `min_displacement_m` from
    its first (parked or queued vehicles; the net displacement is less inflated by tracking
    jitter than a path length or a largest distance);
  `tv_jump`: a step of the TV faster than `max_speed_mps` (a tracking error or an id switch);
  `over_max_scenarios`: usable windows beyond `max_scenarios`.
- Agents. The TV is agent 0, then every other agent valid at any step of the window, in the
  recording's order. `tracks_valid` marks the steps where each was observed.
- Order. Scenarios are sorted by window start, then by the TV's index in the recording, so
  `max_scenarios` keeps the earliest windows.

Every scenario of a recording shares the recording's (whole) lane map and drivable area.

Also here: `midline_xy` (the centreline of a lane from its left and right boundaries) and
`resample_to_grid` (linear interpolation of irregular or non-10 Hz samples onto a 10 Hz grid).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence

import numpy as np
import shapely

from sdwrap.data.reading import ReadResult  # the one shape of a reader's result
from sdwrap.scene import Lane, Scenario

DT_S = 0.1
SKIP_REASONS = (
    "tv_track_shorter_than_window",
    "tv_not_moving",
    "tv_jump",
    "over_max_scenarios",
)


@dataclasses.dataclass
class Recording:
    """Tracks of one recording on a uniform grid of `dt_s`.

    agent_ids: (A,) ids as in the source; agent_types: (A,) int `AgentType` values;
    xy: (A, T, 2) float64 world positions [m]; valid: (A, T) bool;
    heading: (A, T) float64 yaw [rad] (NaN where unknown) or None;
    tv_candidate: (A,) bool, the agents that may become a TV.
    """

    recording_id: str
    agent_ids: Sequence[str]
    agent_types: np.ndarray
    xy: np.ndarray
    valid: np.ndarray
    heading: np.ndarray | None
    tv_candidate: np.ndarray
    dt_s: float = DT_S


def check_window_args(num_history: int, num_future: int, stride_steps: int, max_scenarios):
    """Raise ValueError for a window that cannot be cut."""
    if num_history < 1:
        raise ValueError(f"num_history={num_history}: must be >= 1")
    if num_future < 0:
        raise ValueError(f"num_future={num_future}: must be >= 0")
    if stride_steps < 1:
        raise ValueError(f"stride_steps={stride_steps}: must be >= 1")
    if max_scenarios is not None and max_scenarios < 0:
        raise ValueError(f"max_scenarios={max_scenarios}: must be >= 0 or None")


def _runs(valid: np.ndarray) -> list[tuple[int, int]]:
    """(start, stop) of the maximal runs of True in a (T,) bool array."""
    padded = np.concatenate([[False], valid, [False]]).astype(np.int8)
    edges = np.diff(padded)
    return list(zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1), strict=True))


def cut_windows(
    recording: Recording,
    lanes: Mapping[str, Lane],
    drivable_area: shapely.Geometry,
    *,
    source: str,
    num_history: int = 20,
    num_future: int = 30,
    stride_steps: int = 10,
    min_displacement_m: float = 1.0,
    max_speed_mps: float = 50.0,
    max_scenarios: int | None = None,
) -> ReadResult:
    """Cut a recording into one `Scenario` per TV and window (see the module docstring).

    Args:
      recording: tracks (A, T, 2) on a uniform grid of `recording.dt_s`.
      lanes: the lane map shared by every scenario; drivable_area: likewise.
      source: `Scenario.source`, e.g. "commonroad".
      num_history: history steps including the current one; num_future: steps after it.
      stride_steps: steps between the starts of consecutive windows of one TV.
      min_displacement_m: the TV's net displacement over the window must be at least this.
      max_speed_mps: a TV step faster than this skips the window as `tv_jump`.
      max_scenarios: keep at most this many scenarios (None: all).

    Returns:
      `ReadResult` with the scenarios and the skip counts.
    """
    check_window_args(num_history, num_future, stride_steps, max_scenarios)
    window = num_history + num_future
    skipped = dict.fromkeys(SKIP_REASONS, 0)
    xy, valid = recording.xy, recording.valid
    found: list[tuple[int, int]] = []
    for agent in np.flatnonzero(recording.tv_candidate):
        for start, stop in _runs(valid[agent]):
            if stop - start < window:
                skipped["tv_track_shorter_than_window"] += 1
                continue
            for first in range(start, stop - window + 1, stride_steps):
                path = xy[agent, first : first + window]
                if np.linalg.norm(path[-1] - path[0]) < min_displacement_m:
                    skipped["tv_not_moving"] += 1
                    continue
                step_m = np.linalg.norm(np.diff(path, axis=0), axis=-1)
                if np.max(step_m, initial=0.0) > max_speed_mps * recording.dt_s:
                    skipped["tv_jump"] += 1
                    continue
                found.append((first, int(agent)))
    found.sort()
    if max_scenarios is not None and len(found) > max_scenarios:
        skipped["over_max_scenarios"] = len(found) - max_scenarios
        found = found[:max_scenarios]

    scenarios = []
    ids = [str(i) for i in recording.agent_ids]
    for first, tv in found:
        steps = slice(first, first + window)
        present = valid[:, steps].any(axis=1)
        present[tv] = False
        order = np.concatenate([[tv], np.flatnonzero(present)])
        win_valid = valid[order, steps]
        win_xy = np.where(win_valid[..., None], xy[order, steps], 0.0)
        heading = None
        if recording.heading is not None:
            heading = np.where(win_valid, recording.heading[order, steps], np.nan)
        scenarios.append(
            Scenario(
                scenario_id=f"{recording.recording_id}_{ids[tv]}_{first:05d}",
                tracks_xy=win_xy,
                tracks_valid=win_valid,
                agent_types=np.asarray(recording.agent_types, np.int32)[order],
                tv_index=0,
                lanes=lanes,
                drivable_area=drivable_area,
                num_history=num_history,
                dt_s=recording.dt_s,
                tracks_heading=heading,
                agent_ids=[ids[a] for a in order],
                source=source,
            )
        )
    return ReadResult(scenarios=scenarios, skipped=skipped)


# ----------------------------------------------------------------------------------------------
# Geometry and time helpers.


def polyline_length_m(xy: np.ndarray) -> float:
    return float(np.sum(np.linalg.norm(np.diff(xy, axis=0), axis=1)))


def resample_count(xy: np.ndarray, count: int) -> np.ndarray:
    """(count, 2) points at uniform arc length along an (n, 2) polyline, both ends kept."""
    xy = np.asarray(xy, np.float64)
    step = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(step)])
    if arc[-1] <= 0.0:
        return np.repeat(xy[:1], count, axis=0)
    targets = np.linspace(0.0, arc[-1], count)
    return np.stack([np.interp(targets, arc, xy[:, 0]), np.interp(targets, arc, xy[:, 1])], -1)


def midline_xy(left_xy: np.ndarray, right_xy: np.ndarray, spacing_m: float = 1.0) -> np.ndarray:
    """(n, 2) centreline of a lane: both (k, 2) boundaries, in driving direction, resampled by
    arc length to the same count n (at most `spacing_m` apart, at least as many points as the
    denser boundary) and averaged point by point."""
    longest = max(polyline_length_m(left_xy), polyline_length_m(right_xy))
    count = max(len(left_xy), len(right_xy), int(np.ceil(longest / spacing_m)) + 1, 2)
    return 0.5 * (resample_count(left_xy, count) + resample_count(right_xy, count))


def lane_width_m(centre_xy: np.ndarray, left_xy: np.ndarray, right_xy: np.ndarray) -> float:
    """Mean over the (n, 2) centreline vertices of the distance to the left plus the distance to
    the right boundary."""
    points = shapely.points(centre_xy)
    width = shapely.distance(points, shapely.LineString(left_xy)) + shapely.distance(
        points, shapely.LineString(right_xy)
    )
    return float(np.mean(width))


def lane_polygon(left_xy: np.ndarray, right_xy: np.ndarray) -> shapely.Geometry:
    """The area between two (k, 2) boundaries: the left one, then the right one reversed."""
    ring = np.concatenate([left_xy, right_xy[::-1]])
    return shapely.make_valid(shapely.Polygon(ring))


def resample_to_grid(
    sample_t_s: np.ndarray,
    xy: np.ndarray,
    valid: np.ndarray,
    heading: np.ndarray | None,
    grid_t_s: np.ndarray,
    *,
    max_gap_s: float,
    snap_s: float = 0.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Linear interpolation of samples at times (S,) onto a grid (T,), per agent.

    Args:
      sample_t_s: (S,) increasing sample times [s].
      xy: (A, S, 2) positions; valid: (A, S) bool; heading: (A, S) yaw [rad] or None (it is
        unwrapped between the two samples, NaN stays NaN).
      grid_t_s: (T,) target times [s].
      max_gap_s: a grid time is valid only between two valid samples of the agent at most this
        far apart (gaps are never bridged).
      snap_s: a grid time at most this far outside an agent's first or last valid sample takes
        that sample's value (absorbs timestamp jitter at the ends).

    Returns:
      xy (A, T, 2), valid (A, T), heading (A, T) or None.
    """
    sample_t_s = np.asarray(sample_t_s, np.float64)
    grid_t_s = np.asarray(grid_t_s, np.float64)
    A, T = xy.shape[0], len(grid_t_s)
    out_xy = np.zeros((A, T, 2))
    out_valid = np.zeros((A, T), bool)
    out_heading = None if heading is None else np.full((A, T), np.nan)
    for a in range(A):
        idx = np.flatnonzero(valid[a])
        if len(idx) == 0:
            continue
        t = sample_t_s[idx]
        # Bracketing samples of every grid time.
        hi = np.searchsorted(t, grid_t_s, side="left")
        lo = hi - 1
        exact = (hi < len(t)) & (np.abs(t[np.minimum(hi, len(t) - 1)] - grid_t_s) <= 1e-9)
        lo = np.where(exact, hi, lo)
        before = (lo < 0) & (t[0] - grid_t_s <= snap_s)
        after = (hi >= len(t)) & (grid_t_s - t[-1] <= snap_s)
        lo = np.where(before, 0, np.where(after, len(t) - 1, lo))
        hi = np.where(exact | before | after, lo, hi)
        ok = (lo >= 0) & (hi < len(t))
        lo_c, hi_c = np.clip(lo, 0, len(t) - 1), np.clip(hi, 0, len(t) - 1)
        gap = t[hi_c] - t[lo_c]
        ok &= gap <= max_gap_s + 1e-9
        w = np.where(gap > 0, (grid_t_s - t[lo_c]) / np.where(gap > 0, gap, 1.0), 0.0)
        w = np.clip(w, 0.0, 1.0)
        p0, p1 = xy[a, idx[lo_c]], xy[a, idx[hi_c]]
        out_xy[a] = np.where(ok[:, None], p0 + w[:, None] * (p1 - p0), 0.0)
        out_valid[a] = ok
        if heading is not None:
            h0, h1 = heading[a, idx[lo_c]], heading[a, idx[hi_c]]
            dh = np.angle(np.exp(1j * (h1 - h0)))
            h = np.angle(np.exp(1j * (h0 + w * dh)))
            out_heading[a] = np.where(ok, h, np.nan)
    return out_xy, out_valid, out_heading
