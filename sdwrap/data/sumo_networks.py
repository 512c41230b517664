"""Procedural road networks for the SUMO dataset: the four kinds, drawn from a numpy `Generator`.

Shape legend: n polyline points, L lanes, P points of all lanes together.

Four kinds of network are drawn from a numpy `Generator`, each as SUMO plain XML (nodes and
edges with `shape` polylines, `.nod.xml` / `.edg.xml`); `netconvert` then builds the lane
geometry, the junction shapes and the junctions' internal lanes (the turning paths) and guesses
the lane-to-lane connections:

- "grid": a jittered grid town of 3x3 to 4x4 junctions, 90-170 m blocks, some streets bent
  (a bulge of up to 25 m), some links removed (T-junctions), stubs to the outside where
  traffic enters and leaves; 1-3 lanes per direction per street, priority or traffic-light
  junctions.
- "intersection": one or two T- or 4-way junctions with arms at jittered (not right) angles,
  1-3 lanes per direction, straight or bent arms.
- "curves": a winding two-way road of straights and arcs with radii from 15 m to 300 m (log
  uniform; speed limits follow sqrt(a_lat * R)), 1-3 lanes per direction, a possible lane
  drop, and side roads at T-junctions.
- "ramp": a one-way highway (2-3 lanes, gentle curves) with an on-ramp merge, a lane drop after
  it, an off-ramp that forks off to the right and curves away, and either a plain end or a
  fork into two roads.

Traffic enters at the fringe edges (those leaving a dead-end node) and leaves at the fringe
edges entering one; `trip_pairs` lists the (source, sink) edge pairs of the random routes.

The plain-XML description and `netconvert` are `sdwrap.data.sumo_network_spec`; reading the
built `.net.xml` into lanes and the drivable area is `sdwrap.data.sumo_map`.
"""

from __future__ import annotations

import math

import numpy as np
import shapely

from sdwrap.data.sumo_network_spec import NetworkSpec

NETWORK_KINDS = ("grid", "intersection", "curves", "ramp")
LANE_WIDTH_RANGE_M = (3.0, 3.6)
LATERAL_ACCELERATION_MPS2 = 2.0  # speed limit on an arc of radius R: sqrt(a_lat * R)
_ARC_STEP_RAD = math.radians(3.0)
_ARC_STEP_M = 4.0


# ----------------------------------------------------------------------------------------------
# Geometry of the plain network.


def _unit(angle_rad: float) -> np.ndarray:
    return np.array([math.cos(angle_rad), math.sin(angle_rad)])


def _bent(a: np.ndarray, b: np.ndarray, bulge_m: float, points: int = 12) -> np.ndarray:
    """(points, 2) quadratic Bezier from a to b, its middle pushed sideways by `bulge_m`."""
    d = b - a
    normal = np.array([-d[1], d[0]]) / max(np.linalg.norm(d), 1e-9)
    control = (a + b) / 2 + 2.0 * bulge_m * normal  # the curve's midpoint moves by bulge_m
    t = np.linspace(0.0, 1.0, points)[:, None]
    return (1 - t) ** 2 * a + 2 * (1 - t) * t * control + t**2 * b


def _bezier(p0, p1, p2, points: int = 16) -> np.ndarray:
    t = np.linspace(0.0, 1.0, points)[:, None]
    return (1 - t) ** 2 * p0 + 2 * (1 - t) * t * np.asarray(p1) + t**2 * p2


def _arc(start: np.ndarray, heading_rad: float, radius_m: float, turn_rad: float) -> np.ndarray:
    """(n, 2) arc from `start` along `heading_rad`, turning by `turn_rad` (left positive)."""
    sign = 1.0 if turn_rad > 0 else -1.0
    centre = start + sign * radius_m * _unit(heading_rad + math.pi / 2)
    pieces = max(abs(turn_rad) / _ARC_STEP_RAD, abs(turn_rad) * radius_m / _ARC_STEP_M)
    steps = max(int(math.ceil(pieces)), 1) + 1
    phi0 = heading_rad - sign * math.pi / 2
    phis = phi0 + np.linspace(0.0, turn_rad, steps)
    return centre + radius_m * np.stack([np.cos(phis), np.sin(phis)], -1)


def _curve_speed(radius_m: float, limit_mps: float) -> float:
    return float(min(limit_mps, math.sqrt(LATERAL_ACCELERATION_MPS2 * radius_m)))


def _lanes(rng: np.random.Generator, probabilities=(0.45, 0.4, 0.15)) -> int:
    return int(rng.choice([1, 2, 3], p=probabilities))


