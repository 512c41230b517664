"""LaneGCN (`sdwrap.models.lanegcn`, `sdwrap.models.lanegcn_graph`): parameter count, lane-graph
topology on hand-built roads, the featurizer, the loss against a loop reference, and the model
under jit and vmap on real scenes, in Cartesian and Frenet frames, with padding, and overfitting.

The hand-built road (TV on `a`, heading +x; `l` is the left neighbour lane of `a` and `b`):

    l:  ==================================================>          y = 3.5
    a:  ---------------------------->o----- b ------------>          y = 0
                                      \\
                                       c (bends left)

Lane pieces hold 11 points at 2 m (10 nodes of 2 m); node id = piece * 10 + index in piece.
"""

from __future__ import annotations

import dataclasses
import itertools
import math

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from flax import nnx
from roads import NUM_FUTURE, NUM_HISTORY, arc, graph, lane_area, line, then_straight

from sdwrap.centrelines import find_centrelines
from sdwrap.frenet import scene_to_frenet
from sdwrap.models import lanegcn as lg
from sdwrap.models.lanegcn_graph import (
    GraphLimits,
    LaneGraph,
    crop_lanes,
    extra_bucket,
    graph_counts,
    graph_limits,
    lanegcn_graph,
    nearest_pieces,
    relation_pairs,
)
from sdwrap.models.nnx_functional import parameter_count
from sdwrap.scene import AgentType, Scenario, SceneConfig, build_scene, stack_scenes
from sdwrap.training.data import stack_graphs

SCENE = SceneConfig(max_agents=8, max_lanes=32, crop_radius_m=80.0)
TINY = lg.get_config("tiny")


# ----------------------------------------------------------------------------------------------
# Hand-built scenes.


def fork_lanes(with_left: bool = True):
    a = line((-60.0, 0.0), (0.0, 0.0))
    b = line((0.0, 0.0), (60.0, 0.0))
    c = arc((0.0, 0.0), 0.0, 25.0, math.pi / 2)
    lanes = graph(a=(a, ("b", "c")), b=(b, ()), c=(c, ("c2",)), c2=(then_straight(c, 30.0), ()))
    if with_left:
        lanes = dict(lanes)
        lanes["l"] = dataclasses.replace(
            graph(l=(line((-60.0, 3.5), (60.0, 3.5)), ()))["l"], right_neighbour="a"
        )
        for name in ("a", "b"):
            lanes[name] = dataclasses.replace(lanes[name], left_neighbour="l")
    return lanes


def track(start, velocity, steps=NUM_HISTORY + NUM_FUTURE):
    """(T, 2) constant-velocity track passing `start` at the current step."""
    t = (np.arange(steps) - (NUM_HISTORY - 1)) * 0.1
    return np.asarray(start, float) + t[:, None] * np.asarray(velocity, float)


def fork_scenario(shift_m: float = 0.0) -> Scenario:
    """TV on lane a, one car ahead on b, one on the left lane (with a gap in its history)."""
    lanes = fork_lanes()
    tracks = np.stack(
        [
            track((0.0, 0.0), (10.0 + shift_m, 0.0)),
            track((15.0, 0.2), (8.0, 0.0)),
            track((-5.0, 3.5), (12.0, 0.0)),
        ]
    )
    valid = np.ones(tracks.shape[:2], bool)
    valid[2, 3:6] = False  # a gap: only the run after it counts
    return Scenario(
        scenario_id="fork",
        tracks_xy=tracks,
        tracks_valid=valid,
        agent_types=np.full(3, int(AgentType.VEHICLE)),
        tv_index=0,
        lanes=lanes,
        drivable_area=lane_area(lanes),
        num_history=NUM_HISTORY,
    )


@pytest.fixture(scope="module")
def model():
    return lg.lanegcn_model("tiny", SCENE)


@pytest.fixture(scope="module")
def scenes():
    return [build_scene(fork_scenario(shift), SCENE) for shift in (0.0, 2.0)]


@pytest.fixture(scope="module")
def batched(model):
    """jit(vmap) of apply and of value_and_grad of the mean loss, shared by the tests."""
    apply = jax.jit(jax.vmap(model.apply, in_axes=(None, 0, 0)))

    def mean_loss(params, scenes, graphs):
        losses, aux = jax.vmap(model.loss, in_axes=(None, 0, 0, None))(
            params, scenes, graphs, jax.random.key(0)
        )
        return jnp.mean(losses), aux

    return apply, jax.jit(jax.value_and_grad(mean_loss, has_aux=True))


def chain_scene(scenario, config=SCENE):
    return build_scene(scenario, config)


# ----------------------------------------------------------------------------------------------
# Parameter counts and building blocks.


def test_paper_config_has_the_official_3701161_parameters():
    model = lg.lanegcn_model("paper", SceneConfig())
    params = jax.eval_shape(lambda: model.init(jax.random.key(0), None, None))
    assert parameter_count(params) == 3_701_161
    # The per-module counts of ../shared/specs/models.md section 1.12.
    count = {k: parameter_count(v) for k, v in params.items()}
    assert count["actor_net"] == 422_720
    mapnet = sum(count[k] for k in count if k.startswith(("map_input", "map_seg", "map_fuse")))
    assert mapnet == 1_084_672
    assert count["a2m_meta"] + count["a2m_att0"] + count["a2m_att1"] == 282_624
    assert sum(count[f"m2m_fuse{i}"] for i in range(4)) == 1_050_624
    assert count["m2a_att0"] + count["m2a_att1"] == 265_472
    assert count["pred_net"] == 329_577
    small = lg.lanegcn_model("small", SceneConfig())
    small_params = jax.eval_shape(lambda: small.init(jax.random.key(0), None, None))
    assert parameter_count(small_params) < 200_000


