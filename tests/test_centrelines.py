"""Identification of relevant centrelines (paper: "Identification of Relevant Centrelines").

Hand-built lane graphs in a world frame where the TV stands at the origin heading +x at its
current step (so world = TV frame), driving at 10 m/s: 19 steps of 1 m make a history path of
19 m, so every centreline should reach 19 + 10 m behind and 110 m ahead. In the sketches `>`
marks the TV, `o` a joint between lanes, `x` a dead end, and letters name the lanes.
"""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import shapely
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from roads import (
    AV2_SAMPLE,
    DT_S,
    HISTORY_M,
    NUM_FUTURE,
    NUM_HISTORY,
    SPEED_MPS,
    along,
    arc,
    graph,
    line,
    scenario,
    straight_history,
    then_straight,
)

from sdwrap import metrics
from sdwrap.baselines import constant_acceleration_sd
from sdwrap.centrelines import (
    CentrelineConfig,
    Centrelines,
    find_centrelines,
    training_centreline,
)
from sdwrap.data.av2 import load_scenario
from sdwrap.scene import (
    AgentType,
    build_scene,
    scene_to_world,
    stack_scenes,
    to_device,
)

BEHIND_M = HISTORY_M + CentrelineConfig().behind_margin_m


def find(lanes, config: CentrelineConfig | None = None, **kwargs):
    """(scene, centrelines) of a hand-built scenario, with the layout checks applied."""
    config = CentrelineConfig() if config is None else config
    scene = build_scene(scenario(lanes, **kwargs))
    found = find_centrelines(scene, config)
    check_layout(found, config)
    return scene, found


def check_layout(found: Centrelines, config: CentrelineConfig) -> None:
    """Shapes, dtypes, prefix masks, spacing; valid pieces form a prefix of each row."""
    n, m, k = config.max_centrelines, config.points, config.max_pieces
    assert found.xy.shape == (n, m, 2) and found.xy.dtype == np.float32
    assert found.point_mask.shape == (n, m) and found.point_mask.dtype == bool
    assert found.mask.shape == (n,) and found.lane_pieces.shape == (n, k)
    assert found.lane_pieces.dtype == np.int32
    assert np.asarray(found.is_fallback).shape == () and np.asarray(found.num_found).shape == ()

    def is_prefix(row):
        return not np.any(row[1:] & ~row[:-1])

    assert is_prefix(found.mask)
    for i in range(n):
        assert is_prefix(found.point_mask[i])
        assert is_prefix(found.lane_pieces[i] >= 0)
        assert found.point_mask[i].any() == found.mask[i]
        pts = found.xy[i][found.point_mask[i]]
        assert np.all(found.xy[i][~found.point_mask[i]] == 0)
        if len(pts) > 1:
            step = np.linalg.norm(np.diff(pts, axis=0), axis=1)
            assert step.max() <= config.spacing_m * 1.01 and step.min() > 0.5 * config.spacing_m


def valid_lines(found: Centrelines) -> list[np.ndarray]:
    return [found.xy[i][found.point_mask[i]].astype(float) for i in np.flatnonzero(found.mask)]


def distance_to_polyline(points: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """(P,) distances of (P, 2) points to an (n, 2) polyline."""
    a, ab = poly[:-1][None], np.diff(poly, axis=0)[None]
    ap = points[:, None] - a
    t = np.clip(np.sum(ap * ab, -1) / np.sum(ab * ab, -1), 0, 1)
    return np.min(np.linalg.norm(ap - t[..., None] * ab, axis=-1), axis=1)


def arc_length(poly: np.ndarray) -> float:
    return float(np.sum(np.linalg.norm(np.diff(poly, axis=0), axis=1)))


def reach(poly: np.ndarray) -> tuple[float, float]:
    """(behind, ahead) [m]: arc length from the first point to the TV's projection and on."""
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(poly, axis=0), axis=1))])
    a, b = poly[:-1], poly[1:]
    ab = b - a
    t = np.clip(np.sum(-a * ab, -1) / np.sum(ab * ab, -1), 0, 1)
    foot = a + t[:, None] * ab
    i = int(np.argmin(np.linalg.norm(foot, axis=1)))
    tv_s = s[i] + t[i] * np.linalg.norm(ab[i])
    return float(tv_s), float(s[-1] - tv_s)


# ----------------------------------------------------------------------------------------------
# The walk.


