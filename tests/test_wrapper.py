"""The Frenet wrapper: one vmapped call over centrelines equals a loop, masks hold, an identity
frame hands the model's own output back, and one compiled function serves any number of valid
centrelines."""

import math

import jax
import jax.numpy as jnp
import numpy as np
from roads import arc, graph, lane_area, line, scenario, then_straight

from sdwrap import aggregate
from sdwrap.centrelines import find_centrelines, training_centreline
from sdwrap.models.constant_acceleration import constant_acceleration
from sdwrap.scene import Prediction, build_scene, to_device
from sdwrap.wrapper import (
    frame_of_training_centreline,
    predict_along_centrelines,
    predict_in_frame,
    wrap_predict,
)


def three_way_scene():
    """The TV approaches a three-way split 10 m ahead: straight, 45 deg left, 60 deg right."""
    left = arc((10, 0), 0.0, 30.0, math.radians(45))
    right = arc((10, 0), 0.0, 25.0, -math.radians(60))
    lanes = graph(
        A=(line((-60, 0), (10, 0)), ("B", "C", "D")),
        B=(line((10, 0), (200, 0)), ()),
        C=(np.concatenate([left, then_straight(left, 150)[1:]]), ()),
        D=(np.concatenate([right, then_straight(right, 150)[1:]]), ()),
    )
    scene = build_scene(scenario(lanes, drivable=lane_area(lanes)))
    lines = find_centrelines(scene)
    assert int(np.sum(lines.mask)) == 3
    return to_device(scene), lines


def bending_model(scene):
    """A model whose output depends on its input frame (unlike a constant): it steers towards
    y = 0 of the frame it is given, as a lane follower would in a Frenet frame."""
    pred = constant_acceleration(scene)
    y0 = scene.agent_xy[0, -1, 1]
    decay = jnp.exp(-jnp.arange(pred.trajectories.shape[1]) / 10.0)
    ys = y0 * decay[None, :]
    return pred.replace(trajectories=pred.trajectories.at[..., 1].set(ys))


def test_one_vmapped_call_equals_a_loop_over_centrelines():
    scene, lines = three_way_scene()
    c = jax.jit(wrap_predict, static_argnums=0)(
        bending_model, scene, lines.xy, lines.point_mask, lines.mask
    )
    for i in range(3):
        one = predict_in_frame(bending_model, scene, lines.xy[i], lines.point_mask[i])
        np.testing.assert_allclose(c.trajectories[i], one.trajectories, atol=1e-4)
        np.testing.assert_allclose(c.probabilities[i], one.probabilities, atol=1e-6)
    # The three frames differ, so their candidates do: the wrapper really ran per centreline.
    ends = np.asarray(c.trajectories[:3, 0, -1])
    assert np.min(np.linalg.norm(ends[:, None] - ends[None], axis=-1) + 1e3 * np.eye(3)) > 5.0


def test_masked_centrelines_never_contribute_a_candidate():
    scene, lines = three_way_scene()
    xy = np.asarray(lines.xy).copy()
    mask = np.asarray(lines.mask).copy()
    mask[1] = False
    xy[1] = np.nan  # garbage under the mask must not leak anywhere
    xy[5] = 1e6
    c = wrap_predict(bending_model, scene, xy, lines.point_mask, mask)
    assert not np.any(c.mode_mask[1]) and not np.any(c.mode_mask[3:])
    assert np.all(c.probabilities[1] == 0) and np.all(c.probabilities[3:] == 0)
    assert np.all(np.isfinite(c.trajectories))
    full = wrap_predict(bending_model, scene, lines.xy, lines.point_mask, lines.mask)
    keep = np.array([0, 2])
    np.testing.assert_allclose(c.trajectories[keep], full.trajectories[keep], atol=1e-5)
    for variant in ("up", "up_all", "gs", "km"):
        prior = jnp.array([0.2, 0.5, 0.3, 0, 0, 0, 0, 0])
        pred = aggregate.aggregate(variant, c, prior=prior)
        chosen = np.asarray(pred.trajectories)[np.asarray(pred.mode_mask)]
        masked_ends = np.asarray(full.trajectories[1, :, -1])
        for end in chosen[:, -1]:
            assert np.min(np.linalg.norm(masked_ends - end, axis=-1)) > 1e-3, variant


def test_a_straight_centreline_through_the_tv_hands_back_the_models_own_output():
    """On a straight centreline along the TV's x axis the Frenet frame is the TV frame, so the
    wrapped model's one set of K trajectories is the model's own."""
    lanes = graph(A=(line((-60, 0), (200, 0)), ()))
    scene = to_device(build_scene(scenario(lanes, drivable=lane_area(lanes))))
    lines = find_centrelines(scene)
    assert int(np.sum(lines.mask)) == 1
    c = wrap_predict(bending_model, scene, lines.xy, lines.point_mask, lines.mask)
    own = bending_model(scene)
    np.testing.assert_allclose(c.trajectories[0], own.trajectories, atol=2e-3)
    np.testing.assert_allclose(c.probabilities[0], own.probabilities, atol=1e-6)
    up = aggregate.uniform_prior(c)
    np.testing.assert_allclose(
        np.sort(np.asarray(up.trajectories)[..., 0], axis=0),
        np.sort(np.asarray(own.trajectories)[..., 0], axis=0),
        atol=2e-3,
    )
    assert abs(float(jnp.sum(up.probabilities)) - 1.0) < 1e-6


def test_one_compiled_call_serves_any_number_of_valid_centrelines():
    scene, lines = three_way_scene()
    run = jax.jit(lambda xy, pm, m: predict_along_centrelines(bending_model, scene, xy, pm, m))
    for valid in (1, 2, 3):
        mask = np.arange(lines.mask.shape[0]) < valid
        pred: Prediction = run(lines.xy, lines.point_mask, mask)
        k = pred.probabilities.shape[0] // lines.mask.shape[0]
        assert int(np.sum(pred.mode_mask)) == valid * k
        assert abs(float(jnp.sum(pred.probabilities)) - 1.0) < 1e-5
        assert np.all(np.isfinite(pred.trajectories))
    assert run._cache_size() == 1


def test_the_training_frame_puts_the_ground_truth_in_frenet_coordinates():
    """A future that follows the left branch: C* is that branch, and in its frame the future
    has d close to 0 and s increasing by the distance travelled."""
    left = arc((10, 0), 0.0, 30.0, math.radians(45))
    lanes = graph(
        A=(line((-60, 0), (10, 0)), ("B", "C")),
        B=(line((10, 0), (200, 0)), ()),
        C=(np.concatenate([left, then_straight(left, 150)[1:]]), ()),
    )
    path = np.concatenate([line((0, 0), (10, 0)), left[1:]])
    s = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))])
    travelled = np.arange(1, 31) * 1.0
    future = np.stack(
        [np.interp(travelled, s, path[:, 0]), np.interp(travelled, s, path[:, 1])], -1
    )
    scene = to_device(build_scene(scenario(lanes, future_xy=future, drivable=lane_area(lanes))))
    lines = find_centrelines(scene)
    star = training_centreline(lines, scene.future_xy[0], scene.future_valid[0])
    assert int(star) == 1  # the straight branch is first, the left one second
    local = frame_of_training_centreline(scene, lines.xy, lines.point_mask, star)
    np.testing.assert_allclose(local.future_xy[0, :, 1], 0.0, atol=0.05)
    np.testing.assert_allclose(local.future_xy[0, :, 0], travelled, atol=0.05)