@pytest.mark.parametrize("num_extra", [40, 0])
def test_lane_conv_sums_every_edge_through_its_relations_weights(num_extra):
    """LaneConv against its definition edge by edge (the official `index_add_` of
    W_r h[v] into u): t = W_ctr h + sum over edges (u, v, r) of W_r h[v], on a random graph
    whose receivers have several senders per relation (the extra edges), and on one without
    extra edges."""
    rng = np.random.default_rng(0)
    num_nodes, n, relations = 30, 8, ("pre0", "suc0", "left", "right")
    conv = lg.LaneConv(n, relations, nnx.Rngs(0))
    h = rng.normal(size=(num_nodes, n)).astype(np.float32)
    senders = rng.integers(0, num_nodes, (num_nodes, len(relations))).astype(np.int32)
    mask = rng.random((num_nodes, len(relations))) < 0.7
    extra = [rng.integers(0, m, num_extra).astype(np.int32) for m in (num_nodes, num_nodes, 4)]
    extra_mask = rng.random(num_extra) < 0.8
    lane = np.zeros(1, np.int32)
    graph = LaneGraph(senders, mask, *extra, extra_mask, lane, lane > 0)
    t = h @ np.asarray(conv.ctr.kernel[...])
    edges = [(u, senders[u, r], r) for u in range(num_nodes) for r in range(4) if mask[u, r]]
    edges += [(u, v, r) for u, v, r, m in zip(*extra, extra_mask, strict=True) if m]
    for u, v, r in edges:
        t[u] += h[v] @ np.asarray(getattr(conv, relations[r]).kernel[...])
    want = jax.nn.relu(conv.ctr2(jax.nn.relu(conv.norm(jnp.asarray(t)))) + h)
    np.testing.assert_allclose(conv(jnp.asarray(h), graph), want, rtol=1e-5, atol=1e-5)


def test_upsampling_is_pytorch_linear_with_align_corners_false():
    x = jax.random.normal(jax.random.key(0), (2, 5, 3))
    prev = jnp.concatenate([x[:, :1], x[:, :-1]], 1)
    nxt = jnp.concatenate([x[:, 1:], x[:, -1:]], 1)
    expected = jnp.stack([0.75 * x + 0.25 * prev, 0.75 * x + 0.25 * nxt], 2).reshape(2, 10, 3)
    np.testing.assert_allclose(lg.upsample_linear(x, 10), expected, atol=1e-6)


def test_conv_padding_is_symmetric_like_pytorch():

    conv = lg.ConvGN(1, 1, 3, 2, False, nnx.Rngs(0))
    kernel = np.asarray(conv.conv.kernel[...])[:, 0, 0]
    x = np.arange(1.0, 7.0)
    out = np.asarray(conv.conv(jnp.asarray(x)[None, :, None]))[0, :, 0]
    padded = np.concatenate([[0.0], x, [0.0]])
    expected = [padded[i : i + 3] @ kernel for i in range(0, 6, 2)]
    np.testing.assert_allclose(out, expected, rtol=1e-5)


# ----------------------------------------------------------------------------------------------
# Host-side topology.


def walks(succ: dict[int, set[int]], start: int, steps: int) -> set[int]:
    """Nodes reached from `start` by exactly `steps` steps (a reference for the matrix power)."""
    frontier = {start}
    for _ in range(steps):
        frontier = set().union(*(succ.get(n, set()) for n in frontier))
    return frontier


def pair_set(uv) -> set[tuple[int, int]]:
    return set(zip(uv[0].tolist(), uv[1].tolist(), strict=True))


def test_straight_chain_has_the_dilated_neighbours_of_a_path():
    lanes = graph(a=(line((-60.0, 0.0), (100.0, 0.0)), ()))
    scene = chain_scene(dataclasses.replace(fork_scenario(), lanes=lanes))
    limits = graph_limits(SCENE)
    pairs = relation_pairs(scene, limits)
    # 160 m at 2 m: 80 nodes in 8 pieces of 10, in driving order, so node id = position.
    assert int(scene.lane_mask.sum()) == 8
    for k in range(6):
        d = 2**k
        assert pair_set(pairs[f"pre{k}"]) == {(g, g - d) for g in range(d, 80)}
        assert pair_set(pairs[f"suc{k}"]) == {(g, g + d) for g in range(80 - d)}
    assert len(pairs["left"][0]) == 0 and len(pairs["right"][0]) == 0
    g = lanegcn_graph(scene, limits)
    assert g.senders.shape == (320, 14) and not g.extra_mask.any()
    np.testing.assert_array_equal(
        g.senders[40], [39, 38, 36, 32, 24, 8, 41, 42, 44, 48, 56, 72, 0, 0]
    )
    np.testing.assert_array_equal(g.mask[79, 6:12], False)  # the last node has no successor