def test_straight_road_gives_one_centreline_110m_ahead():
    """One straight lane, no links.

    A: o---------->---------------------------------o
      x=-100      TV                              x=300
    """
    _, found = find(graph(A=(line((-100, 0), (300, 0), 5.0), ())))
    assert not found.is_fallback and int(found.num_found) == 1
    assert found.mask.tolist() == [True] + [False] * 7
    (cl,) = valid_lines(found)
    behind, ahead = reach(cl)
    assert ahead == pytest.approx(110.0, abs=0.05)
    assert behind == pytest.approx(BEHIND_M, abs=0.05)
    np.testing.assert_allclose(cl[:, 1], 0.0, atol=1e-5)
    np.testing.assert_allclose(cl[[0, -1], 0], [-BEHIND_M, 110.0], atol=0.05)


def test_straight_road_in_a_rotated_city_frame_is_found_in_the_tv_frame():
    """The same road at world (3000, -1500), 60 degrees: the centreline is still along +x."""
    yaw = math.radians(60.0)
    origin = np.array([3000.0, -1500.0])
    rot = np.array([[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]])

    def world(xy):
        return np.asarray(xy) @ rot.T + origin

    lanes = graph(A=(world(line((-100, 0), (300, 0), 5.0)), ()))
    history = world(straight_history())
    future = world(np.stack([np.arange(1, 31.0), np.zeros(30)], -1))
    scene = build_scene(scenario(lanes, history_xy=history, future_xy=future))
    (cl,) = valid_lines(find_centrelines(scene))
    np.testing.assert_allclose(cl[:, 1], 0.0, atol=2e-3)
    np.testing.assert_allclose(cl[-1], [110.0, 0.0], atol=0.05)


def fork_lanes(left_turn_rad: float = math.radians(45)):
    """Approach A forks at x=10 into B (straight) and C (left); see the test below."""
    left = arc((10, 0), 0.0, 30.0, left_turn_rad)
    return graph(
        A=(line((-60, 0), (10, 0)), ("B", "C")),
        B=(line((10, 0), (200, 0)), ()),
        C=(np.concatenate([left, then_straight(left, 150)[1:]]), ()),
    )


def test_fork_duplicates_the_centreline():
    """A fork 10 m ahead: one centreline per branch, the straight one (B) first.

                        ___________ C (left, R = 30 m, 45 deg)
                       /
    A: ----->--------o------------------------- B (straight)
            TV     x=10
    """
    _, found = find(fork_lanes())
    assert int(found.num_found) == 2 and found.mask.sum() == 2
    straight, left = valid_lines(found)
    for cl in (straight, left):
        assert reach(cl)[1] == pytest.approx(110.0, abs=0.05)
        assert reach(cl)[0] == pytest.approx(BEHIND_M, abs=0.05)
    np.testing.assert_allclose(straight[:, 1], 0.0, atol=1e-5)
    assert left[-1, 1] > 40.0
    # Both share the approach up to the fork.
    np.testing.assert_allclose(straight[straight[:, 0] < 9], left[left[:, 0] < 9], atol=0.02)


def test_intersection_approach_gives_straight_left_and_right():
    """A 4-way intersection entered at x=20: through (S), left (L, R = 14 m), right (R, 6 m).

                      |  ^  |
                      |  L' |
               -------+  |  +-------
                     L  /
        A: ---->------o----S----------- S'
              TV     x=20
                        \\ R
               -------+  |  +-------
                      |  v R'|
                      |     |

    Order: straight first; both turns end at 90 degrees, but the scene splits lanes into 20 m
    pieces and the walk ranks a successor by the heading change over its first piece: 80
    degrees over the first 20 m of L, 90 over all of R, so L comes before R.
    """
    entry = (20.0, 0.0)
    left = arc(entry, 0.0, 14.0, math.pi / 2)
    right = arc(entry, 0.0, 6.0, -math.pi / 2)
    lanes = graph(
        A=(line((-80, 0), entry), ("S", "L", "R")),
        S=(line(entry, (48, 0)), ("Sx",)),
        Sx=(line((48, 0), (200, 0)), ()),
        L=(left, ("Lx",)),
        Lx=(then_straight(left, 120, math.pi / 2), ()),
        R=(right, ("Rx",)),
        Rx=(then_straight(right, 120, -math.pi / 2), ()),
    )
    _, found = find(lanes)
    assert int(found.num_found) == 3
    straight, first_turn, second_turn = valid_lines(found)
    np.testing.assert_allclose(straight[:, 1], 0.0, atol=1e-5)
    assert first_turn[-1, 1] > 60 and first_turn[-1, 0] == pytest.approx(34.0, abs=0.3)
    assert second_turn[-1, 1] < -60 and second_turn[-1, 0] == pytest.approx(26.0, abs=0.3)
    for cl in (straight, first_turn, second_turn):
        assert reach(cl)[1] == pytest.approx(110.0, abs=0.3)  # chords cut the bends a little


