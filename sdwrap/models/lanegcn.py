"""LaneGCN (Liang et al., ECCV 2020) in Flax NNX, behind the functional `Model` contract.

Shape legend: A agents (actors), Th history steps, Tf future steps, K modes, L lane pieces,
Pl points per piece, N = L * (Pl - 1) lane nodes, R lane relations, C channels, P distance pairs.

Layer by layer as `../shared/specs/models.md` section 1 reads the official code
(uber-research/LaneGCN): ActorNet (1-D CNN with an FPN) -> MapNet (4 LaneConv layers over the
dilated predecessor/successor lists and the left/right neighbours) -> A2M -> M2M -> M2A -> A2A
(distance-gated `Att` message passing) -> PredNet (K separate regression heads) with AttDest
scoring. Widths, depths and bias flags match the official layers, so the `paper` config has
exactly 3,701,161 parameters.

The model reads one `Scene` in whatever frame it is given and cannot tell which frame that is
(`../shared/specs/design.md`): the same functions are LaneGCN on a Cartesian scene and
LaneGCN-SD on a Frenet scene.
- `featurize` builds actor and lane-node features in JAX from the scene's positions.
- The frame-independent lane topology (dilated lists, left/right neighbours) comes from the host,
  `Model.graph_fn` (`sdwrap.models.lanegcn_graph`), once per scene.
- The distance-thresholded pairs of A2M (7 m), M2A (6 m) and A2A (100 m) depend on positions, so
  they are found here, in JAX, in the given frame (`radius_pairs`): the nearest pairs within the
  threshold, up to a fixed budget per scene, as flat (receiver, sender) lists that `Att` gathers
  from and segment-sums into. Flat lists because the pairs are sparse and skewed: a 7 m ball
  around 12 actors touches a few hundred of 1,280 nodes, so (receiver, k) padding would waste
  most of the per-pair work, which is what dominates the cost. The official code keeps every pair
  within the threshold; the budgets are sized from the SUMO scenes so that they do not truncate
  there, and `loss` reports any pairs beyond them (`pairs_dropped`).

Params are a plain nested dict of arrays (`nnx.split` + `State.to_pure_dict`); `apply` and
`loss` rebuild the NNX module with `nnx.replace_by_pure_dict` + `nnx.merge` at trace time, which
keeps them pure functions that `jax.jit`, `jax.vmap` and `jax.grad` take as they are.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
from flax import nnx, struct

from sdwrap.models.base import Model
from sdwrap.models.lanegcn_graph import (
    GraphLimits,
    LaneGraph,
    graph_limits,
    lanegcn_graph,
    node_geometry,
    relation_names,
)
from sdwrap.models.nnx_functional import functional
from sdwrap.scene import Prediction, Scene, SceneConfig

NORM_EPS = 1e-5  # PyTorch's GroupNorm default (flax's is 1e-6)
NODE_META = 4  # turn (2), control, intersection: not in a Scene, fed as zeros


CLS_LOSSES = ("max_margin", "cross_entropy")


@dataclasses.dataclass(frozen=True)
class LaneGCNConfig:
    """LaneGCN's settings (defaults: the official `config` dict, i.e. the `paper` config).

    n_actor, n_map: channels of actor and lane-node features.
    actor_channels, actor_blocks: ActorNet's FPN groups (widths) and Res1d blocks per group.
    num_scales: dilations 2^0 .. 2^(num_scales - 1) of the predecessor/successor lists.
    map_layers, m2m_layers: LaneConv layers of MapNet and M2M; fusion_layers: Att blocks in each
      of A2M, M2A and A2A.
    *_dist_m: the pair thresholds.
    map_pairs_per_actor: budget of (node, actor) pairs within max(actor2map, map2actor) distance,
      per actor slot (x max_agents); A2M and M2A share the list. SUMO scenes need at most 1,467
      pairs with 64 agents (budget 2,560) and 851 with 32 (budget 1,280); the mean is ~240.
    actor_pairs_per_actor: budget of actor pairs within actor2actor distance, per actor slot;
      >= max_agents keeps all pairs (SUMO scenes often have every actor within 100 m of all).
    cross_dist_m, extra_edges_per_node: host-side graph settings (`lanegcn_graph`).
    cls_coef, reg_coef, margin, cls_threshold_m, cls_ignore_m: the loss (`lanegcn_loss_terms`).
    cls_loss: how the scores are trained. "max_margin" (official): where the best mode's error
      is below `cls_threshold_m`, a hinge pushes every mode more than `cls_ignore_m` worse
      `margin` below it, and a satisfied hinge gives no gradient. "cross_entropy": the
      cross-entropy of the softmax of the scores towards the best mode, for every supervised
      actor (the classification term of winner-takes-all losses, as MultiPath++'s here): the
      scores go on learning which mode is best once they order it first.
    supervise_all_actors: the official loss trains on every actor with a known future; False
      supervises the TV (agent 0) only.
    supervise_heading_max_rad: supervise only the actors whose current heading is within this
      of the scene's x axis (the TV's heading), the TV always; None: every actor. Heads shared
      by all actors and regressing in the scene's frame otherwise give one head to oncoming
      traffic, which points behind the TV.
    supervise_sideways_max_m: supervise only the actors whose future moves at most this far
      sideways in the scene's frame (`sideways_move`), the TV always; None: no such limit. For
      training in the frame of C* (`sd_config`), where the TV's own future stays along the
      frame's x axis and the other actors' need not.
    supervise_backward_max_m: supervise only the actors whose future ends at most this far
      behind where they are along the scene's x axis (`backward_move`), the TV always; None:
      no such limit. For `sd_config`, where the TV never drives backwards along C*.
    output_frame: "scene" (official): each head regresses positions in the scene's frame, so
      with every actor supervised a head can specialise in actors that drive against the TV
      (oncoming traffic) and point behind the TV itself; "actor": each head regresses in the
      actor's own heading frame (rotated to the scene's frame after the head), so a head means
      the same motion for every actor.
    max_lanes, max_agents: the model reads only the lane pieces nearest to the TV (chosen on
      the host, `lanegcn_graph.nearest_pieces`) and the agents nearest to it (a Scene orders
      agents TV first, then by distance); None reads the whole scene. The cost of a step is
      about linear in nodes and agents, so this is the CPU budget's main lever.
    """

    n_actor: int = 128
    n_map: int = 128
    actor_channels: tuple[int, ...] = (32, 64, 128)
    actor_blocks: int = 2
    num_scales: int = 6
    map_layers: int = 4
    m2m_layers: int = 4
    fusion_layers: int = 2
    num_modes: int = 6
    num_future: int = 30
    actor2map_dist_m: float = 7.0
    map2actor_dist_m: float = 6.0
    actor2actor_dist_m: float = 100.0
    map_pairs_per_actor: int = 40
    actor_pairs_per_actor: int = 64
    cross_dist_m: float = 6.0
    extra_edges_per_node: float = 2.0
    cls_coef: float = 1.0
    reg_coef: float = 1.0
    margin: float = 0.2
    cls_threshold_m: float = 2.0
    cls_ignore_m: float = 0.2
    cls_loss: str = "max_margin"
    supervise_all_actors: bool = True
    supervise_heading_max_rad: float | None = None
    supervise_sideways_max_m: float | None = None
    supervise_backward_max_m: float | None = None
    output_frame: str = "scene"
    max_lanes: int | None = None
    max_agents: int | None = None

    def __post_init__(self):
        object.__setattr__(self, "actor_channels", tuple(self.actor_channels))
        if self.output_frame not in ("scene", "actor"):
            raise ValueError(
                f"LaneGCNConfig.output_frame={self.output_frame!r}; expected 'scene' or 'actor'"
            )
        if self.cls_loss not in CLS_LOSSES:
            raise ValueError(
                f"LaneGCNConfig.cls_loss={self.cls_loss!r}; expected one of {CLS_LOSSES}"
            )


CONFIGS = {
    "paper": LaneGCNConfig(),
    # The CPU default: a quarter of the widths, half the LaneConv layers, one block per ActorNet
    # group and one Att per fusion block; the same structure (scales, relations, heads, loss),
    # over the nearest lanes and agents only.
    "small": LaneGCNConfig(
        n_actor=32,
        n_map=32,
        actor_channels=(16, 32, 32),
        actor_blocks=1,
        map_layers=2,
        m2m_layers=2,
        fusion_layers=1,
        # 64 pieces of 20 m reach 73 m from the TV in 90% of the SUMO val scenes (median: the
        # whole scene) and hold every TV future within 3 m of a lane; a train step of batch 32
        # takes 0.58 s on 2 cores, against 2.1 s reading all 256 pieces and 64 agents.
        max_lanes=64,
        max_agents=24,
        # The nearest pieces hold the forks: up to 2.2 extra edges per node on SUMO train scenes.
        extra_edges_per_node=3.0,
        # Every actor supervised, in the scene's frame, gave one head to oncoming traffic: it
        # pointed 26 m behind the TV and never won. Supervising the actors heading along the TV
        # (same budget and seed, 500 SUMO val scenes, 2026-12-21): minADE 1.041 -> 0.969 m,
        # minFDE 2.37 -> 2.15 m, val ORP 6.4 -> 5.5%, MIED 26.6 -> 15.8 m, MR1 67.2 -> 74.4%.
        # Heads in each actor's frame instead (output_frame="actor") were far worse at this
        # width: minADE 1.426 m, ORP 23.2%.
        supervise_heading_max_rad=math.pi / 2,
    ),
    # For unit tests only.
    "tiny": LaneGCNConfig(
        n_actor=16,
        n_map=16,
        actor_channels=(8, 16, 16),
        actor_blocks=1,
        map_layers=1,
        m2m_layers=1,
        fusion_layers=1,
    ),
}


# In the frame of C*, the TV's future ends more than 3.5 m sideways of where it starts in 0.8% of
# 500 SUMO val scenes, the other actors heading along C* in 22.2% of 3,333 (`benchmarks/modes.py`
# with an SD row): they turn off C*, or drive a road the frame bends. Trained on them, LaneGCN-SD
# gave two of its six heads to that motion (mean endpoints 15 m left and right of C*, the
# min-FDE head in 0.8% and 1.4% of scenes at the reproduce budget, 2026-12-22). The SD model
# is asked about the TV only, and the TV's turns are other centrelines: supervise the actors
# whose future stays within a lane change of where they are, as the TV's does.
SD_SIDEWAYS_MAX_M = 3.5

# With the sideways limit alone, LaneGCN-SD (city data, reproduce budget, 2026-12-25) gave one of
# its six heads to actors driving backwards along C*: it ended 16.6 m behind the TV, had mean
# probability 0.003 and was never the TV's min-FDE head. Of the other actors it supervised on
# 2,000 city val scenes, 1.06% end more than 1 m behind where they are, 340 of those 473 after a
# history standing still: the SUMO scenes, like Argoverse 1's, carry no recorded yaw, so a car
# that stands has the TV's heading and one waiting on the opposite lane counts as heading along
# C*. The TV itself did so in 4 of 2,000 scenes. Supervise the actors whose future does not
# run backwards. Trained again so (same budget and data, 500 city val scenes): the least-winning
# own head 0.0 -> 7.8%, MIED 9.39 -> 2.22 m, minADE 0.361 -> 0.356 m, top-1 rank 0.97 -> 1.11.
SD_BACKWARD_MAX_M = 1.0


def sd_config(config: str | LaneGCNConfig) -> LaneGCNConfig:
    """The config of a LaneGCN trained in the frame of C* (the SD twin): `config` with only
    the actors whose future stays along the frame, neither sideways (`SD_SIDEWAYS_MAX_M`) nor
    backwards (`SD_BACKWARD_MAX_M`), supervised."""
    return dataclasses.replace(
        get_config(config),
        supervise_sideways_max_m=SD_SIDEWAYS_MAX_M,
        supervise_backward_max_m=SD_BACKWARD_MAX_M,
    )


def get_config(config: str | LaneGCNConfig) -> LaneGCNConfig:
    if isinstance(config, LaneGCNConfig):
        return config
    if config not in CONFIGS:
        raise ValueError(f"unknown LaneGCN config {config!r}; choose from {', '.join(CONFIGS)}")
    return CONFIGS[config]


# ----------------------------------------------------------------------------------------------
# Building blocks (layers.py). PyTorch's default init: U(+-1/sqrt(fan_in)) for weights and biases.

_torch_kernel_init = nnx.initializers.variance_scaling(1.0 / 3.0, "fan_in", "uniform")


def _torch_bias_init(fan_in: int):
    bound = 1.0 / math.sqrt(fan_in)

    def init(key, shape, dtype=jnp.float32):
        return jax.random.uniform(key, shape, dtype, -bound, bound)

    return init


def _dense(n_in: int, n_out: int, bias: bool, rngs: nnx.Rngs) -> nnx.Linear:
    """PyTorch `nn.Linear`."""
    return nnx.Linear(
        n_in,
        n_out,
        use_bias=bias,
        kernel_init=_torch_kernel_init,
        bias_init=_torch_bias_init(n_in),
        rngs=rngs,
    )


def _norm(n: int, rngs: nnx.Rngs, axes=-1) -> nnx.LayerNorm:
    """GroupNorm(1, n): over the channels of a row, or over (length, channels) of a sequence."""
    return nnx.LayerNorm(n, epsilon=NORM_EPS, reduction_axes=axes, feature_axes=-1, rngs=rngs)


def _kernel(linear: nnx.Linear) -> jax.Array:
    return linear.kernel[...]


class LinearGN(nnx.Module):
    """LaneGCN's `Linear`: bias-free linear, GroupNorm(1), optional ReLU. (..., i) -> (..., o)."""

    def __init__(self, n_in: int, n_out: int, act: bool, rngs: nnx.Rngs):
        self.linear = _dense(n_in, n_out, False, rngs)
        self.norm = _norm(n_out, rngs)
        self.act = act

    def __call__(self, x):
        y = self.norm(self.linear(x))
        return jax.nn.relu(y) if self.act else y


