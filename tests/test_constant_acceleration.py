"""CA and CA-SD baselines: kinematics, the Prediction contract, and staying on a curved road."""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from roads import NUM_FUTURE, SPEED_MPS, arc, graph, lane_area, line, scenario, then_straight

from sdwrap import metrics
from sdwrap.baselines import constant_acceleration_sd
from sdwrap.centrelines import find_centrelines
from sdwrap.models.constant_acceleration import constant_acceleration, current_motion
from sdwrap.scene import build_scene, to_device


def curved_road(turn_rad=math.pi / 2, radius_m=30.0):
    r"""A road that runs straight past the TV, then bends (left for turn_rad > 0).

             ___ bend of radius 30 m starting 10 m ahead
            /
    TV ->--'      the TV has driven straight at 10 m/s for 2 s; it has not started turning
    """
    approach = line((-60, 0), (10, 0))
    bend = arc((10, 0), 0.0, radius_m, turn_rad)
    lanes = graph(
        approach=(approach, ("bend",)),
        bend=(bend, ("exit",)),
        exit=(then_straight(bend, 80.0), ()),
    )
    return lanes, lane_area(lanes)


def ca_scene(lanes, area, **kwargs):
    return to_device(build_scene(scenario(lanes, drivable=area, **kwargs)))


def test_ca_modes_follow_the_kinematics_of_their_accelerations():
    lanes, area = curved_road()
    scene = ca_scene(lanes, area)
    pred = jax.jit(constant_acceleration)(scene)
    traj = np.asarray(pred.trajectories)
    assert traj.shape == (6, NUM_FUTURE, 2)
    speed, heading, a_t = (float(x) for x in current_motion(scene))
    assert speed == pytest.approx(SPEED_MPS, abs=1e-3)
    assert abs(heading) < 1e-4 and abs(a_t) < 1e-3
    t = 3.0
    expected_x = {0: 10 * t, 3: 10 * t, 4: 10 * t + 0.5 * 2 * t**2, 5: 10 * t + 0.5 * 4 * t**2}
    for mode, x in expected_x.items():
        assert traj[mode, -1, 0] == pytest.approx(x, abs=1e-3)
    # -4 m/s^2 from 10 m/s stops after 2.5 s at 12.5 m and stays there.
    np.testing.assert_allclose(traj[1, -6:, 0], 12.5, atol=1e-3)
    np.testing.assert_allclose(traj[..., 1], 0.0, atol=1e-4)
    np.testing.assert_allclose(np.asarray(pred.probabilities), 1 / 6, rtol=1e-6)


def test_ca_estimates_the_current_acceleration():
    lanes, area = curved_road()
    t = np.arange(-19, 1) * 0.1
    history = np.stack([10 * t + 0.5 * 1.5 * t**2, np.zeros(20)], -1)  # 1.5 m/s^2, 10 m/s now
    scene = ca_scene(lanes, area, history_xy=history)
    _, _, a_t = current_motion(scene)
    assert float(a_t) == pytest.approx(1.5, abs=0.05)


@pytest.mark.parametrize("turn_rad", [math.pi / 2, -math.pi / 2])
def test_ca_sd_stays_on_road_on_a_curve_where_ca_leaves_it(turn_rad):
    lanes, area = curved_road(turn_rad)
    scene = ca_scene(lanes, area)
    found = find_centrelines(scene)
    assert int(np.sum(found.mask)) == 1
    ca = jax.jit(constant_acceleration)(scene)
    ca_sd = jax.jit(constant_acceleration_sd)(scene, found.xy, found.point_mask, found.mask)
    orp = jax.jit(metrics.off_road_probability)
    edges, edge_mask = scene.drivable_edges, scene.drivable_edge_mask
    orp_ca = float(orp(ca.trajectories, ca.probabilities, ca.mode_mask, edges, edge_mask))
    orp_sd = float(orp(ca_sd.trajectories, ca_sd.probabilities, ca_sd.mode_mask, edges, edge_mask))
    assert orp_ca >= 0.5, orp_ca  # the fast modes go straight off the road
    assert orp_sd < orp_ca
    assert orp_sd == 0.0
    # The zero-acceleration CA-SD mode ends 30 m along the road, on the bend.
    end = np.asarray(ca_sd.trajectories)[3, -1]
    centre = np.array([10.0, 30.0 * np.sign(turn_rad)])
    assert np.linalg.norm(end - centre) == pytest.approx(30.0, abs=0.2)