def test_short_lanes_are_chained_into_one_centreline():
    """Thirty 10 m lanes in a row: one centreline through 14 of them (29 m + 110 m).

    o--o--o--o--o--o--o->o--o--o--o--o-- ... --o
    l00                 TV                    l29
    """
    names = [f"l{i:02d}" for i in range(30)]
    segments = {
        name: (line((-100 + 10 * i, 0), (-90 + 10 * i, 0)), (names[i + 1],) if i < 29 else ())
        for i, name in enumerate(names)
    }
    scene, found = find(graph(**segments))
    assert int(found.num_found) == 1
    (cl,) = valid_lines(found)
    assert reach(cl) == pytest.approx((BEHIND_M, 110.0), abs=0.05)
    pieces = found.lane_pieces[0][found.lane_pieces[0] >= 0]
    # x from -29 to 110 touches the lanes starting at -30, -20, ..., 100: 14 lanes.
    assert len(pieces) == 14 and len(set(pieces.tolist())) == 14
    starts = np.asarray(scene.lane_xy)[pieces, 0, 0]
    np.testing.assert_allclose(starts, np.arange(-30, 110, 10), atol=1e-4)


def test_dead_end_is_extended_straight_to_110m():
    """A lane that bends left by 30 degrees and ends 40 m ahead: the centreline carries on along
    its last direction to 110 m.

                                     . . . . (straight extension)
                               x ''
        A: ---->-------------/
              TV          x=20
    """
    bend = arc((20, 0), 0.0, 20.0, math.radians(30))
    lanes = graph(A=(np.concatenate([line((-60, 0), (20, 0)), bend[1:]]), ()))
    scene, found = find(lanes)
    (cl,) = valid_lines(found)
    assert reach(cl)[1] == pytest.approx(110.0, abs=0.1)
    # The scene's last lane segment (a 2 m chord of the bend) gives the extension's direction.
    last_piece = found.lane_pieces[0][found.lane_pieces[0] >= 0][-1]
    piece = np.asarray(scene.lane_xy[last_piece][scene.lane_point_mask[last_piece]], float)
    end, direction = piece[-1], (piece[-1] - piece[-2]) / np.linalg.norm(piece[-1] - piece[-2])
    assert math.degrees(math.atan2(direction[1], direction[0])) == pytest.approx(30.0, abs=3.0)
    beyond = cl[(cl - end) @ direction > 1.5]
    assert len(beyond) > 60
    offset = beyond - end
    cross = offset[:, 0] * direction[1] - offset[:, 1] * direction[0]
    np.testing.assert_allclose(cross, 0.0, atol=0.02)


def test_ring_road_terminates_without_revisiting_a_lane():
    """A one-way ring of radius 10 m (63 m around) in four quarter lanes, q0 -> q1 -> q2 -> q3 ->
    q0: the walk goes round once, never re-enters a piece, and then continues straight.

               q2
            .-----.
        q3 /       \\ q1
           \\       /
            '--->--'
               q0 (TV)
    """
    centre = np.array([0.0, 10.0])

    def quarter(k):
        phi = np.linspace(-3 * np.pi / 4, -np.pi / 4, 17) + k * np.pi / 2
        return centre + 10.0 * np.stack([np.cos(phi), np.sin(phi)], -1)

    lanes = graph(**{f"q{k}": (quarter(k), (f"q{(k + 1) % 4}",)) for k in range(4)})
    history = centre + 10.0 * np.stack(
        [
            np.cos(-np.pi / 2 - np.arange(19, -1, -1) * 0.05),
            np.sin(-np.pi / 2 - np.arange(19, -1, -1) * 0.05),
        ],
        -1,
    )
    _, found = find(lanes, history_xy=history, future_xy=np.zeros((NUM_FUTURE, 2)) + history[-1])
    assert int(found.num_found) == 1
    pieces = found.lane_pieces[0][found.lane_pieces[0] >= 0].tolist()
    assert len(pieces) == len(set(pieces))
    (cl,) = valid_lines(found)
    assert reach(cl)[1] == pytest.approx(110.0, abs=0.5)  # chords of a 10 m radius


