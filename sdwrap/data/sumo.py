"""The embedded default dataset: Argoverse-1-style scenarios simulated with Eclipse SUMO.

Shape legend: S scenarios, A agents of a scenario, T = 50 steps (Th = 20 history including the
current step, Tf = 30 future) at 10 Hz, V vehicles of a simulation, St its steps, L lanes.

What is generated, and how:
1. Networks. For every network of a split a kind ("grid", "intersection", "curves", "ramp") is
   drawn and `sdwrap.data.sumo_networks` writes its plain XML; `netconvert` builds the lanes,
   the junction shapes and the internal lanes (turning paths).
2. Traffic. Random trips from the fringe edges to the fringe edges (Poisson departures, a rate
   per entry lane drawn per network), a mix of car, SUV, van and truck types; SUMO routes them
   and simulates at 0.1 s with its car-following model (Krauss) and continuous lane changes
   (`--lanechange.duration`, or the sublane model with `lateral_resolution_m`). The floating-car
   data (`--fcd-output` as parquet) gives every vehicle's front-bumper position, angle and lane;
   the vehicle's centre is taken half a length behind the bumper along the bumper's own path
   (as SUMO places the vehicle on its lanes), so that it follows the lanes through tight turns.
3. Tracking noise. Every vehicle's whole track gets white Gaussian noise (`noise_white_m` per
   axis) plus a drift, a stationary AR(1) process with std `noise_drift_m` and time constant
   `noise_drift_time_s`, like the jitter and slow bias of a real tracker.
4. Selection, like Argoverse's. A candidate is a vehicle at a current step (every
   `window_stride_steps` after the warm-up); it is skipped, with a counted reason, when the
   vehicle is not tracked for all 50 steps, jumps (a SUMO teleport), or does not move at least
   `min_tv_path_m`. Usable candidates are labelled from the TV's noiseless future:
     turn: passes an intersection (a junction with 3+ neighbours) and turns >= `turn_min_rad`;
     curve: net heading change >= `curve_min_rad` otherwise (curved roads, ramps, bends), or,
       without a lane change, a future that ends `straight_max_lateral_m` or more to the side of
       the straight line along the current heading (a bent street, an S-bend, a kinked junction);
     lane_change: changes lane within an edge;
     junction_straight: passes an intersection without turning;
     straight: everything else.
   Each network contributes up to `scenarios_per_network` TVs drawn towards `target_mix`
   (at most `max_scenarios_per_vehicle` per vehicle, their current steps
   `min_window_gap_steps` apart). The agents of a scenario are the TV (index 0) and every
   vehicle that comes within `agent_radius_m` of the TV's current position during the window.
5. Map. Lanes from the `.net.xml` including the internal lanes, links through the connections'
   `via` lanes, neighbours, widths, and the drivable area (see `sumo_networks.read_network_map`);
   every scenario of a network shares that network's (whole) map.

Determinism: everything is drawn from `numpy` generators seeded with (seed, split, network
index), and SUMO gets a seed drawn from the same generator, so a config gives the same
scenarios for any number of workers.

Storage and cache: `generate` writes `<cache_dir>/<hash>/` where the hash covers the
`SumoConfig`, `GENERATOR_VERSION` and the SUMO version; a changed setting gives a new folder
(a rebuild), an unchanged one reuses it. `manifest.json` (written last) lists per split the
shards and how many of their scenarios belong to the split, the scene mix, the share of TV
future waypoints on the drivable area, skip reasons and timings. One shard per network,
`<split>/net_<index>.npz` (no pickles):
  map: lane_ids (L,) str, lane_offsets (L+1,), lane_xy (P, 2) float64, lane_width_m (L,),
    lane_is_intersection (L,), lane_left / lane_right (L,) int32 (-1: none),
    lane_successor_offsets (L+1,) / lane_successors, the same for predecessors (CSR, int32),
    drivable_wkb (bytes as uint8);
  scenarios: agent_offsets (S+1,), tracks_xy (sum A, T, 2) float32 world [m],
    tracks_valid (sum A, T), agent_vehicle (sum A,) int32 into vehicle_ids (V,) str,
    category (S,) int8 into `CATEGORIES`, heading_change_rad (S,), current_time_s (S,),
    passes_intersection (S,), lane_change (S,), on_road (S,) int16 TV future waypoints on the
    drivable area; stats_json: the network's statistics.
`load_split` / `iter_split` read a split back into `sdwrap.scene.Scenario`s (TV at index 0,
all agents VEHICLE, no recorded headings, as in Argoverse 1).
"""

from __future__ import annotations

import base64
import collections
import dataclasses
import functools
import hashlib
import json
import math
import os
import pickle
import queue
import subprocess
import sys
import tempfile
import threading
import time
import traceback
import xml.etree.ElementTree as ET
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pyarrow.compute as pc
import pyarrow.parquet as pq
import shapely

from sdwrap.data import sumo_networks
from sdwrap.data.sumo_networks import (
    NetworkMap,
    junction_of,
    read_network_map,
    run_sumo_tool,
    sumo_binary,
)
from sdwrap.scene import AgentType, Lane, Scenario

GENERATOR_VERSION = 4  # bump with every change that alters the generated data
SPLITS = ("train", "val", "test")
CATEGORIES = ("turn", "curve", "lane_change", "junction_straight", "straight")
DT_S = 0.1

# Vehicle types: (id, share, length [m], SUMO attributes). SUMO's angle is a heading in degrees,
# clockwise from north, and its position the front bumper.
VEHICLE_TYPES = (
    ("car", 0.70, 4.5, 'accel="2.6" decel="4.5" sigma="0.5"'),
    ("suv", 0.15, 5.0, 'accel="2.4" decel="4.5" sigma="0.4"'),
    ("van", 0.10, 6.5, 'accel="1.8" decel="4.0" sigma="0.4" maxSpeed="33"'),
    ("truck", 0.05, 11.0, 'vClass="truck" accel="1.2" decel="4.0" sigma="0.3" maxSpeed="25"'),
)


