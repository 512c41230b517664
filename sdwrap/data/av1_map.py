"""Argoverse 1 city maps (argoverse-api `map_files`): lanes, the drivable-area raster and its
transform, and the raster turned into drivable-area polygons.

City map, from a folder of argoverse-api `map_files`:
- `pruned_argoverse_<CITY>_<ID>_vector_map.xml`: `<node id x y [height]>` elements and
  `<way lane_id>` elements with `<nd ref>` (the centreline, in driving direction) and `<tag k v>`
  for successor / predecessor (repeated), l_neighbor_id / r_neighbor_id ("None" for none),
  turn_direction, is_intersection, has_traffic_control ("True" / "False"). Heights, turn
  direction and traffic control are not used. Argoverse 1 has no lane boundaries: every lane
  gets the argoverse-api's hallucination width `LANE_WIDTH_M` = 3.8 m.
- `<CITY>_<ID>_driveable_area_mat_2019_05_28.npy`: a (H, W) raster at 1 m, value 1 drivable.
- `<CITY>_<ID>_npyimage_to_city_se2_2019_05_28.npy` (also read as `.txt`, np.loadtxt): a 3x3
  SE(2) matrix that, despite its name, maps CITY to IMAGE coordinates: the argoverse-api
  (`ArgoverseMap.get_raster_layer_points_boolean`) rounds a city point to integers, maps it with
  this matrix to (column, row) = (x, y) image coordinates and reads raster[row, column].
  So a pixel (row, column) covers the unit square centred on image point (column, row), mapped
  back to the city by the inverse transform.

Raster to polygons (`raster_to_polygons`): the drivable pixels of the window around the
sequence (all its positions +- `map_margin_m`, default 160 m, more than `SceneConfig`'s crop
radius) are merged row by row into runs and the runs' unit-high rectangles are united: the
exact pixel-square area (`exact=True` stops here). Every ring is then chamfered, each vertex
replaced by the midpoints of its unit edges: this is the marching-squares contour halfway
between drivable and non-drivable pixel centres (what a contour plot at level 0.5 draws), at
most sqrt(2)/4 = 0.35 m from the squares, and it turns the 1 m staircase of a 45 degree edge
into a straight line. Each ring of the contour is simplified (Douglas-Peucker, as a line opened
at its lowest-left vertex, without self-intersections) within `tolerance_m` (default 0.5 m),
which removes most of the staircase of other slanted edges; so the boundary is within 0.5 m of
the contour and within 0.85 m of the pixel squares, about the raster's own 1 m resolution. The
polygons are made valid and mapped to the city frame. Lanes are cropped to the same window
(links to lanes outside it are removed), since a city map has thousands of lanes.

Bad input (a missing or truncated file, missing tags or attributes, a matrix that is not a
finite 3x3) raises ValueError naming the file and the field.
"""

from __future__ import annotations

import dataclasses
import xml.etree.ElementTree as ET
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import shapely

from sdwrap.scene import Lane

LANE_WIDTH_M = 3.8
CITY_IDS = {"PIT": 10314, "MIA": 10316}
REQUIRED_TAGS = (
    "has_traffic_control",
    "turn_direction",
    "is_intersection",
    "l_neighbor_id",
    "r_neighbor_id",
)


# ----------------------------------------------------------------------------------------------
# Raster to polygons.


def _rigid(matrix: np.ndarray, path) -> tuple[np.ndarray, np.ndarray]:
    m = np.asarray(matrix, np.float64)
    if m.shape != (3, 3) or not np.isfinite(m).all():
        raise ValueError(f"{path}: the SE(2) matrix has shape {m.shape}; expected a finite (3, 3)")
    r = m[:2, :2]
    if not np.allclose(r.T @ r, np.eye(2), atol=1e-6) or np.linalg.det(r) < 0:
        raise ValueError(f"{path}: the SE(2) matrix's upper left 2x2 block is not a rotation")
    if not np.allclose(m[2], [0.0, 0.0, 1.0], atol=1e-9):
        raise ValueError(f"{path}: the SE(2) matrix's last row is not (0, 0, 1)")
    return r, m[:2, 2]


