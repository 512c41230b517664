"""The Frenet wrapper: run an unchanged model once per centreline, in one vmapped call.

Shape legend: N centrelines, M points per centreline, K modes per centreline, Tf future steps.

`wrap_predict` transforms the scene into every centreline's Frenet frame, runs the model there
and maps its trajectories back to the scene's Cartesian frame: the N * K `Candidates` with
p(t | C) and the centreline of each. `sdwrap.aggregate` reduces them to K-hat modes (uniform or
lane-scoring prior, greedy endpoint NMS, k-means, privileged). `predict_along_centrelines` is
the "UP-all" shortcut: every candidate, flattened, under a uniform prior.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
from flax import struct

from sdwrap import frenet
from sdwrap.frenet import usable_centrelines
from sdwrap.scene import Prediction, Scene


@struct.dataclass
class Candidates:
    """The wrapper's raw output for one scene, in the scene's Cartesian frame.

    trajectories (N, K, Tf, 2); probabilities (N, K): p(t | C), summing to 1 over the valid
    modes of each valid centreline (0 elsewhere); mode_mask (N, K): false for every mode of an
    invalid centreline; centreline_mask (N,).
    """

    trajectories: jax.Array
    probabilities: jax.Array
    mode_mask: jax.Array
    centreline_mask: jax.Array


def predict_in_frame(predict: Callable[[Scene], Prediction], scene: Scene, line, line_mask):
    """`predict` run on `scene` in the Frenet frame of one centreline, trajectories mapped back."""
    local, frame = frenet.scene_and_frame(scene, line, line_mask)
    pred = predict(local)
    shape = pred.trajectories.shape
    back, _ = frenet.unproject(frame, pred.trajectories.reshape(-1, 2))
    return pred.replace(trajectories=back.reshape(shape))


def wrap_predict(
    predict: Callable[[Scene], Prediction],
    scene: Scene,
    centrelines_xy,
    centrelines_point_mask,
    centrelines_mask,
) -> Candidates:
    """All N * K candidates of `predict` run in each centreline's Frenet frame, in Cartesian.

    predict: one scene (in whatever frame it is handed) -> `Prediction` with (K, Tf, 2)
      trajectories; it never learns which frame that is.
    scene: one Cartesian TV-frame scene; centrelines_xy (N, M, 2) with (N, M) point masks and
      an (N,) mask, as `sdwrap.centrelines.find_centrelines` gives them. All N run in one vmap,
      so the call compiles once per N_max whatever the number of valid centrelines.
    """
    xy, point_mask, valid = usable_centrelines(
        centrelines_xy, centrelines_point_mask, centrelines_mask
    )
    preds = jax.vmap(lambda line, m: predict_in_frame(predict, scene, line, m))(xy, point_mask)
    mode_mask = preds.mode_mask & valid[:, None]
    return Candidates(
        trajectories=preds.trajectories,
        probabilities=jnp.where(mode_mask, preds.probabilities, 0.0),
        mode_mask=mode_mask,
        centreline_mask=valid,
    )


def predict_along_centrelines(
    predict: Callable[[Scene], Prediction],
    scene: Scene,
    centrelines_xy,
    centrelines_point_mask,
    centrelines_mask,
) -> Prediction:
    """UP-all: every one of the N * K candidates, p(C) uniform over the valid centrelines.

    Returns trajectories (N * K, Tf, 2), probabilities p(t | C) / N_valid (N * K,) and mode_mask
    (N * K,); candidate i comes from centreline i // K.
    """
    c = wrap_predict(predict, scene, centrelines_xy, centrelines_point_mask, centrelines_mask)
    n, k = c.probabilities.shape
    count = jnp.maximum(jnp.sum(c.centreline_mask), 1)
    return Prediction(
        trajectories=c.trajectories.reshape(n * k, *c.trajectories.shape[2:]),
        probabilities=(c.probabilities / count).reshape(n * k),
        mode_mask=c.mode_mask.reshape(n * k),
    )


def frame_of_training_centreline(scene: Scene, centrelines_xy, centrelines_point_mask, index):
    """The training side: `scene` (ground truth included) in the Frenet frame of centreline
    `index` (C*, from `sdwrap.centrelines.training_centreline`), so a loss on
    `future_xy[0]` is a loss in Frenet coordinates."""
    xy, point_mask, _ = usable_centrelines(
        centrelines_xy, centrelines_point_mask, jnp.ones(centrelines_xy.shape[0], bool)
    )
    return frenet.scene_to_frenet(scene, xy[index], point_mask[index])
