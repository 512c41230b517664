"""The tasks the training loop learns: the lane scorer and (frame x history) predictors.

Shape legend: N centrelines, K modes, Tf future steps.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from sdwrap import aggregate, calibration, metrics
from sdwrap.centrelines import average_displacement, training_centreline
from sdwrap.data.shards import Example
from sdwrap.models.base import Model
from sdwrap.models.lane_scorer import LaneScorerConfig, LaneScorerModel, heading_baseline
from sdwrap.training.loop import Task, config_record
from sdwrap.wrapper import frame_of_training_centreline, wrap_predict

# Two centrelines whose mean distances to the ground truth differ by less than this are the same
# choice: on the SUMO val split only 9.9% of the scenes with several centrelines have a second
# line more than this farther from the ground truth than C* (the others are branches that part
# beyond where the TV gets in 3 s), and among near-equal lines C* is the lower index, a tie rule
# the heading baseline shares and the scorer cannot see (`experiments/train.py
# --model=lane_scorer --resume` on a trained run prints these metrics; 2026-12-23).
DISTINCT_CHOICE_M = 0.5


def lane_scorer_task(config: LaneScorerConfig = LaneScorerConfig(), history_steps: int = 20):
    """Cross-entropy of p(C) against C*; evaluated as top-1 accuracy at picking C*, beside the
    heading baseline (the centreline most aligned with the TV's heading) on the same scenes:
    on every scene, on those with several centrelines (`_multi`), and on those where the
    choice is real, the second-best centreline more than `DISTINCT_CHOICE_M` farther from the
    ground truth than C* (`_distinct`)."""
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
        displacement = average_displacement(lines, scene.future_xy[0], scene.future_valid[0])
        target = jnp.argmin(displacement)  # C*, as `training_centreline` picks it
        picked = jnp.argmax(model.logits(params, scene, lines)) == target
        aligned = heading_baseline(scene, lines) == target
        several = jnp.sum(lines.mask) > 1
        second = jnp.sort(displacement)[1] if displacement.shape[0] > 1 else jnp.inf
        distinct = several & (second - displacement[target] > DISTINCT_CHOICE_M)
        return {
            "top1_accuracy": picked.astype(jnp.float32),
            "heading_baseline_accuracy": aligned.astype(jnp.float32),
            # The accuracies where there is a choice at all.
            "top1_accuracy_multi": jnp.where(several, picked, jnp.nan),
            "heading_baseline_accuracy_multi": jnp.where(several, aligned, jnp.nan),
            "top1_accuracy_distinct": jnp.where(distinct, picked, jnp.nan),
            "heading_baseline_accuracy_distinct": jnp.where(distinct, aligned, jnp.nan),
            "distinct_choice": distinct.astype(jnp.float32),
            "distinct_choice_multi": jnp.where(several, distinct, jnp.nan),
            "num_centrelines": jnp.sum(lines.mask).astype(jnp.float32),
        }

    record = config_record(config)
    record["history_steps"] = history_steps
    return Task("lane_scorer", init, loss, evaluate, model_config=record), model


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


FRAMES = ("cartesian", "sd")
HISTORIES = ("full", "dropout", "none")
HISTORY_DROPOUT = 0.5


def model_input(scene, history: str, rng=None):
    """The scene a predictor sees: its TV history kept ("full"), dropped in half the training
    samples ("dropout", given an rng; kept at inference) or always dropped ("none")."""
    if history == "none":
        return drop_tv_history(scene)
    if history == "dropout" and rng is not None:
        return maybe_drop_tv_history(scene, rng, HISTORY_DROPOUT)
    return scene


def calibrated_prediction(model: Model, params, scene, graph, history: str, temperature=1.0):
    """The prediction validation and the benchmark score: the model on its inference input
    (`model_input`), its probabilities scaled by `temperature` if the model calibrates them."""
    pred = model.apply(params, model_input(scene, history), graph)
    if not model.calibrate_probabilities:
        return pred
    return calibration.temperature_scale(pred, temperature)


def predictor_task(
    model: Model, *, frame: str = "cartesian", history: str = "full", prior=None, name=None
) -> Task:
    """A `Model` trained in the TV frame ("cartesian") or in the frame of C* with the loss in
    Frenet coordinates ("sd"), with the TV history kept, dropped out or removed. Validation runs
    the model as the benchmark does: directly, or through the wrapper with greedy sampling
    (the lane scorer's `prior(scene, centrelines)` if given, else a uniform prior).

    For a model with `calibrate_probabilities`, the task's `fit` gives the data of the
    temperature fit (`sdwrap.calibration`): the model's prediction in its training frame, the
    TV's input as at inference, against the ground truth there; `evaluate` then takes the
    fitted temperature and applies it to the model's probabilities (per centreline, before
    greedy sampling, for SD).
    """
    if frame not in FRAMES or history not in HISTORIES:
        raise ValueError(f"frame {frame!r} / history {history!r}: expected {FRAMES} / {HISTORIES}")

    def training_frame(example: Example):
        scene, lines = example.scene, example.centrelines
        if frame == "sd":
            star = training_centreline(lines, scene.future_xy[0], scene.future_valid[0])
            scene = frame_of_training_centreline(scene, lines.xy, lines.point_mask, star)
        return scene

    def init(rng, example: Example, graph):
        return model.init(rng, example.scene, graph)

    def loss(params, example: Example, graph, rng):
        history_rng, model_rng = jax.random.split(rng)
        scene = training_frame(example)
        return model.loss(params, model_input(scene, history, history_rng), graph, model_rng)

    # The frame of C* moves every point of a scene, so the batch is sized in the frame it
    # trains in: the pairs within a radius are other pairs there.
    scenes_in_training_frame = jax.jit(jax.vmap(training_frame))

    def batch_sizes(examples: Example, graphs):
        scenes = examples.scene if frame == "cartesian" else scenes_in_training_frame(examples)
        return model.batch_sizes(scenes, graphs)

    def batch_loss(params, examples: Example, graphs, rngs, sizes):
        split = jax.vmap(jax.random.split)(rngs)  # as `loss` splits each example's key
        history_rngs, model_rngs = split[:, 0], split[:, 1]

        def one(example, rng):
            return model_input(training_frame(example), history, rng)

        scenes = jax.vmap(one)(examples, history_rngs)
        return model.batch_loss(params, scenes, graphs, model_rngs, sizes)

    def fit(params, example: Example, graph):
        scene = training_frame(example)
        pred = model.apply(params, model_input(scene, history), graph)
        return calibration.fit_data(pred, scene.future_xy[0], scene.future_valid[0])

    def evaluate(params, example: Example, graph, temperature=1.0):
        def predict(s):
            return calibrated_prediction(model, params, s, graph, history, temperature)

        scene, lines = example.scene, example.centrelines
        if frame == "cartesian":
            pred = predict(scene)
        else:
            c = wrap_predict(predict, scene, lines.xy, lines.point_mask, lines.mask)
            p_c = None if prior is None else prior(scene, lines)
            pred = aggregate.greedy_sampling(c, p_c)
        return metrics.prediction_metrics(pred, scene)

    return Task(
        name or model.name, init, loss, evaluate, model.graph_fn, model.pool_loss,
        fit=fit if model.calibrate_probabilities else None,
        model_config=config_record(model.config),
        batch_sizes=batch_sizes if model.batch_loss else None,
        batch_loss=batch_loss if model.batch_loss else None,
    )  # fmt: skip
