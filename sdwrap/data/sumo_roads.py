"""The road kinds of the SUMO networks: a winding two-way road with side roads ("curves") and a
highway with ramps ("ramp"); `sdwrap.data.sumo_networks` describes what each looks like."""

from __future__ import annotations

import math

import numpy as np
import shapely

from sdwrap.data import sumo_drawing as draw
from sdwrap.data.sumo_network_spec import NetworkSpec


def curves_network(rng: np.random.Generator) -> NetworkSpec | None:
    """A winding two-way road (straights and arcs of 15-300 m radius) with side roads; None
    where the drawn road comes back too close to itself."""
    net = NetworkSpec("curves", traffic_scale=1.5)
    width = draw.lane_width(rng)
    lanes = draw.lane_count(rng)
    limit = rng.uniform(13.9, 22.2)
    min_radius = max(15.0, 6.0 + lanes * width)
    pos, heading = np.zeros(2), rng.uniform(-math.pi, math.pi)
    node = net.add_node(pos)
    pieces: list[np.ndarray] = []
    side_nodes: list[tuple[str, float]] = []
    sign = rng.choice([-1.0, 1.0])
    lane_drop_at = int(rng.integers(2, 8)) if rng.random() < 0.3 and lanes > 1 else -1
    for k in range(int(rng.integers(6, 10))):
        if k % 2 == 0:
            length = rng.uniform(30, 120)
            shape = np.stack([pos, pos + length * draw.unit(heading)])
            speed = limit
        else:
            radius = float(np.exp(rng.uniform(np.log(min_radius), np.log(300.0))))
            turn = min(rng.uniform(math.radians(30), math.radians(150)), 450.0 / radius)
            sign = -sign if rng.random() < 0.75 else sign
            shape = draw.arc(pos, heading, radius, sign * turn)
            heading += sign * turn
            speed = draw.curve_speed(radius, limit)
        piece_line = shapely.LineString(shape)
        if pieces and not draw.far_from(
            piece_line, [shapely.LineString(p) for p in pieces[:-1]], 40.0 + 2 * lanes * width
        ):
            return None
        pieces.append(shape)
        pos = shape[-1]
        end = net.add_node(pos, "priority")
        lanes_here = lanes - 1 if 0 <= lane_drop_at <= k else lanes
        net.add_road(
            node,
            end,
            shape,
            lanes_ab=lanes_here,
            lanes_ba=lanes_here,
            speed_mps=speed,
            width_m=width,
            priority=3,
        )
        if k % 2 == 0 and k > 0:
            side_nodes.append((node, heading))
        node = end
    # Side roads (T-junctions) at the start of some straights.
    road = [shapely.LineString(p) for p in pieces]
    for side_node, side_heading in side_nodes:
        if rng.random() < 0.5:
            continue
        start = net.nodes[side_node].xy
        angle = side_heading + rng.choice([-1, 1]) * (math.pi / 2 + rng.uniform(-0.4, 0.4))
        end = start + rng.uniform(70, 140) * draw.unit(angle)
        stem = shapely.LineString([start + 20 * draw.unit(angle), end])
        if not draw.far_from(stem, road, 15.0 + lanes * width):
            continue
        net.nodes[side_node].node_type = "traffic_light" if rng.random() < 0.3 else "priority"
        net.add_road(
            side_node,
            net.add_node(end),
            np.stack([start, end]),
            lanes_ab=1,
            lanes_ba=1,
            speed_mps=11.1,
            width_m=width,
            priority=1,
        )
        road.append(stem)
    draw.fix_degree_two_lights(net)
    for n in (next(iter(net.nodes)), node):
        net.nodes[n].node_type = None
    return net


