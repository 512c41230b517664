"""`sdwrap.data.motion` (behind `benchmarks/tv_motion.py`): TVs whose speeds are known."""

from __future__ import annotations

import numpy as np

from sdwrap.data.motion import tv_motion


def _scenes(speeds_mps, noise_m=0.0, seed=0):
    """TVs driving along x at the given speeds (10 Hz, 20 + 30 steps), with white noise."""
    rng = np.random.default_rng(seed)
    S, A, th, tf = len(speeds_mps), 3, 20, 30
    t = np.arange(-th + 1, tf + 1) / 10.0
    xy = np.zeros((S, A, th + tf, 2))
    xy[:, 0, :, 0] = np.asarray(speeds_mps)[:, None] * t
    xy += rng.normal(0.0, noise_m, xy.shape)
    valid = np.ones((S, A, th + tf), bool)
    agent_mask = np.zeros((S, A), bool)
    agent_mask[:, :2] = True
    lane_mask = np.ones((S, 5), bool)
    return xy[:, :, :th], valid[:, :, :th], xy[:, :, th:], valid[:, :, th:], agent_mask, lane_mask


def test_speeds_travel_and_shares_of_known_tvs():
    m = tv_motion(*_scenes([0.0, 1.0, 3.0, 12.0]))
    assert m["scenes"] == 4
    np.testing.assert_allclose(m["speed_mean"], 4.0)
    np.testing.assert_allclose(m["shares"], [25.0, 25.0, 25.0, 0.0, 25.0, 0.0])
    np.testing.assert_allclose(m["travel_mean"], 3.0 * 4.0)  # 3 s of future
    assert m["agents_mean"] == 2.0 and m["lanes_mean"] == 5.0


def test_tracking_noise_does_not_read_as_speed():
    """0.1 m of white noise at 10 Hz is 1.4 m/s step to step; over 1 s it is 0.14 m/s."""
    m = tv_motion(*_scenes(np.zeros(400), noise_m=0.1))
    assert m["speed_mean"] < 0.3 and m["shares"][0] > 95.0


def test_a_tv_without_its_last_second_or_future_is_left_out():
    xy, valid, fxy, fvalid, amask, lmask = _scenes([2.0, 8.0])
    valid[1, 0, -11] = False  # the second TV's speed cannot be timed
    fvalid[0, 0, :] = False  # the first TV has no future
    fvalid[1, 0, 10:] = False  # the second one's future ends after 1 s
    m = tv_motion(xy, valid, fxy, fvalid, amask, lmask)
    np.testing.assert_allclose(m["speed_mean"], 2.0)
    np.testing.assert_allclose(m["travel_mean"], 8.0)
