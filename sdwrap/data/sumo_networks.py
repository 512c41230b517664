"""Procedural road networks for the SUMO dataset: generation, `netconvert`, and the map reader.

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

`read_network_map` turns a `.net.xml` into `sdwrap.scene.Lane`s (normal and internal lanes,
successors through the `via` internal lanes of every connection, predecessors, left/right
neighbours on the same edge, widths) and the drivable area: the road surface, i.e. the lanes
buffered by half their width plus the junction shapes (`shapely.unary_union`), widened outward
by a shoulder of `SHOULDER_M` (real maps pave beyond the outermost lane line).
"""

from __future__ import annotations

import dataclasses
import math
import os
import shutil
import subprocess
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import shapely

from sdwrap.scene import Lane

NETWORK_KINDS = ("grid", "intersection", "curves", "ramp")
LANE_WIDTH_RANGE_M = (3.0, 3.6)
LATERAL_ACCELERATION_MPS2 = 2.0  # speed limit on an arc of radius R: sqrt(a_lat * R)
_ARC_STEP_RAD = math.radians(3.0)
_ARC_STEP_M = 4.0
_MIN_DISTINCT_M = 1e-3  # a lane shape needs two points this far apart
_AREA_MARGIN_M = 0.05  # lane polygons overlap their neighbours by this much
_MIN_HOLE_M2 = 1.0  # smaller holes in the drivable area are cracks between polygons
# The road surface beyond the outermost lane boundary (gutter, curb-side parking): measured on
# the Argoverse 2 maps in shared/data/av2 by rays to the right of the rightmost lanes, from the
# lane boundary to the drivable-area boundary (`python benchmarks/drivable_area.py`, 968 rays):
# the curb is at the lane line on most of the kerb (median 0.17 m) and a parking strip of 2-3 m
# on a fifth (p90 2.5 m); one width for that mixture, the mean 0.8 m, keeps the paved area
# beside the lanes. (CommonRoad's NGSIM maps have none: their drivable area is the lanelets.)
# Buffering the whole area by it closes only gaps narrower than twice this, so city blocks,
# ramp gores and the strip between divided carriageways stay holes.
SHOULDER_M = 0.8


def sumo_binary(name: str) -> str:
    """Path of a SUMO executable (`sumo`, `netconvert`) from the eclipse-sumo package or PATH."""
    try:
        import sumo  # the eclipse-sumo wheel

        candidate = os.path.join(sumo.SUMO_HOME, "bin", name)
        if os.path.exists(candidate):
            return candidate
    except ImportError:
        pass
    found = shutil.which(name)
    if found is None:
        raise RuntimeError(
            f"SUMO's {name!r} executable was not found; install it with `pip install eclipse-sumo`"
        )
    return found


def run_sumo_tool(command: list[str], output: Path, folder: Path, what: str) -> Path:
    """Run a SUMO executable in `folder`; returns `output`, or raises with the tail of its
    stderr when it failed or wrote nothing."""
    result = subprocess.run(command, capture_output=True, text=True, cwd=folder)
    if result.returncode != 0 or not output.exists():
        name = Path(command[0]).name
        raise RuntimeError(f"{name} failed on {what}: {result.stderr.strip()[-2000:]}")
    return output


# ----------------------------------------------------------------------------------------------
# Plain-XML network description.


@dataclasses.dataclass
class Node:
    node_id: str
    xy: np.ndarray
    node_type: str | None = None  # "priority", "traffic_light"; None lets netconvert choose


@dataclasses.dataclass
class Edge:
    """One directed edge; shape_xy (n, 2) from the from-node to the to-node."""

    edge_id: str
    from_node: str
    to_node: str
    num_lanes: int
    speed_mps: float
    width_m: float
    priority: int
    shape_xy: np.ndarray
    spread_type: str = "right"  # "right": lanes right of the shape (two-way), "center"