class ConvGN(nnx.Module):
    """Bias-free 1-D conv with PyTorch's symmetric padding, GroupNorm(1) over (length, channels)
    per sequence, optional ReLU. (A, T, i) -> (A, T', o)."""

    def __init__(self, n_in, n_out, kernel: int, stride: int, act: bool, rngs: nnx.Rngs):
        pad = (kernel - 1) // 2
        # Explicit padding: flax's 'SAME' with stride 2 pads (0, 1), PyTorch pads (1, 1).
        self.conv = nnx.Conv(
            n_in,
            n_out,
            kernel_size=(kernel,),
            strides=(stride,),
            padding=[(pad, pad)],
            use_bias=False,
            kernel_init=_torch_kernel_init,
            rngs=rngs,
        )
        self.norm = _norm(n_out, rngs, axes=(-2, -1))
        self.act = act

    def __call__(self, x):
        y = self.norm(self.conv(x))
        return jax.nn.relu(y) if self.act else y


class Res1d(nnx.Module):
    """Residual 1-D conv block; a 1x1 conv + GN skip where stride or width changes."""

    def __init__(self, n_in: int, n_out: int, stride: int, rngs: nnx.Rngs):
        self.conv1 = ConvGN(n_in, n_out, 3, stride, True, rngs)
        self.conv2 = ConvGN(n_out, n_out, 3, 1, False, rngs)
        self.downsample = (
            ConvGN(n_in, n_out, 1, stride, False, rngs) if stride != 1 or n_in != n_out else None
        )

    def __call__(self, x):
        skip = x if self.downsample is None else self.downsample(x)
        return jax.nn.relu(self.conv2(self.conv1(x)) + skip)


