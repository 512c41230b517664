"""Where the drivable area ends: ground truth, CA / CA-SD predictions and the road's shoulder, on
the SUMO dataset (the lanes-only area of GENERATOR_VERSION 2 and the road surface with a
shoulder, `sumo_map.SHOULDER_M`) and on the real samples in ../shared/data.

Signed distance of a waypoint to the drivable-area boundary: > 0 inside, < 0 outside, measured
in the world frame on the whole area (not the scene's 150 m crop). Rows per source and area:
  gt      TV future waypoints (valid ones);
  ca      the six CA modes; ca_sd: every valid CA-SD mode (N centrelines x 6).
Columns: median, 5th percentile, share within 0.5 m of the edge (inside), share outside, and
the model's ORP (`sdwrap.metrics.off_road_metrics` on the scene's drivable edges, the number
`experiments/train.py --model=ca|ca_sd` reports).

Shoulder: rays to the right of the rightmost lanes (every 2 m, not in junctions), from the lane
boundary (AV2: the lane polygons between the map's lane boundaries; elsewhere centreline +-
width / 2) to where the ray leaves the drivable area, in 5 cm steps; a ray that crosses another
lane first is counted apart, as is one that stays on the area for 10 m (a parking lot, a plaza).

Diagnosis of CA's ORP: per-mode off-road rates; ORP by the TV's speed, by its future heading
change, by how far the ground truth ends off the straight line CA extrapolates (speed and road
curvature together) and by the SUMO category; the SUMO ORP reweighted to the real samples' mix
of those lateral groups; and (--noise_free) the same SUMO scenes without the tracking noise.

    python benchmarks/drivable_area.py [--num_sumo=600] [--noise_free] [--real_data=../shared/data]

The SUMO scenes are simulated in this process (`sumo.iter_split`: world-frame scenarios with
their networks' whole maps, which the shards do not keep).
"""

from __future__ import annotations

import dataclasses
import itertools
import tempfile
from pathlib import Path

import jax
import numpy as np
import shapely
from absl import app, flags

from sdwrap import console, huge_pages, metrics, xla_cpu
from sdwrap.baselines import constant_acceleration_sd
from sdwrap.centrelines import find_centrelines
from sdwrap.data import shards, sources, sumo, sumo_map, sumo_network_spec, sumo_networks
from sdwrap.data.recordings import lane_polygon
from sdwrap.models.constant_acceleration import constant_acceleration
from sdwrap.scene import build_scene, scene_to_world, stack_scenes

FLAGS = flags.FLAGS
_SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"
flags.DEFINE_integer("num_sumo", 600, "SUMO val scenes (the first ones of the default val split)")
flags.DEFINE_integer("batch_size", 32, "scenes per jitted batch")
flags.DEFINE_bool("noise_free", False, "also evaluate the same SUMO scenes without tracking noise")
flags.DEFINE_string("real_data", str(_SHARED), "folder with av2/ and commonroad_ngsim/")
flags.DEFINE_list(
    "extra_shoulders",
    ["0.17", "2.5"],
    "more SUMO shoulder widths [m] to evaluate (sensitivity: the AV2 median and a parking strip)",
)

EDGE_M = 0.5  # "near the edge"
BESIDE_LANE_M = 10.0  # a boundary point further from every lane is not a shoulder
CA_MODES = ("a_t", "-4", "-2", "0", "+2", "+4")


def sumo_config(num: int, **overrides) -> sumo.SumoConfig:
    """The default config with only `num` val scenes: val networks are drawn from (seed, split,
    index) alone, so these are the first `num` scenes of the default val split."""
    return sumo.SumoConfig(num_train=0, num_val=num, num_test=0, **overrides)


def sumo_net(config: sumo.SumoConfig, index: int, folder: Path) -> Path:
    """The .net.xml of val network `index`, drawn as `sumo.simulate_network` draws it."""
    rng = sumo.network_rng(config, "val", index)
    weights = np.array(config.network_weights, np.float64)
    kind = config.network_kinds[int(rng.choice(len(weights), p=weights / weights.sum()))]
    return sumo_network_spec.build_net(sumo_networks.make_network(kind, rng), folder)