def test_forks_within_forks_multiply_the_centrelines():
    """Two levels of forks give four sequences, in straightest-first depth-first order.

                               ____ B2 (left)
                      ___ B __/____ B1
                     /
    A: --->---------o----- A' ----o-------- A1
                  x=10           x=40\\____ A2 (right)
    """
    b = arc((10, 0), 0.0, 40.0, math.radians(20))
    b2 = arc(b[-1], math.radians(20), 30.0, math.radians(30))
    a2 = arc((40, 0), 0.0, 30.0, math.radians(-30))
    lanes = graph(
        A=(line((-60, 0), (10, 0)), ("Ap", "B")),
        Ap=(line((10, 0), (40, 0)), ("A1", "A2")),
        A1=(line((40, 0), (200, 0)), ()),
        A2=(np.concatenate([a2, then_straight(a2, 120)[1:]]), ()),
        B=(b, ("B1", "B2")),
        B1=(then_straight(b, 120), ()),
        B2=(np.concatenate([b2, then_straight(b2, 120)[1:]]), ()),
    )
    scene, found = find(lanes)
    assert int(found.num_found) == 4 and found.mask.sum() == 4
    a1, a2_line, b1, b2_line = valid_lines(found)
    np.testing.assert_allclose(a1[:, 1], 0.0, atol=1e-5)
    assert a2_line[-1, 1] < -20
    assert 20 < b1[-1, 1] < b2_line[-1, 1]
    # Truncated to N = 3: the first three are kept, num_found still counts four.
    truncated = find_centrelines(scene, CentrelineConfig(max_centrelines=3))
    check_layout(truncated, CentrelineConfig(max_centrelines=3))
    assert int(truncated.num_found) == 4 and truncated.mask.tolist() == [True] * 3
    np.testing.assert_array_equal(truncated.xy, found.xy[:3])


def test_tv_at_a_branching_point_sees_every_branch():
    """The TV exactly on the joint where A ends and B, C begin (the paper's corner case of a TV
    "directly behind a lane branching point"). The three pieces are equally close; the TV
    starts on Z, the one it projects into rather than onto its first point, although the
    branches have the lower piece indices, so both branches are found.

                 ____ C
                /
        Z: ---->o-------- B
               TV
    """
    left = arc((0, 0), 0.0, 30.0, math.radians(45))
    lanes = graph(
        Z=(line((-60, 0), (0, 0)), ("B", "C")),
        B=(line((0, 0), (200, 0)), ()),
        C=(np.concatenate([left, then_straight(left, 150)[1:]]), ()),
    )
    scene, found = find(lanes)
    assert int(found.num_found) == 2
    first_pieces = found.lane_pieces[:2, 0]
    assert np.all(np.asarray(scene.lane_xy)[first_pieces, 0, 0] < -10)  # both start on Z


@pytest.mark.parametrize(
    "lane_xy, why",
    [
        (line((-100, 20), (300, 20), 5.0), "off the map: the only lane is 20 m to the left"),
        (line((300, 0), (-100, 0), 5.0), "reversing against the lane"),
        (line((0, -100), (0, 100), 5.0), "standing on a crossing lane"),
    ],
)
def test_tv_without_a_qualifying_lane_falls_back_to_its_extrapolated_path(lane_xy, why):
    """No lane within 5 m with a heading offset below pi/4: the TV's own straight path.

    off the map:  ----------------------   reversing:  <----<----<---   crossing:   |
                       >  . . . . . .                   > . . . . .              > | . . .
                                                                                     |
    """
    _, found = find(graph(A=(lane_xy, ())))
    assert bool(found.is_fallback), why
    assert int(found.num_found) == 0 and found.mask.tolist() == [True] + [False] * 7
    assert np.all(found.lane_pieces == -1)
    (cl,) = valid_lines(found)
    np.testing.assert_allclose(cl[:, 1], 0.0, atol=1e-5)
    np.testing.assert_allclose(cl[[0, -1], 0], [-BEHIND_M, 110.0], atol=1e-3)