class LinearRes(nnx.Module):
    """Two bias-free linears with GN and a residual (equal widths here). (..., n) -> (..., n)."""

    def __init__(self, n: int, rngs: nnx.Rngs):
        self.linear1 = _dense(n, n, False, rngs)
        self.linear2 = _dense(n, n, False, rngs)
        self.norm1 = _norm(n, rngs)
        self.norm2 = _norm(n, rngs)

    def __call__(self, x):
        h = jax.nn.relu(self.norm1(self.linear1(x)))
        return jax.nn.relu(self.norm2(self.linear2(h)) + x)


class DistMLP(nnx.Module):
    """Offset (..., 2) [m] -> (..., n): nn.Linear + ReLU + Linear(GN, ReLU)."""

    def __init__(self, n: int, rngs: nnx.Rngs):
        self.input = _dense(2, n, True, rngs)
        self.output = LinearGN(n, n, True, rngs)

    def __call__(self, offset):
        return self.output(jax.nn.relu(self.input(offset)))


def upsample_linear(x: jax.Array, length: int) -> jax.Array:
    """(A, T, C) -> (A, length, C), linear with half-pixel centres (PyTorch's
    `interpolate(mode='linear', align_corners=False)`; edges clamp)."""
    return jax.image.resize(x, (x.shape[0], length, x.shape[2]), "linear")


# ----------------------------------------------------------------------------------------------
# The networks (lanegcn.py).


class ActorNet(nnx.Module):
    """Actor histories (A, Th, 3) -> (A, n_actor): Res1d groups, an FPN, the last step."""

    def __init__(self, cfg: LaneGCNConfig, rngs: nnx.Rngs):
        self.num_groups, self.num_blocks = len(cfg.actor_channels), cfg.actor_blocks
        n_in = 3
        for g, n_out in enumerate(cfg.actor_channels):
            for b in range(cfg.actor_blocks):
                stride = 2 if g > 0 and b == 0 else 1
                setattr(self, f"group{g}_{b}", Res1d(n_in, n_out, stride, rngs))
                n_in = n_out
            setattr(self, f"lateral{g}", ConvGN(n_out, cfg.n_actor, 3, 1, False, rngs))
        self.output = Res1d(cfg.n_actor, cfg.n_actor, 1, rngs)

    def __call__(self, x):
        levels = []
        for g in range(self.num_groups):
            for b in range(self.num_blocks):
                x = getattr(self, f"group{g}_{b}")(x)
            levels.append(x)
        out = getattr(self, f"lateral{self.num_groups - 1}")(levels[-1])
        for g in range(self.num_groups - 2, -1, -1):
            lateral = getattr(self, f"lateral{g}")(levels[g])
            out = upsample_linear(out, lateral.shape[1]) + lateral
        return self.output(out)[:, -1]


class LaneConv(nnx.Module):
    """One residual LaneConv layer (MapNet's and M2M's `fuse`): (N, n) -> (N, n).

    t = W_ctr h + sum over relations r of Scatter_u(W_r h[v]);
    h' = ReLU(GN(W_ctr2 ReLU(GN(t))) + h).
    W_r is linear, so the senders of each (receiver, relation) are summed first and multiplied
    once: the dense first senders by a gather, the extra edges by one segment sum into the
    (receiver, relation) slots they reach (`_extra_sums`). The relations are then summed one at
    a time (a scan over r of an (N, n) x (n, n) product): an (N, R, n) operand for all of them
    at once was the largest temporary of inference, 280 MiB of the paper config's 500 at
    batch 32.
    """

    def __init__(self, n: int, relations: tuple[str, ...], rngs: nnx.Rngs):
        self.relations = relations
        self.ctr = _dense(n, n, False, rngs)
        for name in relations:
            setattr(self, name, _dense(n, n, False, rngs))
        self.norm = _norm(n, rngs)
        self.ctr2 = LinearGN(n, n, False, rngs)

    def __call__(self, h, graph: LaneGraph):
        num_nodes, n = h.shape
        # Empty slots read row N, out of range: the gathers fill it with zeros, cheaper than
        # masking and with no padded copy of h.
        first = jnp.where(graph.mask, graph.senders, num_nodes)  # (N, R)
        sums, slot_sum = _extra_sums(h, graph, len(self.relations))
        w_rel = jnp.stack([_kernel(getattr(self, r)) for r in self.relations])  # (R, n, n)

        def add_relation(t, xs):
            senders, extra, w = xs
            return t + (_rows(h, senders) + sums[extra]) @ w, None

        t, _ = jax.lax.scan(add_relation, self.ctr(h), (first.T, slot_sum.T, w_rel))
        return jax.nn.relu(self.ctr2(jax.nn.relu(self.norm(t))) + h)