def test_fork_dilated_lists_match_walks_and_the_packing_keeps_every_edge():
    scene = chain_scene(fork_scenario())
    limits = graph_limits(SCENE)
    pairs = relation_pairs(scene, limits)
    suc0 = {}
    for u, v in pair_set(pairs["suc0"]):
        suc0.setdefault(u, set()).add(v)
    pre0 = {}
    for u, v in pair_set(pairs["pre0"]):
        pre0.setdefault(u, set()).add(v)
    nodes = sorted(set(suc0) | set(pre0) | {v for s in suc0.values() for v in s})
    # The fork: a's last node has two successors (b's and c's first nodes).
    assert max(len(s) for s in suc0.values()) == 2
    for k in range(6):
        expect_suc = {(u, v) for u in nodes for v in walks(suc0, u, 2**k)}
        expect_pre = {(u, v) for u in nodes for v in walks(pre0, u, 2**k)}
        assert pair_set(pairs[f"suc{k}"]) == expect_suc, k
        assert pair_set(pairs[f"pre{k}"]) == expect_pre, k
        for name in (f"suc{k}", f"pre{k}"):  # sorted by (u, v), as the packing needs
            u, v = (np.asarray(x, np.int64) for x in pairs[name])
            assert np.all(np.diff(u * 10**6 + v) > 0), name
    # Every relation round-trips through the dense first-sender table plus the extra list.
    g = lanegcn_graph(scene, limits)
    for r, name in enumerate(limits.names):
        u = np.nonzero(g.mask[:, r])[0]
        packed = set(zip(u.tolist(), g.senders[u, r].tolist(), strict=True))
        extra = g.extra_mask & (g.extra_relations == r)
        packed |= set(
            zip(g.extra_receivers[extra].tolist(), g.extra_senders[extra].tolist(), strict=True)
        )
        assert packed == pair_set(pairs[name]), name
    assert graph_counts(scene, limits)["extra"] == int(g.extra_mask.sum()) > 0


def test_left_neighbours_are_the_nearest_nodes_of_the_neighbour_lane():
    scene = chain_scene(fork_scenario())
    limits = graph_limits(SCENE)
    pairs = relation_pairs(scene, limits)
    ctr = 0.5 * (scene.lane_xy[:, :-1] + scene.lane_xy[:, 1:]).reshape(-1, 2)
    left_u, left_v = pairs["left"]
    # Every node of a and b (y = 0) has its left neighbour 3.5 m away on l, at the same x.
    valid = (scene.lane_point_mask[:, :-1] & scene.lane_point_mask[:, 1:]).reshape(-1)
    on_ab = np.nonzero(valid & np.isclose(ctr[:, 1], 0.0) & (np.abs(ctr[:, 0]) < 60))[0]
    assert len(on_ab) == 60
    assert set(on_ab.tolist()) <= set(left_u.tolist())
    np.testing.assert_allclose(ctr[left_v, 1], 3.5, atol=1e-4)
    np.testing.assert_allclose(ctr[left_v, 0], ctr[left_u, 0], atol=1e-3)
    # l's right neighbour is a; beyond a's end the candidates include b and c, the successors.
    right_u, right_v = pairs["right"]
    np.testing.assert_allclose(ctr[right_u, 1], 3.5, atol=1e-4)
    behind = ctr[right_u, 0] < 0
    assert behind.sum() == 30
    np.testing.assert_allclose(ctr[right_v[behind], 1], 0.0, atol=1e-4)


def test_opposite_neighbour_lanes_are_not_linked():
    lanes = fork_lanes()
    lanes["l"] = dataclasses.replace(
        lanes["l"], centreline_xy=lanes["l"].centreline_xy[::-1].copy()
    )  # now driving the other way: the headings differ by pi
    scenario = dataclasses.replace(fork_scenario(), lanes=lanes)
    pairs = relation_pairs(chain_scene(scenario), graph_limits(SCENE))
    assert len(pairs["left"][0]) == 0 and len(pairs["right"][0]) == 0


def test_graph_errors_name_the_field_to_change():
    scene = chain_scene(fork_scenario())
    with pytest.raises(ValueError, match="SceneConfig.max_lanes=64"):
        lanegcn_graph(scene, graph_limits(dataclasses.replace(SCENE, max_lanes=64)))