def ramp_network(rng: np.random.Generator) -> NetworkSpec | None:
    """A one-way highway with an on-ramp merge, a lane drop, an off-ramp and a fork or an end;
    None where the ramps come too close to the mainline."""
    net = NetworkSpec("ramp", traffic_scale=3.0)
    width = draw.lane_width(rng)
    lanes = int(rng.choice([2, 3], p=[0.6, 0.4]))
    limit = rng.uniform(22.0, 30.0)
    ramp_speed = rng.uniform(13.9, 19.4)
    heading = rng.uniform(-math.pi, math.pi)
    s_merge = rng.uniform(230, 320)
    s_drop = s_merge + rng.uniform(150, 250)
    s_diverge = s_drop + rng.uniform(120, 250)
    # Mainline: straights and gentle arcs until it reaches 250 m past the diverge.
    parts, pos, total, k = [], np.zeros(2), 0.0, 0
    while total < s_diverge + 250:
        if k % 2 == 0:
            shape = np.stack([pos, pos + rng.uniform(150, 300) * draw.unit(heading)])
        else:
            radius = rng.uniform(150, 300)
            turn = rng.choice([-1, 1]) * rng.uniform(0.2, 0.6)
            shape = draw.arc(pos, heading, radius, turn)
            heading += turn
        parts.append(shape if not parts else shape[1:])
        total += float(np.sum(np.linalg.norm(np.diff(shape, axis=0), axis=1)))
        pos, k = shape[-1], k + 1
    main = np.concatenate(parts)
    marks = [0.0, s_merge, s_drop, s_diverge, total]
    main_nodes = [net.add_node(draw.polyline_at(main, s)[0], "priority") for s in marks]
    main_lanes = [lanes, lanes + 1, lanes, lanes]
    for k in range(4):
        net.add_edge(
            main_nodes[k],
            main_nodes[k + 1],
            draw.cut(main, marks[k], marks[k + 1]),
            num_lanes=main_lanes[k],
            speed_mps=limit,
            width_m=width,
            priority=3,
            spread_type="center",
        )
    half = (lanes + 1) * width / 2

    def right_of(s: float, offset: float) -> np.ndarray:
        p, h = draw.polyline_at(main, s)
        return p + offset * draw.unit(h - math.pi / 2)

    # On-ramp: a curve joining the mainline tangentially from the right.
    ramp_start = right_of(s_merge - 200, half + rng.uniform(35, 60))
    on_ramp = draw.bezier(
        ramp_start, right_of(s_merge - 60, half + 2), draw.polyline_at(main, s_merge)[0]
    )
    # Off-ramp: leaves to the right, then curves away with a radius of 40-120 m.
    p0 = draw.polyline_at(main, s_diverge)[0]
    p2 = right_of(s_diverge + 160, half + rng.uniform(35, 55))
    off = draw.bezier(p0, right_of(s_diverge + 70, half + 2), p2)
    off_heading = math.atan2(*(off[-1] - off[-2])[::-1])
    radius = rng.uniform(40, 120)
    off_arc = draw.arc(off[-1], off_heading, radius, -rng.uniform(0.5, 1.6))
    # Away from the merge and the diverge, the ramps keep clear of the mainline's lanes.
    main_line = shapely.LineString(main)
    clearance = half + width / 2
    ramps = np.concatenate([on_ramp, off, off_arc])
    joins = np.stack([on_ramp[-1], off[0]])
    away = np.min(np.linalg.norm(ramps[:, None] - joins[None], axis=-1), axis=1) > 80.0
    if np.any(shapely.distance(shapely.points(ramps[away]), main_line) < clearance):
        return None
    on_node = net.add_node(ramp_start)
    net.add_edge(
        on_node,
        main_nodes[1],
        on_ramp,
        num_lanes=1,
        speed_mps=ramp_speed,
        width_m=width,
        priority=1,
        spread_type="center",
    )
    mid = net.add_node(off[-1], "priority")
    net.add_edge(
        main_nodes[3],
        mid,
        off,
        num_lanes=1,
        speed_mps=ramp_speed,
        width_m=width,
        priority=1,
        spread_type="center",
    )
    net.add_edge(
        mid,
        net.add_node(off_arc[-1]),
        off_arc,
        num_lanes=1,
        speed_mps=draw.curve_speed(radius, ramp_speed),
        width_m=width,
        priority=1,
        spread_type="center",
    )
    # The end: a fork into two roads, or the mainline continues out of the network.
    end_xy, end_heading = draw.polyline_at(main, total)
    if rng.random() < 0.5:
        left_lanes = int(rng.integers(1, lanes + 1))
        for side, branch_lanes in ((1, left_lanes), (-1, max(1, lanes + 1 - left_lanes))):
            lateral = side * rng.uniform(15, 35)
            p1 = end_xy + 70 * draw.unit(end_heading)
            p2 = (
                end_xy
                + 150 * draw.unit(end_heading)
                + lateral * draw.unit(end_heading + math.pi / 2)
            )
            branch = draw.bezier(end_xy, p1, p2)
            tail = p2 + rng.uniform(60, 120) * draw.unit(math.atan2(*(p2 - p1)[::-1]))
            shape = np.concatenate([branch, tail[None]])
            net.nodes[main_nodes[4]].node_type = "priority"
            net.add_edge(
                main_nodes[4],
                net.add_node(tail),
                shape,
                num_lanes=branch_lanes,
                speed_mps=limit * 0.8,
                width_m=width,
                priority=2,
                spread_type="center",
            )
    else:
        net.nodes[main_nodes[4]].node_type = None
    net.nodes[main_nodes[0]].node_type = None
    return net