@dataclasses.dataclass(frozen=True)
class SumoConfig:
    """Settings of the SUMO dataset; every field is part of the cache hash.

    num_train / num_val / num_test: scenarios per split (each split has its own networks);
    scenarios_per_network: the most TVs taken from one simulation;
    network_kinds, network_weights: the kinds drawn per network and their probabilities;
    warmup_s, sim_duration_s: simulated time before and during which TVs are taken;
    traffic_per_lane_range: departures per second per entry lane, drawn per network;
    lane_change_duration_s: SUMO's continuous lane change; lateral_resolution_m: if set, the
      sublane model instead;
    window_stride_steps: spacing of candidate current steps; agent_radius_m: agents within
      this distance of the TV's current position; min_tv_path_m: the TV's path over the 50
      steps; max_step_m: a larger step between two 0.1 s steps is a jump (teleport);
    min_road_ahead_m: every lane sequence ahead of the TV's current position must go on for at
      least this long before the network ends (Argoverse's city maps have no edge nearby; a
      prediction running past the network's fringe would count as off-road);
    max_scenarios_per_vehicle, min_window_gap_steps: how often one vehicle can be the TV;
    noise_*: tracking noise (see the module docstring);
    turn_min_rad, curve_min_rad: heading changes over the future that make a turn / a curve;
    straight_max_lateral_m: a future ending this far to the side of the current heading's
      straight line is no straight one (the noiseless track);
    target_mix: (category, share) the selection aims at per network. The default follows the
      real Argoverse 2 sensor windows in ../shared/data (417 windows of two logs, Pittsburgh
      and Miami, labelled by `sdwrap.data.shards.classify_tv_future`; its stationary 16% left
      out, as SUMO TVs must move `min_tv_path_m`): 80% straight, 8% turns, 5% curves, 7% lane
      changes, the straight share split between open road and straight through a junction.
      Generator versions up to 3 drew 30% turns and 15% curves: 58% of their TV futures ended
      3 m or more beside CA's straight line (real windows: 10%), which put CA and the Cartesian
      models off the road on original scenes far more often than on real data
      (`python benchmarks/drivable_area.py`).
    """

    seed: int = 0
    num_train: int = 20_000
    num_val: int = 2_000
    num_test: int = 2_000
    scenarios_per_network: int = 50
    network_kinds: tuple[str, ...] = ("grid", "intersection", "curves", "ramp")
    network_weights: tuple[float, ...] = (0.35, 0.3, 0.2, 0.15)
    warmup_s: float = 30.0
    sim_duration_s: float = 120.0
    traffic_per_lane_range: tuple[float, float] = (0.03, 0.1)
    lane_change_duration_s: float = 3.0
    lateral_resolution_m: float | None = None
    num_history: int = 20
    num_future: int = 30
    window_stride_steps: int = 5
    agent_radius_m: float = 100.0
    min_tv_path_m: float = 5.0
    max_step_m: float = 5.0
    min_road_ahead_m: float = 110.0
    max_scenarios_per_vehicle: int = 2
    min_window_gap_steps: int = 30
    noise_white_m: float = 0.1
    noise_drift_m: float = 0.15
    noise_drift_time_s: float = 2.0
    turn_min_rad: float = math.radians(30.0)
    curve_min_rad: float = math.radians(15.0)
    straight_max_lateral_m: float = 1.0
    target_mix: tuple[tuple[str, float], ...] = (
        ("turn", 0.08),
        ("curve", 0.05),
        ("lane_change", 0.07),
        ("junction_straight", 0.25),
        ("straight", 0.55),
    )

    def __post_init__(self):
        # Lists (from JSON or flags) become tuples, so that the config stays hashable.
        for name in ("network_kinds", "network_weights", "traffic_per_lane_range"):
            object.__setattr__(self, name, tuple(getattr(self, name)))
        object.__setattr__(self, "target_mix", tuple(tuple(p) for p in self.target_mix))
        for name in ("num_train", "num_val", "num_test"):
            if getattr(self, name) < 0:
                raise ValueError(f"SumoConfig.{name} must be >= 0, got {getattr(self, name)}")
        unknown = [k for k in self.network_kinds if k not in sumo_networks.NETWORK_KINDS]
        if unknown or not self.network_kinds:
            raise ValueError(
                f"SumoConfig.network_kinds {self.network_kinds}: choose from "
                f"{', '.join(sumo_networks.NETWORK_KINDS)}"
            )
        if len(self.network_weights) != len(self.network_kinds) or min(self.network_weights) < 0:
            raise ValueError(
                "SumoConfig.network_weights needs one weight >= 0 per network kind, got "
                f"{self.network_weights} for {self.network_kinds}"
            )
        bad = [c for c, _ in self.target_mix if c not in CATEGORIES]
        if bad:
            raise ValueError(f"SumoConfig.target_mix: unknown categories {bad}; use {CATEGORIES}")
        if self.scenarios_per_network < 1 or self.window_stride_steps < 1:
            raise ValueError(
                "SumoConfig.scenarios_per_network and window_stride_steps must be >= 1"
            )
        if self.sim_duration_s * 10 < self.num_history + self.num_future:
            raise ValueError("SumoConfig.sim_duration_s is shorter than one scenario window")

    def size(self, split: str) -> int:
        return {"train": self.num_train, "val": self.num_val, "test": self.num_test}[split]

    def to_json(self) -> dict:
        return json.loads(json.dumps(dataclasses.asdict(self)))


@functools.cache
def _sumo_version() -> str:
    try:
        import importlib.metadata

        return importlib.metadata.version("eclipse-sumo")
    except Exception:  # a SUMO from PATH
        out = subprocess.run([sumo_binary("sumo"), "--version"], capture_output=True, text=True)
        return out.stdout.splitlines()[0] if out.stdout else "unknown"


def config_hash(config: SumoConfig) -> str:
    """16 hex digits over the config, `GENERATOR_VERSION` and the SUMO version."""
    payload = {"config": config.to_json(), "version": GENERATOR_VERSION, "sumo": _sumo_version()}
    return hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()[:16]


def default_cache_root() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "sdwrap" / "sumo"


def dataset_dir(config: SumoConfig = SumoConfig(), cache_dir: str | Path | None = None) -> Path:
    """The folder of a config's dataset: `<cache_dir or ~/.cache/sdwrap/sumo>/<hash>`."""
    root = Path(cache_dir) if cache_dir is not None else default_cache_root()
    return root / config_hash(config)


# ----------------------------------------------------------------------------------------------
# Simulation of one network.


