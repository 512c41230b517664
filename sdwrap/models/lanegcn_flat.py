"""LaneGCN over a whole batch as one graph, as the official code and jraph batch graphs: the
valid lane nodes, actors, extra edges and distance pairs of all B scenes concatenated into flat
lists, instead of B copies of one scene's padded slots.

Why: a scene's slots are sized for the densest scene (the paper config: 2,560 node slots, 64
actor slots, 5,120 extra-edge slots and 2,560 + 4,096 pair slots per scene, of which the SUMO
train scenes fill about 52%, 19%, 21%, 10% and 5%), and every slot costs a LaneConv row or an
Att pair. Flat lists are sized to what the batch holds instead.

A flat list's length is static, so it is chosen per batch on the host (`counts`, then
`bucketed_sizes`: the totals rounded up to coarse buckets, so that a train step compiles for a
handful of sizes) and travels with the batch (`sdwrap.training.data.ModelBatch.sizes`). The
padded slots map into the lists by `jnp.nonzero(..., size=...)`. A batch in which a scene has
more pairs than its own padded budget (the padded path keeps only its nearest) gets no sizes
and runs scene by scene, so that the flat path never changes a result: its loss, gradients and
predictions equal the vmapped per-scene ones within float32 rounding (the sums run in another
order; `tests/test_lanegcn_flat.py`).

Shape legend as `lanegcn_graph`, plus B scenes.
"""

from __future__ import annotations

import dataclasses
import math
import threading

import jax
import jax.numpy as jnp
import numpy as np

from sdwrap.models.lanegcn import Features, Pairs, map_radius_m, within_radius
from sdwrap.models.lanegcn_graph import LaneGraph


@dataclasses.dataclass(frozen=True)
class FlatSizes:
    """The static lengths of a batch's flat lists: nodes, actors, extra edges, node-actor pairs,
    actor pairs. A train step compiles once per distinct value."""

    nodes: int
    actors: int
    extra: int
    map_pairs: int
    actor_pairs: int


# `bucketed_sizes` rounds each total up to a multiple of (the batch's padded slots / this): fine
# for the nodes (LaneConv's rows, most of the cost), coarse for the rest. Over 150 batches of 32
# SUMO train scenes this gives 11 (paper config) and 13 (small) distinct sizes, and node lists
# 6% (paper) and 4% (small) longer than the nodes they hold, on average.
BUCKETS = FlatSizes(nodes=16, actors=4, extra=4, map_pairs=8, actor_pairs=8)
# A run's typical sizes (`SizeLevels`) compile once, so they are rounded 8 times finer.
FINE_BUCKETS = FlatSizes(*(8 * parts for parts in dataclasses.astuple(BUCKETS)))


def pair_slots(cfg, num_nodes: int, num_actors: int) -> tuple[int, int]:
    """The most pairs the padded path lists per scene: (node-actor, actor-actor)."""
    return (
        min(cfg.map_pairs_per_actor * num_actors, num_nodes * num_actors),
        min(cfg.actor_pairs_per_actor * num_actors, num_actors * num_actors),
    )


def _within(a_xy, a_mask, b_xy, b_mask, radius_m: float) -> jax.Array:
    """`within_radius` of every scene of a batch: (B, R, S)."""
    within = jax.vmap(lambda *args: within_radius(*args, radius_m)[0])
    return within(a_xy, a_mask, b_xy, b_mask)


def _near(feats: Features, cfg) -> tuple[jax.Array, jax.Array]:
    """(B, N, A) node-actor and (B, A, A) actor pairs within their radii."""
    near_map = _within(feats.node_ctrs, feats.node_mask, feats.actor_ctrs, feats.actor_mask,
                       map_radius_m(cfg))  # fmt: skip
    near_actor = _within(feats.actor_ctrs, feats.actor_mask, feats.actor_ctrs, feats.actor_mask,
                         cfg.actor2actor_dist_m)  # fmt: skip
    return near_map, near_actor


def counts(feats: Features, graph: LaneGraph, cfg) -> tuple[jax.Array, jax.Array]:
    """What a batch holds: (5,) totals in `FlatSizes` order, and whether every scene's pairs
    fit its own padded budget."""
    near_map, near_actor = _near(feats, cfg)
    num_nodes, num_actors = feats.node_mask.shape[1], feats.actor_mask.shape[1]
    map_budget, actor_budget = pair_slots(cfg, num_nodes, num_actors)
    totals = jnp.stack([
        jnp.sum(feats.node_mask), jnp.sum(feats.actor_mask), jnp.sum(graph.extra_mask),
        jnp.sum(near_map), jnp.sum(near_actor),
    ])  # fmt: skip
    fits = jnp.all(jnp.sum(near_map, axis=(1, 2)) <= map_budget) & jnp.all(
        jnp.sum(near_actor, axis=(1, 2)) <= actor_budget
    )
    return totals, fits