@settings(max_examples=30, deadline=None)
@given(
    offset_m=st.floats(-7.0, 7.0),
    heading_rad=st.floats(-math.pi, math.pi),
)
def test_start_lane_needs_5m_and_a_heading_offset_below_pi_over_4(offset_m, heading_rad):
    """A straight lane `offset_m` to the side of a TV driving at `heading_rad` to it: the lane is
    the start lane exactly when |offset| <= 5 m and the heading offset is below pi/4; otherwise
    the fallback. The layout invariants hold either way.

        ------------------------------------>  lane (y = offset)
                  TV >  (heading_rad)
    """
    assume(abs(abs(offset_m) - 5.0) > 0.01 and abs(abs(heading_rad) - math.pi / 4) > 0.01)
    lanes = graph(A=(line((-150, offset_m), (250, offset_m), 5.0), ()))
    direction = np.array([math.cos(heading_rad), math.sin(heading_rad)])
    future = np.arange(1, NUM_FUTURE + 1)[:, None] * direction
    _, found = find(lanes, history_xy=straight_history(heading_rad), future_xy=future)
    qualifies = abs(offset_m) <= 5.0 and abs(heading_rad) < math.pi / 4
    assert bool(found.is_fallback) == (not qualifies)
    (cl,) = valid_lines(found)
    if qualifies:  # along the lane, in the TV frame rotated by -heading
        lane_direction = np.array([math.cos(-heading_rad), math.sin(-heading_rad)])
        np.testing.assert_allclose((cl[-1] - cl[0]) @ lane_direction, arc_length(cl), rtol=1e-4)
    else:  # the TV's own path along +x
        np.testing.assert_allclose(cl[:, 1], 0.0, atol=1e-4)


def test_order_is_deterministic_and_straightest_first():
    """Branch ids sort against their straightness (the sharpest turn has the lowest id and
    piece index); the output is still straightest first, and identical on every call.

                  __ a (60 deg)
                 /  _ b (25 deg)
        S: --->-o--'--------- z (straight)
                  \\_ c (-25 deg)
    """

    def branch(turn):
        bend = arc((10, 0), 0.0, 25.0, math.radians(turn))
        return np.concatenate([bend, then_straight(bend, 120, math.radians(turn))[1:]])

    lanes = graph(
        S=(line((-60, 0), (10, 0)), ("a", "b", "c", "z")),
        a=(branch(60), ()),
        b=(branch(25), ()),
        c=(branch(-25), ()),
        z=(line((10, 0), (200, 0)), ()),
    )
    scene, first = find(lanes)
    lines = valid_lines(first)
    end_yaw = [math.degrees(math.atan2(*(cl[-1] - cl[-2])[::-1])) for cl in lines]
    np.testing.assert_allclose(end_yaw, [0, 25, -25, 60], atol=0.5)  # b before c: lower index
    again = find_centrelines(scene)
    for a, b in zip(
        jax.tree_util.tree_leaves(first), jax.tree_util.tree_leaves(again), strict=True
    ):
        np.testing.assert_array_equal(a, b)


def test_merge_extends_backwards_along_the_tv_history():
    """Two lanes merge into M 10 m behind the TV; the TV came along P2 (from the right, at 20
    m/s), so the backward extension follows P2, not the straight P1.

        P1: ----------------------o
                                  o-->------ M
        P2: ---------------o  TV
                        x=-40   x=-10
    """
    p2 = np.array([[-80.0, -8.0], [-40.0, -8.0], [-10.0, 0.0]])
    lanes = graph(
        P1=(line((-80, 0), (-10, 0)), ("M",)),
        P2=(np.concatenate([line(p2[0], p2[1]), line(p2[1], p2[2])[1:]]), ("M",)),
        M=(line((-10, 0), (200, 0)), ()),
    )
    driven = np.concatenate([p2, [[0.0, 0.0]]])
    driven_m = arc_length(driven)
    history = along(driven, driven_m - 2.0 * np.arange(NUM_HISTORY - 1, -1, -1))
    scene, found = find(lanes, history_xy=history)
    (cl,) = valid_lines(found)
    assert distance_to_polyline(history, cl).max() < 0.3
    assert reach(cl)[0] == pytest.approx(38.0 + 10.0, abs=0.5)
    pieces = found.lane_pieces[0][found.lane_pieces[0] >= 0]
    assert np.any(np.asarray(scene.lane_xy)[pieces, 0, 1] < -7.9)  # a piece of P2


def test_lane_without_predecessor_is_extended_straight_backwards():
    """A lane that starts just behind the TV: the part behind is its straight extension.

    . . . . . . o->--------------
              x=-5 TV
    """
    _, found = find(graph(A=(line((-5, 0), (200, 0)), ())))
    (cl,) = valid_lines(found)
    assert reach(cl)[0] == pytest.approx(BEHIND_M, abs=0.05)
    np.testing.assert_allclose(cl[:, 1], 0.0, atol=1e-5)