def test_a_scene_beyond_the_extra_edge_budget_gets_a_larger_bucket_not_an_error(model, scenes):
    """A fork needs extra edges; with a budget of one slot the scene is still read, into the
    smallest power-of-two bucket that holds them, and a batch mixing buckets is padded to the
    largest without changing any prediction."""
    scene = scenes[0]
    roomy = lanegcn_graph(scene, graph_limits(SCENE))
    needed = int(roomy.extra_mask.sum())
    assert needed > 1
    tight = dataclasses.replace(graph_limits(SCENE), extra_edges_per_node=1e-9)
    assert isinstance(tight, GraphLimits) and tight.num_extra == 1
    graph = lanegcn_graph(scene, tight)
    slots = graph.extra_mask.shape[0]
    assert slots == extra_bucket(needed, 1) and needed <= slots < 2 * needed
    assert slots & (slots - 1) == 0  # a power of two times the budget of 1
    for field in ("extra_receivers", "extra_senders", "extra_relations", "extra_mask"):
        np.testing.assert_array_equal(
            getattr(graph, field)[:needed], getattr(roomy, field)[:needed]
        )
    # A batch of the model's own graph and one padded to twice its slots: stacked to the larger.
    big = model.graph_fn(scenes[1])
    wider = jax.tree.map(lambda x: x, big)
    wider = wider.replace(**{
        f: np.concatenate([getattr(big, f), np.zeros_like(getattr(big, f))])
        for f in ("extra_receivers", "extra_senders", "extra_relations", "extra_mask")
    })  # fmt: skip
    mixed = stack_graphs([model.graph_fn(scenes[0]), wider])
    same = stack_graphs([model.graph_fn(s) for s in scenes])
    assert mixed.extra_mask.shape[1] == 2 * same.extra_mask.shape[1]
    params = model.init(jax.random.key(3), scenes[0], None)
    apply = jax.vmap(model.apply, in_axes=(None, 0, 0))
    a = apply(params, stack_scenes(scenes), same)
    b = apply(params, stack_scenes(scenes), mixed)
    np.testing.assert_allclose(a.trajectories, b.trajectories, atol=1e-5)
    np.testing.assert_allclose(a.probabilities, b.probabilities, atol=1e-6)


def test_nearest_pieces_are_kept_and_links_renumbered_to_the_kept_slots():
    scene = chain_scene(fork_scenario())
    valid = np.asarray(scene.lane_mask, bool)
    tv = scene.agent_xy[0, -1]
    dist = np.where(
        np.asarray(scene.lane_point_mask, bool),
        np.linalg.norm(scene.lane_xy - tv, axis=-1),
        np.inf,
    ).min(-1)
    for budget in (1, 4, int(valid.sum()), SCENE.max_lanes):
        index, keep = nearest_pieces(scene, budget)
        chosen = index[keep]
        assert len(chosen) == min(budget, valid.sum()) and (np.diff(chosen) > 0).all()
        assert dist[chosen].max() <= np.sort(dist[valid])[len(chosen) - 1] + 1e-9
        crop = crop_lanes(scene, index, keep)
        np.testing.assert_array_equal(crop.lane_xy[keep], scene.lane_xy[chosen])
        assert not crop.lane_mask[~keep].any() and not crop.lane_point_mask[~keep].any()
        for field in ("lane_successors", "lane_predecessors", "lane_left", "lane_right"):
            old, new = np.asarray(getattr(scene, field))[chosen], getattr(crop, field)[keep]
            # A kept link points at the slot of the same piece; a link out of the crop is -1.
            inside = np.isin(old, chosen) & (old >= 0)
            np.testing.assert_array_equal(index[new[inside]], old[inside])
            assert (new[~inside] == -1).all()
            assert (getattr(crop, field)[~keep] == -1).all()


def test_a_crop_that_holds_the_whole_scene_gives_the_uncropped_prediction(model, scenes, batched):
    """The nearest-pieces crop renumbers the graph without changing it: cropped to as many
    pieces and agents as the scenes have, the model predicts exactly what it does uncropped,
    and a tighter crop reads fewer lanes and changes the prediction."""
    apply, _ = batched
    pieces = int(max(s.lane_mask.sum() for s in scenes))
    agents = int(max(s.agent_mask.sum() for s in scenes))
    params = model.init(jax.random.key(5), scenes[0], None)
    full = apply(params, stack_scenes(scenes), stack_scenes([model.graph_fn(s) for s in scenes]))
    for lanes, same in ((pieces, True), (3, False)):
        cfg = dataclasses.replace(TINY, max_lanes=lanes, max_agents=agents)
        cropped_model = lg.lanegcn_model(cfg, SCENE)
        graphs = stack_scenes([cropped_model.graph_fn(s) for s in scenes])
        assert graphs.senders.shape[1] == lanes * (SCENE.lane_points - 1)
        pred = jax.jit(jax.vmap(cropped_model.apply, in_axes=(None, 0, 0)))(
            params, stack_scenes(scenes), graphs
        )
        close = np.allclose(pred.trajectories, full.trajectories, atol=1e-4)
        assert close == same, lanes


# ----------------------------------------------------------------------------------------------
# Featurizer, pairs and loss.


def test_featurize_keeps_the_last_contiguous_run_of_the_history():
    scene = chain_scene(fork_scenario())
    feats = jax.jit(lg.featurize)(scene)
    f = np.asarray(feats.actor_feats)
    # The car on l was missing at steps 3..5: steps 0..5 are dropped, step 6 starts the run.
    gap = int(np.nonzero(~scene.agent_valid[:3].all(-1))[0][0])
    np.testing.assert_array_equal(f[gap, :, 2], np.arange(NUM_HISTORY) >= 6)
    np.testing.assert_allclose(f[gap, :7, :2], 0.0)
    np.testing.assert_allclose(f[gap, 7:, 0], 1.2, atol=1e-4)  # 12 m/s at 10 Hz
    np.testing.assert_allclose(f[0, 1:, 0], 1.0, atol=1e-4)
    np.testing.assert_allclose(f[3:], 0.0)  # padded actors
    np.testing.assert_array_equal(np.asarray(feats.actor_mask), [1, 1, 1, 0, 0, 0, 0, 0])
    np.testing.assert_allclose(np.asarray(feats.actor_ctrs)[:3], scene.agent_xy[:3, -1], atol=1e-6)
    node_ok = np.asarray(feats.node_mask)
    vec = np.asarray(feats.node_feats)[node_ok]
    length = np.linalg.norm(vec, axis=-1)  # segments of at most 2 m (resampled)
    assert (length > 1.8).all() and (length < 2.0 + 1e-4).all()
    assert not np.asarray(feats.node_meta).any()