def _write_routes(spec, config: SumoConfig, rng: np.random.Generator, path: Path) -> int:
    """Random trips from fringe to fringe edges; returns the number of trips."""
    pairs = spec.trip_pairs()
    if not pairs:
        raise RuntimeError(f"the {spec.kind} network has no fringe-to-fringe trip")
    by_source = collections.defaultdict(list)
    for source, sink in pairs:
        by_source[source].append(sink)
    end_s = config.warmup_s + config.sim_duration_s
    rate = rng.uniform(*config.traffic_per_lane_range) * spec.traffic_scale
    trips = []
    for source in sorted(by_source, key=lambda e: int(e[1:])):
        lam = rate * spec.edges[source].num_lanes
        count = rng.poisson(lam * end_s)
        departs = np.sort(rng.uniform(0.0, end_s, count))
        sinks = rng.choice(len(by_source[source]), count)
        trips += [
            (float(t), source, by_source[source][k]) for t, k in zip(departs, sinks, strict=True)
        ]
    trips.sort()
    lines = ["<routes>", '  <vTypeDistribution id="mix">']
    for type_id, share, length, attributes in VEHICLE_TYPES:
        lines.append(
            f'    <vType id="{type_id}" probability="{share}" length="{length}" {attributes} '
            'speedFactor="normc(1.0,0.1,0.7,1.3)" lcMaxSpeedLatStanding="0" '
            'lcMaxSpeedLatFactor="0.2"/>'
        )
    lines.append("  </vTypeDistribution>")
    for k, (depart, source, sink) in enumerate(trips):
        lines.append(
            f'  <trip id="v{k}" type="mix" depart="{depart:.1f}" from="{source}" to="{sink}" '
            'departLane="best" departSpeed="max"/>'
        )
    lines.append("</routes>")
    path.write_text("\n".join(lines) + "\n")
    return len(trips)


def _simulate(net: Path, routes: Path, config: SumoConfig, seed: int, folder: Path) -> Path:
    fcd = folder / "fcd.parquet"
    end_s = config.warmup_s + config.sim_duration_s
    command = [
        sumo_binary("sumo"),
        "--net-file", str(net),
        "--route-files", str(routes),
        "--step-length", f"{DT_S}",
        "--begin", "0",
        "--end", f"{end_s}",
        "--seed", str(seed),
        "--fcd-output", str(fcd),
        "--fcd-output.attributes", "x,y,angle,lane,type",
        "--ignore-route-errors", "true",
        "--max-depart-delay", "10",
        "--time-to-teleport", "60",
        "--no-step-log", "true",
        "--no-warnings", "true",
        "--duration-log.disable", "true",
        "--xml-validation", "never",
    ]  # fmt: skip
    if config.lateral_resolution_m is not None:
        command += ["--lateral-resolution", f"{config.lateral_resolution_m}"]
    else:
        command += ["--lanechange.duration", f"{config.lane_change_duration_s}"]
    return run_sumo_tool(command, fcd, folder, str(net))


@dataclasses.dataclass
class _Tracks:
    """Dense simulated tracks, V vehicles x St steps.

    xy (V, St, 2): vehicle centres without noise [m]; noisy_xy (V, St, 2): with tracking noise,
    0 where invalid; valid (V, St); yaw (V, St) SUMO's heading [rad, counter-clockwise from +x];
    lane (V, St) int32 codes into lane_ids (-1 where invalid); vehicle_ids (V,) SUMO ids.
    """

    xy: np.ndarray
    noisy_xy: np.ndarray
    valid: np.ndarray
    yaw: np.ndarray
    lane: np.ndarray
    lane_ids: list[str]
    vehicle_ids: list[str]


def _centres(front: np.ndarray, valid: np.ndarray, yaw: np.ndarray, half_m: np.ndarray):
    """(V, St, 2) vehicle centres: half a length behind the front bumper along the bumper's own
    path (the way SUMO places a vehicle's back on its lanes), so that centres follow the lanes
    through tight turns instead of cutting the corner on the chord. Before a vehicle has
    driven half its length the path is extended straight back along its first heading."""
    centre = np.zeros_like(front)
    for vehicle in np.flatnonzero(valid.any(axis=1)):
        steps = np.flatnonzero(valid[vehicle])
        for segment in np.split(steps, np.flatnonzero(np.diff(steps) > 1) + 1):
            pts = front[vehicle, segment]
            arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
            target = arc - half_m[vehicle]
            out = np.stack([np.interp(target, arc, pts[:, 0]), np.interp(target, arc, pts[:, 1])])
            back = target < 0
            heading = yaw[vehicle, segment[0]]
            out[:, back] = pts[0][:, None] + target[back] * np.array(
                [[math.cos(heading)], [math.sin(heading)]]
            )
            centre[vehicle, segment] = out.T
    return centre


def _read_fcd(fcd: Path, config: SumoConfig, rng: np.random.Generator) -> _Tracks:
    table = pq.read_table(fcd)
    table = table.filter(pc.is_valid(table.column("vehicle_id")))
    steps_total = int(round((config.warmup_s + config.sim_duration_s) / DT_S)) + 1
    step = np.rint(table.column("timestep_time").to_numpy() / DT_S).astype(np.int64)
    vehicles = pc.dictionary_encode(table.column("vehicle_id")).combine_chunks()
    lanes = pc.dictionary_encode(table.column("vehicle_lane")).combine_chunks()
    types = pc.dictionary_encode(table.column("vehicle_type")).combine_chunks()
    v = vehicles.indices.to_numpy()
    vehicle_ids = vehicles.dictionary.to_pylist()
    V = len(vehicle_ids)
    length = {t[0]: t[2] for t in VEHICLE_TYPES}
    type_length = np.array([length.get(t, 4.5) for t in types.dictionary.to_pylist()])
    angle = np.radians(table.column("vehicle_angle").to_numpy().astype(np.float64))

    front = np.zeros((V, steps_total, 2))
    valid = np.zeros((V, steps_total), bool)
    yaw = np.zeros((V, steps_total))
    lane = np.full((V, steps_total), -1, np.int32)
    half = np.zeros(V)
    front[v, step, 0] = table.column("vehicle_x").to_numpy()
    front[v, step, 1] = table.column("vehicle_y").to_numpy()
    valid[v, step] = True
    yaw[v, step] = np.pi / 2 - angle
    lane[v, step] = lanes.indices.to_numpy()
    half[v] = type_length[types.indices.to_numpy()] / 2
    xy = _centres(front, valid, yaw, half)

    # Tracking noise: white plus a stationary AR(1) drift per vehicle.
    phi = math.exp(-DT_S / config.noise_drift_time_s) if config.noise_drift_time_s > 0 else 0.0
    drift = np.zeros((V, steps_total, 2))
    drift[:, 0] = rng.normal(0.0, config.noise_drift_m, (V, 2))
    innovation = rng.normal(0.0, config.noise_drift_m * math.sqrt(1 - phi**2), (V, steps_total, 2))
    for t in range(1, steps_total):
        drift[:, t] = phi * drift[:, t - 1] + innovation[:, t]
    white = rng.normal(0.0, config.noise_white_m, (V, steps_total, 2))
    noisy = np.where(valid[..., None], xy + drift + white, 0.0)
    return _Tracks(xy, noisy, valid, yaw, lane, lanes.dictionary.to_pylist(), vehicle_ids)