def bucketed_sizes(totals, cfg, batch: int, num_nodes: int, num_actors: int,
                   num_extra: int, buckets: FlatSizes = BUCKETS) -> FlatSizes:  # fmt: skip
    """Host side: each of `counts`' totals rounded up to its bucket (`buckets`), at least 1 and
    at most the batch's padded slots."""
    map_pairs, actor_pairs = pair_slots(cfg, num_nodes, num_actors)
    slots = (num_nodes, num_actors, num_extra, map_pairs, actor_pairs)
    sizes = []
    for total, slot, parts in zip(totals, slots, dataclasses.astuple(buckets), strict=True):
        slot *= batch
        step = slot / parts
        sizes.append(max(1, min(slot, math.ceil(math.ceil(int(total) / step) * step))))
    return FlatSizes(*sizes)


class SizeLevels:
    """The sizes a run hands its batches, per batch shape: two levels, so that a train step
    compiles a few times in a run and most batches still get lists near their own size.

    For the first `warmup` batches, the elementwise largest `bucketed_sizes` so far (a step
    compiles when a batch needs more than every one before it). Then `typical`: the
    `quantile`-th percentile of those batches' totals, rounded up to `FINE_BUCKETS`, for every
    batch that fits it, and the largest coarse buckets so far (still growing) for the rest.

    Why not the largest alone (until 2026-12-24): over an epoch of the SUMO train split (625
    batches of 32, small config) the largest grew to 1.12x the mean nodes, 1.64x the actors,
    2.39x the extra edges and 1.9x the pairs, and a train step at those sizes ran 2.6-2.8
    steps/s against 4.1-4.2 at each batch's own buckets. Replayed on that epoch's totals, the
    two levels give 1.04x, 1.37x, 1.49x, 1.30x and 1.38x with 6 distinct sizes, against the 21
    of per-batch buckets (15-20 s of compilation each). Thread-safe: Grain's batch threads
    call it.
    """

    def __init__(self, warmup: int = 32, quantile: float = 95.0):
        self.warmup, self.quantile = warmup, quantile
        self._lock = threading.Lock()
        self._levels: dict = {}

    def choose(self, shape, totals, round_up) -> FlatSizes:
        """The sizes of a batch of `shape` holding `totals` (`counts`' order);
        `round_up(totals, buckets=...)` is `bucketed_sizes` for this batch shape."""
        totals = tuple(int(t) for t in totals)
        coarse = round_up(totals, buckets=BUCKETS)
        with self._lock:
            level = self._levels.setdefault(shape, _Levels(largest=coarse))
            level.largest = _elementwise(max, level.largest, coarse)
            if level.typical is None:
                level.seen.append(totals)
                if len(level.seen) >= self.warmup:
                    quantile = np.percentile(level.seen, self.quantile, axis=0)
                    level.typical = _elementwise(
                        min, round_up(quantile, buckets=FINE_BUCKETS), level.largest
                    )
                return level.largest
            fits = zip(totals, dataclasses.astuple(level.typical), strict=True)
            return level.typical if all(t <= s for t, s in fits) else level.largest


@dataclasses.dataclass
class _Levels:
    """`SizeLevels`' state for one batch shape: the warm-up's totals until `typical` is set."""

    largest: FlatSizes
    typical: FlatSizes | None = None
    seen: list = dataclasses.field(default_factory=list)


def _elementwise(fn, a: FlatSizes, b: FlatSizes) -> FlatSizes:
    return FlatSizes(*map(fn, dataclasses.astuple(a), dataclasses.astuple(b)))


@dataclasses.dataclass(frozen=True)
class _Compaction:
    """Where the valid entries of a (B, S) mask go in a flat list of `size`.

    position (size,): each entry's batch slot b * S + s (B * S past the count); valid (size,):
    the entry holds one; index (B * S + 1,): each slot's entry, `size` for invalid slots and the
    extra slot B * S, so that gathers through it read an appended zero row.
    """

    position: jax.Array
    valid: jax.Array
    index: jax.Array


