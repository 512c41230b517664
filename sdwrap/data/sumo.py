"""The embedded default dataset: Argoverse-1-style scenarios simulated with Eclipse SUMO, read
like any other source: one unit per network, simulated when it is read.

Shape legend: S scenarios, A agents of a scenario, T = 50 steps (Th = 20 history including the
current step, Tf = 30 future) at 10 Hz, V vehicles of a simulation, St its steps, L lanes.

What is generated, and how:
1. Networks. For every network of a split a kind ("grid", "intersection", "curves", "ramp") is
   drawn, `sdwrap.data.sumo_networks` draws the network, `sumo_network_spec` writes its plain
   XML, and `netconvert` builds the lanes, the junction shapes and the internal lanes (turning
   paths).
2. Traffic (`sdwrap.data.sumo_simulation`). Random trips from the fringe edges to the fringe
   edges (Poisson departures, a rate per entry lane drawn per network), a mix of car, SUV, van
   and truck types; SUMO routes them and simulates at 0.1 s with its car-following model
   (Krauss) and continuous lane changes (`--lanechange.duration`, or the sublane model with
   `lateral_resolution_m`). The floating-car data (`--fcd-output` as parquet) gives every
   vehicle's front-bumper position, angle and lane; the vehicle's centre is taken half a length
   behind the bumper along the bumper's own path (as SUMO places the vehicle on its lanes), so
   that it follows the lanes through tight turns.
3. Tracking noise. Every vehicle's whole track gets white Gaussian noise (`noise_white_m` per
   axis) plus a drift, a stationary AR(1) process with std `noise_drift_m` and time constant
   `noise_drift_time_s`, like the jitter and slow bias of a real tracker.
4. Selection, like Argoverse's (`sdwrap.data.sumo_selection`). A candidate is a vehicle at a
   current step (every `window_stride_steps` after the warm-up); it is skipped, with a counted
   reason, when the vehicle is not tracked for all 50 steps, jumps (a SUMO teleport), does not
   move at least `min_tv_path_m`, or its road ends within `min_road_ahead_m`. Usable candidates
   are labelled from the TV's noiseless future (`sumo_selection.CATEGORIES`):
     turn: passes an intersection (a junction with 3+ neighbours) and turns >= `turn_min_rad`;
     curve: net heading change >= `curve_min_rad` otherwise (curved roads, ramps, bends), or,
       without a lane change, a future that ends `straight_max_lateral_m` or more to the side of
       the straight line along the current heading (a bent street, an S-bend, a kinked junction);
     lane_change: changes lane within an edge;
     junction_straight: passes an intersection without turning;
     straight: everything else;
     stationary (only where `stationary_max_path_m` > 0, as in the "city" preset): a future
       path shorter than that, whatever its shape.
   Each network contributes up to `scenarios_per_network` TVs drawn towards `target_mix`
   (at most `max_scenarios_per_vehicle` per vehicle, their current steps
   `min_window_gap_steps` apart). The agents of a scenario are the TV (index 0) and every
   vehicle that comes within `agent_radius_m` of the TV's current position during the window.
5. Map. Lanes from the `.net.xml` including the internal lanes, links through the connections'
   `via` lanes, neighbours, widths, and the drivable area (see `sumo_map.read_network_map`);
   every scenario of a network shares that network's (whole) map.

As a source (`sdwrap.data.sources`, "sumo"): the options are `split` and any `SumoConfig`
field; the units of a split are its networks, `<split>/<index>` (`network_units`), read by
`load_network` in index order. A split has exactly `SumoConfig.size(split)` scenes
(`split_size`): the shard pipeline (`sdwrap.data.pipeline.preprocess`, and so
`sdwrap.training.data.prepared_shards`, which caches them) writes the scenes of networks 0, 1,
2, ... until it has that many. A network whose build or simulation fails is a counted skip
with its reason (`network_failed_<stage>`) and its error, and the next networks fill in for it;
the candidates the selection cannot use are counted skips by reason too. Each scenario carries
the selection's labels of its TV (`Scenario.labels`, then `Record.labels`: selection_category,
heading_change_rad, passes_intersection, lane_change, current_time_s). `iter_split` streams a
split's scenarios in this process, without shards (world-frame `Scenario`s with the networks'
whole maps, for diagnostics such as `benchmarks/drivable_area.py`).

Determinism: everything is drawn from `numpy` generators seeded with (seed, split, network
index) (`network_rng`), and SUMO gets a seed drawn from the same generator, so a config gives
the same scenarios for any number of workers. `cache_key` (the config, `GENERATOR_VERSION` and
the SUMO version) is part of the shard cache's key, so a changed setting or generator is a
rebuild.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import subprocess
import tempfile
import xml.etree.ElementTree as ET
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import shapely

from sdwrap.data import sumo_networks
from sdwrap.data.reading import ReadResult
from sdwrap.data.sumo_map import read_network_map
from sdwrap.data.sumo_network_spec import build_net, sumo_binary
from sdwrap.data.sumo_selection import (
    CATEGORIES,
    candidates,
    network_lanes,
    select,
    window_scenarios,
)
from sdwrap.data.sumo_simulation import DT_S, read_fcd, simulate, write_routes
from sdwrap.scene import Scenario

__all__ = [
    "CATEGORIES",
    "DT_S",
    "GENERATOR_VERSION",
    "SPLITS",
    "NetworkFailed",
    "SumoConfig",
    "cache_key",
    "iter_split",
    "load_network",
    "network_rng",
    "network_units",
    "simulate_network",
    "split_size",
]

GENERATOR_VERSION = 4  # bump with every change that alters the generated data
SPLITS = ("train", "val", "test")
NETWORK_FAILED = "network_failed_"
"""Skip reason prefix of a network whose build or simulation failed (+ the stage)."""


@dataclasses.dataclass(frozen=True)
class SumoConfig:
    """Settings of the SUMO dataset; every field is part of the shard cache's key (`cache_key`).

    num_train / num_val / num_test: scenarios per split (each split has its own networks);
    scenarios_per_network: the most TVs taken from one simulation;
    network_kinds, network_weights: the kinds drawn per network and their probabilities;
    warmup_s, sim_duration_s: simulated time before and during which TVs are taken;
    traffic_per_lane_range: departures per second per entry lane, drawn per network;
    speed_factor: SUMO's per-vehicle factor on the speed limit, (mean, deviation, low, high)
      of its truncated normal (`normc`);
    lane_change_duration_s: SUMO's continuous lane change; lateral_resolution_m: if set, the
      sublane model instead;
    window_stride_steps: spacing of candidate current steps; agent_radius_m: agents within
      this distance of the TV's current position; min_tv_path_m: the TV's path over the 50
      steps; max_step_m: a larger step between two 0.1 s steps is a jump (teleport);
    stationary_max_path_m: a TV whose noiseless future path is shorter is the selection's
      "stationary" category (0: none is; then `min_tv_path_m` > 0 keeps standing TVs out);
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
      and Miami, labelled by `sdwrap.data.labels.classify_tv_future`; its stationary 16% left
      out, as the default's TVs must move `min_tv_path_m`; the "city" preset keeps them): 80%
      straight, 8% turns, 5% curves, 7% lane changes, the straight share split between open
      road and straight through a junction.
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
    speed_factor: tuple[float, float, float, float] = (1.0, 0.1, 0.7, 1.3)
    lane_change_duration_s: float = 3.0
    lateral_resolution_m: float | None = None
    num_history: int = 20
    num_future: int = 30
    window_stride_steps: int = 5
    agent_radius_m: float = 100.0
    min_tv_path_m: float = 5.0
    max_step_m: float = 5.0
    stationary_max_path_m: float = 0.0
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
        for name in ("network_kinds", "network_weights", "traffic_per_lane_range", "speed_factor"):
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
        mean, deviation, low, high = self.speed_factor
        if not 0 < low <= mean <= high or deviation < 0:
            raise ValueError(
                "SumoConfig.speed_factor is (mean, deviation, low, high) with "
                f"0 < low <= mean <= high and deviation >= 0, got {self.speed_factor}"
            )
        if self.sim_duration_s * 10 < self.num_history + self.num_future:
            raise ValueError("SumoConfig.sim_duration_s is shorter than one scenario window")

    def size(self, split: str) -> int:
        return {"train": self.num_train, "val": self.num_val, "test": self.num_test}[split]

    def to_json(self) -> dict:
        return json.loads(json.dumps(dataclasses.asdict(self)))