def area_names() -> dict[str, float]:
    """{area name: shoulder width}: the v2 lanes-only area, the fix, and the sensitivity widths."""
    names = {
        "lanes (v2)": 0.0,
        f"road surface {sumo_map.SHOULDER_M} m": sumo_map.SHOULDER_M,
    }
    names.update({f"shoulder {w} m": float(w) for w in FLAGS.extra_shoulders})
    return names


def network_of(scenario) -> str:
    return scenario.scenario_id.split("-")[3]  # sumo-<seed>-<split>-<network>-<k>


def sumo_maps(config, scenarios):
    """({area name: {network: area}}, {network: lanes}) of the val networks the scenarios use,
    rebuilt with `netconvert` (deterministic) and read with each shoulder width."""
    areas = {name: {} for name in area_names()}
    lanes = {}
    for index in sorted({network_of(s) for s in scenarios}):
        with tempfile.TemporaryDirectory() as folder:
            net = sumo_net(config, int(index), Path(folder))
            for name, width in area_names().items():
                net_map = sumo_map.read_network_map(net, shoulder_m=width)
                areas[name][index] = net_map.drivable_area
        cached = next(s for s in scenarios if network_of(s) == index)
        assert set(net_map.lanes) == set(cached.lanes), f"network {index} was not rebuilt as cached"
        lanes[index] = net_map.lanes
    return areas, lanes


_predict = jax.jit(
    jax.vmap(
        lambda scene, xy, pm, m: (
            constant_acceleration(scene),
            constant_acceleration_sd(scene, xy, pm, m),
        )
    )
)
_orp = jax.jit(jax.vmap(lambda t, p, mm, e, em: metrics.off_road_metrics(t, p, mm, e, em)["orp"]))
# (K,): whether each mode leaves the area anywhere.
_mode_off = jax.jit(jax.vmap(lambda t, e, em: metrics.off_road_waypoints(t, e, em).any(-1)))


def signed_distance(area: shapely.Geometry, xy: np.ndarray) -> np.ndarray:
    """(...,) distance of (..., 2) world points to the area's boundary, > 0 inside."""
    flat = np.asarray(xy, np.float64).reshape(-1, 2)
    points = shapely.points(flat)
    d = shapely.distance(area.boundary, points)
    inside = shapely.intersects_xy(area, flat[:, 0], flat[:, 1])
    return np.where(inside, d, -d).reshape(np.shape(xy)[:-1])


@dataclasses.dataclass
class Records:
    """Per-scene arrays of one source: world-frame waypoints and what is needed for ORP."""

    gt: list = dataclasses.field(default_factory=list)  # (Tf, 2) valid TV future
    ca: list = dataclasses.field(default_factory=list)  # (6, Tf, 2)
    ca_sd: list = dataclasses.field(default_factory=list)  # (valid modes, Tf, 2)
    speed: list = dataclasses.field(default_factory=list)  # TV speed at the current step
    turn_deg: list = dataclasses.field(default_factory=list)  # future heading change
    # |y| of the last valid GT waypoint in the TV frame: how far the TV leaves the straight line
    # CA extrapolates (speed and road curvature together); NaN without a future.
    lateral_m: list = dataclasses.field(default_factory=list)
    network: list = dataclasses.field(default_factory=list)  # SUMO network index, else ''
    orp: dict = dataclasses.field(default_factory=dict)  # {(area, model): [per scene]}
    mode_off: dict = dataclasses.field(default_factory=dict)  # {area: [(6,) CA modes off]}
    own_area: list = dataclasses.field(default_factory=list)  # the scenario's drivable area


def _heading_change_deg(xy: np.ndarray, th: int) -> float:
    """Angle between the TV's last 0.5 s of history and its last 0.5 s of future."""
    a, b = xy[th - 1] - xy[th - 6], xy[-1] - xy[-6]
    if min(np.linalg.norm(a), np.linalg.norm(b)) < 0.5:
        return 0.0
    return float(np.degrees(abs(np.angle(complex(*b) / complex(*a)))))