def _chamfer_ring(coords: np.ndarray) -> np.ndarray:
    """Closed ring on the pixel-corner lattice -> closed ring through its unit edges' midpoints."""
    unit = shapely.get_coordinates(shapely.segmentize(shapely.linearrings(coords), 1.0))
    mid = 0.5 * (unit[:-1] + unit[1:])
    return np.concatenate([mid, mid[:1]])


def _chamfer(area: shapely.Geometry) -> shapely.Geometry:
    polygons = []
    for polygon in shapely.get_parts(area):
        if polygon.is_empty:
            continue
        shell = _chamfer_ring(shapely.get_coordinates(polygon.exterior))
        holes = [_chamfer_ring(shapely.get_coordinates(h)) for h in polygon.interiors]
        polygons.append(shapely.make_valid(shapely.Polygon(shell, holes)))
    return shapely.union_all(polygons) if polygons else shapely.Polygon()


def _simplify_ring(coords: np.ndarray, tolerance_m: float) -> np.ndarray:
    """Douglas-Peucker of a closed (n, 2) ring as a line opened at its lowest-left vertex (a
    vertex of its convex hull, so pinning it as the line's ends costs little). As an open line
    every removed vertex stays within the tolerance, which GEOS' ring simplification does not
    quite guarantee (it may also drop the ring's start point; measured up to 0.73 m at 0.5 m)."""
    ring = coords[:-1]
    start = np.lexsort((ring[:, 1], ring[:, 0]))[0]
    line = np.concatenate([ring[start:], ring[:start], ring[start : start + 1]])
    simple = shapely.simplify(shapely.LineString(line), tolerance_m, preserve_topology=True)
    return shapely.get_coordinates(simple)


def _simplify(area: shapely.Geometry, tolerance_m: float) -> shapely.Geometry:
    polygons = []
    for polygon in shapely.get_parts(area):
        shell = _simplify_ring(shapely.get_coordinates(polygon.exterior), tolerance_m)
        if len(shell) < 4:
            continue
        holes = [
            _simplify_ring(shapely.get_coordinates(hole), tolerance_m) for hole in polygon.interiors
        ]
        polygon = shapely.Polygon(shell, [h for h in holes if len(h) >= 4])
        polygons.append(shapely.make_valid(polygon))
    return shapely.union_all(polygons) if polygons else shapely.Polygon()


def raster_to_polygons(
    raster: np.ndarray,
    city_to_image: np.ndarray,
    bounds_city: tuple[float, float, float, float] | None = None,
    *,
    tolerance_m: float = 0.5,
    exact: bool = False,
) -> shapely.Geometry:
    """Drivable polygons in the city frame from an argoverse-api drivable-area raster.

    Args:
      raster: (H, W) raster at 1 m per pixel, value 1 drivable (anything else not).
      city_to_image: (3, 3) SE(2) matrix mapping city (x, y) to image (column, row).
      bounds_city: (4,) (min_x, min_y, max_x, max_y) city window to convert; None: all of it.
        The result covers at least the window (whole pixels around it).
      tolerance_m: Douglas-Peucker tolerance on the pixel-centre contour: the boundary stays
        within this distance of the contour, so within tolerance_m + sqrt(2)/4 of the squares.
      exact: return the union of the pixel squares itself (no contour, no simplification).

    Returns:
      A valid (Multi)Polygon, empty if no pixel of the window is drivable.
    """
    raster = np.asarray(raster)
    if raster.ndim != 2:
        raise ValueError(f"raster has shape {raster.shape}; expected (H, W)")
    rotation, translation = _rigid(city_to_image, "city_to_image")
    H, W = raster.shape
    r0, r1, c0, c1 = 0, H - 1, 0, W - 1
    if bounds_city is not None:
        x0, y0, x1, y1 = bounds_city
        corners = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], np.float64)
        image = corners @ rotation.T + translation
        c0 = max(int(np.floor(image[:, 0].min())) - 1, 0)
        c1 = min(int(np.ceil(image[:, 0].max())) + 1, W - 1)
        r0 = max(int(np.floor(image[:, 1].min())) - 1, 0)
        r1 = min(int(np.ceil(image[:, 1].max())) + 1, H - 1)
        if c0 > c1 or r0 > r1:
            return shapely.Polygon()
    window = raster[r0 : r1 + 1, c0 : c1 + 1] == 1
    padded = np.pad(window, ((0, 0), (1, 1))).astype(np.int8)
    step = np.diff(padded, axis=1)
    rows, starts = np.nonzero(step == 1)
    _, stops = np.nonzero(step == -1)  # same row-major order as the starts
    if len(rows) == 0:
        return shapely.Polygon()
    boxes = shapely.box(c0 + starts - 0.5, r0 + rows - 0.5, c0 + stops - 0.5, r0 + rows + 0.5)
    area = shapely.union_all(boxes)
    if not exact:
        area = _chamfer(area)
        if tolerance_m > 0:
            area = _simplify(area, tolerance_m)
    area = shapely.transform(area, lambda xy: (xy - translation) @ rotation)
    return shapely.make_valid(area)


