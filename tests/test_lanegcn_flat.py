"""LaneGCN over a batch as one flat graph (`sdwrap.models.lanegcn_flat`): the same loss,
diagnostics, gradients, predictions and train steps as the per-scene model vmapped over the
batch, on simulated SUMO scenes; the bucketed sizes; and the batches that must run scene by
scene."""

from __future__ import annotations

import collections
import dataclasses
import functools
import itertools

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from sdwrap.data.shards import ShardReader
from sdwrap.models import lanegcn as lg
from sdwrap.models import lanegcn_flat
from sdwrap.models.base import Model
from sdwrap.training import loop
from sdwrap.training.data import epoch_batches
from sdwrap.training.tasks import predictor_task

TINY = lg.get_config("tiny")
# The small config's shape: the nearest pieces and agents only (`model_view` crops).
CROPPED = dataclasses.replace(TINY, max_lanes=24, max_agents=6, extra_edges_per_node=3.0)


def _batch(shards, model_or_task, size=4):
    """The first val batch, sized by a task's `batch_sizes` or for a model's own scenes."""
    sizes_fn = model_or_task.batch_sizes
    if isinstance(model_or_task, Model):

        def sizes_fn(examples, graphs):
            return model_or_task.batch_sizes(examples.scene, graphs)

    reader = ShardReader(shards["val"])
    stream = epoch_batches(
        reader, size, seed=0, epoch=0, graph_fn=model_or_task.graph_fn, sizes_fn=sizes_fn
    )
    return next(iter(stream))


def _close(a, b, atol):
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-4, atol=atol)


def test_the_flat_batch_equals_the_scenes_vmapped(tiny_shards):
    model = lg.lanegcn_model(CROPPED)
    batch = _batch(tiny_shards, model)
    assert batch.sizes is not None
    scenes, graphs = batch.example.scene, batch.graph
    one = jax.tree.map(lambda x: x[0], (scenes, graphs))
    params = model.init(jax.random.key(0), *one)
    rngs = jax.random.split(jax.random.key(1), 4)

    def vmapped(p):
        return jax.vmap(model.loss, in_axes=(None, 0, 0, 0))(p, scenes, graphs, rngs)

    def flat(p):
        return model.batch_loss(p, scenes, graphs, rngs, batch.sizes)

    def summed(fn):
        def total(p):
            losses, aux = fn(p)
            return jnp.sum(losses), aux

        return jax.jit(jax.value_and_grad(total, has_aux=True))

    (ref_loss, ref_aux), ref_grad = summed(vmapped)(params)
    (got_loss, got_aux), got_grad = summed(flat)(params)
    assert float(ref_aux["reg_count"].sum()) > 0  # actors were supervised
    np.testing.assert_allclose(float(got_loss), float(ref_loss), rtol=1e-5)
    assert set(got_aux) == set(ref_aux)
    _close(got_aux, ref_aux, atol=1e-3)  # reg_sum: thousands, summed in another order
    _close(got_grad, ref_grad, atol=1e-5)

    ref_pred = jax.jit(jax.vmap(model.apply, in_axes=(None, 0, 0)))(params, scenes, graphs)
    got_pred = jax.jit(model.batch_apply, static_argnums=3)(params, scenes, graphs, batch.sizes)
    _close(got_pred, ref_pred, atol=1e-5)


