"""LaneGCN's lane graph on the host: node-level predecessor/successor lists, dilated, and the
left/right neighbours, padded to fixed shapes (numpy).

Shape legend: L lane pieces, Pl points per piece, P = Pl - 1 nodes per piece, N = L * P nodes,
S = `max_lane_links`, R relations (2 * num_scales + 2), X extra edges (padded).

A node is one segment of a lane piece, between points i and i + 1 (LaneGCN's "lane node"); node
id = piece * P + i. The topology does not depend on the frame the scene is later expressed in,
so it is computed once per scene (on the Cartesian TV-frame scene) and reused for every Frenet
frame of that scene (`sdwrap.models.base`).

Relations, as in the official `get_lane_graph` / `dilated_nbrs` / `preprocess` (u receives,
v sends):
- `pre0`: u = node i + 1 of a piece, v = node i; and u = the first node of a piece, v = the last
  node of each of its predecessor pieces. `suc0` is the same with successors.
- `pre{k}`, `suc{k}` for k = 1 .. num_scales - 1: the pairs of the boolean matrix power
  A^(2^k) of the scale-0 adjacency, i.e. joined by a walk of exactly 2^k steps.
- `left` / `right`: for each node u, the nearest node v (centre distance) among the nodes of the
  piece's left (right) neighbour piece and that piece's predecessors and successors, kept if
  closer than `cross_dist_m` and the two segment headings differ by less than pi/4. At most one
  per node. (The official `cross_angle` is set but never applied, so it is left out here too.)

Layout. Almost every (receiver, relation) has at most one sender: on the SUMO scenes only forks
and merges give more (at most 3 or 4, and about 0.5 extra edges per valid node). So each
relation's first sender per receiver sits in a dense (N, R) table, which the model reads with
one gather and no scatter, and the rest go to a short flat list of X = ceil(f * N) extra edges
(f = `extra_edges_per_node`) that is segment-summed. The dense table has an exact bound; the
extra list has none (forks multiply walks), so its size is measured: `graph_counts` reports what
a scene needs (SUMO: at most 1.7 N with 128 or 256 pieces). A scene that needs more than the
budget X is never refused: its list gets the next bucket X * 2^j that fits (`extra_bucket`), and
`sdwrap.training.data.stack_graphs` pads a batch to its largest bucket, so a step compiles once
per bucket seen (the padding is masked: the outputs do not depend on the bucket).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from flax import struct
from scipy import sparse

from sdwrap.scene import Scene, SceneConfig

HEADING_GATE_RAD = 0.25 * math.pi


def relation_names(num_scales: int) -> tuple[str, ...]:
    """The relations in table order: pre0.., suc0.., left, right."""
    pre = tuple(f"pre{k}" for k in range(num_scales))
    suc = tuple(f"suc{k}" for k in range(num_scales))
    return pre + suc + ("left", "right")


@dataclasses.dataclass(frozen=True)
class GraphLimits:
    """Fixed sizes of one scene's lane graph.

    num_lanes, nodes_per_lane, max_lane_links: L, P = Pl - 1 (N = L * P nodes) and S; L is the
      number of pieces the model reads, the `scene_lanes` of a scene or fewer (the nearest ones,
      `nearest_pieces`).
    scene_lanes: the scene's own piece count (`SceneConfig.max_lanes`).
    names: the R relations; num_scales: dilations 2^0 .. 2^(num_scales - 1).
    extra_edges_per_node: f, the extra-edge budget X = ceil(f * N).
    cross_dist_m: the left/right search radius.
    """

    num_lanes: int
    nodes_per_lane: int
    max_lane_links: int
    num_scales: int
    extra_edges_per_node: float
    cross_dist_m: float
    scene_lanes: int = 0

    def __post_init__(self):
        if not self.scene_lanes:
            object.__setattr__(self, "scene_lanes", self.num_lanes)

    @property
    def cropped(self) -> bool:
        return self.num_lanes < self.scene_lanes

    @property
    def names(self) -> tuple[str, ...]:
        return relation_names(self.num_scales)

    @property
    def num_nodes(self) -> int:
        return self.num_lanes * self.nodes_per_lane

    @property
    def num_extra(self) -> int:
        return int(math.ceil(self.extra_edges_per_node * self.num_nodes))


def graph_limits(
    scene_config: SceneConfig,
    num_scales: int = 6,
    extra_edges_per_node: float = 2.0,
    cross_dist_m: float = 6.0,
    max_lanes: int | None = None,
) -> GraphLimits:
    """The graph shapes of scenes built with `scene_config` (see the module docstring), over the
    `max_lanes` pieces nearest to the TV (None: all of them)."""
    if scene_config.lane_points < 2:
        raise ValueError(f"SceneConfig.lane_points={scene_config.lane_points}: need >= 2")
    if max_lanes is not None and max_lanes < 1:
        raise ValueError(f"max_lanes={max_lanes}: need >= 1 (or None for all lanes)")
    lanes = scene_config.max_lanes if max_lanes is None else min(max_lanes, scene_config.max_lanes)
    return GraphLimits(
        num_lanes=lanes,
        scene_lanes=scene_config.max_lanes,
        nodes_per_lane=scene_config.lane_points - 1,
        max_lane_links=scene_config.max_lane_links,
        num_scales=num_scales,
        extra_edges_per_node=extra_edges_per_node,
        cross_dist_m=cross_dist_m,
    )


@struct.dataclass
class LaneGraph:
    """One scene's lane graph (numpy; batches stack along a leading axis).

    senders (N, R) int32, mask (N, R) bool: the first sender of each (receiver, relation).
    extra_receivers, extra_senders, extra_relations (X,) int32, extra_mask (X,) bool: the other
      edges. Empty slots hold 0 and mask False.
    lane_index (L,) int32, lane_keep (L,) bool: the scene's pieces the nodes belong to (node id
      = slot * P + i reads piece lane_index[slot]); slots with lane_keep False are empty.
    """

    senders: np.ndarray
    mask: np.ndarray
    extra_receivers: np.ndarray
    extra_senders: np.ndarray
    extra_relations: np.ndarray
    extra_mask: np.ndarray
    lane_index: np.ndarray
    lane_keep: np.ndarray


# ----------------------------------------------------------------------------------------------
# Node geometry and the scale-0 links.


def node_geometry(lane_xy: np.ndarray, lane_point_mask: np.ndarray):
    """Centres (L, P, 2), segment vectors (L, P, 2) and validity (L, P) of the lane nodes."""
    a, b = lane_xy[:, :-1], lane_xy[:, 1:]
    valid = lane_point_mask[:, :-1] & lane_point_mask[:, 1:]
    return 0.5 * (a + b), b - a, valid


def _scale0_pairs(scene: Scene, valid: np.ndarray, forward: bool) -> tuple[np.ndarray, ...]:
    """(u, v) of `suc0` (forward) or `pre0`: within pieces, then across piece links."""
    lanes, nodes = valid.shape
    ids = np.arange(lanes * nodes).reshape(lanes, nodes)
    inner = valid[:, 1:]  # node i + 1 exists (then node i does too: masks are prefixes)
    first, second = ids[:, :-1][inner], ids[:, 1:][inner]
    u_in, v_in = (first, second) if forward else (second, first)

    has_node = valid.any(-1)
    last = np.maximum(valid.sum(-1) - 1, 0)
    links = np.asarray(scene.lane_successors if forward else scene.lane_predecessors)
    own, slot = np.nonzero(links >= 0)
    other = links[own, slot]
    ok = has_node[own] & has_node[other]
    own, other = own[ok], other[ok]
    if forward:  # the last node of a piece receives from the first node of each successor
        u_x, v_x = ids[own, last[own]], ids[other, 0]
    else:  # the first node of a piece receives from the last node of each predecessor
        u_x, v_x = ids[own, 0], ids[other, last[other]]
    return np.concatenate([u_in, u_x]), np.concatenate([v_in, v_x])


def _dilated(pairs: list[tuple[np.ndarray, np.ndarray]], num_nodes: int, num_scales: int):
    """Per adjacency (u, v) of `pairs`: [(u, v)] for A^(2^k), k = 0 .. num_scales - 1, sorted by
    (u, v); boolean products.

    The adjacencies are squared together, as the diagonal blocks of one sparse matrix: a power
    of a block-diagonal matrix is the block-diagonal of the powers, and on these small graphs
    scipy's per-call overhead, not the product, is the cost (pre and suc in one call: half).
    """
    offsets = num_nodes * np.arange(len(pairs))
    u = np.concatenate([a + o for (a, _), o in zip(pairs, offsets, strict=True)])
    v = np.concatenate([b + o for (_, b), o in zip(pairs, offsets, strict=True)])
    size = num_nodes * len(pairs)
    mat = sparse.csr_matrix((np.ones(len(u), np.int32), (u, v)), shape=(size, size), dtype=np.int32)
    mat.sum_duplicates()
    mat.data[:] = 1
    out = [[] for _ in pairs]
    for k in range(num_scales):
        if k:
            mat = mat @ mat
            mat.data[:] = 1  # a boolean product: walk counts would overflow on ring roads
        mat.sort_indices()
        # Rows in order, columns sorted within each: every block's pairs come out sorted.
        rows = np.repeat(np.arange(size, dtype=np.int32), np.diff(mat.indptr))
        cols = mat.indices.astype(np.int32)
        block = rows // num_nodes
        for i, o in enumerate(offsets):
            inside = block == i
            out[i].append((rows[inside] - o, cols[inside] - o))
    return out


def _side_pairs(scene: Scene, ctr, vec, valid, side: np.ndarray, cross_dist_m: float):
    """(u, v) of the left or right relation (see the module docstring)."""
    nodes = valid.shape[1]
    succ = np.asarray(scene.lane_successors)
    pred = np.asarray(scene.lane_predecessors)
    nbr = np.asarray(side)
    own = np.nonzero((nbr >= 0) & valid.any(-1))[0]  # only pieces that have a neighbour
    if len(own) == 0:
        return np.zeros(0, np.int32), np.zeros(0, np.int32)
    # Candidate pieces per piece: the neighbour, its predecessors and its successors (-1: none).
    cand = np.concatenate([nbr[own, None], pred[nbr[own]], succ[nbr[own]]], axis=1)
    c_ok = cand >= 0
    c_safe = np.where(c_ok, cand, 0)
    c_ctr = ctr[c_safe].reshape(len(own), -1, 2)  # (L', C * P, 2)
    c_valid = (valid[c_safe] & c_ok[..., None]).reshape(len(own), -1)
    c_ids = (c_safe[..., None] * nodes + np.arange(nodes)).reshape(len(own), -1)

    diff = ctr[own][:, :, None, :] - c_ctr[:, None, :, :]  # (L', P, C * P, 2)
    dist2 = np.where(c_valid[:, None, :], np.einsum("...i,...i->...", diff, diff), np.inf)
    best = np.argmin(dist2, axis=-1)  # (L', P)
    best_dist2 = np.take_along_axis(dist2, best[..., None], -1)[..., 0]
    v = np.take_along_axis(c_ids, best, -1)
    u = own[:, None] * nodes + np.arange(nodes)
    keep = valid[own] & (best_dist2 < cross_dist_m**2)
    u, v = u[keep], v[keep]
    flat_vec = vec.reshape(-1, 2)
    t1 = np.arctan2(flat_vec[u, 1], flat_vec[u, 0])
    t2 = np.arctan2(flat_vec[v, 1], flat_vec[v, 0])
    dt = np.abs(t1 - t2)
    dt = np.where(dt > np.pi, np.abs(dt - 2 * np.pi), dt)
    ok = dt < HEADING_GATE_RAD
    return u[ok].astype(np.int32), v[ok].astype(np.int32)


def _check_shapes(scene: Scene, limits: GraphLimits) -> None:
    if np.ndim(scene.lane_xy) != 3:
        raise ValueError(
            f"lanegcn_graph takes one scene (lane_xy (L, Pl, 2)), got lane_xy of shape "
            f"{np.shape(scene.lane_xy)}; build graphs per scene and stack them"
        )
    lanes, points = np.shape(scene.lane_xy)[:2]
    links = np.shape(scene.lane_successors)[-1]
    expected = (limits.scene_lanes, limits.nodes_per_lane + 1, limits.max_lane_links)
    if (lanes, points, links) != expected:
        raise ValueError(
            f"scene has {lanes} lanes of {points} points with {links} links each, but the model "
            f"was built for SceneConfig.max_lanes={expected[0]}, lane_points={expected[1]} and "
            f"max_lane_links={expected[2]}"
        )


def nearest_pieces(scene: Scene, max_lanes: int) -> tuple[np.ndarray, np.ndarray]:
    """The `max_lanes` valid pieces nearest to the TV's current position (closest point), in
    piece order: index (max_lanes,) int32 and keep (max_lanes,) bool (False: padding).

    Chosen on the host from the Cartesian scene, so every Frenet frame of it reads the same
    pieces (the graph is frame independent)."""
    xy = np.asarray(scene.lane_xy, np.float64)
    point_ok = np.asarray(scene.lane_point_mask, bool) & np.asarray(scene.lane_mask, bool)[:, None]
    tv = np.asarray(scene.agent_xy, np.float64)[0, -1]
    dist = np.where(point_ok, np.linalg.norm(xy - tv, axis=-1), np.inf).min(axis=-1)
    order = np.argsort(dist, kind="stable")[:max_lanes]
    chosen = np.sort(order[np.isfinite(dist[order])])
    index = np.zeros(max_lanes, np.int32)
    index[: len(chosen)] = chosen
    keep = np.arange(max_lanes) < len(chosen)
    return index, keep


def crop_lanes(scene: Scene, index: np.ndarray, keep: np.ndarray) -> Scene:
    """The scene with only the pieces `index` (numpy): geometry gathered, links renumbered to
    the new slots (a link to a piece left out becomes -1), empty slots masked."""
    new_id = np.full(np.shape(scene.lane_xy)[0] + 1, -1, np.int32)  # [-1] maps -1 to -1
    new_id[index[keep]] = np.nonzero(keep)[0]

    def links(x):
        out = new_id[np.asarray(x)[index]]
        return np.where(np.expand_dims(keep, tuple(range(1, out.ndim))), out, -1)

    point_mask = np.asarray(scene.lane_point_mask)[index] & keep[:, None]
    return scene.replace(
        lane_xy=np.asarray(scene.lane_xy)[index],
        lane_point_mask=point_mask,
        lane_mask=np.asarray(scene.lane_mask)[index] & keep,
        lane_orientation=np.asarray(scene.lane_orientation)[index],
        lane_successors=links(scene.lane_successors),
        lane_predecessors=links(scene.lane_predecessors),
        lane_left=links(scene.lane_left),
        lane_right=links(scene.lane_right),
    )


def relation_pairs(scene: Scene, limits: GraphLimits) -> dict[str, tuple[np.ndarray, ...]]:
    """Unpadded (u, v) int32 arrays of every relation of one numpy scene (already cropped to
    `limits.num_lanes` pieces if the limits crop)."""
    lane_xy = np.asarray(scene.lane_xy, np.float64)
    ctr, vec, valid = node_geometry(lane_xy, np.asarray(scene.lane_point_mask, bool))
    n = limits.num_nodes
    pairs = {}
    kinds = (("pre", False), ("suc", True))
    scale0 = [_scale0_pairs(scene, valid, forward) for _, forward in kinds]
    for (kind, _), scales in zip(kinds, _dilated(scale0, n, limits.num_scales), strict=True):
        for k, uv in enumerate(scales):
            pairs[f"{kind}{k}"] = uv
    pairs["left"] = _side_pairs(scene, ctr, vec, valid, scene.lane_left, limits.cross_dist_m)
    pairs["right"] = _side_pairs(scene, ctr, vec, valid, scene.lane_right, limits.cross_dist_m)
    return pairs


def graph_counts(scene: Scene, limits: GraphLimits) -> dict[str, int]:
    """What a scene needs, for sizing the budget: edges per relation, extra edges (beyond the
    first sender of a receiver), and valid nodes."""
    scene, _, _ = _cropped(scene, limits)
    pairs = relation_pairs(scene, limits)
    counts = {name: len(u) for name, (u, _) in pairs.items()}
    counts["extra"] = sum(len(u) - len(np.unique(u)) for u, _ in pairs.values())
    _, _, valid = node_geometry(np.asarray(scene.lane_xy), np.asarray(scene.lane_point_mask))
    counts["nodes"] = int(valid.sum())
    return counts


def _cropped(scene: Scene, limits: GraphLimits):
    _check_shapes(scene, limits)
    if not limits.cropped:
        return scene, np.arange(limits.num_lanes, dtype=np.int32), np.ones(limits.num_lanes, bool)
    index, keep = nearest_pieces(scene, limits.num_lanes)
    return crop_lanes(scene, index, keep), index, keep


def extra_bucket(needed: int, budget: int) -> int:
    """The extra-edge slots of a scene needing `needed`: the budget, or the smallest
    budget * 2^j that holds them (few distinct shapes, so few compilations)."""
    slots = max(int(budget), 1)
    while slots < needed:
        slots *= 2
    return slots


def lanegcn_graph(scene: Scene, limits: GraphLimits) -> LaneGraph:
    """The padded `LaneGraph` of one scene with numpy leaves (shapes from `limits`; the extra
    edges in `extra_bucket` slots, `limits.num_extra` unless the scene needs more).

    Raises ValueError naming the `SceneConfig` fields when the scene's shapes do not match.
    """
    scene, lane_index, lane_keep = _cropped(scene, limits)
    pairs = relation_pairs(scene, limits)
    n, names = limits.num_nodes, limits.names
    senders = np.zeros((n, len(names)), np.int32)
    mask = np.zeros((n, len(names)), bool)
    extra = []
    for r, name in enumerate(names):
        u, v = pairs[name]  # sorted by receiver
        first = np.concatenate([[True], u[1:] != u[:-1]]) if len(u) else np.zeros(0, bool)
        senders[u[first], r] = v[first]
        mask[u[first], r] = True
        rest = ~first
        extra.append((u[rest], v[rest], np.full(int(rest.sum()), r, np.int32)))
    eu, ev, er = (np.concatenate(parts) for parts in zip(*extra, strict=True))
    budget = extra_bucket(len(eu), limits.num_extra)

    def pad(x):
        out = np.zeros(budget, x.dtype)
        out[: len(x)] = x
        return out

    return LaneGraph(
        senders=senders,
        mask=mask,
        extra_receivers=pad(eu.astype(np.int32)),
        extra_senders=pad(ev.astype(np.int32)),
        extra_relations=pad(er),
        extra_mask=pad(np.ones(len(eu), bool)),
        lane_index=lane_index,
        lane_keep=lane_keep,
    )


__all__ = [
    "GraphLimits",
    "LaneGraph",
    "crop_lanes",
    "extra_bucket",
    "nearest_pieces",
    "graph_counts",
    "graph_limits",
    "lanegcn_graph",
    "node_geometry",
    "relation_names",
    "relation_pairs",
]