# ----------------------------------------------------------------------------------------------
# Candidates, labels and selection.


def _window_sum(flags: np.ndarray, start: np.ndarray, stop: np.ndarray) -> np.ndarray:
    """Per row v of (V, St) `flags`, the sum over steps [start, stop) for (V, C) bounds."""
    cs = np.concatenate([np.zeros((flags.shape[0], 1)), np.cumsum(flags, axis=1)], axis=1)
    rows = np.arange(flags.shape[0])[:, None]
    return cs[rows, stop] - cs[rows, start]


def _road_ahead_m(net_map: NetworkMap, cap_m: float) -> dict[str, float]:
    """Per lane: the shortest distance from its start to the end of the network along any
    successor sequence, at most the lane's length plus `cap_m` (Bellman-Ford from above)."""
    lanes = net_map.lanes
    length = {k: float(shapely.LineString(v.centreline_xy).length) for k, v in lanes.items()}
    succ = {k: [s for s in v.successors if s in lanes] for k, v in lanes.items()}
    ahead = {k: length[k] + (cap_m if succ[k] else 0.0) for k in lanes}
    for _ in range(len(lanes)):
        changed = False
        for k in lanes:
            if succ[k]:
                value = min(ahead[k], length[k] + min(ahead[s] for s in succ[k]))
                if value < ahead[k]:
                    ahead[k], changed = value, True
        if not changed:
            break
    return ahead


def _candidates(tracks: _Tracks, net_map: NetworkMap, config: SumoConfig):
    """Usable (vehicle, current step) pairs with their labels, and the skip counts."""
    th, tf = config.num_history, config.num_future
    V, St = tracks.valid.shape
    first = int(round(config.warmup_s / DT_S)) + th - 1
    current = np.arange(first, St - tf, config.window_stride_steps)
    skips = collections.Counter()
    if V == 0 or len(current) == 0:
        empty = np.zeros(0, np.int64)
        found = {
            k: empty for k in ("vehicle", "current", "category", "heading_change_rad", "lateral_m")
        }
        return found | {"passes_intersection": empty > 0, "lane_change": empty > 0}, skips
    start, stop = current - (th - 1), current + tf + 1  # the 50-step window [start, stop)
    start_v = np.broadcast_to(start, (V, len(current)))
    stop_v = np.broadcast_to(stop, (V, len(current)))
    present = tracks.valid[:, current]
    tracked = _window_sum(tracks.valid, start_v, stop_v) == th + tf

    step_m = np.linalg.norm(np.diff(tracks.xy, axis=1), axis=-1)
    both = tracks.valid[:, 1:] & tracks.valid[:, :-1]
    step_m = np.where(both, step_m, 0.0)
    step_m = np.concatenate([step_m, np.zeros((V, 1))], axis=1)  # step t -> t + 1
    path_m = _window_sum(step_m, start_v, stop_v - 1)
    jumps = _window_sum(step_m > config.max_step_m, start_v, stop_v - 1) > 0

    skips["tv_not_tracked_all_steps"] = int(np.sum(present & ~tracked))
    skips["tv_jump_or_teleport"] = int(np.sum(present & tracked & jumps))
    usable = present & tracked & ~jumps
    skips["tv_not_moving"] = int(np.sum(usable & (path_m < config.min_tv_path_m)))
    usable &= path_m >= config.min_tv_path_m
    road_ahead = _road_ahead_m(net_map, config.min_road_ahead_m)
    short = np.zeros_like(usable)
    rows, cols = np.nonzero(usable)
    for v, c in zip(rows, cols, strict=True):
        t = current[c]
        lane_id = tracks.lane_ids[tracks.lane[v, t]]
        if lane_id not in net_map.lanes:  # a bypassed degenerate internal lane
            short[v, c] = True
            continue
        line = shapely.LineString(net_map.lanes[lane_id].centreline_xy)
        along_m = line.project(shapely.Point(tracks.xy[v, t]))
        short[v, c] = road_ahead.get(lane_id, 0.0) - along_m < config.min_road_ahead_m
    skips["road_ends_ahead"] = int(np.sum(short))
    usable &= ~short

    # Labels from the noiseless future.
    lane_ids = tracks.lane_ids
    in_intersection = np.array(
        [junction_of(k) in net_map.intersections for k in lane_ids] + [False]
    )[tracks.lane]
    edge_of = [net_map.lane_edge.get(k, k.rsplit("_", 1)[0]) for k in lane_ids]
    edge_code = {e: i for i, e in enumerate(dict.fromkeys(edge_of))}
    lane_edge = np.array([edge_code[e] for e in edge_of] + [-1])[tracks.lane]
    lane_index = np.array([net_map.lane_index.get(k, 0) for k in lane_ids] + [-1])[tracks.lane]
    changes = (lane_edge[:, 1:] == lane_edge[:, :-1]) & (lane_index[:, 1:] != lane_index[:, :-1])
    changes &= both
    changes = np.concatenate([changes, np.zeros((V, 1), bool)], axis=1)
    cur_v = np.broadcast_to(current, (V, len(current)))
    passes = _window_sum(in_intersection, cur_v + 1, stop_v) > 0
    lane_change = _window_sum(changes, cur_v, stop_v - 1) > 0
    turn = np.angle(np.exp(1j * (tracks.yaw[:, stop - 1] - tracks.yaw[:, current])))
    heading = tracks.yaw[:, current]
    ahead = tracks.xy[:, stop - 1] - tracks.xy[:, current]  # (V, C, 2), noiseless
    lateral_m = np.abs(np.cos(heading) * ahead[..., 1] - np.sin(heading) * ahead[..., 0])

    category = np.full((V, len(current)), CATEGORIES.index("straight"), np.int8)
    category[passes] = CATEGORIES.index("junction_straight")
    category[lane_change] = CATEGORIES.index("lane_change")
    bends = (lateral_m >= config.straight_max_lateral_m) & ~lane_change
    category[(np.abs(turn) >= config.curve_min_rad) | bends] = CATEGORIES.index("curve")
    category[passes & (np.abs(turn) >= config.turn_min_rad)] = CATEGORIES.index("turn")

    vehicle, column = np.nonzero(usable)
    found = {
        "vehicle": vehicle,
        "current": current[column],
        "category": category[vehicle, column],
        "heading_change_rad": turn[vehicle, column],
        "lateral_m": lateral_m[vehicle, column],
        "passes_intersection": passes[vehicle, column],
        "lane_change": lane_change[vehicle, column],
    }
    return found, skips


