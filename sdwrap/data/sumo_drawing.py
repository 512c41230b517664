"""Drawing primitives of the procedural SUMO networks (`sdwrap.data.sumo_networks`): arcs,
bends and Bezier pieces of a road's polyline, lane counts and widths, speed limits on curves,
and the clean-up every network kind shares."""

from __future__ import annotations

import math

import numpy as np
import shapely

from sdwrap.data.sumo_network_spec import NetworkSpec

LANE_WIDTH_RANGE_M = (3.0, 3.6)
LATERAL_ACCELERATION_MPS2 = 2.0  # speed limit on an arc of radius R: sqrt(a_lat * R)
ARC_STEP_RAD = math.radians(3.0)
ARC_STEP_M = 4.0


def unit(angle_rad: float) -> np.ndarray:
    return np.array([math.cos(angle_rad), math.sin(angle_rad)])


def bent(a: np.ndarray, b: np.ndarray, bulge_m: float, points: int = 12) -> np.ndarray:
    """(points, 2) quadratic Bezier from a to b, its middle pushed sideways by `bulge_m`."""
    d = b - a
    normal = np.array([-d[1], d[0]]) / max(np.linalg.norm(d), 1e-9)
    control = (a + b) / 2 + 2.0 * bulge_m * normal  # the curve's midpoint moves by bulge_m
    t = np.linspace(0.0, 1.0, points)[:, None]
    return (1 - t) ** 2 * a + 2 * (1 - t) * t * control + t**2 * b


def bezier(p0, p1, p2, points: int = 16) -> np.ndarray:
    t = np.linspace(0.0, 1.0, points)[:, None]
    return (1 - t) ** 2 * p0 + 2 * (1 - t) * t * np.asarray(p1) + t**2 * p2


def arc(start: np.ndarray, heading_rad: float, radius_m: float, turn_rad: float) -> np.ndarray:
    """(n, 2) arc from `start` along `heading_rad`, turning by `turn_rad` (left positive)."""
    sign = 1.0 if turn_rad > 0 else -1.0
    centre = start + sign * radius_m * unit(heading_rad + math.pi / 2)
    pieces = max(abs(turn_rad) / ARC_STEP_RAD, abs(turn_rad) * radius_m / ARC_STEP_M)
    steps = max(int(math.ceil(pieces)), 1) + 1
    phi0 = heading_rad - sign * math.pi / 2
    phis = phi0 + np.linspace(0.0, turn_rad, steps)
    return centre + radius_m * np.stack([np.cos(phis), np.sin(phis)], -1)


def curve_speed(radius_m: float, limit_mps: float) -> float:
    return float(min(limit_mps, math.sqrt(LATERAL_ACCELERATION_MPS2 * radius_m)))


def lane_count(rng: np.random.Generator, probabilities=(0.45, 0.4, 0.15)) -> int:
    return int(rng.choice([1, 2, 3], p=probabilities))


def lane_width(rng: np.random.Generator) -> float:
    return float(rng.uniform(*LANE_WIDTH_RANGE_M))


def far_from(line: shapely.Geometry, others: list[shapely.Geometry], clearance_m: float) -> bool:
    return all(line.distance(o) >= clearance_m for o in others)


def fix_degree_two_lights(net: NetworkSpec) -> None:
    """Traffic lights only at intersections (3 or more neighbours); bends and ends: priority."""
    for node_id, degree in net.degree().items():
        node = net.nodes[node_id]
        if degree < 3 and node.node_type == "traffic_light":
            node.node_type = "priority"
        if degree == 1:
            node.node_type = None


def polyline_at(line: np.ndarray, s_m: float) -> tuple[np.ndarray, float]:
    """Point and heading at arc length `s_m` of an (n, 2) polyline."""
    seg = np.linalg.norm(np.diff(line, axis=0), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    k = int(np.clip(np.searchsorted(arc, s_m) - 1, 0, len(seg) - 1))
    t = (s_m - arc[k]) / max(seg[k], 1e-9)
    d = line[k + 1] - line[k]
    return line[k] + t * d, math.atan2(d[1], d[0])


def cut(line: np.ndarray, s0: float, s1: float) -> np.ndarray:
    """The part of an (n, 2) polyline between arc lengths s0 and s1."""
    seg = np.linalg.norm(np.diff(line, axis=0), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    inner = line[(arc > s0) & (arc < s1)]
    return np.concatenate([[polyline_at(line, s0)[0]], inner, [polyline_at(line, s1)[0]]])