CITY = dataclasses.replace(
    SumoConfig(),
    speed_factor=(0.7, 0.1, 0.5, 0.95),
    traffic_per_lane_range=(0.15, 0.4),
    min_tv_path_m=0.0,
    stationary_max_path_m=2.0,
    target_mix=(
        ("turn", 0.067),
        ("curve", 0.042),
        ("lane_change", 0.059),
        ("junction_straight", 0.21),
        ("straight", 0.462),
        ("stationary", 0.16),
    ),
)
"""The "city" preset (`--data=sumo:city`): TVs at city speeds, standing ones included. The
default's TVs drive at 13.9 m/s on average (the first 500 val scenes, 3.8% slower than 0.5
m/s); the real samples in ../shared/data at 5.4 (361 Argoverse 2 sensor windows, 14.7%
standing) and 5.8 m/s (CommonRoad NGSIM; `python benchmarks/tv_motion.py`). Here vehicles
keep to 70% of the limit on average, traffic is two to four times denser (queues at the
lights), and up to 16% of the TVs stand (the Argoverse 2 windows' share by
`sdwrap.data.labels`: under 2 m over the future), the other categories scaled to the rest."""

PRESETS = {"free_flow": SumoConfig(), "city": CITY}
"""The named SUMO configs: the path of `--data=sumo:<preset>`. "free_flow" is `SumoConfig()`:
sparse traffic at the speed limit (the default dataset up to 2026-12-25)."""
DEFAULT_PRESET = "city"
"""The preset of `--data=sumo:` (no path): the embedded default dataset. City speeds since
2026-12-25: on free-flow scenes the Cartesian baselines could not be both accurate and on the
road (issue 15; the README's "SUMO at city speeds")."""