def test_long_lines_trim_behind_first_then_the_far_part_ahead():
    """M = 120 points at 1 m hold 119 m: 110 m ahead and only 9 m behind; M = 60 holds 59 m
    ahead and nothing behind."""
    lanes = graph(A=(line((-100, 0), (300, 0), 5.0), ()))
    for points, expected in [(120, (9.0, 110.0)), (60, (0.0, 59.0))]:
        config = CentrelineConfig(points=points)
        _, found = find(lanes, config)
        (cl,) = valid_lines(found)
        assert len(cl) == points
        assert reach(cl) == pytest.approx(expected, abs=0.05)


def test_walk_follows_perturbed_lane_geometry():
    """The walk reads only the scene arrays: lanes shifted 1.5 m to the left give a centreline
    1.5 m to the left (as on a scene-attacked scene)."""
    scene = build_scene(scenario(graph(A=(line((-100, 0), (300, 0), 5.0), ()))))
    on_device = find_centrelines(to_device(scene))  # jax leaves are read back to the host
    np.testing.assert_allclose(valid_lines(on_device)[0][:, 1], 0.0, atol=1e-5)
    shifted = np.where(scene.lane_point_mask[..., None], scene.lane_xy + [0.0, 1.5], 0.0)
    found = find_centrelines(scene.replace(lane_xy=shifted.astype(np.float32)))
    (cl,) = valid_lines(found)
    np.testing.assert_allclose(cl[:, 1], 1.5, atol=1e-5)


def test_scene_without_a_valid_tv_is_rejected():
    scene = build_scene(scenario(graph(A=(line((-100, 0), (300, 0), 5.0), ()))))
    valid = np.array(scene.agent_valid)
    valid[0, -1] = False
    with pytest.raises(ValueError, match=r"agent_valid\[0, -1\]"):
        find_centrelines(scene.replace(agent_valid=valid))
    with pytest.raises(ValueError, match="agent_xy"):
        find_centrelines(stack_scenes([scene, scene]))
    bad = np.array(scene.lane_xy)
    bad[0, 0, 0] = np.nan
    with pytest.raises(ValueError, match="lane_xy"):
        find_centrelines(scene.replace(lane_xy=bad))
    with pytest.raises(ValueError, match="points"):
        CentrelineConfig(points=1)


# ----------------------------------------------------------------------------------------------
# The training frame C*.


def test_training_centreline_picks_the_branch_the_future_follows():
    """At the fork of `test_fork_duplicates_the_centreline`, a future along C gives C* = 1, one
    along B gives C* = 0; jitted and vmapped over the two scenes."""
    lanes = fork_lanes()
    steps = SPEED_MPS * DT_S * np.arange(1, NUM_FUTURE + 1) * 1.5
    left_path = np.concatenate([line((0, 0), (10, 0)), lanes["C"].centreline_xy[1:]])
    futures = [np.stack([steps, np.zeros(NUM_FUTURE)], -1), along(left_path, steps)]
    scenes = [build_scene(scenario(lanes, future_xy=f)) for f in futures]
    found = [find_centrelines(s) for s in scenes]
    for scene, cls, expected in zip(scenes, found, [0, 1], strict=True):
        index = training_centreline(cls, scene.future_xy[0], scene.future_valid[0])
        assert index.dtype == np.int32 and int(index) == expected
    batched = jax.tree_util.tree_map(lambda *x: np.stack(x), *found)
    future = np.stack([s.future_xy[0] for s in scenes])
    valid = np.stack([s.future_valid[0] for s in scenes])
    np.testing.assert_array_equal(
        jax.jit(jax.vmap(training_centreline))(batched, future, valid), [0, 1]
    )
    # Masked-out future steps do not count: only the first 5 steps (before the fork) are valid
    # and both centrelines fit them equally: the tie goes to the straighter one.
    valid_head = np.zeros(NUM_FUTURE, bool)
    valid_head[:5] = True
    assert int(training_centreline(found[1], scenes[1].future_xy[0], valid_head)) == 0


# ----------------------------------------------------------------------------------------------
# The Argoverse 2 sample.


@pytest.fixture(scope="module")
def av2_sample():
    scenario = load_scenario(AV2_SAMPLE)
    scene = build_scene(scenario)
    return scenario, scene, find_centrelines(scene)