# ----------------------------------------------------------------------------------------------
# City map.


@dataclasses.dataclass(frozen=True)
class CityMap:
    """An Argoverse 1 city map: lanes by lane id, the drivable-area raster and its transform.

    raster: (H, W) bool; city_to_image: (3, 3); lane_bounds: (L, 4) bounding boxes of the
    centrelines in the order of `lane_ids`.
    """

    city: str
    lanes: Mapping[str, Lane]
    lane_ids: tuple[str, ...]
    lane_bounds: np.ndarray
    raster: np.ndarray
    city_to_image: np.ndarray
    vector_map_path: Path

    def lanes_within(self, bounds_city) -> dict[str, Lane]:
        """Lanes whose centreline bounding box meets the (4,) window; links trimmed to them."""
        x0, y0, x1, y1 = bounds_city
        b = self.lane_bounds
        hit = (b[:, 0] <= x1) & (b[:, 2] >= x0) & (b[:, 1] <= y1) & (b[:, 3] >= y0)
        order = [self.lane_ids[i] for i in np.flatnonzero(hit)]
        kept = set(order)
        out = {}
        for lane_id in order:
            lane = self.lanes[lane_id]
            out[lane_id] = dataclasses.replace(
                lane,
                successors=tuple(s for s in lane.successors if s in kept),
                predecessors=tuple(p for p in lane.predecessors if p in kept),
                left_neighbour=lane.left_neighbour if lane.left_neighbour in kept else None,
                right_neighbour=lane.right_neighbour if lane.right_neighbour in kept else None,
            )
        return out

    def drivable_area_within(self, bounds_city, tolerance_m: float = 0.5) -> shapely.Geometry:
        """`raster_to_polygons` of the (4,) window."""
        return raster_to_polygons(
            self.raster, self.city_to_image, bounds_city, tolerance_m=tolerance_m
        )


def _one_file(folder: Path, pattern: str, what: str) -> Path:
    matches = sorted(folder.glob(pattern))
    if len(matches) != 1:
        found = "none" if not matches else ", ".join(p.name for p in matches)
        raise ValueError(
            f"{folder}: expected exactly one {what} file matching {pattern!r}, found {found}"
        )
    return matches[0]


def _bool_tag(value: str, path: Path, where: str) -> bool:
    if value not in ("True", "False"):
        raise ValueError(f"{path}: {where} is {value!r}; expected 'True' or 'False'")
    return value == "True"