@dataclasses.dataclass
class NetworkSpec:
    """A plain network; traffic_scale multiplies the traffic per entry lane (busier highways)."""

    kind: str
    traffic_scale: float = 1.0
    nodes: dict[str, Node] = dataclasses.field(default_factory=dict)
    edges: dict[str, Edge] = dataclasses.field(default_factory=dict)

    def add_node(self, xy, node_type: str | None = None) -> str:
        node_id = f"n{len(self.nodes)}"
        self.nodes[node_id] = Node(node_id, np.asarray(xy, np.float64), node_type)
        return node_id

    def add_edge(
        self,
        a: str,
        b: str,
        shape_xy,
        *,
        num_lanes: int,
        speed_mps: float,
        width_m: float,
        priority: int = 1,
        spread_type: str = "right",
    ) -> str:
        edge_id = f"e{len(self.edges)}"
        shape = np.asarray(shape_xy, np.float64)
        self.edges[edge_id] = Edge(
            edge_id, a, b, num_lanes, speed_mps, width_m, priority, shape, spread_type
        )
        return edge_id

    def add_road(self, a: str, b: str, shape_xy, *, lanes_ab: int, lanes_ba: int, **kw) -> None:
        """A two-way road: edges a->b and b->a on either side of the shared centre shape."""
        shape = np.asarray(shape_xy, np.float64)
        if lanes_ab > 0:
            self.add_edge(a, b, shape, num_lanes=lanes_ab, **kw)
        if lanes_ba > 0:
            self.add_edge(b, a, shape[::-1], num_lanes=lanes_ba, **kw)

    def degree(self) -> dict[str, int]:
        """Number of distinct neighbour nodes of every node."""
        neighbours: dict[str, set[str]] = {n: set() for n in self.nodes}
        for e in self.edges.values():
            neighbours[e.from_node].add(e.to_node)
            neighbours[e.to_node].add(e.from_node)
        return {n: len(s) for n, s in neighbours.items()}

    def roads_too_close(self, margin_m: float = 2.0) -> bool:
        """Whether two roads without a common node come closer than their half widths plus
        `margin_m` (they would cross or overlap without a junction)."""
        roads: dict[frozenset, tuple[shapely.Geometry, float]] = {}
        for e in self.edges.values():
            key = frozenset((e.from_node, e.to_node))
            half = e.num_lanes * e.width_m * (0.5 if e.spread_type == "center" else 1.0)
            line, known = roads.get(key, (shapely.LineString(e.shape_xy), 0.0))
            roads[key] = (line, max(known, half))
        items = list(roads.items())
        for i, (nodes_a, (line_a, half_a)) in enumerate(items):
            for nodes_b, (line_b, half_b) in items[i + 1 :]:
                if not nodes_a & nodes_b and line_a.distance(line_b) < half_a + half_b + margin_m:
                    return True
        return False

    def trip_pairs(self) -> list[tuple[str, str]]:
        """(source edge, sink edge) pairs: from a fringe node into the network and out again."""
        degree = self.degree()
        fringe = {n for n, d in degree.items() if d == 1}
        sources = [e for e in self.edges.values() if e.from_node in fringe]
        sinks = [e for e in self.edges.values() if e.to_node in fringe]
        return [(s.edge_id, t.edge_id) for s in sources for t in sinks if t.to_node != s.from_node]

    def write_plain_xml(self, folder: Path) -> tuple[Path, Path]:
        folder.mkdir(parents=True, exist_ok=True)
        nod, edg = folder / "net.nod.xml", folder / "net.edg.xml"
        lines = ["<nodes>"]
        for n in self.nodes.values():
            t = f' type="{n.node_type}"' if n.node_type else ""
            lines.append(f'  <node id="{n.node_id}" x="{n.xy[0]:.3f}" y="{n.xy[1]:.3f}"{t}/>')
        lines.append("</nodes>")
        nod.write_text("\n".join(lines) + "\n")
        lines = ["<edges>"]
        for e in self.edges.values():
            shape = " ".join(f"{x:.3f},{y:.3f}" for x, y in e.shape_xy)
            lines.append(
                f'  <edge id="{e.edge_id}" from="{e.from_node}" to="{e.to_node}" '
                f'numLanes="{e.num_lanes}" speed="{e.speed_mps:.2f}" width="{e.width_m:.2f}" '
                f'priority="{e.priority}" spreadType="{e.spread_type}" shape="{shape}"/>'
            )
        lines.append("</edges>")
        edg.write_text("\n".join(lines) + "\n")
        return nod, edg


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