def _width(rng: np.random.Generator) -> float:
    return float(rng.uniform(*LANE_WIDTH_RANGE_M))


def _far_from(line: shapely.Geometry, others: list[shapely.Geometry], clearance_m: float) -> bool:
    return all(line.distance(o) >= clearance_m for o in others)


# ----------------------------------------------------------------------------------------------
# The four kinds.


def grid_network(rng: np.random.Generator) -> NetworkSpec:
    """A jittered grid town with bent streets, missing links (T-junctions) and entry stubs."""
    net = NetworkSpec("grid")
    nx, ny = int(rng.integers(3, 5)), int(rng.integers(3, 5))
    xs = np.concatenate([[0.0], np.cumsum(rng.uniform(90, 170, nx - 1))])
    ys = np.concatenate([[0.0], np.cumsum(rng.uniform(90, 170, ny - 1))])
    row_lanes = [_lanes(rng) for _ in range(ny)]
    col_lanes = [_lanes(rng) for _ in range(nx)]
    row_speed = rng.uniform(11.0, 16.7, ny)
    col_speed = rng.uniform(11.0, 16.7, nx)
    width = _width(rng)
    ids = {}
    for i in range(nx):
        for j in range(ny):
            xy = np.array([xs[i], ys[j]]) + np.clip(rng.normal(0, 8, 2), -20, 20)
            ids[i, j] = net.add_node(xy, "traffic_light" if rng.random() < 0.45 else "priority")

    links = [((i, j), (i + 1, j), "row", j) for i in range(nx - 1) for j in range(ny)]
    links += [((i, j), (i, j + 1), "col", i) for i in range(nx) for j in range(ny - 1)]
    degree = {k: 0 for k in ids}
    for a, b, _, _ in links:
        degree[a] += 1
        degree[b] += 1
    kept = []  # drop some links between 4-way junctions: they become T-junctions
    for link in links:
        a, b = link[0], link[1]
        if rng.random() < 0.15 and degree[a] > 3 and degree[b] > 3:
            degree[a] -= 1
            degree[b] -= 1
            continue
        kept.append(link)
    if not _connected(list(ids), [(a, b) for a, b, _, _ in kept]):
        kept = links
    for a, b, axis, k in kept:
        lanes = row_lanes[k] if axis == "row" else col_lanes[k]
        speed = row_speed[k] if axis == "row" else col_speed[k]
        pa, pb = net.nodes[ids[a]].xy, net.nodes[ids[b]].xy
        bulge = rng.uniform(5, 25) * rng.choice([-1, 1]) if rng.random() < 0.3 else 0.0
        shape = _bent(pa, pb, bulge) if bulge else np.stack([pa, pb])
        net.add_road(
            ids[a],
            ids[b],
            shape,
            lanes_ab=lanes,
            lanes_ba=lanes,
            speed_mps=speed,
            width_m=width,
            priority=lanes + (1 if axis == "row" else 0),
        )
    # Stubs to the outside at the boundary nodes (corners pick one of their two directions).
    for (i, j), node in ids.items():
        outward = []
        if i in (0, nx - 1):
            outward.append(("row", j, np.array([-1.0 if i == 0 else 1.0, 0.0])))
        if j in (0, ny - 1):
            outward.append(("col", i, np.array([0.0, -1.0 if j == 0 else 1.0])))
        if not outward or rng.random() < 0.25:
            continue
        axis, k, direction = outward[int(rng.integers(len(outward)))]
        lanes = row_lanes[k] if axis == "row" else col_lanes[k]
        speed = row_speed[k] if axis == "row" else col_speed[k]
        angle = math.atan2(direction[1], direction[0]) + rng.normal(0, 0.15)
        start = net.nodes[node].xy
        end = start + rng.uniform(60, 100) * _unit(angle)
        fringe = net.add_node(end)
        net.add_road(
            node,
            fringe,
            np.stack([start, end]),
            lanes_ab=lanes,
            lanes_ba=lanes,
            speed_mps=speed,
            width_m=width,
            priority=lanes,
        )
    _fix_degree_two_lights(net)
    return net


def _connected(nodes: list, links: list[tuple]) -> bool:
    neighbours = {n: [] for n in nodes}
    for a, b in links:
        neighbours[a].append(b)
        neighbours[b].append(a)
    seen, stack = {nodes[0]}, [nodes[0]]
    while stack:
        for m in neighbours[stack.pop()]:
            if m not in seen:
                seen.add(m)
                stack.append(m)
    return len(seen) == len(nodes)


