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

The grid and intersection kinds are drawn here, the curves and ramp kinds in
`sdwrap.data.sumo_roads`, both from the primitives of `sdwrap.data.sumo_drawing`. The
plain-XML description and `netconvert` are `sdwrap.data.sumo_network_spec`; reading the built
`.net.xml` into lanes and the drivable area is `sdwrap.data.sumo_map`.
"""

from __future__ import annotations

import math

import numpy as np

from sdwrap.data import sumo_drawing as draw
from sdwrap.data.sumo_network_spec import NetworkSpec
from sdwrap.data.sumo_roads import curves_network, ramp_network

NETWORK_KINDS = ("grid", "intersection", "curves", "ramp")


def grid_network(rng: np.random.Generator) -> NetworkSpec:
    """A jittered grid town with bent streets, missing links (T-junctions) and entry stubs."""
    net = NetworkSpec("grid")
    nx, ny = int(rng.integers(3, 5)), int(rng.integers(3, 5))
    xs = np.concatenate([[0.0], np.cumsum(rng.uniform(90, 170, nx - 1))])
    ys = np.concatenate([[0.0], np.cumsum(rng.uniform(90, 170, ny - 1))])
    row_lanes = [draw.lane_count(rng) for _ in range(ny)]
    col_lanes = [draw.lane_count(rng) for _ in range(nx)]
    row_speed = rng.uniform(11.0, 16.7, ny)
    col_speed = rng.uniform(11.0, 16.7, nx)
    width = draw.lane_width(rng)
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
        shape = draw.bent(pa, pb, bulge) if bulge else np.stack([pa, pb])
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
        end = start + rng.uniform(60, 100) * draw.unit(angle)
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
    draw.fix_degree_two_lights(net)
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


def intersection_network(rng: np.random.Generator) -> NetworkSpec:
    """One or two T- or 4-way junctions with arms at jittered angles, straight or bent."""
    net = NetworkSpec("intersection", traffic_scale=1.5)
    width = draw.lane_width(rng)
    heading = rng.uniform(-math.pi, math.pi)
    main_lanes = (draw.lane_count(rng, (0.3, 0.45, 0.25)), draw.lane_count(rng, (0.3, 0.45, 0.25)))
    speed = rng.uniform(11.0, 16.7)
    count = 1 if rng.random() < 0.5 else 2
    spacing = rng.uniform(110, 170)
    centres = [np.zeros(2) + k * spacing * draw.unit(heading) for k in range(count)]
    junctions = [
        net.add_node(c, "traffic_light" if rng.random() < 0.5 else "priority") for c in centres
    ]

    def arm(node: str, angle: float, lanes_out: int, lanes_in: int, priority: int) -> None:
        start = net.nodes[node].xy
        end = start + rng.uniform(110, 200) * draw.unit(angle)
        bulge = rng.uniform(5, 25) * rng.choice([-1, 1]) if rng.random() < 0.35 else 0.0
        shape = draw.bent(start, end, bulge) if bulge else np.stack([start, end])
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
        cross = draw.lane_count(rng)
        for side in sides:
            angle = heading + side * (math.pi / 2 + rng.uniform(-0.35, 0.35))
            arm(node, angle, cross, cross, 1)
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