def build_net(spec: NetworkSpec, folder: Path, *, internal_link_detail: int = 12) -> Path:
    """Write the plain XML and run `netconvert`; returns the path of `net.net.xml`."""
    nod, edg = spec.write_plain_xml(folder)
    net = folder / "net.net.xml"
    command = [
        sumo_binary("netconvert"),
        "--node-files", str(nod),
        "--edge-files", str(edg),
        "--output-file", str(net),
        "--no-turnarounds", "true",
        "--junctions.internal-link-detail", str(internal_link_detail),
        "--junctions.limit-turn-speed", "5.5",
        "--tls.cycle.time", "60",
        "--no-warnings", "true",
        "--xml-validation", "never",
    ]  # fmt: skip
    return run_sumo_tool(command, net, folder, str(edg))


# ----------------------------------------------------------------------------------------------
# Reading the .net.xml into lanes and the drivable area.


@dataclasses.dataclass
class NetworkMap:
    """The map of one network.

    lanes: lane id -> `Lane` (SUMO lane ids; internal lanes start with ':');
    drivable_area: union of the lane polygons and the junction shapes, widened by a shoulder;
    lane_edge, lane_index: the SUMO edge and index of every lane (index 0 is the rightmost);
    intersections: junction ids with 3 or more neighbour junctions;
    bypassed_lanes: degenerate internal lanes (shorter than 1 mm) replaced by direct links.
    """

    lanes: dict[str, Lane]
    drivable_area: shapely.Geometry
    lane_edge: dict[str, str]
    lane_index: dict[str, int]
    intersections: frozenset[str]
    bypassed_lanes: tuple[str, ...] = ()


def _shape(text: str) -> np.ndarray:
    return np.array([[float(v) for v in p.split(",")[:2]] for p in text.split()], np.float64)


def _polygons(geometry: shapely.Geometry) -> list[shapely.Geometry]:
    """The polygons among the parts of a geometry (make_valid can leave lines and points)."""
    parts = shapely.get_parts(geometry)
    return [p for p in parts if p.geom_type == "Polygon" and p.area > 0]


def _fill_slivers(polygon: shapely.Geometry) -> shapely.Geometry:
    """The polygon without the holes under `_MIN_HOLE_M2`: cracks where lane polygons and junction
    shapes only touch (a city block is a hole of thousands of square metres)."""
    holes = [r for r in polygon.interiors if shapely.Polygon(r).area >= _MIN_HOLE_M2]
    return shapely.Polygon(polygon.exterior, holes)


def _extended(lane: Lane, open_end_m: float = 1.0) -> np.ndarray:
    """The centreline extended straight at both ends: by `_AREA_MARGIN_M` into the junction (so
    that lane and junction polygons overlap instead of touching along a crack) and by
    `open_end_m` where the network ends (no successor or no predecessor)."""
    xy = lane.centreline_xy
    head, tail = xy[0] - xy[1], xy[-1] - xy[-2]
    head_m = _AREA_MARGIN_M if lane.predecessors else open_end_m
    tail_m = _AREA_MARGIN_M if lane.successors else open_end_m
    return np.concatenate(
        [
            (xy[0] + head_m * head / np.linalg.norm(head))[None],
            xy,
            (xy[-1] + tail_m * tail / np.linalg.norm(tail))[None],
        ]
    )


def junction_of(lane_id: str) -> str | None:
    """The junction id of an internal lane id ':J_<k>_<i>', None for a normal lane."""
    if not lane_id.startswith(":"):
        return None
    return lane_id[1:].rsplit("_", 2)[0]