def _compact(mask: jax.Array, size: int) -> _Compaction:
    flat = mask.reshape(-1)
    slots = flat.shape[0]
    (position,) = jnp.nonzero(flat, size=size, fill_value=slots)
    valid = jnp.arange(size) < jnp.sum(flat)
    index = jnp.full(slots + 1, size, jnp.int32)
    index = index.at[position].set(jnp.arange(size, dtype=jnp.int32))
    index = index.at[slots].set(size)
    return _Compaction(position.astype(jnp.int32), valid, index)


def take_rows(a: jax.Array, position: jax.Array) -> jax.Array:
    """Rows `position` of `a` (B, S, ...) read as (B * S, ...), zeros past the end."""
    rows = a.reshape((-1,) + a.shape[2:])
    rows = jnp.concatenate([rows, jnp.zeros((1,) + rows.shape[1:], rows.dtype)], axis=0)
    return rows[position]


def _pairs(ok: jax.Array, size: int, receivers: _Compaction, senders: _Compaction) -> Pairs:
    """Flat `Pairs` from a (B, R, S) mask of wanted pairs, in (scene, receiver, sender) order."""
    _, num_r, num_s = ok.shape
    (position,) = jnp.nonzero(ok.reshape(-1), size=size, fill_value=0)
    wanted = jnp.sum(ok).astype(jnp.int32)
    valid = jnp.arange(size) < wanted
    b, rest = position // (num_r * num_s), position % (num_r * num_s)
    r = receivers.index[b * num_r + rest // num_s]
    s = senders.index[b * num_s + rest % num_s]
    # Unused entries point at entry 0 (in range) and are masked by `valid`.
    return Pairs(jnp.where(valid, r, 0), jnp.where(valid, s, 0), valid, wanted)


@dataclasses.dataclass(frozen=True)
class FlatBatch:
    """A batch as one graph: flat `Features` and `LaneGraph`, the flat pairs, and where the
    flat actors came from (`actors.position`: batch slot b * A + a)."""

    feats: Features
    graph: LaneGraph
    a2m: Pairs
    a2a: Pairs
    actors: _Compaction


def flatten(feats: Features, graph: LaneGraph, sizes: FlatSizes, cfg) -> FlatBatch:
    """Per-scene `Features` (B, ...) and `LaneGraph` (B, ...) as one flat graph of `sizes`
    (from `counts` of the same batch: a list shorter than its total drops entries)."""
    batch, num_nodes = feats.node_mask.shape
    nodes = _compact(feats.node_mask, sizes.nodes)
    actors = _compact(feats.actor_mask, sizes.actors)
    extra = _compact(graph.extra_mask, sizes.extra)

    # Scene-local node ids -> batch slots -> list entries (masked: the zero row).
    offset = (jnp.arange(batch, dtype=jnp.int32) * num_nodes)[:, None]
    senders = nodes.index[graph.senders + offset[..., None]]
    senders = take_rows(jnp.where(graph.mask, senders, sizes.nodes), nodes.position)
    mask = take_rows(graph.mask, nodes.position) & nodes.valid[:, None]
    extra_receivers = take_rows(nodes.index[graph.extra_receivers + offset], extra.position)
    extra_senders = take_rows(nodes.index[graph.extra_senders + offset], extra.position)
    flat_graph = LaneGraph(
        senders=jnp.where(mask, senders, sizes.nodes),
        mask=mask,
        # Unused entries add the zero row into entry 0.
        extra_receivers=jnp.where(extra.valid, extra_receivers, 0),
        extra_senders=jnp.where(extra.valid, extra_senders, sizes.nodes),
        extra_relations=take_rows(graph.extra_relations, extra.position),
        extra_mask=extra.valid,
        lane_index=graph.lane_index,
        lane_keep=graph.lane_keep,
    )
    flat_feats = Features(
        actor_feats=take_rows(feats.actor_feats, actors.position),
        actor_ctrs=take_rows(feats.actor_ctrs, actors.position),
        actor_heading=take_rows(feats.actor_heading, actors.position),
        actor_mask=actors.valid,
        node_ctrs=take_rows(feats.node_ctrs, nodes.position),
        node_feats=take_rows(feats.node_feats, nodes.position),
        node_mask=nodes.valid,
        node_meta=take_rows(feats.node_meta, nodes.position),
    )
    near_map, near_actor = _near(feats, cfg)
    a2m = _pairs(near_map, sizes.map_pairs, nodes, actors)
    a2a = _pairs(near_actor, sizes.actor_pairs, actors, actors)
    return FlatBatch(flat_feats, flat_graph, a2m, a2a, actors)
