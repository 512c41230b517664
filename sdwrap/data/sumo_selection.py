"""Which simulated windows become scenarios (step 4 of `sdwrap.data.sumo`'s docstring): the
usable candidates with their selection labels, the quota towards the target mix, the selection,
and the chosen windows cut out as `Scenario`s.

Shape legend: V vehicles, St steps, C candidate current steps, T = Th + Tf window steps.
"""

from __future__ import annotations

import collections
from typing import TYPE_CHECKING

import numpy as np
import shapely

from sdwrap.data.sumo_map import NetworkMap, junction_of
from sdwrap.data.sumo_simulation import DT_S, Tracks
from sdwrap.scene import AgentType, Lane, Scenario

if TYPE_CHECKING:
    from sdwrap.data.sumo import SumoConfig

CATEGORIES = ("turn", "curve", "lane_change", "junction_straight", "straight", "stationary")
"""The selection's categories (`candidates`), from the noiseless future and SUMO's lane ids:
what `SumoConfig.target_mix` draws towards. Not the scene-mix taxonomy of the records
(`sdwrap.data.labels.CATEGORIES`), which every source shares."""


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


def candidates(tracks: Tracks, net_map: NetworkMap, config: SumoConfig):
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
    future_m = _window_sum(step_m, cur_v, stop_v - 1)  # the noiseless path over the future
    category[future_m < config.stationary_max_path_m] = CATEGORIES.index("stationary")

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


def allocate(target: int, mix: dict[str, float], available: dict[str, int]) -> dict[str, int]:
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


def select(found: dict, config: SumoConfig, rng: np.random.Generator) -> np.ndarray:
    """Indices into `found`: up to `scenarios_per_network`, towards `target_mix`."""
    count = len(found["vehicle"])
    order = rng.permutation(count)
    mix = dict(config.target_mix)
    available = {c: int(np.sum(found["category"] == k)) for k, c in enumerate(CATEGORIES)}
    quota = allocate(config.scenarios_per_network, mix, available)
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


def network_lanes(net_map: NetworkMap) -> dict[str, Lane]:
    """The network's lanes as every scenario of it carries them: a neighbour that is no lane of
    the map (a bypassed degenerate lane) is None, widths are floats."""
    lanes = net_map.lanes
    return {
        lane_id: Lane(
            lane_id=lane_id,
            centreline_xy=np.asarray(lane.centreline_xy, np.float64),
            successors=tuple(lane.successors),
            predecessors=tuple(lane.predecessors),
            left_neighbour=lane.left_neighbour if lane.left_neighbour in lanes else None,
            right_neighbour=lane.right_neighbour if lane.right_neighbour in lanes else None,
            width_m=float(lane.width_m),
            is_intersection=bool(lane.is_intersection),
        )
        for lane_id, lane in lanes.items()
    }


def window_scenarios(
    tracks: Tracks,
    found: dict,
    chosen: np.ndarray,
    lanes: dict[str, Lane],
    area: shapely.Geometry,
    config: SumoConfig,
    name: str,
    source: str,
) -> list[Scenario]:
    """The chosen candidates as `Scenario`s, in `chosen` order: the TV (index 0) and every
    vehicle that comes within `agent_radius_m` of the TV's current position during the
    window, tracks with their noise in float32 precision (A, T, 2), all agents VEHICLE, no
    recorded headings (as in Argoverse 1); ids `<name>-<k>`; every scenario shares `lanes` and
    `area`. `labels` holds the selection's labels of the TV: selection_category (into
    `CATEGORIES`), heading_change_rad, passes_intersection, lane_change, current_time_s."""
    th, tf = config.num_history, config.num_future
    out = []
    for k, i in enumerate(chosen):
        tv, cur = int(found["vehicle"][i]), int(found["current"][i])
        window = slice(cur - th + 1, cur + tf + 1)
        valid = tracks.valid[:, window]
        xy = tracks.noisy_xy[:, window]
        dist = np.linalg.norm(xy - tracks.noisy_xy[tv, cur], axis=-1)
        near = np.any(valid & (dist <= config.agent_radius_m), axis=1)
        near[tv] = False
        agents = np.concatenate([[tv], np.flatnonzero(near)])
        track = np.where(valid[agents][..., None], xy[agents], 0.0).astype(np.float32)
        labels = {
            "selection_category": CATEGORIES[int(found["category"][i])],
            "heading_change_rad": float(np.float32(found["heading_change_rad"][i])),
            "passes_intersection": bool(found["passes_intersection"][i]),
            "lane_change": bool(found["lane_change"][i]),
            "current_time_s": float(np.float32(cur) * np.float32(DT_S)),
        }
        out.append(
            Scenario(
                scenario_id=f"{name}-{k:04d}",
                tracks_xy=track.astype(np.float64),
                tracks_valid=valid[agents],
                agent_types=np.full(len(agents), int(AgentType.VEHICLE), np.int32),
                tv_index=0,
                lanes=lanes,
                drivable_area=area,
                num_history=th,
                dt_s=DT_S,
                tracks_heading=None,
                agent_ids=[str(tracks.vehicle_ids[j]) for j in agents],
                source=source,
                labels=labels,
            )
        )
    return out