def test_actor_frame_heads_turn_with_the_actor_and_scene_frame_heads_ignore_its_heading():
    """With `output_frame="actor"` a head's offsets are in the actor's heading frame: the same
    features with the heading turned by 90 deg give the offsets turned by 90 deg; the official
    `"scene"` heads give the same offsets whatever the heading."""
    x = jax.random.normal(jax.random.key(0), (3, TINY.n_actor))
    ctr = jnp.array([[1.0, 2.0], [-5.0, 0.0], [0.0, 0.0]])
    for frame in ("scene", "actor"):
        net = lg.PredNet(dataclasses.replace(TINY, output_frame=frame), nnx.Rngs(0))
        reg0, _ = net(x, ctr, jnp.zeros(3))
        reg90, _ = net(x, ctr, jnp.full(3, math.pi / 2))
        off0, off90 = reg0 - ctr[:, None, None], reg90 - ctr[:, None, None]
        expected = jnp.stack([-off0[..., 1], off0[..., 0]], -1) if frame == "actor" else off0
        np.testing.assert_allclose(off90, expected, atol=1e-5)
        assert not np.allclose(off0, expected) or frame == "scene"
    with pytest.raises(ValueError, match="output_frame"):
        dataclasses.replace(TINY, output_frame="world")


def test_the_actors_own_heading_reaches_the_heads_after_the_crop():
    """The heading the actor-frame heads turn by is each kept agent's current heading."""
    scene = chain_scene(fork_scenario())
    view = lg.model_view(scene, lg.lanegcn_model(TINY, SCENE).graph_fn(scene), 2)
    feats = lg.featurize(view)
    np.testing.assert_allclose(feats.actor_heading, scene.agent_heading[:2, -1])
    assert view.agent_velocity.shape[0] == view.agent_type.shape[0] == 2


def test_radius_pairs_keep_the_nearest_within_the_radius():
    recv = jnp.array([[0.0, 0.0], [10.0, 0.0], [50.0, 0.0]])
    send = jnp.array([[1.0, 0.0], [7.0, 0.0], [10.0, 4.0], [0.0, 0.5]])
    mask_r, mask_s = jnp.array([True, True, True]), jnp.array([True, True, True, False])
    every = lg.radius_pairs(recv, mask_r, send, mask_s, 7.0, 100)
    got = {
        (int(r), int(s))
        for r, s, v in zip(every.receiver, every.sender, every.valid, strict=True)
        if v
    }
    assert got == {(0, 0), (0, 1), (1, 1), (1, 2)}  # 7 m is inclusive; sender 3 is masked
    assert int(every.wanted) == 4
    two = lg.radius_pairs(recv, mask_r, send, mask_s, 7.0, 2)
    assert {(int(r), int(s)) for r, s in zip(two.receiver, two.sender, strict=True)} == {
        (0, 0),
        (1, 1),
    }
    assert int(two.wanted) == 4


def reference_loss(reg, cls, gt, has, cfg):
    """The official PredLoss with explicit loops (numpy)."""
    cls_sum = cls_n = reg_sum = reg_n = 0.0
    for a in range(reg.shape[0]):
        valid = np.nonzero(has[a])[0]
        if len(valid) == 0 or valid[-1] == 0:
            continue
        last = valid[-1]
        dist = np.linalg.norm(reg[a, :, last] - gt[a, last], axis=-1)
        best = int(np.argmin(dist))
        if dist[best] < cfg.cls_threshold_m:
            for k in range(reg.shape[1]):
                margin = cls[a, best] - cls[a, k]
                if dist[k] - dist[best] > cfg.cls_ignore_m and margin < cfg.margin:
                    cls_sum += cfg.margin - margin
                    cls_n += 1
        diff = np.abs(reg[a, best, valid] - gt[a, valid])
        reg_sum += np.where(diff < 1, 0.5 * diff**2, diff - 0.5).sum()
        reg_n += len(valid)
    return cls_sum / (cls_n + 1e-10) + reg_sum / (reg_n + 1e-10)


def test_loss_matches_the_official_definition():
    rng = np.random.default_rng(0)
    gt = rng.normal(size=(5, 30, 2)) * 3
    reg = (
        gt[:, None] + rng.normal(size=(5, 6, 30, 2)) * np.array([0.3, 1, 2, 3, 4, 5])[:, None, None]
    )
    cls = rng.normal(size=(5, 6)) * 0.1
    has = np.ones((5, 30), bool)
    has[1, 20:] = False  # last valid step 19
    has[2] = False  # no future
    has[3, 1:] = False  # valid only at t = 0: dropped, as in the official code
    terms = lg.lanegcn_loss_terms(
        jnp.asarray(reg),
        jnp.asarray(cls),
        jnp.asarray(gt),
        jnp.asarray(has),
        jnp.ones(5, bool),
        TINY,
    )
    got = float(lg.pooled_loss(terms, TINY))
    assert got == pytest.approx(reference_loss(reg, cls, gt, has, TINY), rel=1e-5)
    assert float(terms["reg_count"]) == 30 + 20 + 30
    assert float(terms["cls_count"]) > 0