def _fix_degree_two_lights(net: NetworkSpec) -> None:
    """Traffic lights only at intersections (3 or more neighbours); bends and ends: priority."""
    for node_id, degree in net.degree().items():
        node = net.nodes[node_id]
        if degree < 3 and node.node_type == "traffic_light":
            node.node_type = "priority"
        if degree == 1:
            node.node_type = None


def intersection_network(rng: np.random.Generator) -> NetworkSpec:
    """One or two T- or 4-way junctions with arms at jittered angles, straight or bent."""
    net = NetworkSpec("intersection", traffic_scale=1.5)
    width = _width(rng)
    heading = rng.uniform(-math.pi, math.pi)
    main_lanes = (_lanes(rng, (0.3, 0.45, 0.25)), _lanes(rng, (0.3, 0.45, 0.25)))
    speed = rng.uniform(11.0, 16.7)
    count = 1 if rng.random() < 0.5 else 2
    spacing = rng.uniform(110, 170)
    centres = [np.zeros(2) + k * spacing * _unit(heading) for k in range(count)]
    junctions = [
        net.add_node(c, "traffic_light" if rng.random() < 0.5 else "priority") for c in centres
    ]

    def arm(node: str, angle: float, lanes_out: int, lanes_in: int, priority: int) -> None:
        start = net.nodes[node].xy
        end = start + rng.uniform(110, 200) * _unit(angle)
        bulge = rng.uniform(5, 25) * rng.choice([-1, 1]) if rng.random() < 0.35 else 0.0
        shape = _bent(start, end, bulge) if bulge else np.stack([start, end])
        fringe = net.add_node(end)
        net.add_road(
            node,
            fringe,
            shape,
            lanes_ab=lanes_out,
            lanes_ba=lanes_in,
            speed_mps=speed,
            width_m=width,
            priority=priority,
        )

    # The main road through the junctions.
    arm(junctions[0], heading + math.pi + rng.normal(0, 0.15), main_lanes[1], main_lanes[0], 3)
    arm(junctions[-1], heading + rng.normal(0, 0.15), main_lanes[0], main_lanes[1], 3)
    for a, b in zip(junctions[:-1], junctions[1:], strict=True):
        pa, pb = net.nodes[a].xy, net.nodes[b].xy
        net.add_road(
            a,
            b,
            np.stack([pa, pb]),
            lanes_ab=main_lanes[0],
            lanes_ba=main_lanes[1],
            speed_mps=speed,
            width_m=width,
            priority=3,
        )
    # Cross arms: a T (one arm, either side) or a 4-way junction, at jittered angles.
    for node in junctions:
        sides = [1, -1] if rng.random() < 0.55 else [int(rng.choice([1, -1]))]
        cross = _lanes(rng)
        for side in sides:
            angle = heading + side * (math.pi / 2 + rng.uniform(-0.35, 0.35))
            arm(node, angle, cross, cross, 1)
    return net