def _allocate(target: int, mix: dict[str, float], available: dict[str, int]) -> dict[str, int]:
    """Split `target` over the categories in proportion to `mix`, capped by `available`; what a
    capped category cannot take goes to the others (water filling)."""
    quota = dict.fromkeys(CATEGORIES, 0)
    left = min(target, sum(available.values()))
    while left > 0:
        open_ = [c for c in CATEGORIES if quota[c] < available.get(c, 0)]
        weights = np.array([mix.get(c, 0.0) for c in open_])
        if weights.sum() <= 0:
            weights = np.ones(len(open_))
        ideal = left * weights / weights.sum()
        give = np.floor(ideal).astype(int)
        for j in np.argsort(-(ideal - give), kind="stable")[: left - give.sum()]:
            give[j] += 1  # the remainder by the largest fractions
        for c, g in zip(open_, give, strict=True):
            take = min(int(g), available[c] - quota[c])
            quota[c] += take
            left -= take
    return quota


def _select(found: dict, config: SumoConfig, rng: np.random.Generator) -> np.ndarray:
    """Indices into `found`: up to `scenarios_per_network`, towards `target_mix`."""
    count = len(found["vehicle"])
    order = rng.permutation(count)
    mix = dict(config.target_mix)
    available = {c: int(np.sum(found["category"] == k)) for k, c in enumerate(CATEGORIES)}
    quota = _allocate(config.scenarios_per_network, mix, available)
    taken: dict[int, list[int]] = collections.defaultdict(list)
    chosen: list[int] = []

    def admit(i: int) -> bool:
        steps = taken[int(found["vehicle"][i])]
        if len(steps) >= config.max_scenarios_per_vehicle:
            return False
        cur = int(found["current"][i])
        return all(abs(cur - s) >= config.min_window_gap_steps for s in steps)

    for k, c in enumerate(CATEGORIES):
        got = 0
        for i in order[found["category"][order] == k]:
            if got >= quota[c]:
                break
            if admit(i):
                taken[int(found["vehicle"][i])].append(int(found["current"][i]))
                chosen.append(int(i))
                got += 1
    # Fill what the per-vehicle limits left open from any category.
    chosen_set = set(chosen)
    for i in order:
        if len(chosen) >= config.scenarios_per_network:
            break
        if int(i) not in chosen_set and admit(i):
            taken[int(found["vehicle"][i])].append(int(found["current"][i]))
            chosen.append(int(i))
    chosen = np.array(chosen, np.int64)
    # Deterministic output order: by current step, then vehicle.
    key = np.lexsort((found["vehicle"][chosen], found["current"][chosen]))
    return chosen[key]


# ----------------------------------------------------------------------------------------------
# Shards.


def _pack_map(net_map: NetworkMap) -> dict[str, np.ndarray]:
    ids = list(net_map.lanes)
    index = {k: i for i, k in enumerate(ids)}
    lanes = [net_map.lanes[k] for k in ids]

    def csr(links: list[tuple[str, ...]]) -> tuple[np.ndarray, np.ndarray]:
        offsets = np.cumsum([0] + [len(x) for x in links]).astype(np.int64)
        flat = np.array([index[k] for x in links for k in x], np.int32)
        return offsets, flat

    succ_off, succ = csr([lane.successors for lane in lanes])
    pred_off, pred = csr([lane.predecessors for lane in lanes])
    return {
        "lane_ids": np.array(ids),
        "lane_offsets": np.cumsum([0] + [len(lane.centreline_xy) for lane in lanes]),
        "lane_xy": np.concatenate([lane.centreline_xy for lane in lanes]),
        "lane_width_m": np.array([lane.width_m for lane in lanes]),
        "lane_is_intersection": np.array([lane.is_intersection for lane in lanes]),
        "lane_left": np.array([index.get(lane.left_neighbour, -1) for lane in lanes], np.int32),
        "lane_right": np.array([index.get(lane.right_neighbour, -1) for lane in lanes], np.int32),
        "lane_successor_offsets": succ_off,
        "lane_successors": succ,
        "lane_predecessor_offsets": pred_off,
        "lane_predecessors": pred,
        "drivable_wkb": np.frombuffer(shapely.to_wkb(net_map.drivable_area), np.uint8),
    }


def _unpack_map(shard) -> tuple[dict[str, Lane], shapely.Geometry]:
    ids = [str(k) for k in shard["lane_ids"]]
    offsets, xy = shard["lane_offsets"], shard["lane_xy"]
    width, inter = shard["lane_width_m"], shard["lane_is_intersection"]
    left, right = shard["lane_left"], shard["lane_right"]
    so, s = shard["lane_successor_offsets"], shard["lane_successors"]
    po, p = shard["lane_predecessor_offsets"], shard["lane_predecessors"]
    lanes = {}
    for i, lane_id in enumerate(ids):
        lanes[lane_id] = Lane(
            lane_id=lane_id,
            centreline_xy=xy[offsets[i] : offsets[i + 1]],
            successors=tuple(ids[j] for j in s[so[i] : so[i + 1]]),
            predecessors=tuple(ids[j] for j in p[po[i] : po[i + 1]]),
            left_neighbour=ids[left[i]] if left[i] >= 0 else None,
            right_neighbour=ids[right[i]] if right[i] >= 0 else None,
            width_m=float(width[i]),
            is_intersection=bool(inter[i]),
        )
    area = shapely.from_wkb(shard["drivable_wkb"].tobytes())
    return lanes, area


def _scenario_arrays(tracks: _Tracks, found: dict, chosen: np.ndarray, area, config):
    """The selected scenarios as concatenated arrays, and TV future waypoints on the area."""
    th, tf = config.num_history, config.num_future
    offsets, xy_parts, valid_parts, vehicle_parts, on_road = [0], [], [], [], []
    for i in chosen:
        tv, cur = int(found["vehicle"][i]), int(found["current"][i])
        window = slice(cur - th + 1, cur + tf + 1)
        valid = tracks.valid[:, window]
        xy = tracks.noisy_xy[:, window]
        dist = np.linalg.norm(xy - tracks.noisy_xy[tv, cur], axis=-1)
        near = np.any(valid & (dist <= config.agent_radius_m), axis=1)
        near[tv] = False
        agents = np.concatenate([[tv], np.flatnonzero(near)])
        track = np.where(valid[agents][..., None], xy[agents], 0.0).astype(np.float32)
        xy_parts.append(track)
        valid_parts.append(valid[agents])
        vehicle_parts.append(agents.astype(np.int32))
        offsets.append(offsets[-1] + len(agents))
        future = track[0, th:].astype(np.float64)
        on_road.append(int(np.sum(shapely.intersects_xy(area, future[:, 0], future[:, 1]))))
    empty_xy = np.zeros((0, th + tf, 2), np.float32)
    return {
        "agent_offsets": np.array(offsets, np.int64),
        "tracks_xy": np.concatenate(xy_parts) if xy_parts else empty_xy,
        "tracks_valid": np.concatenate(valid_parts)
        if valid_parts
        else np.zeros((0, th + tf), bool),
        "agent_vehicle": np.concatenate(vehicle_parts) if vehicle_parts else np.zeros(0, np.int32),
        "on_road": np.array(on_road, np.int16),
    }