def evaluate(scenarios, areas: dict[str, dict[str, shapely.Geometry]] | None) -> Records:
    """CA and CA-SD on every scenario; ORP against each area (`areas` {name: {network: area}},
    None: the scenarios' own). Scenarios whose scene cannot be built are skipped and counted."""
    rec, skipped = Records(), 0
    size = FLAGS.batch_size
    stream = iter(scenarios)
    for batch in iter(lambda: list(itertools.islice(stream, size)), []):
        scenes, kept = [], []
        for s in batch:
            try:
                scenes.append(build_scene(s))
                kept.append(s)
            except ValueError:
                skipped += 1
        if not scenes:
            continue
        count = len(scenes)
        padded = scenes + [scenes[-1]] * (size - count)
        lines = [find_centrelines(s) for s in padded]
        stacked = stack_scenes(padded)
        ca, sd = _predict(
            stacked,
            np.stack([c.xy for c in lines]),
            np.stack([c.point_mask for c in lines]),
            np.stack([c.mask for c in lines]),
        )
        ca_t, sd_t, sd_mask = (
            np.asarray(x) for x in (ca.trajectories, sd.trajectories, sd.mode_mask)
        )
        by_area = {"own": {"": None}} if areas is None else areas
        for name, maps in by_area.items():
            if areas is None:
                edges, edge_mask = stacked.drivable_edges, stacked.drivable_edge_mask
            else:
                rebuilt = [
                    build_scene(dataclasses.replace(s, drivable_area=maps[network_of(s)]))
                    for s in kept
                ]
                rebuilt = stack_scenes(rebuilt + [rebuilt[-1]] * (size - count))
                edges, edge_mask = rebuilt.drivable_edges, rebuilt.drivable_edge_mask
            for model, p in (("ca", ca), ("ca_sd", sd)):
                orp = np.asarray(
                    _orp(p.trajectories, p.probabilities, p.mode_mask, edges, edge_mask)
                )
                rec.orp.setdefault((name, model), []).extend(orp[:count])
            per_mode = np.asarray(_mode_off(ca.trajectories, edges, edge_mask))
            rec.mode_off.setdefault(name, []).extend(per_mode[:count])
        for i, s in enumerate(kept):
            scene, th = scenes[i], s.num_history
            future_valid = s.tracks_valid[0, th:]
            rec.gt.append(s.tracks_xy[0, th:][future_valid])
            rec.ca.append(scene_to_world(scene, ca_t[i]))
            rec.ca_sd.append(scene_to_world(scene, sd_t[i][sd_mask[i]]))
            v = np.asarray(scene.agent_velocity[0, -1])
            rec.speed.append(float(np.linalg.norm(v)))
            rec.turn_deg.append(_heading_change_deg(s.tracks_xy[0], th))
            gt_local = np.asarray(scene.future_xy[0])[np.asarray(scene.future_valid[0])]
            rec.lateral_m.append(abs(float(gt_local[-1, 1])) if len(gt_local) else np.nan)
            rec.network.append(network_of(s) if areas is not None else "")
            rec.own_area.append(s.drivable_area)
    if skipped:
        print(f"  ({skipped} scenarios skipped: no scene could be built)")
    return rec


def _stats(d: np.ndarray) -> list[str]:
    if d.size == 0:
        return ["-"] * 4
    near = np.mean((d >= 0) & (d < EDGE_M))
    return [
        f"{np.median(d):.2f}",
        f"{np.percentile(d, 5):.2f}",
        f"{near:.1%}",
        f"{np.mean(d < 0):.1%}",
    ]


def distance_rows(source: str, rec: Records, area_of, name: str) -> list[list[str]]:
    """Rows (gt, ca, ca_sd) of the signed-distance table; area_of(i) is scene i's area."""
    rows = []
    for what in ("gt", "ca", "ca_sd"):
        parts = [signed_distance(area_of(i), xy).ravel() for i, xy in enumerate(getattr(rec, what))]
        d = np.concatenate(parts) if parts else np.zeros(0)
        orp = "" if what == "gt" else f"{100 * np.nanmean(rec.orp[(name, what)]):.1f}"
        rows.append([source, name, what, str(len(parts)), *_stats(d), orp])
    return rows