def test_cross_entropy_scores_train_every_actor_towards_its_best_mode():
    rng = np.random.default_rng(1)
    gt = rng.normal(size=(4, 30, 2)) * 3
    reg = gt[:, None] + rng.normal(size=(4, 6, 30, 2)) * 2.0
    cls = rng.normal(size=(4, 6))
    has = np.ones((4, 30), bool)
    has[1, 12:] = False  # the best mode is judged at the last valid step, 11
    has[2, 1:] = False  # valid only at t = 0: not supervised
    cfg = dataclasses.replace(TINY, cls_loss="cross_entropy")

    def cls_sum(scores):
        args = (jnp.asarray(reg), scores, jnp.asarray(gt), jnp.asarray(has), jnp.ones(4, bool))
        return lg.lanegcn_loss_terms(*args, cfg)["cls_sum"]

    args = (jnp.asarray(reg), jnp.asarray(cls), jnp.asarray(gt), jnp.asarray(has))
    terms = lg.lanegcn_loss_terms(*args, jnp.ones(4, bool), cfg)
    expected = []
    for a in (0, 1, 3):
        last = np.nonzero(has[a])[0][-1]
        best = np.argmin(np.linalg.norm(reg[a, :, last] - gt[a, last], axis=-1))
        expected.append(np.log(np.exp(cls[a]).sum()) - cls[a, best])
    assert float(terms["cls_count"]) == 3
    assert float(terms["cls_sum"]) == pytest.approx(sum(expected), rel=1e-5)
    # Unlike the hinge, it is never satisfied: the best mode's score always gets a gradient,
    # even where the best mode ends far off (the hinge skips errors above cls_threshold_m).
    grad = jax.grad(cls_sum)(jnp.asarray(cls))
    assert np.all(np.abs(np.asarray(grad)[[0, 1, 3]]).sum(-1) > 0)
    assert np.all(np.asarray(grad)[2] == 0)
    with pytest.raises(ValueError, match="cls_loss"):
        dataclasses.replace(TINY, cls_loss="focal")


def test_supervising_codirectional_actors_drops_exactly_the_oncoming_ones(model, scenes):
    """`supervise_heading_max_rad=pi/2`: an actor heading against the TV is left out of the
    loss exactly as if its future were unknown; the TV stays supervised whatever its heading,
    and with every actor heading along the TV the loss is the official one."""
    scene = jax.tree.map(jnp.asarray, scenes[0])
    params = model.init(jax.random.key(1), scene, None)
    graph = model.graph_fn(scenes[0])
    codir = lg.lanegcn_model(
        dataclasses.replace(TINY, supervise_heading_max_rad=math.pi / 2), SCENE
    )

    def loss(m, s):
        return float(m.loss(params, s, graph, jax.random.key(0))[0])

    assert np.abs(np.asarray(scene.agent_heading)[:3, -1]).max() < 0.5
    assert loss(codir, scene) == pytest.approx(loss(model, scene), rel=1e-6)
    oncoming = scene.replace(agent_heading=scene.agent_heading.at[1:].set(math.pi))
    unknown = oncoming.replace(future_valid=oncoming.future_valid.at[1:].set(False))
    assert loss(codir, oncoming) == pytest.approx(loss(model, unknown), rel=1e-6)
    assert loss(codir, oncoming) != pytest.approx(loss(model, oncoming), rel=1e-4)
    tv_back = scene.replace(agent_heading=scene.agent_heading.at[0].set(math.pi))
    assert loss(codir, tv_back) == pytest.approx(loss(model, tv_back), rel=1e-6)


def test_sideways_move_is_the_lateral_offset_at_the_last_valid_future_step():
    future = np.zeros((3, 30, 2), np.float32)
    future[:, :, 1] = np.linspace(0.0, 6.0, 30)
    valid = np.ones((3, 30), bool)
    valid[1, 10:] = False  # last valid step 9
    valid[2] = False
    now = np.array([[0.0, 1.0], [0.0, 1.0], [0.0, 1.0]], np.float32)
    move = np.asarray(lg.sideways_move(jnp.asarray(future), jnp.asarray(valid), jnp.asarray(now)))
    np.testing.assert_allclose(move, [5.0, abs(6.0 * 9 / 29 - 1.0), 0.0], rtol=1e-6)


def test_backward_move_is_how_far_the_last_valid_future_step_lies_behind():
    future = np.zeros((3, 30, 2), np.float32)
    future[:, :, 0] = np.linspace(-1.0, -7.0, 30)
    future[2, :, 0] = np.linspace(1.0, 9.0, 30)
    valid = np.ones((3, 30), bool)
    valid[1, 10:] = False  # last valid step 9
    now = np.array([[0.0, 5.0], [0.0, 5.0], [0.0, 5.0]], np.float32)
    back = np.asarray(lg.backward_move(jnp.asarray(future), jnp.asarray(valid), jnp.asarray(now)))
    np.testing.assert_allclose(back, [7.0, 1.0 + 6.0 * 9 / 29, -9.0], rtol=1e-6)
    valid[0] = False
    back = lg.backward_move(jnp.asarray(future), jnp.asarray(valid), jnp.asarray(now))
    assert float(back[0]) == 0.0