def _read_vector_map(path: Path) -> dict[str, Lane]:
    try:
        root = ET.parse(path).getroot()
    except (ET.ParseError, OSError, UnicodeDecodeError) as error:
        raise ValueError(
            f"{path}: not a readable Argoverse vector-map XML file ({error})"
        ) from error
    nodes = {}
    for i, node in enumerate(root.iter("node")):
        try:
            nodes[node.attrib["id"]] = (float(node.attrib["x"]), float(node.attrib["y"]))
        except KeyError as error:
            raise ValueError(f"{path}: node[{i}] has no attribute {error.args[0]}") from error
        except ValueError as error:
            raise ValueError(f"{path}: node {node.get('id')} has a non-numeric x or y") from error
    raw = {}
    for i, way in enumerate(root.iter("way")):
        lane_id = way.get("lane_id")
        if lane_id is None:
            raise ValueError(f"{path}: way[{i}] has no attribute lane_id")
        where = f"way lane_id={lane_id}"
        tags: dict[str, list[str]] = {}
        for tag in way.iter("tag"):
            if "k" not in tag.attrib or "v" not in tag.attrib:
                raise ValueError(f"{path}: {where} has a <tag> without k or v")
            tags.setdefault(tag.attrib["k"], []).append(tag.attrib["v"])
        missing = [k for k in REQUIRED_TAGS if k not in tags]
        if missing:
            raise ValueError(f"{path}: {where} has no tag {', '.join(missing)}")
        refs = []
        for nd in way.iter("nd"):
            ref = nd.get("ref")
            if ref not in nodes:
                raise ValueError(f"{path}: {where} refers to node {ref!r}, which is not defined")
            refs.append(nodes[ref])
        if len(refs) < 2:
            raise ValueError(f"{path}: {where} has {len(refs)} <nd> node(s); at least 2 are needed")

        is_intersection = _bool_tag(tags["is_intersection"][0], path, f"{where} is_intersection")
        raw[lane_id] = (
            np.array(refs, np.float64),
            tags.get("successor", []),
            tags.get("predecessor", []),
            None if tags["l_neighbor_id"][0] == "None" else tags["l_neighbor_id"][0],
            None if tags["r_neighbor_id"][0] == "None" else tags["r_neighbor_id"][0],
            is_intersection,
        )
    if not raw:
        raise ValueError(f"{path}: no <way> elements (lane segments)")
    lanes = {}
    for lane_id, (centre, succ, pred, left, right, is_intersection) in raw.items():
        lanes[lane_id] = Lane(  # links to lanes that the map does not define are dropped
            lane_id=lane_id,
            centreline_xy=centre,
            successors=tuple(s for s in dict.fromkeys(succ) if s in raw),
            predecessors=tuple(p for p in dict.fromkeys(pred) if p in raw),
            left_neighbour=left if left in raw else None,
            right_neighbour=right if right in raw else None,
            width_m=LANE_WIDTH_M,
            is_intersection=is_intersection,
        )
    return lanes


def load_city_map(map_dir: str | Path, city: str) -> CityMap:
    """Read one city's vector map, drivable-area raster and transform from a `map_files` folder.

    Args:
      map_dir: the folder with the argoverse-api map files (see the module docstring).
      city: the city code as in CITY_NAME, e.g. "PIT" or "MIA".
    """
    folder = Path(map_dir)
    if not folder.is_dir():
        raise ValueError(f"{folder}: not a map folder (does not exist or is not a folder)")
    xml_path = _one_file(folder, f"pruned_argoverse_{city}_*_vector_map.xml", "vector map")
    raster_path = _one_file(folder, f"{city}_*_driveable_area_mat_*.npy", "drivable-area raster")
    se2_paths = sorted(folder.glob(f"{city}_*_npyimage_to_city_se2_*.npy")) + sorted(
        folder.glob(f"{city}_*_npyimage_to_city_se2_*.txt")
    )
    if not se2_paths:
        raise ValueError(
            f"{folder}: no {city}_*_npyimage_to_city_se2_*.npy (or .txt) raster transform file"
        )
    se2_path = se2_paths[0]
    try:
        raster = np.load(raster_path, allow_pickle=False)
    except (OSError, ValueError, EOFError) as error:
        raise ValueError(f"{raster_path}: not a readable .npy raster ({error})") from error
    if raster.ndim != 2:
        raise ValueError(f"{raster_path}: the raster has shape {raster.shape}; expected (H, W)")
    try:
        if se2_path.suffix == ".npy":
            matrix = np.load(se2_path, allow_pickle=False)
        else:
            matrix = np.loadtxt(se2_path)
    except (OSError, ValueError, EOFError) as error:
        raise ValueError(f"{se2_path}: not a readable 3x3 matrix ({error})") from error
    _rigid(matrix, se2_path)
    lanes = _read_vector_map(xml_path)
    ids = tuple(lanes)
    bounds = np.array(
        [[*lane.centreline_xy.min(0), *lane.centreline_xy.max(0)] for lane in lanes.values()]
    )
    return CityMap(
        city=city,
        lanes=lanes,
        lane_ids=ids,
        lane_bounds=bounds,
        raster=raster == 1,
        city_to_image=np.asarray(matrix, np.float64),
        vector_map_path=xml_path,
    )
