"""The contract every learned predictor meets, so that the wrapper and the training loop drive
LaneGCN, MultiPath++ and the lane scorer alike.

A model is written for ONE scene (no batch axis) in whatever frame it is handed; batches are a
`jax.vmap` outside, and so are the N centrelines of the wrapper. That is what keeps a model from
knowing whether it runs in a Cartesian or a Frenet frame. Layers that need batch statistics
(BatchNorm) therefore do not fit; models use layer or group normalisation instead.

Frame-independent, host-side inputs (LaneGCN's dilated lane-graph lists) are the model's
`graph`: computed once per scene from the numpy `Scene` by `Model.graph_fn`, batched by stacking,
and passed unchanged to every frame of that scene.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import jax

from sdwrap.scene import Prediction, Scene

Params = Any
Graph = Any


def no_graph(scene: Scene) -> None:
    """For models that read nothing but the `Scene`."""
    del scene
    return None


@dataclasses.dataclass(frozen=True)
class Model:
    """A predictor as pure functions over one scene.

    init(rng, scene, graph) -> params: a pytree (Orbax saves it as it is).
    apply(params, scene, graph) -> Prediction with (K, Tf, 2) trajectories in the scene's frame.
    loss(params, scene, graph, rng) -> (scalar loss, dict of scalar diagnostics), against the
      TV's ground truth `scene.future_xy[0]` in the scene's frame; `rng` drives dropout or any
      other training-time randomness.
    graph_fn(scene with numpy arrays) -> graph pytree of numpy arrays (fixed shapes per config).
    pool_loss(diagnostics with a batch axis, padding examples zeroed) -> the batch loss, for
      models whose loss is normalised over the whole batch rather than per scene (LaneGCN
      averages over all supervised actors of the batch); None: the mean of per-scene losses.
    batch_sizes(numpy scenes, graphs) -> static sizes or None, batch_loss(params, scenes,
      graphs, rngs, sizes), batch_apply(params, scenes, graphs, sizes): optional, for models that
      run a batch faster as a whole than scene by scene (LaneGCN: the batch as one flat graph,
      `lanegcn_flat`). `batch_sizes` runs on the host per batch (its value is hashable: a step
      compiles once per value); the other two equal `jax.vmap` of `loss` / `apply` within float32
      rounding, and are that vmap where sizes is None. The training step and the speed
      benchmark use them; the wrapper, whose vmap over centrelines needs the per-scene
      functions, does not.
    calibrate_probabilities: `apply`'s probabilities only rank the modes (scores not trained as
      a likelihood), so training fits them a temperature (`sdwrap.calibration`) that evaluation
      and the benchmark apply.
    scores_nearest_mode: its probabilities are trained as the chance that a mode is the one
      nearest the ground truth (winner-takes-all scores: LaneGCN's hinge, MultiPath++'s
      winner-takes-all or classifier losses), not as a mixture density's weights; the
      benchmark can rank such a model's output by the chance of a hit
      (`sdwrap.aggregate.rank_by_hit_probability`, `--ranking=hit_probability`).
    config: the settings it was built from (a dataclass, or None): recorded with every
      checkpoint, so that a checkpoint is never restored into a model built differently with
      the same parameter shapes (another output frame or loss, say).
    """

    name: str
    init: Callable[[jax.Array, Scene, Graph], Params]
    apply: Callable[[Params, Scene, Graph], Prediction]
    loss: Callable[[Params, Scene, Graph, jax.Array], tuple[jax.Array, dict[str, jax.Array]]]
    graph_fn: Callable[[Scene], Graph] = no_graph
    pool_loss: Callable[[dict[str, jax.Array]], jax.Array] | None = None
    batch_sizes: Callable | None = None
    batch_loss: Callable | None = None
    batch_apply: Callable | None = None
    calibrate_probabilities: bool = False
    scores_nearest_mode: bool = False
    config: Any = None
