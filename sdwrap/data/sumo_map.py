"""Reading a SUMO `.net.xml` into the map of a scenario.

`read_network_map` turns a `.net.xml` into `sdwrap.scene.Lane`s (normal and internal lanes,
successors through the `via` internal lanes of every connection, predecessors, left/right
neighbours on the same edge, widths) and the drivable area: the road surface, i.e. the lanes
buffered by half their width plus the junction shapes (`shapely.unary_union`), widened outward
by a shoulder of `SHOULDER_M` (real maps pave beyond the outermost lane line).

Shape legend: n polyline points.
"""

from __future__ import annotations

import dataclasses
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import shapely

from sdwrap.scene import Lane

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