def test_ca_sd_masks_the_modes_of_padded_centrelines():
    r"""A fork gives two centrelines out of N_max = 8: 12 valid modes of 48."""
    approach = line((-60, 0), (10, 0))
    left = arc((10, 0), 0.0, 40.0, 0.8)
    right = arc((10, 0), 0.0, 40.0, -0.8)
    lanes = graph(
        approach=(approach, ("left", "right")),
        left=(np.concatenate([left, then_straight(left, 90)[1:]]), ()),
        right=(np.concatenate([right, then_straight(right, 90)[1:]]), ()),
    )
    scene = ca_scene(lanes, lane_area(lanes))
    found = find_centrelines(scene)
    pred = jax.jit(constant_acceleration_sd)(scene, found.xy, found.point_mask, found.mask)
    assert pred.trajectories.shape == (48, NUM_FUTURE, 2)
    mask = np.asarray(pred.mode_mask)
    assert mask.sum() == 12 and mask[:12].all()
    probs = np.asarray(pred.probabilities)
    assert probs[mask].sum() == pytest.approx(1.0, abs=1e-6) and np.all(probs[~mask] == 0)
    assert np.all(np.isfinite(np.asarray(pred.trajectories)))
    # One branch bends left, the other right.
    ends_y = np.asarray(pred.trajectories)[[3, 9], -1, 1]
    assert ends_y[0] * ends_y[1] < 0


def test_ca_sd_gradients_through_the_wrapper_are_finite():
    lanes, area = curved_road()
    scene = ca_scene(lanes, area)
    found = find_centrelines(scene)

    def loss(agent_xy):
        pred = constant_acceleration_sd(
            scene.replace(agent_xy=agent_xy), found.xy, found.point_mask, found.mask
        )
        return jnp.sum(jnp.where(pred.mode_mask[:, None, None], pred.trajectories, 0.0) ** 2)

    grad = jax.jit(jax.grad(loss))(scene.agent_xy)
    assert np.all(np.isfinite(np.asarray(grad)))


def test_ca_sd_follows_the_centreline_with_its_lateral_offset_kept():
    """A TV 1 m left of its lane centre and heading 5 degrees off it: along the centreline,
    every CA-SD mode keeps d = 1 m instead of drifting with the heading error."""
    lanes = graph(A=(line((-60, 0), (200, 0)), ()))
    heading = math.radians(5)
    back = 10.0 * 0.1 * np.arange(19, -1, -1)
    history = np.stack([-back * math.cos(heading), 1.0 - back * math.sin(heading)], -1)
    scene = ca_scene(lanes, lane_area(lanes), history_xy=history)
    lines = find_centrelines(scene)
    pred = constant_acceleration_sd(scene, lines.xy, lines.point_mask, lines.mask)
    kept = np.asarray(pred.trajectories)[np.asarray(pred.mode_mask)]
    from sdwrap.frenet import to_frenet

    d = jax.vmap(lambda t: to_frenet(t, lines.xy[0], lines.point_mask[0]))(jnp.asarray(kept))
    np.testing.assert_allclose(d[..., 1], 1.0, atol=0.15)


def test_the_tv_view_is_all_ca_reads_so_its_predictions_are_the_same():
    """CA-SD runs on `tv_view(scene)`, the TV alone (the wrapper then transforms 20 points per
    centreline, not the map): CA and CA-SD give the same trajectories as on the whole scene, on
    a scene with other agents and a fork."""
    from sdwrap.baselines import ca, ca_in_frame, tv_view
    from sdwrap.wrapper import predict_along_centrelines

    approach = line((-60, 0), (10, 0))
    left = arc((10, 0), 0.0, 40.0, 0.8)
    lanes = graph(
        approach=(approach, ("left", "ahead")),
        left=(np.concatenate([left, then_straight(left, 90)[1:]]), ()),
        ahead=(line((10, 0), (150, 0)), ()),
    )
    one = scenario(lanes, drivable=lane_area(lanes))
    oncoming = np.stack([np.linspace(60, 30, one.tracks_xy.shape[1]), np.full(50, 3.5)], -1)
    two = dataclasses.replace(
        one, tracks_xy=np.concatenate([one.tracks_xy, oncoming[None]]),
        tracks_valid=np.ones((2, 50), bool), agent_types=np.repeat(one.agent_types, 2),
    )  # fmt: skip
    scene = to_device(build_scene(two))
    assert int(np.sum(scene.agent_mask)) == 2
    view = tv_view(scene)
    assert view.agent_xy.shape[0] == 1 and not np.any(view.lane_mask)
    found = find_centrelines(scene)
    whole = jax.jit(lambda s: predict_along_centrelines(ca_in_frame, s, found.xy,
                                                        found.point_mask, found.mask))  # fmt: skip
    for a, b in ((ca(scene), ca(view)), (whole(scene), whole(view))):
        np.testing.assert_array_equal(np.asarray(a.trajectories), np.asarray(b.trajectories))
        np.testing.assert_array_equal(np.asarray(a.probabilities), np.asarray(b.probabilities))