def shoulders_of(lanes, area: shapely.Geometry, surface: shapely.Geometry, step_m: float = 2.0):
    """Shoulder widths [m] right of the rightmost lanes: rays along the right normal, every
    `step_m` along the lane (not within 3 m of its ends, not in junctions), from the lane
    boundary (centreline + width / 2) to where the ray leaves the drivable area. Returns
    (widths of the rays that leave it within `BESIDE_LANE_M`, count of rays that do not, count
    of rays that cross another lane first: no shoulder there, a lane the map does not link)."""
    offsets = np.arange(0.02, BESIDE_LANE_M + 0.05, 0.05)
    widths, open_rays, blocked = [], 0, 0
    for lane_id, lane in lanes.items():
        if lane.right_neighbour is not None or lane.is_intersection or lane_id.startswith(":"):
            continue
        line = shapely.LineString(lane.centreline_xy)
        for s in np.arange(3.0, line.length - 3.0, step_m):
            a, b = (np.array(line.interpolate(s + d).coords[0]) for d in (-0.5, 0.5))
            t = (b - a) / max(np.linalg.norm(b - a), 1e-9)
            origin = np.array(line.interpolate(s).coords[0])
            ray = origin + (lane.width_m / 2 + offsets)[:, None] * np.array([t[1], -t[0]])
            inside = shapely.intersects_xy(area, ray[:, 0], ray[:, 1])
            if inside.all():
                open_rays += 1
                continue
            first_out = int(np.argmin(inside))
            if shapely.intersects_xy(surface, ray[2:first_out, 0], ray[2:first_out, 1]).any():
                blocked += 1
                continue
            widths.append(offsets[first_out])
    return np.array(widths), open_rays, blocked


def shoulder_row(name: str, maps) -> list[str]:
    """One row of the shoulder table, pooled over `maps`: (lanes, area, lane surface) triples."""
    parts = [shoulders_of(*m) for m in maps]
    widths = np.concatenate([w for w, _, _ in parts])
    open_rays, blocked = sum(p[1] for p in parts), sum(p[2] for p in parts)
    total = len(widths) + open_rays + blocked
    q = [f"{np.percentile(widths, p):.2f}" if widths.size else "-" for p in (10, 25, 50, 75, 90)]
    return [
        name, str(len(maps)), str(total), f"{open_rays / max(total, 1):.1%}",
        f"{blocked / max(total, 1):.1%}", *q, f"{widths.mean():.2f}" if widths.size else "-",
    ]  # fmt: skip


def lanes_surface(lanes) -> shapely.Geometry:
    """Centreline +- width / 2 of every lane (flat ends)."""
    return shapely.unary_union(
        [
            shapely.buffer(shapely.LineString(ln.centreline_xy), ln.width_m / 2, cap_style="flat")
            for ln in lanes.values()
            if len(ln.centreline_xy) >= 2
        ]
    )


def av2_lane_surface(map_json: Path) -> shapely.Geometry:
    """The lane polygons between the left and right lane boundaries of an AV2 map archive."""
    import json

    segments = json.loads(map_json.read_text())["lane_segments"].values()
    xy = lambda pts: np.array([[p["x"], p["y"]] for p in pts])  # noqa: E731
    return shapely.unary_union(
        [
            lane_polygon(xy(s["left_lane_boundary"]), xy(s["right_lane_boundary"]))
            for s in segments
            if s["lane_type"] in ("VEHICLE", "BUS")
        ]
    )


def markdown(header, rows) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    return "\n".join(lines + ["| " + " | ".join(r) + " |" for r in rows])


def holes_row(index: str, areas: dict[str, shapely.Geometry]) -> list[str]:
    out = [index]
    for area in areas.values():
        holes = [shapely.Polygon(r).area for p in shapely.get_parts(area) for r in p.interiors]
        big = [h for h in holes if h >= 1000.0]
        out += [f"{len(big)}", f"{sum(big) / 1e3:.1f}", f"{area.area / 1e3:.1f}"]
    return out


