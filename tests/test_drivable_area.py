"""The SUMO drivable area is the road surface: lanes plus a shoulder, holes kept.

A hand-built network (one `netconvert` run, about a second): a square block of two-way streets
(100 m sides, two lanes per direction) and, apart from it, a divided road, two one-way
carriageways with a strip between them:

    +-----------+
    |   block   |        ===>====>===  carriageway 1
    |  (a hole) |          strip (off road)
    +-----------+        ===<====<===  carriageway 2

Across the middle of a street, from the centreline of the outermost lane to the right:
    lane edge (w / 2) + shoulder - 0.1 m: on the road;  + shoulder + 0.3 m: off it.
"""

from __future__ import annotations

import numpy as np
import pytest
import shapely

from sdwrap.data import sumo_map, sumo_network_spec
from sdwrap.data.sumo_map import SHOULDER_M
from sdwrap.data.sumo_network_spec import NetworkSpec

WIDTH_M, SIDE_M = 3.2, 100.0
STRIP_M = 2 * SHOULDER_M + 1.0  # wider than two shoulders: must stay a gap


@pytest.fixture(scope="module")
def maps(tmp_path_factory):
    """(road surface, lanes-only map) of the hand-built network."""
    net = NetworkSpec("grid")
    corners = [
        net.add_node(xy, "priority") for xy in ((0, 0), (SIDE_M, 0), (SIDE_M, SIDE_M), (0, SIDE_M))
    ]
    for a, b in zip(corners, corners[1:] + corners[:1], strict=True):
        shape = np.stack([net.nodes[a].xy, net.nodes[b].xy])
        net.add_road(a, b, shape, lanes_ab=2, lanes_ba=2, speed_mps=13.9, width_m=WIDTH_M)
    apart = WIDTH_M + STRIP_M  # centre to centre of the one-lane carriageways
    for y, (x0, x1) in ((300.0, (0.0, 150.0)), (300.0 - apart, (150.0, 0.0))):
        a, b = net.add_node((x0, y)), net.add_node((x1, y))
        net.add_edge(
            a, b, [[x0, y], [x1, y]], num_lanes=1, speed_mps=25.0, width_m=WIDTH_M,
            spread_type="center",
        )  # fmt: skip
    path = sumo_network_spec.build_net(net, tmp_path_factory.mktemp("net"))
    return sumo_map.read_network_map(path), sumo_map.read_network_map(path, shoulder_m=0)


def _right_of_middle(lane, offsets_m):
    """(len(offsets), 2) points right of a lane's centreline at its middle."""
    line = shapely.LineString(lane.centreline_xy)
    s = line.length / 2
    a, b = (np.array(line.interpolate(s + d).coords[0]) for d in (-0.5, 0.5))
    t = (b - a) / np.linalg.norm(b - a)
    right = np.array([t[1], -t[0]])
    return np.array(line.interpolate(s).coords[0]) + np.asarray(offsets_m)[:, None] * right


def _outermost_lanes(net_map):
    """Index-0 lanes of the normal edges: their right side is the kerb or the strip."""
    return [
        lane
        for lane_id, lane in net_map.lanes.items()
        if not lane_id.startswith(":") and net_map.lane_index[lane_id] == 0
    ]


def test_the_area_reaches_a_shoulder_beyond_the_outermost_lane_and_no_further(maps):
    road, lanes_only = maps
    outer = _outermost_lanes(road)
    assert len(outer) == 10  # 8 street directions and 2 carriageways
    for lane in outer:
        half = lane.width_m / 2
        assert abs(lane.width_m - WIDTH_M) < 1e-6
        on = _right_of_middle(lane, [0.0, half, half + SHOULDER_M - 0.1])
        off = _right_of_middle(lane, [half + SHOULDER_M + 0.3, half + SHOULDER_M + 0.8])
        assert shapely.intersects_xy(road.drivable_area, on[:, 0], on[:, 1]).all(), lane.lane_id
        assert not shapely.intersects_xy(road.drivable_area, off[:, 0], off[:, 1]).any()
        # The lanes alone end at the lane edge: the shoulder is what the new area adds.
        beyond = _right_of_middle(lane, [half + 0.3])
        assert not shapely.intersects_xy(lanes_only.drivable_area, beyond[:, 0], beyond[:, 1]).any()


def test_blocks_and_the_strip_between_carriageways_stay_holes(maps):
    road, lanes_only = maps
    area = road.drivable_area
    assert not area.intersects(shapely.Point(SIDE_M / 2, SIDE_M / 2))
    strip_centre = shapely.Point(75.0, 300.0 - (WIDTH_M + STRIP_M) / 2)
    assert not area.intersects(strip_centre)
    assert lanes_only.drivable_area.distance(strip_centre) > SHOULDER_M
    holes = [shapely.Polygon(r).area for p in shapely.get_parts(area) for r in p.interiors]
    old = [
        shapely.Polygon(r).area
        for p in shapely.get_parts(lanes_only.drivable_area)
        for r in p.interiors
    ]
    block = max(holes)
    # The block loses a shoulder's width along its perimeter (about 4 x 87 m), nothing more.
    assert max(old) - 4 * 90 * SHOULDER_M * 1.1 < block < max(old)
    assert block > 5000.0