def test_the_lists_are_buckets_that_hold_the_batch():
    cfg = lg.get_config("paper")
    slots = (4 * 2560, 4 * 64, 4 * 5120, 4 * 2560, 4 * 4096)
    previous = None
    for total in (0, 1, 639, 640, 641, 5000, 10_240):
        totals = np.minimum(np.array([total] * 5), slots)
        sizes = dataclasses.astuple(lanegcn_flat.bucketed_sizes(totals, cfg, 4, 2560, 64, 5120))
        for size, t, slot, parts in zip(
            sizes, totals, slots, dataclasses.astuple(lanegcn_flat.BUCKETS), strict=True
        ):
            assert max(t, 1) <= size <= slot
            assert size in (1, slot) or size % (slot // parts) == 0  # 1: an empty list
        if previous is not None:
            assert all(a >= b for a, b in zip(sizes, previous, strict=True))
        previous = sizes
    # One more node than a bucket holds takes the next bucket.
    step = 4 * 2560 // lanegcn_flat.BUCKETS.nodes
    on = lanegcn_flat.bucketed_sizes(np.array([step, 1, 1, 1, 1]), cfg, 4, 2560, 64, 5120)
    over = lanegcn_flat.bucketed_sizes(np.array([step + 1, 1, 1, 1, 1]), cfg, 4, 2560, 64, 5120)
    assert (on.nodes, over.nodes) == (step, 2 * step)


def test_a_scene_over_its_own_pair_budget_runs_scene_by_scene(tiny_shards):
    """The padded path keeps only a scene's nearest pairs where it has more than its budget;
    the flat one would keep them all. Such a batch gets no sizes, and the step vmaps."""
    tight = dataclasses.replace(CROPPED, map_pairs_per_actor=1)
    model = lg.lanegcn_model(tight)
    batch = _batch(tiny_shards, model)
    assert batch.sizes is None
    scenes, graphs = batch.example.scene, batch.graph
    params = model.init(jax.random.key(0), *jax.tree.map(lambda x: x[0], (scenes, graphs)))
    rngs = jax.random.split(jax.random.key(1), 4)
    ref = jax.vmap(model.loss, in_axes=(None, 0, 0, 0))(params, scenes, graphs, rngs)
    assert float(jnp.sum(ref[1]["pairs_dropped"])) > 0
    _close(model.batch_loss(params, scenes, graphs, rngs, None), ref, atol=0.0)


@pytest.mark.parametrize("frame", ["cartesian", "sd"])
def test_train_steps_with_and_without_the_flat_batch_agree(tiny_shards, frame):
    """The loop's step (`make_train_step`) on a batch with sizes and on the same batch without,
    from the same state and key: the history dropout draws the same scenes, the update is the
    same. In the frame of C* (LaneGCN-SD) the batch is sized and flattened there."""
    cfg = lg.sd_config(CROPPED) if frame == "sd" else CROPPED
    task = predictor_task(lg.lanegcn_model(cfg), frame=frame, history="dropout")
    assert task.batch_loss is not None
    batch = _batch(tiny_shards, task)
    assert batch.sizes is not None
    scene_by_scene = dataclasses.replace(batch, sizes=None)
    # Plain SGD, so that the update is the gradient: Adam's first step is the gradient's sign,
    # which float rounding flips for gradients near zero.
    tx = optax.sgd(1.0)
    one = jax.tree.map(lambda x: x[0], (batch.example, batch.graph))
    params = task.init(jax.random.key(0), *one)
    state = {"params": params, "opt_state": tx.init(params)}
    step = loop.make_train_step(task, tx)
    results = [step(state, b, jax.random.key(3)) for b in (batch, scene_by_scene)]
    (flat_state, flat_stats), (ref_state, ref_stats) = results
    np.testing.assert_allclose(float(flat_stats["loss"]), float(ref_stats["loss"]), rtol=1e-5)
    _close(flat_state["params"], ref_state["params"], atol=1e-5)


def test_a_run_hands_out_two_levels_that_always_hold_the_batch():
    """`SizeLevels`: the largest buckets so far during the warm-up, then the typical level for
    batches that fit it and the (still growing) largest for the rest; never less than a batch
    holds."""
    cfg = lg.get_config("paper")
    shape = (4, 2560, 64, 5120)
    round_up = functools.partial(lanegcn_flat.bucketed_sizes, cfg=cfg, batch=4, num_nodes=2560,
                                 num_actors=64, num_extra=5120)  # fmt: skip
    levels = lanegcn_flat.SizeLevels(warmup=20, quantile=90.0)
    rng = np.random.default_rng(0)
    # Nodes, actors, extra edges and pairs of batches of 4 scenes, with rare large ones.
    typical_batch = np.array([4000, 60, 5000, 900, 700])
    handed, own = [], []
    for i in range(200):
        totals = (typical_batch * rng.uniform(0.7, 1.0, 5)).astype(int)
        if i % 25 == 24:
            totals = totals * 2
        own.append(round_up(totals))
        sizes = levels.choose(shape, totals, round_up)
        assert all(s >= t for s, t in zip(dataclasses.astuple(sizes), totals, strict=True))
        handed.append(sizes)
    warm, later = handed[:20], handed[20:]
    for before, after in itertools.pairwise(map(dataclasses.astuple, warm)):
        assert all(a >= b for a, b in zip(after, before, strict=True))
    typical = collections.Counter(later).most_common(1)[0][0]
    assert sum(s == typical for s in later) >= 0.8 * len(later)
    # Typical, and the largest as the big batches grow it: fewer than the batches' own buckets.
    assert len(set(later)) <= 4 < len(set(own))
    # The typical level is finer than the coarse buckets: less than the largest in every list.
    largest = max(later, key=lambda s: s.nodes)
    pairs = zip(dataclasses.astuple(typical), dataclasses.astuple(largest), strict=True)
    assert all(t < g for t, g in pairs)