def breakdown_rows(source: str, rec: Records, name: str, groups: dict[str, np.ndarray]):
    ca = np.asarray(rec.orp[(name, "ca")])
    sd = np.asarray(rec.orp[(name, "ca_sd")])
    return [
        [source, g, str(int(m.sum())), f"{m.mean():.1%}", f"{100 * np.nanmean(ca[m]):.1f}",
         f"{100 * np.nanmean(sd[m]):.1f}"]
        for g, m in groups.items() if m.any()
    ]  # fmt: skip


def groups_of(rec: Records) -> dict[str, np.ndarray]:
    speed, turn, lateral = (np.asarray(x) for x in (rec.speed, rec.turn_deg, rec.lateral_m))
    return {
        "all": np.ones(len(speed), bool),
        "speed < 2 m/s": speed < 2,
        "speed 2-8 m/s": (speed >= 2) & (speed < 8),
        "speed >= 8 m/s": speed >= 8,
        "heading change < 15 deg": turn < 15,
        "heading change 15-30 deg": (turn >= 15) & (turn < 30),
        "heading change >= 30 deg": turn >= 30,
        "GT off the straight line < 1 m": lateral < 1,
        "GT off the straight line 1-3 m": (lateral >= 1) & (lateral < 3),
        "GT off the straight line >= 3 m": lateral >= 3,
    }


def _summaries(label: str, rec: Records, name: str, groups, area_of, out) -> None:
    """Append the rows of one (source, area) to the distance, breakdown and mode tables."""
    out["distance"] += distance_rows(label, rec, area_of, name)
    out["breakdown"] += breakdown_rows(f"{label} {name}", rec, name, groups)
    off = np.mean(np.asarray(rec.mode_off[name]), 0)
    out["modes"].append([f"{label} {name}", *(f"{100 * v:.1f}" for v in off)])


