"""SUMO simulation of one network: random trips, the `sumo` run, and its floating-car data read
into dense, noisy tracks (steps 2 and 3 of `sdwrap.data.sumo`'s docstring).

Shape legend: V vehicles of a simulation, St its steps (10 Hz).
"""

from __future__ import annotations

import collections
import dataclasses
import math
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pyarrow.compute as pc
import pyarrow.parquet as pq

from sdwrap.data.sumo_network_spec import run_sumo_tool, sumo_binary

if TYPE_CHECKING:
    from sdwrap.data.sumo import SumoConfig

DT_S = 0.1

# Vehicle types: (id, share, length [m], SUMO attributes). SUMO's angle is a heading in degrees,
# clockwise from north, and its position the front bumper.
VEHICLE_TYPES = (
    ("car", 0.70, 4.5, 'accel="2.6" decel="4.5" sigma="0.5"'),
    ("suv", 0.15, 5.0, 'accel="2.4" decel="4.5" sigma="0.4"'),
    ("van", 0.10, 6.5, 'accel="1.8" decel="4.0" sigma="0.4" maxSpeed="33"'),
    ("truck", 0.05, 11.0, 'vClass="truck" accel="1.2" decel="4.0" sigma="0.3" maxSpeed="25"'),
)


def write_routes(spec, config: SumoConfig, rng: np.random.Generator, path: Path) -> int:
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
    mean, deviation, low, high = config.speed_factor
    speed_factor = f"normc({mean},{deviation},{low},{high})"
    lines = ["<routes>", '  <vTypeDistribution id="mix">']
    for type_id, share, length, attributes in VEHICLE_TYPES:
        lines.append(
            f'    <vType id="{type_id}" probability="{share}" length="{length}" {attributes} '
            f'speedFactor="{speed_factor}" lcMaxSpeedLatStanding="0" '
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


def simulate(net: Path, routes: Path, config: SumoConfig, seed: int, folder: Path) -> Path:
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
class Tracks:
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


def read_fcd(fcd: Path, config: SumoConfig, rng: np.random.Generator) -> Tracks:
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
    return Tracks(xy, noisy, valid, yaw, lane, lanes.dictionary.to_pylist(), vehicle_ids)