def test_av2_reader_reads_the_sample(av2_sample):
    scenario, scene, _ = av2_sample
    assert scenario.tracks_xy.shape[1:] == (50, 2) and scenario.num_history == 20
    assert scenario.agent_ids[scenario.tv_index] == "138951"
    assert scenario.tracks_valid[scenario.tv_index].all()
    assert len(scenario.lanes) == 34  # the 34 VEHICLE lanes; the 37 BIKE lanes are dropped
    for lane in scenario.lanes.values():
        assert 2.0 < lane.width_m < 6.0
        assert all(s in scenario.lanes for s in lane.successors + lane.predecessors)
    assert scenario.drivable_area.area > 1000.0
    assert np.isfinite(scenario.tracks_heading[scenario.tracks_valid]).all()
    assert set(np.unique(scenario.agent_types)) <= set(int(t) for t in AgentType)
    np.testing.assert_allclose(scene.agent_xy[0, -1], 0.0, atol=1e-6)


def test_av2_sample_future_follows_a_found_centreline(av2_sample):
    _, scene, found = av2_sample
    assert not found.is_fallback and found.mask.sum() >= 1
    future = np.asarray(scene.future_xy[0], float)[np.asarray(scene.future_valid[0])]
    worst = [distance_to_polyline(future, cl).max() for cl in valid_lines(found)]
    assert min(worst) < 2.0


def test_the_search_inputs_give_the_same_centrelines_in_fewer_bytes(av2_sample):
    """`search_inputs` keeps what `find_centrelines` reads: the same search result on the real
    sample, one scene or a batch of them (what the benchmark ships to its workers)."""
    from sdwrap.centrelines import search_inputs

    _, scene, found = av2_sample
    scene = jax.tree.map(np.asarray, scene)
    view = search_inputs(scene)
    for name in ("xy", "point_mask", "mask", "lane_pieces", "is_fallback", "num_found"):
        np.testing.assert_array_equal(
            getattr(find_centrelines(view), name), getattr(found, name), err_msg=name
        )
    size = lambda s: sum(x.nbytes for x in jax.tree.leaves(s))  # noqa: E731
    assert size(view) < size(scene) / 2
    batch = jax.tree.map(lambda x: np.stack([x, x]), scene)
    one = jax.tree.map(lambda x: x[1], search_inputs(batch))
    np.testing.assert_array_equal(find_centrelines(one).xy, found.xy)


def test_av2_sample_future_lies_on_the_drivable_area(av2_sample):
    scenario, scene, _ = av2_sample
    future = np.asarray(scene.future_xy[0])[np.asarray(scene.future_valid[0])]
    world = scene_to_world(scene, future)
    assert shapely.contains_xy(scenario.drivable_area, world[:, 0], world[:, 1]).all()


def test_av2_sample_recorded_future_has_zero_orp(av2_sample):
    """The recorded future as a one-mode prediction: ORP against the scene's drivable edges."""
    _, scene, found = av2_sample
    future = jnp.asarray(scene.future_xy[0])[None]
    orp = metrics.off_road_probability(
        future, jnp.ones(1), jnp.ones(1, bool), scene.drivable_edges, scene.drivable_edge_mask
    )
    assert float(orp) == 0.0
    ca_sd = constant_acceleration_sd(to_device(scene), found.xy, found.point_mask, found.mask)
    values = metrics.prediction_metrics(ca_sd, to_device(scene))
    assert all(np.isfinite(float(v)) for v in values.values())


def copy_sample(tmp_path: Path, *, parquet=True, map_json=True) -> Path:
    folder = tmp_path / AV2_SAMPLE.name
    folder.mkdir()
    for source in AV2_SAMPLE.iterdir():
        if (source.suffix == ".parquet" and parquet) or (source.suffix == ".json" and map_json):
            shutil.copy(source, folder / source.name)
    return folder


def test_av2_reader_names_a_missing_map_file(tmp_path):
    folder = copy_sample(tmp_path, map_json=False)
    with pytest.raises(ValueError, match="log_map_archive"):
        load_scenario(folder)


def test_av2_reader_names_a_truncated_parquet(tmp_path):
    folder = copy_sample(tmp_path)
    (path,) = folder.glob("*.parquet")
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match=rf"{path.name}.*not a readable parquet"):
        load_scenario(folder)


def test_av2_reader_names_a_missing_column(tmp_path):
    folder = copy_sample(tmp_path)
    (path,) = folder.glob("*.parquet")
    table = pq.read_table(path)
    pq.write_table(table.drop_columns(["heading"]), path)
    with pytest.raises(ValueError, match=rf"{path.name}.*heading"):
        load_scenario(folder)
    pq.write_table(table.set_column(5, "position_x", pa.array(["a"] * len(table))), path)
    with pytest.raises(ValueError, match=rf"{path.name}.*position_x"):
        load_scenario(folder)