def _rows(h, index):
    """h[index] with zeros where index is out of range (an empty slot's index N)."""
    return jnp.take(h, index, axis=0, mode="fill", fill_value=0)


def _extra_sums(h, graph: LaneGraph, num_rel: int) -> tuple[jax.Array, jax.Array]:
    """The extra edges' sender features summed per (receiver, relation) slot they reach:
    sums (X + 1, n), one row per distinct slot and a zero row last, and slot_sum (N, R) int32,
    the row of each slot (the zero row where no extra edge reaches it). Distinct slots are
    numbered by a sort of the X edges, so nothing of size N x R x n is formed."""
    num_nodes = h.shape[0]
    num_extra = graph.extra_mask.shape[0]
    if num_extra == 0:
        return jnp.zeros((1, h.shape[1]), h.dtype), jnp.zeros((num_nodes, num_rel), jnp.int32)
    senders = jnp.where(graph.extra_mask, graph.extra_senders, num_nodes)
    slot = graph.extra_receivers * num_rel + graph.extra_relations  # masked: zeros, harmless
    order = jnp.argsort(slot)
    sorted_slot = slot[order]
    starts = jnp.concatenate([jnp.ones(1, bool), sorted_slot[1:] != sorted_slot[:-1]])
    row = jnp.cumsum(starts, dtype=jnp.int32) - 1  # (X,) in sorted order
    sums = jax.ops.segment_sum(
        _rows(h, senders[order]), row, num_segments=num_extra + 1, indices_are_sorted=True
    )
    slot_sum = jnp.full(num_nodes * num_rel, num_extra, jnp.int32)
    slot_sum = slot_sum.at[jnp.where(starts, sorted_slot, num_nodes * num_rel)].set(
        row, mode="drop"
    )
    return sums, slot_sum.reshape(num_nodes, num_rel)


@struct.dataclass
class Pairs:
    """Distance pairs as flat lists: receiver (P,), sender (P,) int32, valid (P,); `wanted` ()
    is how many pairs were within the radius (more than P: the farthest were dropped)."""

    receiver: jax.Array
    sender: jax.Array
    valid: jax.Array
    wanted: jax.Array


def within_radius(receiver_xy, receiver_mask, sender_xy, sender_mask, radius_m: float):
    """(R, S) valid pairs within `radius_m` (inclusive) and their squared distances."""
    diff = receiver_xy[:, None, :] - sender_xy[None, :, :]
    dist2 = jnp.sum(diff * diff, axis=-1)
    return receiver_mask[:, None] & sender_mask[None, :] & (dist2 <= radius_m**2), dist2