def test_the_sd_config_drops_exactly_the_actors_moving_sideways_or_backwards(model, scenes):
    """`sd_config`: an actor whose future ends more than `SD_SIDEWAYS_MAX_M` sideways of where
    it is, or more than `SD_BACKWARD_MAX_M` behind it, leaves the loss exactly as if its future
    were unknown; one within both, and the TV however it moves, stay supervised; the parameters
    are the same."""
    scene = jax.tree.map(jnp.asarray, scenes[0])
    params = model.init(jax.random.key(1), scene, None)
    graph = model.graph_fn(scenes[0])
    sd = lg.lanegcn_model(lg.sd_config(TINY), SCENE)
    assert sd.config.supervise_sideways_max_m == lg.SD_SIDEWAYS_MAX_M
    assert sd.config.supervise_backward_max_m == lg.SD_BACKWARD_MAX_M
    assert lg.sd_config("small") == dataclasses.replace(
        lg.get_config("small"),
        supervise_sideways_max_m=lg.SD_SIDEWAYS_MAX_M,
        supervise_backward_max_m=lg.SD_BACKWARD_MAX_M,
    )

    jitted = {id(m): jax.jit(m.loss) for m in (model, sd)}

    def loss(m, s):
        return float(jitted[id(m)](params, s, graph, jax.random.key(0))[0])

    def shifted(s, agent, dy, axis=1):
        ramp = jnp.linspace(0.0, dy, s.future_xy.shape[1])
        return s.replace(future_xy=s.future_xy.at[agent, :, axis].add(ramp))

    def unknown(s, agent):
        return s.replace(future_valid=s.future_valid.at[agent].set(False))

    move = lg.sideways_move(scene.future_xy, scene.future_valid, scene.agent_xy[:, -1])
    assert float(jnp.max(move[:3])) < 1.0  # the fork scene's actors drive along
    assert loss(sd, scene) == pytest.approx(loss(model, scene), rel=1e-6)
    away = shifted(scene, 1, 2 * lg.SD_SIDEWAYS_MAX_M)
    assert loss(sd, away) == pytest.approx(loss(model, unknown(away, 1)), rel=1e-6)
    assert loss(sd, away) != pytest.approx(loss(model, away), rel=1e-4)
    near = shifted(scene, 1, 0.5 * lg.SD_SIDEWAYS_MAX_M)
    assert loss(sd, near) == pytest.approx(loss(model, near), rel=1e-6)
    tv_away = shifted(scene, 0, 3 * lg.SD_SIDEWAYS_MAX_M)
    assert loss(sd, tv_away) == pytest.approx(loss(model, tv_away), rel=1e-6)
    # Backwards along the frame: the actor's whole forward travel undone, and more.
    offset = lg.future_offset(scene.future_xy, scene.future_valid, scene.agent_xy[:, -1])
    travel = float(offset[1, 0])
    back = shifted(scene, 1, -(travel + 2 * lg.SD_BACKWARD_MAX_M), axis=0)
    assert loss(sd, back) == pytest.approx(loss(model, unknown(back, 1)), rel=1e-6)
    assert loss(sd, back) != pytest.approx(loss(model, back), rel=1e-4)
    slow = shifted(scene, 1, -(travel + 0.5 * lg.SD_BACKWARD_MAX_M), axis=0)
    assert loss(sd, slow) == pytest.approx(loss(model, slow), rel=1e-6)
    tv_back = shifted(scene, 0, -(30.0 + 2 * lg.SD_BACKWARD_MAX_M), axis=0)
    assert loss(sd, tv_back) == pytest.approx(loss(model, tv_back), rel=1e-6)


# ----------------------------------------------------------------------------------------------
# The model on scenes.


def test_forward_and_backward_under_jit_and_vmap(model, scenes, batched):
    apply, loss_grad = batched
    graphs = [model.graph_fn(s) for s in scenes]
    batch, graph_batch = stack_scenes(scenes), stack_scenes(graphs)
    params = model.init(jax.random.key(0), scenes[0], graphs[0])
    pred = apply(params, batch, graph_batch)
    assert pred.trajectories.shape == (2, 6, NUM_FUTURE, 2)
    np.testing.assert_allclose(np.asarray(pred.probabilities).sum(-1), 1.0, rtol=1e-5)
    assert np.asarray(pred.mode_mask).all()
    (loss, aux), grads = loss_grad(params, batch, graph_batch)
    assert np.isfinite(float(loss)) and float(loss) > 0
    leaves = jax.tree_util.tree_leaves(grads)
    assert all(np.isfinite(np.asarray(g)).all() for g in leaves)
    # Every layer below PredNet learns; in PredNet only the best modes' heads do, and the
    # scoring only once a mode is within cls_threshold_m = 2 m, as in the official loss.
    for path, g in jax.tree_util.tree_flatten_with_path(grads)[0]:
        if jax.tree_util.keystr(path).startswith("['pred_net']"):
            continue
        assert float(jnp.abs(g).sum()) > 0, jax.tree_util.keystr(path)
    # Three actors per scene have futures: all are supervised.
    np.testing.assert_array_equal(np.asarray(aux["reg_count"]), [90.0, 90.0])
    np.testing.assert_array_equal(np.asarray(aux["pairs_dropped"]), 0.0)