def test_av2_reader_names_a_missing_map_field(tmp_path):
    folder = copy_sample(tmp_path)
    (path,) = folder.glob("*.json")
    archive = json.loads(path.read_text())
    vehicle_lane = next(
        lane for lane in archive["lane_segments"].values() if lane["lane_type"] == "VEHICLE"
    )
    del vehicle_lane["centerline"]
    path.write_text(json.dumps(archive))
    with pytest.raises(ValueError, match=rf"{path.name}.*centerline"):
        load_scenario(folder)


def test_av2_reader_offers_the_native_5s_plus_6s_window():
    scenario = load_scenario(AV2_SAMPLE, num_history=50, num_future=60)
    assert scenario.tracks_xy.shape[1] == 110 and scenario.num_history == 50
    assert scenario.tracks_valid[scenario.tv_index].all()
    scene = build_scene(scenario)
    assert scene.agent_xy.shape[1] == 50 and scene.future_xy.shape[1] == 60


def _random_pieces(seed, repeats, holes, pieces=40, points=11):
    """Random-walk lane pieces (padded points anywhere), optionally with a repeated point and
    masked points inside a piece."""
    rng = np.random.default_rng(seed)
    xy = rng.uniform(-15, 15, (pieces, 1, 2)) + np.cumsum(rng.normal(0, 2, (pieces, points, 2)), 1)
    if repeats:
        xy[:, 3] = xy[:, 2] + rng.uniform(-5e-7, 5e-7, (pieces, 2))
    point_mask = np.arange(points)[None] < rng.integers(1, points + 1, pieces)[:, None]
    if holes:
        point_mask &= rng.random((pieces, points)) > 0.3
    lane_mask = rng.random(pieces) > 0.1
    xy[~point_mask] = rng.uniform(-1e3, 1e3, (int((~point_mask).sum()), 2))  # padding: anything
    return xy, point_mask, lane_mask


@settings(max_examples=60, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    radius=st.floats(0.5, 8.0),
    repeats=st.booleans(),
    holes=st.booleans(),
)
def test_the_start_lane_prefilter_never_drops_a_piece_the_exact_test_accepts(
    seed, radius, repeats, holes
):
    """`_LaneGraph.near_origin` bounds the distance of every piece to the TV over the padded
    arrays, before `_project_point` tests the few it keeps: a piece whose exact distance is
    within the radius is always kept, with repeated points (merged by `_drop_repeats`) and
    masked points inside a piece (chained across by `_polyline`) too."""
    from sdwrap.centrelines import _LaneGraph, _project_point

    xy, point_mask, lane_mask = _random_pieces(seed, repeats, holes)
    none = np.full((len(xy), 1), -1)
    graph = _LaneGraph(xy, point_mask, lane_mask, none, none)
    kept = set(graph.near_origin(radius).tolist())
    for j in range(len(xy)):
        poly = graph.polyline(j)
        if poly is not None and _project_point(np.zeros(2), poly)[0] <= radius:
            assert j in kept, (j, _project_point(np.zeros(2), poly)[0])


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), repeats=st.booleans(), holes=st.booleans())
def test_the_lane_graph_tables_equal_the_pieces_built_one_by_one(seed, repeats, holes):
    """The polylines, lengths and links `_LaneGraph` reads from its one pass over the padded
    arrays are bit for bit those of building each piece on its own (`_polyline`: valid points
    chained, repeats dropped; `_arc`), on pieces with repeats, holes and too few points."""
    from sdwrap.centrelines import _arc, _LaneGraph

    xy, point_mask, lane_mask = _random_pieces(seed, repeats, holes)
    rng = np.random.default_rng(seed + 1)
    links = rng.integers(-1, len(xy) + 2, (len(xy), 3))  # -1 padding and out-of-range entries
    graph = _LaneGraph(xy, point_mask, lane_mask, links, links[::-1])
    for j in range(len(xy)):
        built = graph._polyline(j)
        poly = graph.polyline(j)
        if built is None:
            assert poly is None and graph.links("successors", j) == []
            continue
        np.testing.assert_array_equal(poly, built)
        assert graph.length(j) == float(_arc(built)[-1])
        for table, rows in (("successors", links), ("predecessors", links[::-1])):
            expected = [int(k) for k in rows[j] if 0 <= k < len(xy)]
            expected = [k for k in dict.fromkeys(expected) if graph._polyline(k) is not None]
            assert graph.links(table, j) == expected