def _split_code(split: str) -> int:
    return SPLITS.index(split)


def network_rng(config: SumoConfig, split: str, index: int) -> np.random.Generator:
    return np.random.default_rng([config.seed, _split_code(split), index])


def _write_shard(path: Path, arrays: dict[str, np.ndarray]) -> None:
    tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")  # unique if two runs share a folder
    with open(tmp, "wb") as file:
        np.savez(file, **arrays)
    os.replace(tmp, path)


def generate_network(task: tuple[SumoConfig, str, int, str]) -> dict:
    """Simulate network `index` of `split` and write its shard; returns its statistics.

    A shard that already exists (an interrupted run) is reused: it is deterministic.
    """
    config, split, index, shard_path = task
    shard = Path(shard_path)
    if shard.exists():
        with np.load(shard, allow_pickle=False) as data:
            return json.loads(str(data["stats_json"]))
    began = time.perf_counter()
    rng = network_rng(config, split, index)
    weights = np.array(config.network_weights, np.float64)
    kind = config.network_kinds[int(rng.choice(len(weights), p=weights / weights.sum()))]
    stats = {"split": split, "index": index, "kind": kind, "skips": {}, "seconds": {}}
    stage = "network"
    try:
        with tempfile.TemporaryDirectory(prefix="sdwrap_sumo_") as folder:
            folder = Path(folder)
            spec = sumo_networks.make_network(kind, rng)
            net = sumo_networks.build_net(spec, folder)
            stage = "map"
            net_map = read_network_map(net)
            stage = "routes"
            stats["trips"] = _write_routes(spec, config, rng, folder / "trips.rou.xml")
            stage = "simulation"
            t = time.perf_counter()
            fcd = _simulate(net, folder / "trips.rou.xml", config, int(rng.integers(2**31)), folder)
            stats["seconds"]["sumo"] = time.perf_counter() - t
            stage = "fcd"
            tracks = _read_fcd(fcd, config, rng)
    except (RuntimeError, OSError, ValueError, ET.ParseError) as error:
        stats["skips"] = {f"network_failed_{stage}": 1}
        stats["error"] = str(error)[-500:]
        stats["num_scenarios"] = 0
        stats["category"], stats["on_road"], stats["num_agents"] = [], [], []
        stats["unused"] = {}
        _write_shard(shard, {"stats_json": np.array(json.dumps(stats))})
        return stats

    found, skips = _candidates(tracks, net_map, config)
    select_rng = np.random.default_rng([config.seed, _split_code(split), index, 1])
    chosen = _select(found, config, select_rng)
    shapely.prepare(net_map.drivable_area)
    arrays = _scenario_arrays(tracks, found, chosen, net_map.drivable_area, config)
    labels = {k: np.asarray(v)[chosen] for k, v in found.items()}
    stats["skips"] = dict(skips)
    stats["unused"] = {"usable_not_selected": len(found["vehicle"]) - len(chosen)}
    stats["num_scenarios"] = len(chosen)
    stats["category"] = [int(c) for c in labels["category"]]
    stats["on_road"] = [int(c) for c in arrays["on_road"]]
    stats["num_agents"] = np.diff(arrays["agent_offsets"]).tolist()
    stats["num_lanes"] = len(net_map.lanes)
    stats["num_internal_lanes"] = sum(k.startswith(":") for k in net_map.lanes)
    stats["bypassed_lanes"] = len(net_map.bypassed_lanes)
    stats["seconds"]["total"] = time.perf_counter() - began
    arrays.update(_pack_map(net_map))
    arrays.update(
        vehicle_ids=np.array(tracks.vehicle_ids),
        category=np.asarray(labels["category"], np.int8),
        heading_change_rad=np.asarray(labels["heading_change_rad"], np.float32),
        current_time_s=np.asarray(labels["current"], np.float32) * DT_S,
        passes_intersection=np.asarray(labels["passes_intersection"], bool),
        lane_change=np.asarray(labels["lane_change"], bool),
        stats_json=np.array(json.dumps(stats)),
    )
    _write_shard(shard, arrays)
    return stats


# ----------------------------------------------------------------------------------------------
# Generation, loading and the summary.


