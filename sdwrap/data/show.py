"""Render scenes to PNG (matplotlib, Agg backend): a look at what a model is fed.

    python -m sdwrap.data.show --source=av2 --path=DIR --output=DIR [--count=N]
        [--option=KEY=VALUE ...]
    python -m sdwrap.data.show --source=shards --path=SHARD_DIR --output=DIR [--count=N]

Each figure is drawn in the TV frame (TV at the origin at its current step, x along its
heading), equal aspect, cropped to `VIEW_M` (60 m behind to 120 m ahead, 45 m to each side):
  drivable area   filled light grey: the scenario's exact polygon when the `Scenario` is given,
                  otherwise rebuilt from the scene's boundary edges (`drivable_edges`);
  lanes           thin dark grey lane-piece polylines with a small arrow in driving direction
                  at the middle of each piece;
  other agents    history in blue (solid), a dot at the current position;
  TV              history in red (solid), ending at the origin (a star marker), its
                  ground-truth future in red dashed, its last point a cross;
  centrelines     the `find_centrelines` output, one colour each, thick and semi-transparent
                  (labelled 'fallback' when no start lane qualified).
`render_scene` is the library function (also used for the benchmark figures).
"""

from __future__ import annotations

import re
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import shapely  # noqa: E402
from matplotlib.patches import PathPatch  # noqa: E402
from matplotlib.path import Path as MplPath  # noqa: E402

from sdwrap.centrelines import Centrelines  # noqa: E402
from sdwrap.scene import Scenario, Scene, scene_origin, world_to_frame  # noqa: E402

__all__ = [
    "DPI",
    "FIGURE_SIZE_IN",
    "VIEW_M",
    "draw_scene",
    "drivable_area_from_edges",
    "render_scene",
]

VIEW_M = (-60.0, 120.0, -45.0, 45.0)  # x_min, x_max, y_min, y_max in the TV frame [m]
FIGURE_SIZE_IN = (12.0, 6.0)
DPI = 100
_AREA_COLOUR = "#d9d9d9"
_LANE_COLOUR = "#555555"
_TV_COLOUR = "#d62728"
_AGENT_COLOUR = "#1f77b4"
_CENTRELINE_COLOURS = ("#2ca02c", "#ff7f0e", "#9467bd", "#17becf", "#e377c2", "#bcbd22")


def _ring_codes(coords: np.ndarray) -> np.ndarray:
    codes = np.full(len(coords), MplPath.LINETO, dtype=MplPath.code_type)
    codes[0] = MplPath.MOVETO
    codes[-1] = MplPath.CLOSEPOLY
    return codes


def _polygon_path(polygon: shapely.Polygon) -> MplPath:
    """A matplotlib path of a polygon with holes (exterior CCW, holes CW)."""
    polygon = shapely.geometry.polygon.orient(polygon, 1.0)
    rings = [np.asarray(polygon.exterior.coords)] + [
        np.asarray(r.coords) for r in polygon.interiors
    ]
    rings = [r for r in rings if len(r) >= 4]
    return MplPath(np.concatenate(rings), np.concatenate([_ring_codes(r) for r in rings]))


def _polygons(area: shapely.Geometry) -> list[shapely.Polygon]:
    return [p for p in shapely.get_parts(area) if isinstance(p, shapely.Polygon) and not p.is_empty]