def read_network_map(net_path: Path, *, shoulder_m: float = SHOULDER_M) -> NetworkMap:
    """Lanes (normal and internal), their links and widths, and the drivable area of a net:
    the lane and junction polygons widened by `shoulder_m` (0: the lanes alone, as up to
    `sumo.GENERATOR_VERSION` 2)."""
    root = ET.parse(net_path).getroot()
    shapes: dict[str, np.ndarray] = {}
    widths: dict[str, float] = {}
    lane_edge: dict[str, str] = {}
    lane_index: dict[str, int] = {}
    edge_lanes: dict[str, list[str]] = {}
    neighbours: dict[str, set[str]] = {}
    for edge in root.iter("edge"):
        function = edge.get("function", "normal")
        if function not in ("normal", "internal"):
            continue
        edge_id = edge.get("id")
        if function == "normal":
            a, b = edge.get("from"), edge.get("to")
            neighbours.setdefault(a, set()).add(b)
            neighbours.setdefault(b, set()).add(a)
        for lane in edge.iter("lane"):
            lane_id = lane.get("id")
            shapes[lane_id] = _shape(lane.get("shape"))
            widths[lane_id] = float(lane.get("width", 3.2))
            lane_edge[lane_id] = edge_id
            lane_index[lane_id] = int(lane.get("index"))
            edge_lanes.setdefault(edge_id, []).append(lane_id)
    intersections = frozenset(j for j, s in neighbours.items() if len(s) >= 3)

    successors: dict[str, list[str]] = {k: [] for k in shapes}
    for c in root.iter("connection"):
        src = f"{c.get('from')}_{c.get('fromLane')}"
        dst = c.get("via") or f"{c.get('to')}_{c.get('toLane')}"
        if src in shapes and dst in shapes and dst not in successors[src]:
            successors[src].append(dst)

    # Degenerate internal lanes (no two distinct points): link around them.
    def degenerate(lane_id: str) -> bool:
        xy = shapes[lane_id]
        return len(xy) < 2 or np.max(np.linalg.norm(xy - xy[0], axis=1)) < _MIN_DISTINCT_M

    bypassed = tuple(sorted(k for k in shapes if degenerate(k)))
    for lane_id in bypassed:
        for src, succ in successors.items():
            if lane_id in succ:
                succ.remove(lane_id)
                succ.extend(s for s in successors[lane_id] if s not in succ and s != src)
    for lane_id in bypassed:
        del successors[lane_id]
    predecessors: dict[str, list[str]] = {k: [] for k in successors}
    for src, succ in successors.items():
        for dst in succ:
            predecessors[dst].append(src)

    lanes: dict[str, Lane] = {}
    for lane_id in successors:
        same_edge = {lane_index[k]: k for k in edge_lanes[lane_edge[lane_id]] if k in successors}
        index = lane_index[lane_id]
        lanes[lane_id] = Lane(
            lane_id=lane_id,
            centreline_xy=shapes[lane_id],
            successors=tuple(successors[lane_id]),
            predecessors=tuple(predecessors[lane_id]),
            left_neighbour=same_edge.get(index + 1),
            right_neighbour=same_edge.get(index - 1),
            width_m=widths[lane_id],
            is_intersection=junction_of(lane_id) in intersections,
        )

    polygons = [
        shapely.buffer(
            shapely.LineString(_extended(lane)),
            lane.width_m / 2 + _AREA_MARGIN_M,
            cap_style="flat",
            join_style="mitre",
            mitre_limit=3.0,
        )
        for lane in lanes.values()
    ]
    for junction in root.iter("junction"):
        if junction.get("type") == "internal" or not junction.get("shape"):
            continue
        ring = _shape(junction.get("shape"))
        if len(ring) >= 3:
            polygons.extend(_polygons(shapely.make_valid(shapely.Polygon(ring))))
    area = _tidy(shapely.unary_union(polygons))
    if shoulder_m > 0:
        area = road_surface(area, shoulder_m)
    return NetworkMap(lanes, area, lane_edge, lane_index, intersections, bypassed)


def road_surface(lane_area: shapely.Geometry, shoulder_m: float) -> shapely.Geometry:
    """The lane area widened outward by `shoulder_m` all round: a shoulder beside the outermost
    lanes and at the junction corners; holes (blocks, gaps between roads) shrink by as much."""
    # Mitre joins keep the corners and the vertex count (round joins would add arcs, and
    # boundary edges are a budget of `SceneConfig`); the limit bevels very sharp corners.
    area = shapely.buffer(lane_area, shoulder_m, join_style="mitre", mitre_limit=2.0)
    return _tidy(area)


def _tidy(area: shapely.Geometry) -> shapely.Geometry:
    """The area simplified to 2 cm (fewer boundary edges) without its crack-sized holes."""
    area = shapely.simplify(area, 0.02, preserve_topology=True)
    return shapely.unary_union([_fill_slivers(p) for p in _polygons(area)])
