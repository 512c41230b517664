"""The tasks the training loop learns: the lane scorer and (frame x history) predictors.

Shape legend: N centrelines, K modes, Tf future steps.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from sdwrap.centrelines import training_centreline
from sdwrap.data.shards import Example
from sdwrap.models.lane_scorer import LaneScorerConfig, LaneScorerModel, heading_baseline
from sdwrap.training.loop import Task


def lane_scorer_task(config: LaneScorerConfig = LaneScorerConfig(), history_steps: int = 20):
    """Cross-entropy of p(C) against C*; evaluated as top-1 accuracy at picking C*, beside the
    heading baseline (the centreline most aligned with the TV's heading) on the same scenes."""
    model = LaneScorerModel(config, history_steps)

    def init(rng, example: Example, graph):
        del example, graph
        return model.init(rng)

    def loss(params, example: Example, graph, rng):
        del graph, rng
        return model.loss(params, example.scene, example.centrelines)

    def evaluate(params, example: Example, graph):
        del graph
        scene, lines = example.scene, example.centrelines
        target = training_centreline(lines, scene.future_xy[0], scene.future_valid[0])
        picked = jnp.argmax(model.logits(params, scene, lines))
        several = jnp.sum(lines.mask) > 1
        return {
            "top1_accuracy": (picked == target).astype(jnp.float32),
            "heading_baseline_accuracy": (heading_baseline(scene, lines) == target).astype(
                jnp.float32
            ),
            # The accuracies where there is a choice at all.
            "top1_accuracy_multi": jnp.where(several, picked == target, jnp.nan),
            "heading_baseline_accuracy_multi": jnp.where(
                several, heading_baseline(scene, lines) == target, jnp.nan
            ),
            "num_centrelines": jnp.sum(lines.mask).astype(jnp.float32),
        }

    return Task("lane_scorer", init, loss, evaluate), model


def drop_tv_history(scene):
    """The TV's motion history removed: only its current position is kept (valid), earlier steps
    are invalid and zeroed, velocities zeroed. The TV frame's heading stays, as it defines the
    frame. Used by the DO (in half the training samples) and NH (always) variants."""
    scene = jax.tree.map(jnp.asarray, scene)
    th = scene.agent_valid.shape[-1]
    keep = jnp.arange(th) == th - 1
    valid = scene.agent_valid.at[0].set(scene.agent_valid[0] & keep)
    xy = scene.agent_xy.at[0].set(jnp.where(keep[:, None], scene.agent_xy[0], 0.0))
    velocity = scene.agent_velocity.at[0].set(jnp.zeros_like(scene.agent_velocity[0]))
    heading = scene.agent_heading.at[0].set(jnp.where(keep, scene.agent_heading[0], 0.0))
    return scene.replace(
        agent_valid=valid, agent_xy=xy, agent_velocity=velocity, agent_heading=heading
    )


def maybe_drop_tv_history(scene, rng, probability: float):
    drop = jax.random.bernoulli(rng, probability)
    dropped = drop_tv_history(scene)
    return jax.tree.map(lambda a, b: jnp.where(drop, a, b), dropped, scene)