def curves_network(rng: np.random.Generator) -> NetworkSpec | None:
    """A winding two-way road (straights and arcs of 15-300 m radius) with side roads; None
    where the drawn road comes back too close to itself."""
    net = NetworkSpec("curves", traffic_scale=1.5)
    width = _width(rng)
    lanes = _lanes(rng)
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
            shape = np.stack([pos, pos + length * _unit(heading)])
            speed = limit
        else:
            radius = float(np.exp(rng.uniform(np.log(min_radius), np.log(300.0))))
            turn = min(rng.uniform(math.radians(30), math.radians(150)), 450.0 / radius)
            sign = -sign if rng.random() < 0.75 else sign
            shape = _arc(pos, heading, radius, sign * turn)
            heading += sign * turn
            speed = _curve_speed(radius, limit)
        piece_line = shapely.LineString(shape)
        if pieces and not _far_from(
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
        end = start + rng.uniform(70, 140) * _unit(angle)
        stem = shapely.LineString([start + 20 * _unit(angle), end])
        if not _far_from(stem, road, 15.0 + lanes * width):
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
    _fix_degree_two_lights(net)
    for n in (next(iter(net.nodes)), node):
        net.nodes[n].node_type = None
    return net


def _polyline_at(line: np.ndarray, s_m: float) -> tuple[np.ndarray, float]:
    """Point and heading at arc length `s_m` of an (n, 2) polyline."""
    seg = np.linalg.norm(np.diff(line, axis=0), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    k = int(np.clip(np.searchsorted(arc, s_m) - 1, 0, len(seg) - 1))
    t = (s_m - arc[k]) / max(seg[k], 1e-9)
    d = line[k + 1] - line[k]
    return line[k] + t * d, math.atan2(d[1], d[0])


def _cut(line: np.ndarray, s0: float, s1: float) -> np.ndarray:
    """The part of an (n, 2) polyline between arc lengths s0 and s1."""
    seg = np.linalg.norm(np.diff(line, axis=0), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    inner = line[(arc > s0) & (arc < s1)]
    return np.concatenate([[_polyline_at(line, s0)[0]], inner, [_polyline_at(line, s1)[0]]])


def ramp_network(rng: np.random.Generator) -> NetworkSpec | None:
    """A one-way highway with an on-ramp merge, a lane drop, an off-ramp and a fork or an end;
    None where the ramps come too close to the mainline."""
    net = NetworkSpec("ramp", traffic_scale=3.0)
    width = _width(rng)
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
            shape = np.stack([pos, pos + rng.uniform(150, 300) * _unit(heading)])
        else:
            radius = rng.uniform(150, 300)
            turn = rng.choice([-1, 1]) * rng.uniform(0.2, 0.6)
            shape = _arc(pos, heading, radius, turn)
            heading += turn
        parts.append(shape if not parts else shape[1:])
        total += float(np.sum(np.linalg.norm(np.diff(shape, axis=0), axis=1)))
        pos, k = shape[-1], k + 1
    main = np.concatenate(parts)
    marks = [0.0, s_merge, s_drop, s_diverge, total]
    main_nodes = [net.add_node(_polyline_at(main, s)[0], "priority") for s in marks]
    main_lanes = [lanes, lanes + 1, lanes, lanes]
    for k in range(4):
        net.add_edge(
            main_nodes[k],
            main_nodes[k + 1],
            _cut(main, marks[k], marks[k + 1]),
            num_lanes=main_lanes[k],
            speed_mps=limit,
            width_m=width,
            priority=3,
            spread_type="center",
        )
    half = (lanes + 1) * width / 2

    def right_of(s: float, offset: float) -> np.ndarray:
        p, h = _polyline_at(main, s)
        return p + offset * _unit(h - math.pi / 2)

    # On-ramp: a curve joining the mainline tangentially from the right.
    ramp_start = right_of(s_merge - 200, half + rng.uniform(35, 60))
    on_ramp = _bezier(ramp_start, right_of(s_merge - 60, half + 2), _polyline_at(main, s_merge)[0])
    # Off-ramp: leaves to the right, then curves away with a radius of 40-120 m.
    p0 = _polyline_at(main, s_diverge)[0]
    p2 = right_of(s_diverge + 160, half + rng.uniform(35, 55))
    off = _bezier(p0, right_of(s_diverge + 70, half + 2), p2)
    off_heading = math.atan2(*(off[-1] - off[-2])[::-1])
    radius = rng.uniform(40, 120)
    off_arc = _arc(off[-1], off_heading, radius, -rng.uniform(0.5, 1.6))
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
        speed_mps=_curve_speed(radius, ramp_speed),
        width_m=width,
        priority=1,
        spread_type="center",
    )
    # The end: a fork into two roads, or the mainline continues out of the network.
    end_xy, end_heading = _polyline_at(main, total)
    if rng.random() < 0.5:
        left_lanes = int(rng.integers(1, lanes + 1))
        for side, branch_lanes in ((1, left_lanes), (-1, max(1, lanes + 1 - left_lanes))):
            lateral = side * rng.uniform(15, 35)
            p1 = end_xy + 70 * _unit(end_heading)
            p2 = end_xy + 150 * _unit(end_heading) + lateral * _unit(end_heading + math.pi / 2)
            branch = _bezier(end_xy, p1, p2)
            tail = p2 + rng.uniform(60, 120) * _unit(math.atan2(*(p2 - p1)[::-1]))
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


_MAKERS = {
    "grid": grid_network,
    "intersection": intersection_network,
    "curves": curves_network,
    "ramp": ramp_network,
}


def make_network(kind: str, rng: np.random.Generator, *, tries: int = 50) -> NetworkSpec:
    """Draw a plain network of `kind` (one of `NETWORK_KINDS`), drawing again while a draw
    fails its own checks or two of its roads cross or overlap without a junction."""
    if kind not in _MAKERS:
        raise ValueError(f"unknown network kind {kind!r}; choose from {', '.join(NETWORK_KINDS)}")
    for _ in range(tries):
        net = _MAKERS[kind](rng)
        if net is not None and not net.roads_too_close():
            return net
    raise RuntimeError(f"could not draw a {kind} network without crossing roads in {tries} tries")