def generate(
    config: SumoConfig = SumoConfig(),
    cache_dir: str | Path | None = None,
    workers: int = 2,
    progress: bool = True,
) -> Path:
    """Generate (or reuse) the dataset of `config`; returns its folder.

    Args:
      config: the generator settings (their hash names the folder).
      cache_dir: root folder of the cache, default `~/.cache/sdwrap/sumo` (or
        `$XDG_CACHE_HOME/sdwrap/sumo`).
      workers: processes simulating networks in parallel (1: in this process).
      progress: show a progress bar.

    Returns:
      The dataset folder, with `manifest.json` and one shard per network under each split.

    Raises:
      RuntimeError if a split cannot be filled (too many networks failed or gave no scenarios).
    """
    folder = dataset_dir(config, cache_dir)
    manifest_path = folder / "manifest.json"
    if manifest_path.exists():
        return folder
    began = time.perf_counter()
    for split in SPLITS:
        (folder / split).mkdir(parents=True, exist_ok=True)
    results: dict[str, list[dict]] = {s: [] for s in SPLITS}
    planned = {s: 0 for s in SPLITS}

    def shortfall(split: str) -> int:
        return config.size(split) - sum(r["num_scenarios"] for r in results[split])

    for _ in range(8):  # a first round sized with 5% spare, then top-ups for failed networks
        tasks = []
        for split in SPLITS:
            missing = shortfall(split)
            if missing <= 0:
                continue
            count = math.ceil(1.05 * missing / config.scenarios_per_network) + (
                1 if planned[split] == 0 and missing > config.scenarios_per_network else 0
            )
            for index in range(planned[split], planned[split] + count):
                tasks.append((config, split, index, str(folder / split / f"net_{index:05d}.npz")))
            planned[split] += count
        if not tasks:
            break
        for stats in _run_tasks(tasks, workers, progress):
            results[stats["split"]].append(stats)
    for split in SPLITS:
        if shortfall(split) > 0:
            raise RuntimeError(
                f"the SUMO generator could not fill the {split} split: "
                f"{config.size(split) - shortfall(split)} of {config.size(split)} scenarios "
                f"from {planned[split]} networks; see the errors in {folder / split}"
            )
    manifest = {
        "generator_version": GENERATOR_VERSION,
        "sumo_version": _sumo_version(),
        "config": config.to_json(),
        "workers": workers,
        "seconds": time.perf_counter() - began,
        "splits": {s: _split_record(config, s, results[s]) for s in SPLITS},
    }
    tmp = manifest_path.with_name(f"manifest.json.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(manifest, indent=1))
    os.replace(tmp, manifest_path)
    return folder


_RESULT_PREFIX = "SDWRAP_SUMO_RESULT "


def _run_tasks(tasks: list, workers: int, progress: bool) -> Iterator[dict]:
    """Run network tasks, in this process (workers <= 1) or in worker processes; yields each
    network's statistics as it finishes."""
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(tasks), desc="SUMO networks", unit="net")
    try:
        if workers <= 1:
            for task in tasks:
                yield generate_network(task)
                if bar:
                    bar.update()
        else:
            for stats in _run_in_workers(tasks, workers):
                yield stats
                if bar:
                    bar.update()
    finally:
        if bar:
            bar.close()


def _run_in_workers(tasks: list, workers: int) -> Iterator[dict]:
    """Persistent `python` worker processes fed one task at a time over a pipe.

    Plain subprocesses rather than `multiprocessing`: a fork would copy JAX's threads, and a
    spawn re-runs a caller's script that lacks an `if __name__ == "__main__"` guard.
    """
    pending = collections.deque(tasks)
    lock = threading.Lock()
    done: queue.Queue = queue.Queue()
    env = dict(os.environ)
    package_root = str(Path(__file__).resolve().parents[2])
    env["PYTHONPATH"] = os.pathsep.join(p for p in (package_root, env.get("PYTHONPATH")) if p)
    command = [sys.executable, "-c", "from sdwrap.data.sumo import _worker_main; _worker_main()"]
    procs = [
        subprocess.Popen(command, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=env)
        for _ in range(min(workers, len(tasks)))
    ]

    def drive(proc: subprocess.Popen) -> None:
        try:
            while True:
                with lock:
                    if not pending:
                        return
                    task = pending.popleft()
                proc.stdin.write(base64.b64encode(pickle.dumps(task)).decode() + "\n")
                proc.stdin.flush()
                while True:
                    line = proc.stdout.readline()
                    if not line:
                        raise RuntimeError(f"a SUMO worker exited with code {proc.wait()}")
                    if line.startswith(_RESULT_PREFIX):
                        break
                done.put(("ok", json.loads(line[len(_RESULT_PREFIX) :])))
        except BaseException as error:  # noqa: BLE001 - handed to the main thread
            done.put(("error", error))

    threads = [threading.Thread(target=drive, args=(p,), daemon=True) for p in procs]
    for thread in threads:
        thread.start()
    try:
        for _ in range(len(tasks)):
            status, item = done.get()
            if status == "error":
                raise item
            if "worker_error" in item:
                raise RuntimeError(f"a SUMO worker failed:\n{item['worker_error']}")
            yield item
    finally:
        with lock:
            pending.clear()
        for proc in procs:
            if proc.poll() is None:
                proc.stdin.close()
        for proc, thread in zip(procs, threads, strict=True):
            thread.join(timeout=60)
            if proc.poll() is None:
                proc.kill()
            proc.wait()


def _worker_main() -> None:
    """The loop of a worker process: one pickled task per stdin line, one JSON result each."""
    for line in sys.stdin:
        try:
            stats = generate_network(pickle.loads(base64.b64decode(line)))
        except Exception:  # noqa: BLE001 - reported to the parent, which raises
            stats = {"worker_error": traceback.format_exc()}
        sys.stdout.write(_RESULT_PREFIX + json.dumps(stats) + "\n")
        sys.stdout.flush()


def _split_record(config: SumoConfig, split: str, results: list[dict]) -> dict:
    """Shards in order and how many scenarios of each belong to the split, plus statistics."""
    need = config.size(split)
    shards, categories, on_road, agents = [], [], [], []
    skips, unused = collections.Counter(), collections.Counter()
    kinds, seconds = collections.Counter(), collections.Counter()
    for stats in sorted(results, key=lambda r: r["index"]):
        skips.update(stats["skips"])
        unused.update(stats["unused"])
        kinds[stats["kind"]] += 1
        seconds.update(stats.get("seconds", {}))
        use = min(stats["num_scenarios"], need)
        need -= use
        unused["beyond_split_size"] += stats["num_scenarios"] - use
        if use:
            shards.append([f"{split}/net_{stats['index']:05d}.npz", use, stats["kind"]])
            categories += stats["category"][:use]
            on_road += stats["on_road"][:use]
            agents += stats["num_agents"][:use]
    mix = collections.Counter(CATEGORIES[c] for c in categories)
    return {
        "num_scenarios": len(categories),
        "num_networks": len(results),
        "network_kinds": dict(kinds),
        "shards": shards,
        "mix": {c: mix.get(c, 0) for c in CATEGORIES},
        "on_road_waypoints": [int(sum(on_road)), len(on_road) * config.num_future],
        "mean_agents": float(np.mean(agents)) if agents else 0.0,
        "skips": dict(skips),
        "unused": dict(unused),
        "worker_seconds": {k: round(v, 1) for k, v in seconds.items()},
    }


def _read_manifest(config: SumoConfig, cache_dir, generate_missing: bool) -> tuple[Path, dict]:
    folder = dataset_dir(config, cache_dir)
    if not (folder / "manifest.json").exists():
        if not generate_missing:
            raise FileNotFoundError(f"{folder}: no SUMO dataset for this config; run generate()")
        generate(config, cache_dir)
    return folder, json.loads((folder / "manifest.json").read_text())