def main(argv):
    del argv
    real = Path(FLAGS.real_data)
    out = {"distance": [], "breakdown": [], "modes": []}
    shoulders = []

    # SUMO: the first num_sumo val scenes; every area on the same scenes and predictions.
    config = sumo_config(FLAGS.num_sumo)
    scenarios = list(sumo.iter_split("val", config))
    maps, net_lanes = sumo_maps(config, scenarios)
    on_road = np.mean([shards.tv_future_on_road(s, s.num_future).mean() for s in scenarios])
    print(
        f"SUMO val: {len(scenarios)} scenes on {len(net_lanes)} networks "
        f"(GENERATOR_VERSION {sumo.GENERATOR_VERSION}): "
        f"{on_road:.2%} of TV future waypoints on the drivable area"
    )
    rec = evaluate(scenarios, maps)
    sumo_recs, real_recs = {"sumo": rec}, {}
    labels = np.array([s.labels["selection_category"] for s in scenarios])
    assert len(labels) == len(rec.speed), "a scene could not be built: labels out of step"
    groups = groups_of(rec)
    groups.update({f"category {c}": labels == c for c in sumo.CATEGORIES})
    for name, by_net in maps.items():
        _summaries("sumo", rec, name, groups, lambda i, m=by_net: m[rec.network[i]], out)
        triples = [(net_lanes[k], a, lanes_surface(net_lanes[k])) for k, a in by_net.items()]
        shoulders.append(shoulder_row(f"sumo {name}", triples))
    holes = [holes_row(i, {n: maps[n][i] for n in maps}) for i in sorted(net_lanes)]

    if FLAGS.noise_free:
        clean = sumo_config(FLAGS.num_sumo, noise_white_m=0.0, noise_drift_m=0.0)
        clean_scenes = list(sumo.iter_split("val", clean))
        rec_clean = evaluate(clean_scenes, maps)
        sumo_recs["sumo noise-free"] = rec_clean
        clean_groups = groups_of(rec_clean)
        for name, by_net in maps.items():
            area_of = lambda i, m=by_net: m[rec_clean.network[i]]  # noqa: E731
            _summaries("sumo noise-free", rec_clean, name, clean_groups, area_of, out)

    # The real samples, each with its own map.
    real_sources = {
        "av2_sensor": real / "av2" / "sensor_logs",
        "av2": real / "av2" / "motion_forecasting",
        "commonroad": real / "commonroad_ngsim",
    }
    av2_maps = []
    for source, path in real_sources.items():
        scenes = list(sources.iter_scenarios(source, str(path)))
        rec_real = real_recs[source] = evaluate(scenes, None)
        _summaries(
            source, rec_real, "own", groups_of(rec_real), lambda i, r=rec_real: r.own_area[i], out
        )
        by_map = {}
        for s in scenes:
            by_map.setdefault(id(s.drivable_area), s)
        for s in by_map.values():
            if source.startswith("av2"):
                map_json = next(p for p in path.rglob("log_map_archive_*.json") if _same_map(p, s))
                triple = (s.lanes, s.drivable_area, av2_lane_surface(map_json))
                av2_maps.append(triple)
            else:
                triple = (s.lanes, s.drivable_area, lanes_surface(s.lanes))
            shoulders.append(shoulder_row(f"{source} {s.scenario_id[:17]}", [triple]))
    shoulders.append(shoulder_row("av2 (all maps)", av2_maps))

    # SUMO's ORP if its scenes had a real sample's mix of lateral groups.
    reweighted = []
    lateral = [g for g in groups_of(rec) if g.startswith("GT off")]
    for label, r in sumo_recs.items():
        for name in maps:
            ca = np.asarray(r.orp[(name, "ca")])
            for target, t in real_recs.items():
                shares = [np.mean(groups_of(t)[g]) for g in lateral]
                if np.isnan(np.asarray(t.lateral_m)).all():
                    continue
                means = [np.nanmean(ca[groups_of(r)[g]]) for g in lateral]
                value = sum(w * m for w, m in zip(shares, means, strict=True))
                real_orp = np.nanmean(t.orp[("own", "ca")])
                reweighted.append([f"{label} {name}", target, f"{100 * np.nanmean(ca):.1f}",
                                   f"{100 * value:.1f}", f"{100 * real_orp:.1f}"])  # fmt: skip

    print("\n## Signed distance to the drivable-area boundary (> 0 inside), and ORP (original)")
    print(
        markdown(
            [
                "source",
                "area",
                "waypoints of",
                "scenes",
                "median m",
                "p5 m",
                f"inside, < {EDGE_M} m from the edge",
                "outside",
                "ORP %",
            ],
            out["distance"],
        )
    )
    print("\n## Shoulder right of the rightmost lanes: lane boundary to the drivable-area boundary")
    print(
        markdown(
            [
                "map",
                "maps",
                "rays",
                f"open > {BESIDE_LANE_M:.0f} m",
                "another lane first",
                "p10 m",
                "p25 m",
                "median m",
                "p75 m",
                "p90 m",
                "mean m",
            ],
            shoulders,
        )
    )
    print("\n## CA: share of scenes where each mode leaves the drivable area (%)")
    print(markdown(["source / area", *CA_MODES], out["modes"]))
    print("\n## ORP by scene group (%)")
    print(
        markdown(
            ["source / area", "group", "scenes", "share", "CA ORP", "CA-SD ORP"], out["breakdown"]
        )
    )
    print(
        "\n## CA ORP of SUMO reweighted to a real sample's shares of the 'GT off the straight "
        "line' groups (%)"
    )
    print(
        markdown(["sumo / area", "mix of", "SUMO CA ORP", "reweighted", "real CA ORP"], reweighted)
    )
    print("\n## SUMO networks: holes >= 1000 m^2 (count, k m^2) and area (k m^2)")
    columns = [f"{n}: {c}" for n in maps for c in ("holes", "hole area", "area")]
    print(markdown(["network", *columns], holes))


def _same_map(map_json: Path, scenario) -> bool:
    """Whether an AV2 map archive's folder holds this scenario's log or scenario."""
    folder = map_json.parent.parent if map_json.parent.name == "map" else map_json.parent
    return folder.name in scenario.scenario_id or scenario.scenario_id.startswith(folder.name)


if __name__ == "__main__":
    huge_pages.reexec()
    xla_cpu.configure()
    console.quiet_libraries()
    app.run(main)