def test_a_scene_and_its_frenet_version_run_through_the_same_functions(model, scenes, batched):
    """The frame-agnostic rule: one featurizer and one graph for both frames."""
    apply, loss_grad = batched
    scene = scenes[0]
    lines = find_centrelines(scene)
    frenet = jax.jit(scene_to_frenet)(scene, lines.xy[0], lines.point_mask[0])
    frenet = jax.tree_util.tree_map(np.asarray, frenet)
    graph = model.graph_fn(scene)  # topology: once per scene, reused in every frame
    batch, graphs = stack_scenes([scene, frenet]), stack_scenes([graph, graph])
    params = model.init(jax.random.key(1), scene, graph)
    pred = apply(params, batch, graphs)
    (_, aux), _ = loss_grad(params, batch, graphs)
    assert np.isfinite(np.asarray(pred.trajectories)).all()
    assert np.isfinite(np.asarray(aux["loss"])).all()
    # The featurizer read the Frenet positions (s, d), whatever they mean to the caller.
    feats = jax.jit(lg.featurize)(frenet)
    np.testing.assert_allclose(np.asarray(feats.actor_ctrs)[:3], frenet.agent_xy[:3, -1])
    assert not np.allclose(np.asarray(pred.trajectories[0]), np.asarray(pred.trajectories[1]))


def test_padding_does_not_change_the_prediction(model, scenes, batched):
    apply, _ = batched
    wide_config = dataclasses.replace(SCENE, max_agents=16, max_lanes=48)
    wide_model = lg.lanegcn_model("tiny", wide_config)
    wide = [build_scene(fork_scenario(shift), wide_config) for shift in (0.0, 2.0)]
    assert int(scenes[0].lane_mask.sum()) == int(wide[0].lane_mask.sum()) < SCENE.max_lanes
    params = model.init(jax.random.key(2), scenes[0], None)
    narrow_graphs = stack_scenes([model.graph_fn(s) for s in scenes])
    pred_narrow = apply(params, stack_scenes(scenes), narrow_graphs)
    wide_apply = jax.vmap(wide_model.apply, in_axes=(None, 0, 0))
    wide_graphs = stack_scenes([wide_model.graph_fn(s) for s in wide])
    pred_wide = jax.jit(wide_apply)(params, stack_scenes(wide), wide_graphs)
    np.testing.assert_allclose(pred_narrow.trajectories, pred_wide.trajectories, atol=1e-4)
    np.testing.assert_allclose(pred_narrow.probabilities, pred_wide.probabilities, atol=1e-5)


def test_loss_decreases_when_overfitting_two_scenes(model, scenes, batched):
    _, loss_grad = batched  # compiled once for the module; the loop stays in Python
    graphs = [model.graph_fn(s) for s in scenes]
    batch, graph_batch = stack_scenes(scenes), stack_scenes(graphs)
    params = model.init(jax.random.key(3), scenes[0], graphs[0])
    opt = optax.adam(3e-3)
    state = opt.init(params)

    @jax.jit
    def update(params, state, grads):
        updates, state = opt.update(grads, state, params)
        return optax.apply_updates(params, updates), state

    losses = []
    for _ in range(300):
        (loss, _), grads = loss_grad(params, batch, graph_batch)
        params, state = update(params, state, grads)
        losses.append(float(loss))
    losses = np.asarray(losses)
    assert np.isfinite(losses).all()
    assert losses[-10:].mean() < 0.2 * losses[:10].mean()


def test_sumo_scenes_fit_the_budgets_and_run(model, batched):
    """Real scenes from the embedded SUMO dataset, when it has been generated: their graphs fit
    the budgets of the small config, and the model runs on them (cropped to the test
    shapes, to reuse the compiled functions)."""
    from sdwrap.data import sumo
    from sdwrap.data.shards import MANIFEST_NAME
    from sdwrap.training.data import shard_directory

    if not (shard_directory("sumo:", "val") / MANIFEST_NAME).exists():
        pytest.skip("the SUMO val shards are not cached (python experiments/train.py makes them)")
    # Val scenes 0 and 100 of the default preset, simulated again (their networks alone).
    default = sumo.PRESETS[sumo.DEFAULT_PRESET]
    first = dataclasses.replace(default, num_train=0, num_val=101, num_test=0)
    scenarios = list(itertools.islice(sumo.iter_split("val", first), 0, 101, 100))
    small = lg.lanegcn_model("small")  # the nearest 64 pieces of a default SceneConfig scene
    for scenario in scenarios:
        small.graph_fn(build_scene(scenario, SceneConfig()))  # raises if over budget
    _, loss_grad = batched
    scenes = [build_scene(s, SCENE) for s in scenarios]
    graphs = stack_scenes([model.graph_fn(s) for s in scenes])
    params = model.init(jax.random.key(4), scenes[0], None)
    (loss, aux), grads = loss_grad(params, stack_scenes(scenes), graphs)
    assert np.isfinite(float(loss)) and float(aux["pairs_dropped"].sum()) == 0
    assert all(np.isfinite(np.asarray(g)).all() for g in jax.tree_util.tree_leaves(grads))