def iter_split(
    split: str,
    config: SumoConfig = SumoConfig(),
    cache_dir: str | Path | None = None,
    *,
    generate_missing: bool = True,
) -> Iterator[Scenario]:
    """Stream the scenarios of a split (generating the dataset first if it is not cached).

    Scenarios of one network share one `lanes` dict and one `drivable_area` object.
    """
    if split not in SPLITS:
        raise ValueError(f"unknown split {split!r}; choose from {', '.join(SPLITS)}")
    folder, manifest = _read_manifest(config, cache_dir, generate_missing)
    th = config.num_history
    for name, count, kind in manifest["splits"][split]["shards"]:
        with np.load(folder / name, allow_pickle=False) as shard:
            lanes, area = _unpack_map(shard)
            offsets = shard["agent_offsets"]
            xy = shard["tracks_xy"].astype(np.float64)
            valid = shard["tracks_valid"]
            vehicle = shard["agent_vehicle"]
            vehicle_ids = shard["vehicle_ids"]
        stem = Path(name).stem
        for k in range(count):
            a0, a1 = offsets[k], offsets[k + 1]
            yield Scenario(
                scenario_id=f"sumo-{config.seed}-{split}-{stem[4:]}-{k:04d}",
                tracks_xy=xy[a0:a1],
                tracks_valid=valid[a0:a1],
                agent_types=np.full(a1 - a0, int(AgentType.VEHICLE), np.int32),
                tv_index=0,
                lanes=lanes,
                drivable_area=area,
                num_history=th,
                dt_s=DT_S,
                tracks_heading=None,
                agent_ids=[str(vehicle_ids[j]) for j in vehicle[a0:a1]],
                source=f"sumo:{kind}",
            )


def load_split(
    split: str, config: SumoConfig = SumoConfig(), cache_dir: str | Path | None = None
) -> list[Scenario]:
    """All scenarios of a split as a list (see `iter_split`)."""
    return list(iter_split(split, config, cache_dir))


def load_labels(
    split: str, config: SumoConfig = SumoConfig(), cache_dir: str | Path | None = None
) -> dict[str, np.ndarray]:
    """Per-scenario labels of a split, in `iter_split` order: category (S,) int8 into
    `CATEGORIES`, heading_change_rad (S,), passes_intersection (S,), lane_change (S,),
    current_time_s (S,), on_road (S,) TV future waypoints on the drivable area."""
    folder, manifest = _read_manifest(config, cache_dir, True)
    keys = ("category", "heading_change_rad", "passes_intersection", "lane_change")
    keys += ("current_time_s", "on_road")
    parts = collections.defaultdict(list)
    for name, count, _ in manifest["splits"][split]["shards"]:
        with np.load(folder / name, allow_pickle=False) as shard:
            for key in keys:
                parts[key].append(shard[key][:count])
    if not parts:  # an empty split
        return {k: np.zeros(0) for k in keys}
    return {k: np.concatenate(parts[k]) for k in keys}


def summary(
    config: SumoConfig = SumoConfig(),
    cache_dir: str | Path | None = None,
    *,
    print_summary: bool = True,
) -> dict:
    """Counts, scene mix, on-road share, timings and skip reasons of a generated dataset.

    Generates the dataset first if it is not cached. Returns a dict with, per split,
    num_scenarios, num_networks, network_kinds, mix (counts per category), turning_share
    (turn + curve), on_road_share (TV future waypoints on the drivable area), mean_agents,
    skips (candidates that cannot be used, and failed networks, by reason) and unused (usable
    candidates left out by the selection or beyond the split size); and seconds (wall-clock
    generation time), workers and the folder.
    """
    folder, manifest = _read_manifest(config, cache_dir, True)
    out = {"folder": str(folder), "seconds": manifest["seconds"], "workers": manifest["workers"]}
    for split in SPLITS:
        record = manifest["splits"][split]
        n = max(record["num_scenarios"], 1)
        on, total = record["on_road_waypoints"]
        out[split] = {
            "num_scenarios": record["num_scenarios"],
            "num_networks": record["num_networks"],
            "network_kinds": record["network_kinds"],
            "mix": record["mix"],
            "turning_share": (record["mix"]["turn"] + record["mix"]["curve"]) / n,
            "on_road_share": on / max(total, 1),
            "mean_agents": record["mean_agents"],
            "skips": record["skips"],
            "unused": record["unused"],
        }
    if print_summary:
        print(format_summary(out))
    return out


def format_summary(result: dict) -> str:
    lines = [
        f"SUMO dataset {result['folder']}",
        f"generated in {result['seconds']:.1f} s with {result['workers']} worker(s)",
    ]
    for split in SPLITS:
        r = result[split]
        if r["num_scenarios"] == 0:
            lines.append(f"{split}: 0 scenarios")
            continue
        n = r["num_scenarios"]
        mix = ", ".join(f"{c} {v} ({v / n:.0%})" for c, v in r["mix"].items())
        kinds = ", ".join(f"{k} {v}" for k, v in sorted(r["network_kinds"].items()))
        skips = ", ".join(f"{k} {v}" for k, v in sorted(r["skips"].items()))
        unused = ", ".join(f"{k} {v}" for k, v in sorted(r["unused"].items()))
        lines += [
            f"{split}: {r['num_scenarios']} scenarios from {r['num_networks']} networks ({kinds}),"
            f" {r['mean_agents']:.1f} agents per scenario",
            f"  mix: {mix}; turning or curving {r['turning_share']:.1%}",
            f"  TV future waypoints on the drivable area: {r['on_road_share']:.2%}",
            f"  skipped candidates: {skips}",
            f"  usable but not taken: {unused}",
        ]
    return "\n".join(lines)


def _main() -> None:
    from absl import app, flags

    flags.DEFINE_string("cache_dir", None, "cache root (default ~/.cache/sdwrap/sumo)")
    flags.DEFINE_integer("workers", 2, "parallel simulation processes")
    flags.DEFINE_integer("seed", 0, "generator seed")
    flags.DEFINE_integer("num_train", SumoConfig.num_train, "training scenarios")
    flags.DEFINE_integer("num_val", SumoConfig.num_val, "validation scenarios")
    flags.DEFINE_integer("num_test", SumoConfig.num_test, "test scenarios")
    FLAGS = flags.FLAGS

    def main(argv):
        del argv
        config = SumoConfig(
            seed=FLAGS.seed,
            num_train=FLAGS.num_train,
            num_val=FLAGS.num_val,
            num_test=FLAGS.num_test,
        )
        generate(config, FLAGS.cache_dir, workers=FLAGS.workers)
        summary(config, FLAGS.cache_dir)

    app.run(main)


if __name__ == "__main__":
    # Through the imported module, so that the configs sent to the workers pickle by its name.
    from sdwrap.data import sumo

    sumo._main()