@functools.cache
def _sumo_version() -> str:
    try:
        import importlib.metadata

        return importlib.metadata.version("eclipse-sumo")
    except Exception:  # a SUMO from PATH
        out = subprocess.run([sumo_binary("sumo"), "--version"], capture_output=True, text=True)
        return out.stdout.splitlines()[0] if out.stdout else "unknown"


def cache_key(options: Mapping[str, Any]) -> dict[str, Any]:
    """What the scenes of the options' config depend on besides the network index: the config,
    `GENERATOR_VERSION` and the SUMO version (part of the shard cache's key)."""
    config, _ = _config_and_split(options)
    return {"config": config.to_json(), "version": GENERATOR_VERSION, "sumo": _sumo_version()}


def network_rng(config: SumoConfig, split: str, index: int) -> np.random.Generator:
    return np.random.default_rng([config.seed, SPLITS.index(split), index])


class NetworkFailed(ValueError):
    """A network that could not be built or simulated: `reason` names the stage."""

    def __init__(self, reason: str, message: str):
        super().__init__(message)
        self.reason = reason


def simulate_network(config: SumoConfig, split: str, index: int) -> ReadResult:
    """Simulate network `index` of `split` and select its scenarios.

    Returns a `ReadResult`: the scenarios (ids `sumo-<seed>-<split>-<index:05d>-<k:04d>`, in
    the order of their current step, then vehicle; source `sumo:<kind>`) and the candidates
    that cannot be used, counted by reason. Raises `NetworkFailed` (a `ValueError`, so a
    counted skip of the unit) if the network, its map, its routes, the simulation or its
    floating-car data fails.
    """
    if split not in SPLITS:
        raise ValueError(f"unknown split {split!r}; choose from {', '.join(SPLITS)}")
    rng = network_rng(config, split, index)
    weights = np.array(config.network_weights, np.float64)
    kind = config.network_kinds[int(rng.choice(len(weights), p=weights / weights.sum()))]
    stage = "network"
    try:
        with tempfile.TemporaryDirectory(prefix="sdwrap_sumo_") as folder:
            folder = Path(folder)
            spec = sumo_networks.make_network(kind, rng)
            net = build_net(spec, folder)
            stage = "map"
            net_map = read_network_map(net)
            stage = "routes"
            write_routes(spec, config, rng, folder / "trips.rou.xml")
            stage = "simulation"
            fcd = simulate(net, folder / "trips.rou.xml", config, int(rng.integers(2**31)), folder)
            stage = "fcd"
            tracks = read_fcd(fcd, config, rng)
    except (RuntimeError, OSError, ValueError, ET.ParseError) as error:
        raise NetworkFailed(
            f"{NETWORK_FAILED}{stage}", f"{kind} network: {str(error)[-500:]}"
        ) from error
    found, skips = candidates(tracks, net_map, config)
    select_rng = np.random.default_rng([config.seed, SPLITS.index(split), index, 1])
    chosen = select(found, config, select_rng)
    shapely.prepare(net_map.drivable_area)
    name = f"sumo-{config.seed}-{split}-{index:05d}"
    scenarios = window_scenarios(
        tracks, found, chosen, network_lanes(net_map), net_map.drivable_area, config, name,
        f"sumo:{kind}",
    )  # fmt: skip
    return ReadResult(scenarios, dict(skips))


