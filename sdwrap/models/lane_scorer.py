"""The lane scorer: p(C) over one scene's centrelines, the prior of the wrapper's aggregation.

The paper's appendix model. Inputs, both Cartesian in the TV frame: the TV's past trajectory and
a sequence of poses along the centreline ahead of the TV. Each goes through one linear layer,
the two are concatenated, and an MLP with two hidden layers of 512 gives one score per
centreline; a softmax over the scene's valid centrelines gives p(C). Trained with cross-entropy
against C*, the centreline closest to the ground truth (`sdwrap.centrelines.training_centreline`).

Shape legend: N centrelines, M points per centreline, Th history steps.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from flax import nnx

from sdwrap import frenet
from sdwrap.centrelines import Centrelines, training_centreline
from sdwrap.frenet import usable_centrelines
from sdwrap.models.nnx_functional import functional
from sdwrap.scene import Scene


@dataclasses.dataclass(frozen=True)
class LaneScorerConfig:
    """num_poses poses every pose_spacing_m ahead of the TV (the 110 m of the search by
    default); input_width: each input's linear layer; hidden: the MLP's hidden widths;
    scale_m: coordinates are divided by it so inputs are of order one."""

    num_poses: int = 23
    pose_spacing_m: float = 5.0
    input_width: int = 128
    hidden: tuple[int, ...] = (512, 512)
    scale_m: float = 50.0


def centreline_poses(scene: Scene, xy, point_mask, config: LaneScorerConfig) -> jax.Array:
    """(num_poses, 4) (x, y, cos yaw, sin yaw) along one centreline from the TV's projection."""
    frame = frenet.make_frame(xy, point_mask, origin=scene.agent_xy[0, -1])
    s = jnp.arange(config.num_poses, dtype=jnp.float32) * config.pose_spacing_m
    points, yaw = frenet.unproject(frame, jnp.stack([s, jnp.zeros_like(s)], -1))
    return jnp.concatenate(
        [points / config.scale_m, jnp.cos(yaw)[:, None], jnp.sin(yaw)[:, None]], -1
    )


def history_features(scene: Scene, config: LaneScorerConfig) -> jax.Array:
    """(Th * 3,) the TV's past positions (scaled, zero where invalid) and their validity."""
    valid = scene.agent_valid[0]
    xy = jnp.where(valid[:, None], scene.agent_xy[0], 0.0) / config.scale_m
    return jnp.concatenate([xy, valid[:, None].astype(xy.dtype)], -1).reshape(-1)


class LaneScorer(nnx.Module):
    def __init__(self, history_size: int, config: LaneScorerConfig, *, rngs: nnx.Rngs):
        width = config.input_width
        self.history = nnx.Linear(history_size, width, rngs=rngs)
        self.poses = nnx.Linear(config.num_poses * 4, width, rngs=rngs)
        sizes = (2 * width, *config.hidden)
        self.hidden = nnx.List(
            [nnx.Linear(a, b, rngs=rngs) for a, b in zip(sizes[:-1], sizes[1:], strict=True)]
        )
        self.score = nnx.Linear(sizes[-1], 1, rngs=rngs)

    def __call__(self, history: jax.Array, poses: jax.Array) -> jax.Array:
        """history (H,), poses (N, P * 4) -> (N,) scores."""
        h = jnp.broadcast_to(self.history(history), (poses.shape[0], self.history.out_features))
        x = jnp.concatenate([h, self.poses(poses)], -1)
        for layer in self.hidden:
            x = jax.nn.relu(layer(x))
        return self.score(x)[:, 0]


@dataclasses.dataclass(frozen=True)
class LaneScorerModel:
    """Pure functions of the lane scorer for one scene (vmap for batches).

    logits(params, scene, centrelines) -> (N,) scores, -inf at invalid centrelines;
    prior(...) -> (N,) p(C), zero at invalid centrelines (uniform if none is valid is moot: all
      zero); loss(params, scene, centrelines) -> (cross-entropy against C*, diagnostics).
    """

    config: LaneScorerConfig
    history_steps: int

    @property
    def _module(self):
        return functional(lambda rngs: LaneScorer(self.history_steps * 3, self.config, rngs=rngs))

    def init(self, rng: jax.Array):
        return self._module.init(rng)

    def _scores(self, params, scene: Scene, centrelines: Centrelines):
        """((N,) raw scores, (N,) usable-centreline mask)."""
        xy, point_mask, valid = usable_centrelines(
            centrelines.xy, centrelines.point_mask, centrelines.mask
        )
        poses = jax.vmap(lambda a, m: centreline_poses(scene, a, m, self.config))(xy, point_mask)
        scores = self._module.bind(params)(
            history_features(scene, self.config), poses.reshape(poses.shape[0], -1)
        )
        return scores, valid

    def logits(self, params, scene: Scene, centrelines: Centrelines) -> jax.Array:
        scores, valid = self._scores(params, scene, centrelines)
        return jnp.where(valid, scores, -jnp.inf)

    # The mask, not isfinite(logits), says which centrelines count: a NaN score from diverged
    # parameters must reach the loss and the prior, not pass for an invalid centreline.
    def prior(self, params, scene: Scene, centrelines: Centrelines) -> jax.Array:
        logits, valid = self._scores(params, scene, centrelines)
        return jnp.where(valid, jax.nn.softmax(jnp.where(valid, logits, -1e30)), 0.0)

    def loss(self, params, scene: Scene, centrelines: Centrelines):
        logits, valid = self._scores(params, scene, centrelines)
        target = training_centreline(centrelines, scene.future_xy[0], scene.future_valid[0])
        safe = jnp.where(valid, logits, -1e30)
        log_p = safe - jax.nn.logsumexp(safe)
        loss = -log_p[target]
        correct = jnp.argmax(safe) == target
        return loss, {"top1_accuracy": correct.astype(jnp.float32)}


def heading_baseline(scene: Scene, centrelines: Centrelines, lookahead_m: float = 30.0):
    """Index () of the centreline most aligned with the TV's heading: the smallest angle between
    the TV's current heading and the chord from the TV's projection to the point `lookahead_m`
    ahead on the line (every branch starts on the same lane, so the tangent at the TV itself
    cannot tell them apart). Ties go to the lower index."""
    xy, point_mask, valid = usable_centrelines(
        centrelines.xy, centrelines.point_mask, centrelines.mask
    )
    origin = scene.agent_xy[0, -1]
    sd = jnp.array([[0.0, 0.0], [lookahead_m, 0.0]], jnp.float32)

    def angle(a, m):
        ends = frenet.from_frenet(sd, a, m, origin=origin)
        chord = ends[1] - ends[0]
        return jnp.abs(
            frenet.wrap_angle(jnp.arctan2(chord[1], chord[0]) - scene.agent_heading[0, -1])
        )

    angles = jnp.where(valid, jax.vmap(angle)(xy, point_mask), jnp.inf)
    return jnp.argmin(angles).astype(jnp.int32)


__all__ = [
    "LaneScorerConfig",
    "LaneScorerModel",
    "centreline_poses",
    "heading_baseline",
    "history_features",
]