def radius_pairs(
    receiver_xy, receiver_mask, sender_xy, sender_mask, radius_m: float, max_pairs: int
) -> Pairs:
    """The nearest (at most `max_pairs`) valid (receiver, sender) pairs within `radius_m`
    (inclusive, as the official `dist <= th`).

    receiver_xy (R, 2), receiver_mask (R,), sender_xy (S, 2), sender_mask (S,) -> `Pairs` with
    P = min(max_pairs, R * S), nearest first; when the budget covers every pair they are listed
    in (receiver, sender) order with no top-k. Pure JAX: the pairs follow the positions of
    whatever frame the scene is in.
    """
    num_senders = sender_xy.shape[0]
    ok, dist2 = within_radius(receiver_xy, receiver_mask, sender_xy, sender_mask, radius_m)
    wanted = jnp.sum(ok).astype(jnp.int32)
    if max_pairs >= ok.size:
        flat = jnp.arange(ok.size, dtype=jnp.int32)
        valid = ok.reshape(-1)
    else:
        score = jax.lax.stop_gradient(jnp.where(ok, -dist2, -jnp.inf)).reshape(-1)
        top, flat = jax.lax.top_k(score, max_pairs)
        valid = top > -jnp.inf
    flat = flat.astype(jnp.int32)
    return Pairs(flat // num_senders, flat % num_senders, valid, wanted)


def swap_within(pairs: Pairs, receiver_xy, sender_xy, radius_m: float) -> Pairs:
    """The reversed pairs (senders receive) that lie within a smaller `radius_m`: M2A's 6 m
    pairs from A2M's 7 m list (the nearest come first, so none is lost to the budget first)."""
    diff = receiver_xy[pairs.receiver] - sender_xy[pairs.sender]
    inside = jnp.sum(diff * diff, axis=-1) <= radius_m**2
    return Pairs(pairs.sender, pairs.receiver, pairs.valid & inside, pairs.wanted)


class Att(nnx.Module):
    """Distance-gated message passing with sum aggregation (`Att`; not softmax attention).

    x (R, n_agt) receivers at x_xy (R, 2); ctx (S, n_ctx) senders at ctx_xy (S, 2); pairs (P,).
    Per pair m_ij = W_b ReLU(GN(W [DistMLP(c_i - c_j), q_i, y_j])). Two exact rewrites keep the
    per-pair work to two (n, n) products: W is split into its three column blocks (q_i and y_j
    are transformed once per node, then gathered), and the bias-free W_b is applied after the sum.
    """

    def __init__(self, n_agt: int, n_ctx: int, rngs: nnx.Rngs):
        self.dist = DistMLP(n_ctx, rngs)
        self.query = LinearGN(n_agt, n_ctx, True, rngs)
        self.ctx = LinearGN(3 * n_ctx, n_agt, True, rngs)
        self.ctx_out = _dense(n_agt, n_agt, False, rngs)
        self.agt = _dense(n_agt, n_agt, False, rngs)
        self.norm = _norm(n_agt, rngs)
        self.linear = LinearGN(n_agt, n_agt, False, rngs)

    def __call__(self, x, x_xy, ctx, ctx_xy, pairs: Pairs):
        n_ctx = ctx.shape[-1]
        w = _kernel(self.ctx.linear)
        w_dist, w_query, w_ctx = w[:n_ctx], w[n_ctx : 2 * n_ctx], w[2 * n_ctx :]
        offset = x_xy[pairs.receiver] - ctx_xy[pairs.sender]  # (P, 2)
        z = self.dist(offset) @ w_dist
        z = z + (self.query(x) @ w_query)[pairs.receiver] + (ctx @ w_ctx)[pairs.sender]
        z = jnp.where(pairs.valid[:, None], jax.nn.relu(self.ctx.norm(z)), 0.0)  # GN per pair
        message = jax.ops.segment_sum(z, pairs.receiver, num_segments=x.shape[0])
        y = self.agt(x) + self.ctx_out(message)
        return jax.nn.relu(self.linear(jax.nn.relu(self.norm(y))) + x)


class AttDest(nnx.Module):
    """Mode features from each mode's endpoint: (A, n), ctr (A, 2), dest (A, K, 2) -> (A, K, n)."""

    def __init__(self, n: int, rngs: nnx.Rngs):
        self.dist = DistMLP(n, rngs)
        self.agt = LinearGN(2 * n, n, True, rngs)

    def __call__(self, x, ctr, dest):
        d = self.dist(ctr[:, None, :] - dest)
        x = jnp.broadcast_to(x[:, None, :], d.shape[:-1] + x.shape[-1:])
        return self.agt(jnp.concatenate([d, x], axis=-1))


class PredNet(nnx.Module):
    """K regression heads and AttDest scoring: (A, n), ctr (A, 2), heading (A,) -> reg
    (A, K, Tf, 2) positions in the scene's frame (the actor's centre added), cls (A, K) raw
    scores. With `output_frame="actor"` the heads' offsets are rotated by each actor's heading
    first. The endpoints fed to AttDest are detached, as in the official code."""

    def __init__(self, cfg: LaneGCNConfig, rngs: nnx.Rngs):
        n = cfg.n_actor
        self.num_modes, self.num_future = cfg.num_modes, cfg.num_future
        self.actor_frame = cfg.output_frame == "actor"
        for k in range(cfg.num_modes):
            setattr(self, f"head{k}", LinearRes(n, rngs))
            setattr(self, f"head{k}_out", _dense(n, 2 * cfg.num_future, True, rngs))
        self.att_dest = AttDest(n, rngs)
        self.cls = LinearRes(n, rngs)
        self.cls_out = _dense(n, 1, True, rngs)

    def __call__(self, x, ctr, heading):
        reg = jnp.stack(
            [
                getattr(self, f"head{k}_out")(getattr(self, f"head{k}")(x))
                for k in range(self.num_modes)
            ],
            axis=1,
        )
        reg = reg.reshape(x.shape[0], self.num_modes, self.num_future, 2)
        if self.actor_frame:
            c, s = jnp.cos(heading)[:, None, None], jnp.sin(heading)[:, None, None]
            x_, y_ = reg[..., 0], reg[..., 1]
            reg = jnp.stack([c * x_ - s * y_, s * x_ + c * y_], -1)
        reg = reg + ctr[:, None, None, :]
        mode_features = self.att_dest(x, ctr, jax.lax.stop_gradient(reg[:, :, -1]))
        cls = self.cls_out(self.cls(mode_features))[..., 0]
        return reg, cls


# ----------------------------------------------------------------------------------------------
# Features (frame-agnostic, JAX) and the whole network.


@struct.dataclass
class Features:
    """LaneGCN's inputs for one scene, in the scene's frame.

    actor_feats (A, Th, 3): displacement to the previous step and a validity flag over the last
      contiguous run of valid steps ending at the current step (zeros elsewhere);
    actor_ctrs (A, 2): current positions; actor_heading (A,): current headings [rad], zero
      where absent; actor_mask (A,): present at the current step;
    node_ctrs (N, 2), node_feats (N, 2): segment midpoints and vectors; node_mask (N,);
    node_meta (N, 4): LaneGCN's turn / control / intersection flags, zeros (not in a Scene).
    """

    actor_feats: jax.Array
    actor_ctrs: jax.Array
    actor_heading: jax.Array
    actor_mask: jax.Array
    node_ctrs: jax.Array
    node_feats: jax.Array
    node_mask: jax.Array
    node_meta: jax.Array


def model_view(scene: Scene, graph: LaneGraph, max_agents: int | None) -> Scene:
    """The part of a scene the model reads: the pieces the graph was built over
    (`graph.lane_index`) and the first `max_agents` agents (None: all). Any frame."""
    keep = graph.lane_keep.astype(bool)
    index = graph.lane_index
    scene = scene.replace(
        lane_xy=scene.lane_xy[index],
        lane_point_mask=scene.lane_point_mask[index] & keep[:, None],
        lane_mask=scene.lane_mask[index] & keep,
    )
    if max_agents is None or max_agents >= scene.agent_mask.shape[0]:
        return scene
    a = slice(0, max_agents)
    return scene.replace(
        agent_xy=scene.agent_xy[a],
        agent_heading=scene.agent_heading[a],
        agent_velocity=scene.agent_velocity[a],
        agent_type=scene.agent_type[a],
        agent_valid=scene.agent_valid[a],
        agent_mask=scene.agent_mask[a],
        future_xy=scene.future_xy[a],
        future_valid=scene.future_valid[a],
    )


def featurize(scene: Scene) -> Features:
    """`Features` of one scene (no batch axis), from its positions in whatever frame it is in."""
    xy, valid = scene.agent_xy, scene.agent_valid.astype(bool)
    # The last contiguous run ending at the current step (earlier steps before a gap are dropped).
    run = jnp.flip(jnp.cumprod(jnp.flip(valid, -1).astype(jnp.int32), -1), -1).astype(bool)
    actor_mask = scene.agent_mask.astype(bool) & valid[:, -1]
    run = run & actor_mask[:, None]
    pos = jnp.where(run[..., None], xy, 0.0)
    step = jnp.where((run[:, 1:] & run[:, :-1])[..., None], pos[:, 1:] - pos[:, :-1], 0.0)
    step = jnp.concatenate([jnp.zeros_like(step[:, :1]), step], axis=1)
    actor_feats = jnp.concatenate([step, run[..., None].astype(xy.dtype)], axis=-1)
    actor_ctrs = jnp.where(actor_mask[:, None], xy[:, -1], 0.0)

    ctr, vec, node_valid = node_geometry(scene.lane_xy, scene.lane_point_mask.astype(bool))
    node_valid = node_valid & scene.lane_mask.astype(bool)[:, None]
    node_valid = node_valid.reshape(-1)
    ctr = jnp.where(node_valid[:, None], ctr.reshape(-1, 2), 0.0)
    vec = jnp.where(node_valid[:, None], vec.reshape(-1, 2), 0.0)
    return Features(
        actor_feats=actor_feats,
        actor_ctrs=actor_ctrs,
        actor_heading=jnp.where(actor_mask, scene.agent_heading[:, -1], 0.0),
        actor_mask=actor_mask,
        node_ctrs=ctr,
        node_feats=vec,
        node_mask=node_valid,
        node_meta=jnp.zeros(ctr.shape[:1] + (NODE_META,), ctr.dtype),
    )


class LaneGCN(nnx.Module):
    """The whole network on one scene: `Features`, `LaneGraph` -> reg (A', K, Tf, 2), cls (A', K)
    for the first `num_actors_out` actors (None: all), and the number of distance pairs beyond
    the budgets (0 unless a scene is denser than the budgets allow)."""

    def __init__(self, cfg: LaneGCNConfig, rngs: nnx.Rngs):
        self.cfg = cfg
        n_map, n_actor = cfg.n_map, cfg.n_actor
        relations = _relations(cfg)
        self.actor_net = ActorNet(cfg, rngs)
        # MapNet: node embedding from centres plus one from segment vectors, then LaneConv.
        self.map_input = _dense(2, n_map, True, rngs)
        self.map_input_out = LinearGN(n_map, n_map, False, rngs)
        self.map_seg = _dense(2, n_map, True, rngs)
        self.map_seg_out = LinearGN(n_map, n_map, False, rngs)
        for i in range(cfg.map_layers):
            setattr(self, f"map_fuse{i}", LaneConv(n_map, relations, rngs))
        self.a2m_meta = LinearGN(n_map + NODE_META, n_map, True, rngs)
        for i in range(cfg.fusion_layers):
            setattr(self, f"a2m_att{i}", Att(n_map, n_actor, rngs))
        for i in range(cfg.m2m_layers):
            setattr(self, f"m2m_fuse{i}", LaneConv(n_map, relations, rngs))
        for i in range(cfg.fusion_layers):
            setattr(self, f"m2a_att{i}", Att(n_actor, n_map, rngs))
        for i in range(cfg.fusion_layers):
            setattr(self, f"a2a_att{i}", Att(n_actor, n_actor, rngs))
        self.pred_net = PredNet(cfg, rngs)

    def __call__(self, feats: Features, graph: LaneGraph, num_actors_out: int | None = None):
        cfg = self.cfg
        a_xy, a_mask = feats.actor_ctrs, feats.actor_mask
        # Pairs are found once: positions do not change between layers. M2A's 6 m pairs are a
        # subset of A2M's 7 m pairs, so one (node, actor) list serves both.
        num_actors = a_mask.shape[0]
        map_budget = cfg.map_pairs_per_actor * num_actors
        a2m = radius_pairs(
            feats.node_ctrs, feats.node_mask, a_xy, a_mask, map_radius_m(cfg), map_budget
        )
        actor_budget = cfg.actor_pairs_per_actor * num_actors
        a2a = radius_pairs(a_xy, a_mask, a_xy, a_mask, cfg.actor2actor_dist_m, actor_budget)
        reg, cls = self.forward(feats, graph, a2m, a2a, num_actors_out)
        dropped = sum(jnp.maximum(q.wanted - q.valid.shape[0], 0) for q in (a2m, a2a))
        return reg, cls, dropped

    def forward(self, feats: Features, graph: LaneGraph, a2m: Pairs, a2a: Pairs,
                num_actors_out: int | None = None):  # fmt: skip
        """The network over given distance pairs: (node, actor) within `map_radius_m` and
        (actor, actor) within actor2actor_dist_m. Any set of nodes and actors, one scene's or a
        whole batch's as one graph (`lanegcn_flat`)."""
        cfg = self.cfg
        actors = self.actor_net(feats.actor_feats)
        a_xy, n_xy = feats.actor_ctrs, feats.node_ctrs

        nodes = self.map_input_out(jax.nn.relu(self.map_input(n_xy)))
        nodes = nodes + self.map_seg_out(jax.nn.relu(self.map_seg(feats.node_feats)))
        nodes = jax.nn.relu(nodes)
        for i in range(cfg.map_layers):
            nodes = getattr(self, f"map_fuse{i}")(nodes, graph)

        nodes = self.a2m_meta(jnp.concatenate([nodes, feats.node_meta], axis=-1))
        for i in range(cfg.fusion_layers):
            nodes = getattr(self, f"a2m_att{i}")(nodes, n_xy, actors, a_xy, a2m)
        for i in range(cfg.m2m_layers):
            nodes = getattr(self, f"m2m_fuse{i}")(nodes, graph)

        m2a = swap_within(a2m, n_xy, a_xy, cfg.map2actor_dist_m)
        for i in range(cfg.fusion_layers):
            actors = getattr(self, f"m2a_att{i}")(actors, a_xy, nodes, n_xy, m2a)
        for i in range(cfg.fusion_layers):
            actors = getattr(self, f"a2a_att{i}")(actors, a_xy, actors, a_xy, a2a)

        a_heading = feats.actor_heading
        if num_actors_out is not None:
            actors, a_xy = actors[:num_actors_out], a_xy[:num_actors_out]
            a_heading = a_heading[:num_actors_out]
        return self.pred_net(actors, a_xy, a_heading)


def map_radius_m(cfg: LaneGCNConfig) -> float:
    """The radius of the one (node, actor) pair list A2M and M2A share."""
    return max(cfg.actor2map_dist_m, cfg.map2actor_dist_m)


def _relations(cfg: LaneGCNConfig) -> tuple[str, ...]:
    return relation_names(cfg.num_scales)


def check_graph(graph: LaneGraph, limits: GraphLimits) -> None:
    """Static shape check: the graph was built for this model's SceneConfig and config."""
    want = (limits.num_nodes, len(limits.names))
    if graph.senders.shape[-2:] != want or graph.extra_mask.shape[-1] < limits.num_extra:
        raise ValueError(
            f"lane graph has senders {graph.senders.shape} and {graph.extra_mask.shape[-1]} extra "
            f"slots, the model expects {want} and at least {limits.num_extra}: build it with "
            "this model's graph_fn (same SceneConfig and LaneGCNConfig)"
        )


# ----------------------------------------------------------------------------------------------
# Loss (PredLoss / Loss).


def _smooth_l1(x):
    ax = jnp.abs(x)
    return jnp.where(ax < 1.0, 0.5 * x * x, ax - 0.5)  # beta = 1


def future_offset(future_xy, future_valid, agent_xy_now):
    """Per agent, (its position at its last valid future step - its position now) (A, 2) in
    the scene's frame; 0 without a valid future step. future_xy (A, Tf, 2), future_valid
    (A, Tf), agent_xy_now (A, 2)."""
    steps = jnp.arange(future_valid.shape[-1])
    last = jnp.max(jnp.where(future_valid, steps, -1), axis=-1)
    end = jnp.take_along_axis(future_xy, jnp.maximum(last, 0)[:, None, None], axis=-2)[:, 0]
    return jnp.where((last >= 0)[:, None], end - agent_xy_now, 0.0)


def sideways_move(future_xy, future_valid, agent_xy_now):
    """Per agent, |y at its last valid future step - y now| in the scene's frame."""
    return jnp.abs(future_offset(future_xy, future_valid, agent_xy_now)[:, 1])


def backward_move(future_xy, future_valid, agent_xy_now):
    """Per agent, how far its last valid future step lies behind where it is now along the scene's
    x axis, x now - x then (negative: ahead; `future_offset`)."""
    return -future_offset(future_xy, future_valid, agent_xy_now)[:, 0]


def lanegcn_loss_terms(
    reg, cls, gt, has, actor_mask, cfg: LaneGCNConfig, segments=None, num_segments: int = 0
) -> dict[str, jax.Array]:
    """The official loss's sums and counts for one scene.

    reg (A, K, Tf, 2), cls (A, K), gt (A, Tf, 2), has (A, Tf), actor_mask (A,). Every actor with a
    valid future step after the first is supervised (the official code trains on all actors):
    the mode k* with the smallest error at the actor's last valid step gets the smooth-L1
    regression; where that error is below `cls_threshold_m`, each mode more than `cls_ignore_m`
    worse is pushed `margin` below k*'s score by a hinge (`cls_loss="cross_entropy"`: the
    cross-entropy towards k* of every supervised actor instead). Returns cls_sum, cls_count
    (active hinges, or supervised actors), reg_sum, reg_count (valid actor steps); with
    `segments` (A,) int, the scene of each actor of a batch flattened into one list
    (`lanegcn_flat`), each as (num_segments,) per-scene sums.
    """

    def total(per_actor):
        if segments is None:
            return jnp.sum(per_actor)
        return jax.ops.segment_sum(per_actor, segments, num_segments=num_segments)

    num_future = has.shape[-1]
    has = has.astype(bool) & actor_mask.astype(bool)[:, None]
    last = has + 0.1 * jnp.arange(num_future) / num_future
    last_idx = jnp.argmax(last, axis=-1)
    actor_ok = jnp.max(last, axis=-1) > 1.0  # as official: a future valid only at t=0 is dropped
    end = jnp.take_along_axis(reg, last_idx[:, None, None, None], axis=2)[:, :, 0]  # (A, K, 2)
    gt_end = jnp.take_along_axis(gt, last_idx[:, None, None], axis=1)  # (A, 1, 2)
    dist = jnp.sqrt(jnp.sum((end - gt_end) ** 2, axis=-1) + 1e-12)  # (A, K); eps: finite grads
    best = jnp.argmin(dist, axis=-1)
    best_dist = jnp.min(dist, axis=-1)

    if cfg.cls_loss == "cross_entropy":
        log_p = jax.nn.log_softmax(cls, axis=-1)
        nll = -jnp.take_along_axis(log_p, best[:, None], axis=1)[:, 0]
        cls_sum = total(jnp.where(actor_ok, nll, 0.0))
        cls_count = total(actor_ok.astype(reg.dtype))
    else:
        margin = jnp.take_along_axis(cls, best[:, None], axis=1) - cls
        considered = (
            actor_ok[:, None]
            & (best_dist < cfg.cls_threshold_m)[:, None]
            & (dist - best_dist[:, None] > cfg.cls_ignore_m)
        )
        active = considered & (margin < cfg.margin)
        cls_sum = total(jnp.sum(jnp.where(active, cfg.margin - margin, 0.0), axis=-1))
        cls_count = total(jnp.sum(active, axis=-1).astype(reg.dtype))

    best_reg = jnp.take_along_axis(reg, best[:, None, None, None], axis=1)[:, 0]  # (A, Tf, 2)
    steps = has & actor_ok[:, None]
    reg_error = jnp.where(steps[..., None], _smooth_l1(best_reg - gt), 0.0)
    return {
        "cls_sum": cls_sum,
        "cls_count": cls_count,
        "reg_sum": total(jnp.sum(reg_error, axis=(-2, -1))),
        "reg_count": total(jnp.sum(steps, axis=-1).astype(reg.dtype)),
    }


def pooled_loss(terms: dict[str, jax.Array], cfg: LaneGCNConfig) -> jax.Array:
    """L = cls_coef * cls_sum / cls_count + reg_coef * reg_sum / reg_count.

    On one scene's terms this is the per-scene loss; on terms with a batch axis (vmapped `loss`
    diagnostics) the sums and counts are pooled over the batch first, which is the official
    normalisation (over all actors of the batch).
    """
    sums = {k: jnp.sum(terms[k]) for k in ("cls_sum", "cls_count", "reg_sum", "reg_count")}
    return scene_loss(sums, 0, cfg)[0]


def tv_prediction(reg, cls) -> Prediction:
    """The TVs' modes (..., K, Tf, 2) and scores (..., K) as a `Prediction` (softmax weights)."""
    return Prediction(
        trajectories=reg, probabilities=jax.nn.softmax(cls), mode_mask=jnp.ones(cls.shape, bool)
    )


def supervised_actors(cfg: LaneGCNConfig, feats: Features, is_tv, future_xy, future_valid):
    """Which actors the loss trains on (`supervise_*` of the config); `is_tv` marks the TVs,
    future_xy (A, Tf, 2) / future_valid (A, Tf) are the actors' futures. Per actor, so it serves
    one scene or a batch's actors flattened into one list."""
    supervised = feats.actor_mask
    if not cfg.supervise_all_actors:
        supervised = supervised & is_tv
    if cfg.supervise_heading_max_rad is not None:
        along = jnp.cos(feats.actor_heading) >= math.cos(cfg.supervise_heading_max_rad)
        supervised = supervised & (along | is_tv)
    if cfg.supervise_sideways_max_m is not None:
        move = sideways_move(future_xy, future_valid, feats.actor_ctrs)
        supervised = supervised & ((move <= cfg.supervise_sideways_max_m) | is_tv)
    if cfg.supervise_backward_max_m is not None:
        back = backward_move(future_xy, future_valid, feats.actor_ctrs)
        supervised = supervised & ((back <= cfg.supervise_backward_max_m) | is_tv)
    return supervised


def scene_loss(terms: dict[str, jax.Array], dropped, cfg: LaneGCNConfig):
    """(loss, diagnostics) of a scene from its `lanegcn_loss_terms`; elementwise, so per-scene
    terms of a batch, (B,) each, give (B,) losses and diagnostics."""
    cls_loss = terms["cls_sum"] / (terms["cls_count"] + 1e-10)
    reg_loss = terms["reg_sum"] / (terms["reg_count"] + 1e-10)
    total = cfg.cls_coef * cls_loss + cfg.reg_coef * reg_loss
    diagnostics = dict(terms)
    diagnostics["loss"] = total
    diagnostics["cls_loss"] = cls_loss
    diagnostics["reg_loss"] = reg_loss
    diagnostics["pairs_dropped"] = jnp.asarray(dropped).astype(total.dtype)
    return total, diagnostics


# ----------------------------------------------------------------------------------------------
# The `Model`.


def lanegcn_model(
    config: str | LaneGCNConfig = "paper",
    scene_config: SceneConfig = SceneConfig(),
) -> Model:
    """LaneGCN as a `Model` (pure functions over one scene; vmap for batches).

    init(rng, scene, graph) -> params (nested dict of arrays).
    apply(params, scene, graph) -> `Prediction`: the TV's K trajectories (K, Tf, 2) in the
      scene's frame in head order, probabilities = softmax of the scores, all modes valid
      (uncalibrated: `calibrate_probabilities`, `sdwrap.calibration`). The official PredNet
      sorts the modes by score; every metric here takes the most probable mode by argmax, and
      head order lets `benchmarks/modes.py` show which heads ever win.
    loss(params, scene, graph, rng) -> (per-scene loss, diagnostics): the official loss on every
      actor with a known future (`supervise_all_actors`), against `scene.future_xy` in the
      scene's frame. Diagnostics: loss, cls_loss, reg_loss, the sums and counts behind them
      (`pooled_loss` on vmapped diagnostics gives the official normalisation over the whole
      batch) and pairs_dropped (0 unless a scene overflows the pair budgets). `rng` is unused:
      LaneGCN has no dropout.
    graph_fn(numpy scene) -> `LaneGraph`, padded to the budgets of `graph_limits(scene_config)`.
    """
    # The flat batch path builds on this module's layers and features.
    from sdwrap.models import lanegcn_flat

    cfg = get_config(config)
    limits = graph_limits(
        scene_config, cfg.num_scales, cfg.extra_edges_per_node, cfg.cross_dist_m, cfg.max_lanes
    )

    # Its structure is built on first use, so that making a Model is free.
    bridge = functional(lambda rngs: LaneGCN(cfg, rngs=rngs))
    bind = bridge.bind

    def init(rng, scene, graph):
        del scene, graph  # the parameter shapes depend on the config only
        return bridge.init(rng)

    def apply(params, scene, graph) -> Prediction:
        check_graph(graph, limits)
        scene = model_view(scene, graph, cfg.max_agents)
        reg, cls, _ = bind(params)(featurize(scene), graph, 1)
        return tv_prediction(reg[0], cls[0])

    def check_future(scene):
        if scene.future_xy.shape[-2] != cfg.num_future:
            raise ValueError(
                f"scene has {scene.future_xy.shape[-2]} future steps, "
                f"LaneGCNConfig.num_future={cfg.num_future}"
            )

    def loss(params, scene, graph, rng):
        del rng
        check_future(scene)
        check_graph(graph, limits)
        scene = model_view(scene, graph, cfg.max_agents)
        feats = featurize(scene)
        reg, cls, dropped = bind(params)(feats, graph)
        is_tv = jnp.arange(feats.actor_mask.shape[0]) == 0
        supervised = supervised_actors(cfg, feats, is_tv, scene.future_xy, scene.future_valid)
        terms = lanegcn_loss_terms(reg, cls, scene.future_xy, scene.future_valid, supervised, cfg)
        return scene_loss(terms, dropped, cfg)

    def graph_fn(scene):
        return lanegcn_graph(scene, limits)

    def features(scenes, graphs):
        check_graph(graphs, limits)
        views = jax.vmap(model_view, in_axes=(0, 0, None))(scenes, graphs, cfg.max_agents)
        return jax.vmap(featurize)(views), views

    @jax.jit
    def _counts(scenes, graphs):
        return lanegcn_flat.counts(features(scenes, graphs)[0], graphs, cfg)

    levels = lanegcn_flat.SizeLevels()

    def batch_sizes(scenes, graphs):
        """Host side, per batch: the `FlatSizes` of its flat lists, or None where a scene
        overflows its own pair budget (the batch then runs scene by scene). Always enough for
        the batch, and few distinct ones in a run (`SizeLevels`)."""
        totals, fits = jax.device_get(_counts(scenes, graphs))
        if not fits:
            return None
        batch, num_actors = scenes.agent_mask.shape[:2]
        if cfg.max_agents is not None:
            num_actors = min(num_actors, cfg.max_agents)
        num_extra = graphs.extra_mask.shape[-1]
        round_up = functools.partial(lanegcn_flat.bucketed_sizes, cfg=cfg, batch=batch,
                                     num_nodes=limits.num_nodes, num_actors=num_actors,
                                     num_extra=num_extra)  # fmt: skip
        return levels.choose((batch, num_actors, num_extra), totals, round_up)

    def batch_loss(params, scenes, graphs, rngs, sizes=None):
        if sizes is None:
            return jax.vmap(loss, in_axes=(None, 0, 0, 0))(params, scenes, graphs, rngs)
        check_future(scenes)
        feats, views = features(scenes, graphs)
        batch, num_actors = feats.actor_mask.shape
        flat = lanegcn_flat.flatten(feats, graphs, sizes, cfg)
        reg, cls = bind(params).forward(flat.feats, flat.graph, flat.a2m, flat.a2a)
        position = flat.actors.position
        future_xy = lanegcn_flat.take_rows(views.future_xy, position)
        future_valid = lanegcn_flat.take_rows(views.future_valid, position)
        is_tv = flat.actors.valid & (position % num_actors == 0)
        supervised = supervised_actors(cfg, flat.feats, is_tv, future_xy, future_valid)
        terms = lanegcn_loss_terms(
            reg, cls, future_xy, future_valid, supervised, cfg,
            segments=position // num_actors, num_segments=batch,
        )  # fmt: skip
        return scene_loss(terms, jnp.zeros(batch), cfg)

    def batch_apply(params, scenes, graphs, sizes=None) -> Prediction:
        if sizes is None:
            return jax.vmap(apply, in_axes=(None, 0, 0))(params, scenes, graphs)
        feats, _ = features(scenes, graphs)
        batch, num_actors = feats.actor_mask.shape
        flat = lanegcn_flat.flatten(feats, graphs, sizes, cfg)
        reg, cls = bind(params).forward(flat.feats, flat.graph, flat.a2m, flat.a2a)
        tv = flat.actors.index[jnp.arange(batch) * num_actors]
        return tv_prediction(reg[tv], cls[tv])

    return Model(
        name="lanegcn",
        init=init,
        apply=apply,
        loss=loss,
        graph_fn=graph_fn,
        pool_loss=lambda terms: pooled_loss(terms, cfg),
        batch_sizes=batch_sizes,
        batch_loss=batch_loss,
        batch_apply=batch_apply,
        # The max-margin term leaves scores only `margin` apart: a softmax over them is not a
        # likelihood.
        calibrate_probabilities=True,
        scores_nearest_mode=True,  # the hinge and the cross-entropy both score the best mode
        config=cfg,
    )


__all__ = [
    "CONFIGS",
    "Features",
    "LaneGCN",
    "LaneGCNConfig",
    "check_graph",
    "featurize",
    "get_config",
    "lanegcn_loss_terms",
    "lanegcn_model",
    "model_view",
    "radius_pairs",
    "pooled_loss",
    "upsample_linear",
]