def _config_and_split(options: Mapping[str, Any]) -> tuple[SumoConfig, str]:
    fields = {k: v for k, v in options.items() if k not in ("split", "preset")}
    split = str(options.get("split", "train"))
    if split not in SPLITS:
        raise ValueError(f"sumo option split={split!r}; choose from {', '.join(SPLITS)}")
    preset = str(options.get("preset") or DEFAULT_PRESET)
    if preset not in PRESETS:
        raise ValueError(
            f"sumo preset {preset!r} (--data=sumo:{preset}): choose from "
            f"{', '.join(repr(p) for p in PRESETS)}"
        )
    try:
        return dataclasses.replace(PRESETS[preset], **fields), split
    except TypeError as error:
        raise ValueError(f"sumo options {sorted(fields)}: {error}") from None


def split_size(options: Mapping[str, Any]) -> int:
    """The scenes of the split the options name: `SumoConfig.size(split)`."""
    config, split = _config_and_split(options)
    return config.size(split)


def network_units(options: Mapping[str, Any]) -> list[str]:
    """The networks a split may read, `<split>/<index>` in index order: as many as the split
    needs with 5% to spare, four times over (failed networks and ones with fewer usable
    candidates are made up for by the next ones); none for an empty split."""
    config, split = _config_and_split(options)
    size = config.size(split)
    if size == 0:
        return []
    needed = math.ceil(1.05 * size / config.scenarios_per_network)
    return [f"{split}/{index:05d}" for index in range(4 * needed + 8)]


def load_network(unit: str, **options) -> ReadResult:
    """The source's reader: the scenarios of one unit of `network_units`."""
    config, _ = _config_and_split(options)
    split, _, index = unit.partition("/")
    if split not in SPLITS or not index.isdigit():
        raise ValueError(f"sumo unit {unit!r}: expected <split>/<network index>")
    return simulate_network(config, split, int(index))


def iter_split(split: str, config: SumoConfig | None = None) -> Iterator[Scenario]:
    """Stream the `config.size(split)` scenarios of a split (None: the default preset's),
    simulated in this process (no shards: world-frame `Scenario`s with their networks' whole
    maps). The stream's `skips` counts the failed networks and unusable candidates. For
    training and evaluation use the cached shards (`sdwrap.training.data.prepared_shards`)."""
    from sdwrap.data import sources

    fields = {} if config is None else dataclasses.asdict(config)  # none: the reader's preset
    return sources.iter_scenarios("sumo", "", split=split, **fields)