def _odd_crossings(points: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """(P,) bool: a ray from each point towards +x crosses an odd number of edges."""
    (x0, y0), (x1, y1) = edges[:, 0].T, edges[:, 1].T
    px, py = points[:, :1], points[:, 1:]
    spans = (y0 > py) != (y1 > py)
    with np.errstate(divide="ignore", invalid="ignore"):
        x_cross = x0 + (py - y0) * (x1 - x0) / (y1 - y0)
    return (np.sum(spans & (px < x_cross), axis=1) % 2) == 1


def drivable_area_from_edges(edges, edge_mask) -> shapely.Geometry:
    """The drivable area as polygons, rebuilt from a scene's boundary edges.

    Args:
      edges: (E, 2, 2) boundary segments [m]; edge_mask: (E,) bool.

    Returns:
      The union of the faces of the edge arrangement (`shapely.polygonize`) that lie inside by
      the even-odd rule, so holes stay holes.
    """
    edges = np.asarray(edges, np.float64)[np.asarray(edge_mask, bool)]
    if not len(edges):
        return shapely.Polygon()
    lines = shapely.linestrings(edges)
    faces = _polygons(shapely.polygonize(shapely.get_parts(shapely.union_all(lines))))
    if not faces:
        return shapely.Polygon()
    probes = shapely.get_coordinates(shapely.point_on_surface(faces))
    inside = _odd_crossings(probes, edges)
    return shapely.union_all([f for f, keep in zip(faces, inside, strict=True) if keep])


def _area_in_view(scene: Scene, scenario: Scenario | None, box: shapely.Polygon):
    if scenario is not None:
        origin, yaw = scene_origin(scene), float(np.asarray(scene.yaw))
        area = shapely.transform(scenario.drivable_area, lambda c: world_to_frame(c, origin, yaw))
    else:
        area = drivable_area_from_edges(scene.drivable_edges, scene.drivable_edge_mask)
    return shapely.intersection(shapely.make_valid(area), box)


def render_scene(
    scene: Scene,
    centrelines: Centrelines | None,
    path: str | Path,
    *,
    scenario: Scenario | None = None,
    title: str | None = None,
    view_m: tuple[float, float, float, float] = VIEW_M,
    figure_size_in: tuple[float, float] = FIGURE_SIZE_IN,
    dpi: int = DPI,
) -> Path:
    """Draw one Cartesian TV-frame scene and its centrelines to a PNG file.

    Args:
      scene: one `Scene` (no batch axis), numpy or jax leaves.
      centrelines: its `Centrelines` (N, M, 2) in the scene frame, or None.
      path: the PNG file to write (folders are created).
      scenario: the `Scenario` the scene was built from; if given, the drivable area is its
        exact polygon, else it is rebuilt from `scene.drivable_edges`.
      title: figure title (default: none).
      view_m: (x_min, x_max, y_min, y_max) of the view in the TV frame [m].
      figure_size_in, dpi: the PNG has figure_size_in * dpi pixels.

    Returns:
      The path written.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(figsize=figure_size_in, dpi=dpi)
    try:
        draw_scene(ax, scene, centrelines, scenario=scenario, view_m=view_m)
        ax.legend(loc="upper right", fontsize=7, framealpha=0.85)
        if title:
            ax.set_title(title, fontsize=9)
        fig.tight_layout()
        fig.savefig(path, dpi=dpi)
    finally:
        plt.close(fig)
    return path


def draw_scene(
    ax,
    scene: Scene,
    centrelines: Centrelines | None = None,
    *,
    scenario: Scenario | None = None,
    view_m: tuple[float, float, float, float] = VIEW_M,
) -> None:
    """Draw one TV-frame scene (drivable area, lanes, centrelines, agents) on matplotlib axes."""
    x_min, x_max, y_min, y_max = view_m
    margin = 5.0
    box = shapely.box(x_min - margin, y_min - margin, x_max + margin, y_max + margin)
    for polygon in _polygons(_area_in_view(scene, scenario, box)):
        ax.add_patch(
            PathPatch(_polygon_path(polygon), facecolor=_AREA_COLOUR, edgecolor="#bdbdbd",
                      linewidth=0.5, zorder=0)
        )  # fmt: skip
    _draw_lanes(ax, scene)
    _draw_centrelines(ax, centrelines)
    _draw_agents(ax, scene)
    ax.set_xlim(x_min, x_max)
    ax.set_ylim(y_min, y_max)
    ax.set_aspect("equal", adjustable="box")
    ax.set_xlabel("x along the TV heading [m]")
    ax.set_ylabel("y to the left [m]")
    ax.grid(True, linewidth=0.3, alpha=0.5)


def _draw_lanes(ax, scene: Scene) -> None:
    xy = np.asarray(scene.lane_xy, np.float64)
    point_mask = np.asarray(scene.lane_point_mask, bool)
    mids, directions = [], []
    first = True
    for j in np.flatnonzero(np.asarray(scene.lane_mask, bool)):
        pts = xy[j][point_mask[j]]
        if len(pts) < 2:
            continue
        ax.plot(pts[:, 0], pts[:, 1], color=_LANE_COLOUR, linewidth=0.6, zorder=1,
                label="lane centrelines" if first else None)  # fmt: skip
        first = False
        k = (len(pts) - 1) // 2
        step = pts[k + 1] - pts[k]
        norm = np.linalg.norm(step)
        if norm > 1e-6:
            mids.append((pts[k] + pts[k + 1]) / 2)
            directions.append(step / norm)
    if mids:
        mids, directions = np.array(mids), 1.5 * np.array(directions)
        ax.quiver(mids[:, 0], mids[:, 1], directions[:, 0], directions[:, 1], angles="xy",
                  scale_units="xy", scale=1.0, color=_LANE_COLOUR, width=0.0015, headwidth=4,
                  headlength=4, headaxislength=3.5, zorder=1)  # fmt: skip


def _draw_centrelines(ax, centrelines: Centrelines | None) -> None:
    if centrelines is None:
        return
    xy = np.asarray(centrelines.xy, np.float64)
    point_mask = np.asarray(centrelines.point_mask, bool)
    fallback = bool(np.asarray(centrelines.is_fallback))
    for n in np.flatnonzero(np.asarray(centrelines.mask, bool)):
        pts = xy[n][point_mask[n]]
        colour = _CENTRELINE_COLOURS[n % len(_CENTRELINE_COLOURS)]
        label = "fallback line" if fallback else f"centreline {n}"
        ax.plot(pts[:, 0], pts[:, 1], color=colour, linewidth=5, alpha=0.35,
                solid_capstyle="round", zorder=2, label=label)  # fmt: skip


def _draw_agents(ax, scene: Scene) -> None:
    hist = np.asarray(scene.agent_xy, np.float64)
    valid = np.asarray(scene.agent_valid, bool)
    mask = np.asarray(scene.agent_mask, bool)
    first = True
    for a in np.flatnonzero(mask)[1:]:
        pts = hist[a][valid[a]]
        if not len(pts):
            continue
        ax.plot(pts[:, 0], pts[:, 1], color=_AGENT_COLOUR, linewidth=1.0, alpha=0.8, zorder=3,
                label="other agents (history)" if first else None)  # fmt: skip
        first = False
        if valid[a, -1]:
            ax.plot(*hist[a, -1], "o", color=_AGENT_COLOUR, markersize=2.5, zorder=3)
    tv = hist[0][valid[0]]
    ax.plot(tv[:, 0], tv[:, 1], color=_TV_COLOUR, linewidth=2.0, zorder=4, label="TV history")
    future = np.asarray(scene.future_xy, np.float64)[0]
    future_valid = np.asarray(scene.future_valid, bool)[0]
    if future_valid.any():
        line = np.concatenate([hist[0, -1:], future[future_valid]])
        ax.plot(line[:, 0], line[:, 1], "--", color=_TV_COLOUR, linewidth=1.8, zorder=4,
                label="TV ground-truth future")  # fmt: skip
        ax.plot(line[-1, 0], line[-1, 1], "x", color=_TV_COLOUR, markersize=6, zorder=5)
    ax.plot(*hist[0, -1], "*", color=_TV_COLOUR, markersize=9, zorder=5)


# ----------------------------------------------------------------------------------------------
# Command line.


def _file_name(index: int, scenario_id: str) -> str:
    return f"{index:04d}_{re.sub(r'[^A-Za-z0-9._-]+', '_', scenario_id)[:80]}.png"


def _title(scenario_id: str, source: str, category: str, centrelines) -> str:
    count = int(np.sum(np.asarray(centrelines.mask)))
    fallback = " (fallback)" if bool(np.asarray(centrelines.is_fallback)) else ""
    return f"{scenario_id} [{source}] TV future: {category}; {count} centreline(s){fallback}"


def _main() -> None:
    from absl import app, flags

    from sdwrap.data import sources

    flags.DEFINE_enum(
        "source", "av2", sources.source_names() + ("shards",), "dataset reader, or shards"
    )
    flags.DEFINE_string("path", None, "what the reader reads, or a shard directory")
    flags.DEFINE_string("output", None, "folder for the PNG files")
    flags.DEFINE_integer("count", 8, "render at most this many scenes")
    flags.DEFINE_multi_string("option", [], "reader option KEY=VALUE")
    flags.mark_flags_as_required(["output"])
    FLAGS = flags.FLAGS

    def main(argv):
        del argv
        from sdwrap.centrelines import find_centrelines
        from sdwrap.data import shards
        from sdwrap.scene import build_scene

        out = Path(FLAGS.output)
        written = 0
        if FLAGS.source == "shards":
            for record in shards.ShardReader(FLAGS.path):
                if written >= FLAGS.count:
                    break
                ex = record.example
                category = shards.CATEGORIES[int(ex.category)]
                title = _title(record.scenario_id, record.source, category, ex.centrelines)
                target = out / _file_name(written, record.scenario_id)
                render_scene(ex.scene, ex.centrelines, target, title=title)
                print(target)
                written += 1
            return
        options = dict(sources.parse_option(o) for o in FLAGS.option)
        stream = sources.iter_scenarios(FLAGS.source, FLAGS.path or "", **options)
        for scenario in stream:
            if written >= FLAGS.count:
                break
            try:
                scene = build_scene(scenario)
                lines = find_centrelines(scene)
            except ValueError as error:
                stream.skips.add("scene error", str(scenario.scenario_id), str(error))
                continue
            category = shards.classify_tv_future(scene, lines)
            title = _title(str(scenario.scenario_id), scenario.source, category, lines)
            target = out / _file_name(written, str(scenario.scenario_id))
            render_scene(scene, lines, target, scenario=scenario, title=title)
            print(target)
            written += 1
        print(f"rendered {written} scene(s) to {out}; skipped {stream.skips.format()}")

    app.run(main)


if __name__ == "__main__":
    _main()
