"""Scene-attack perturbations (`sdwrap.attack`) against the analytic values of the spec.

Every attack is a lateral shear y += f(x) in the TV frame, zero before the border b = 5 m:

    y                                            smooth turn: P/3 at b + 10, then slope P/10
    |                              ___---        double turn: back to straight, P metres over
    |                      ___---                ripple road: 0 .. 2P, period 60 m
    |             ____---
    +---TV-----b--+--------+---------> x
    0          5  15
"""

from __future__ import annotations

import dataclasses
import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import shapely
from hypothesis import given, settings
from hypothesis import strategies as st
from roads import AV2_SAMPLE, graph, line, scenario

from sdwrap import attack as at
from sdwrap.centrelines import find_centrelines
from sdwrap.checks import InputError
from sdwrap.metrics import on_drivable_area
from sdwrap.scene import (
    AgentType,
    Scenario,
    SceneConfig,
    build_scene,
    polyline_yaw,
    stack_scenes,
)

B = 5.0
POWERS = at.SIGNED_POWERS
CODE = at.AttackConfig(code_derivative_bug=True)
DENSE = at.AttackConfig(radius_samples=60_001)  # a grid fine enough to find the sharpest point
SMALL = SceneConfig(max_agents=4, max_lanes=64, max_drivable_edges=512)
on_area = jax.jit(on_drivable_area)


def profile(x, attack, power):
    f, f1, f2 = at.lateral_profile(np.asarray(x, np.float32), attack, power)
    return np.asarray(f), np.asarray(f1), np.asarray(f2)


# ----------------------------------------------------------------------------------------------
# The lateral profiles.


@pytest.mark.parametrize("power", POWERS)
def test_smooth_turn_reaches_a_third_of_the_power_10_m_past_the_border_then_slopes_p_over_10(
    power,
):
    x = np.array([-20.0, 0.0, 4.99, B, B + 10.0, B + 20.0, B + 60.0])
    f, f1, f2 = profile(x, "smooth_turn", power)
    np.testing.assert_allclose(f[:4], 0.0, atol=1e-12)
    assert f[4] == pytest.approx(power / 3, rel=1e-6)
    np.testing.assert_allclose(f[5:], power / 3 + power / 10 * (x[5:] - B - 10), rtol=1e-6)
    np.testing.assert_allclose(f1[4:], power / 10, rtol=1e-6)
    np.testing.assert_allclose(f2[4:], 0.0, atol=1e-12)
    # The bend is a cubic, a = P / 3000, with curvature P / 50 just before its end.
    fb, _, fb2 = profile(B + 9.999, "smooth_turn", power)
    assert fb == pytest.approx(power / 3000 * 9.999**3, rel=1e-5)
    assert fb2 == pytest.approx(power / 50, rel=1e-3)


@pytest.mark.parametrize("power", POWERS)
def test_double_turn_shifts_road_by_power_metres(power):
    x = np.array([0.0, B + 10.0, B + 20.0, B + 40.0, B + 100.0])
    f, f1, f2 = profile(x, "double_turn", power)
    assert f[0] == 0.0
    assert f[1] == pytest.approx(power / 3, rel=1e-6)  # the first bend as the smooth turn
    np.testing.assert_allclose(f[2:], power, rtol=1e-6)
    np.testing.assert_allclose(f1[2:], 0.0, atol=1e-6)
    np.testing.assert_allclose(f2[2:], 0.0, atol=1e-12)


@pytest.mark.parametrize("power", POWERS)
def test_ripple_road_peaks_at_twice_the_power(power):
    x = B + np.linspace(0.0, 180.0, 3601)
    f, _, _ = profile(x, "ripple_road", power)
    peaks = np.isclose(x - B, 30.0) | np.isclose(x - B, 90.0) | np.isclose(x - B, 150.0)
    np.testing.assert_allclose(f[peaks], 2 * power, rtol=1e-5)
    assert np.max(np.abs(f)) == pytest.approx(2 * abs(power), rel=1e-6)
    assert np.all(f * np.sign(power) >= -1e-5)  # one-sided: 0 .. 2P
    assert profile(B - 0.01, "ripple_road", power)[0] == 0.0


@pytest.mark.parametrize("attack", at.ATTACKS)
def test_profile_derivatives_are_the_exact_ones(attack):
    """f' and f'' agree with autodiff of f away from the branch points."""
    x = np.linspace(-10.0, 120.0, 1301, dtype=np.float32)
    x = x[np.min(np.abs(x[:, None] - np.array([5.0, 15.0, 25.0])), axis=1) > 0.05]

    def f(xi):
        return at.lateral_profile(xi, attack, 7)[0]

    d1 = jax.vmap(jax.grad(f))(x)
    d2 = jax.vmap(jax.grad(jax.grad(f)))(x)
    _, f1, f2 = profile(x, attack, 7)
    np.testing.assert_allclose(f1, d1, atol=1e-5)
    np.testing.assert_allclose(f2, d2, atol=1e-5)


# ----------------------------------------------------------------------------------------------
# The 0.7 g speed limit: the table of spec 1.5 (R_min [m], v_max [m/s], rounded to 0.1).

TABLE = {
    # P: smooth (code), double (code), double (exact f', dense grid), ripple
    1: ((52.3, 18.9), (52.3, 18.9), (50.0, 18.5), (91.2, 25.0)),
    3: ((19.3, 11.5), (19.3, 11.5), (16.7, 10.7), (30.4, 14.4)),
    5: ((13.9, 9.8), (13.8, 9.7), (10.0, 8.3), (18.2, 11.2)),
    7: ((11.8, 9.0), (11.6, 8.9), (7.1, 7.0), (13.0, 9.5)),
    9: ((10.4, 8.4), (10.2, 8.4), (5.6, 6.2), (10.1, 8.3)),
}


def limit(attack, power, config):
    r, v = at.speed_limit(attack, power, config=config)
    return float(r), float(v)


def assert_rounds_to(got, want):
    # The table was rounded twice (to 0.01, then to 0.1, half up): 52.248 m prints as 52.3, so
    # an entry is within 0.05 + 0.005 of the value.
    for g, w in zip(got, want, strict=True):
        assert abs(g - w) <= 0.055, (got, want)


@pytest.mark.parametrize("power", sorted(TABLE))
@pytest.mark.parametrize("sign", [1, -1])
def test_min_radius_and_speed_match_the_spec_table(power, sign):
    smooth, double_code, double_exact, ripple = TABLE[power]
    p = sign * power
    # The code columns: the original's 100-point grid and its f' bug.
    assert_rounds_to(limit("smooth_turn", p, CODE), smooth)
    assert_rounds_to(limit("double_turn", p, CODE), double_code)
    assert_rounds_to(limit("ripple_road", p, CODE), ripple)
    # The exact-derivative column (dense grid): R_min = 50 / P at the end of the second bend.
    assert_rounds_to(limit("double_turn", p, DENSE), double_exact)
    assert limit("double_turn", p, DENSE)[0] == pytest.approx(50 / power, rel=1e-3)
    # The bug only touches the double turn: exact derivatives give the same smooth and ripple.
    assert_rounds_to(limit("smooth_turn", p, at.AttackConfig()), smooth)
    assert_rounds_to(limit("ripple_road", p, at.AttackConfig()), ripple)


def test_default_speed_limit_uses_exact_derivatives_on_the_100_point_grid():
    """Exact f' sharpens the double turn's second bend, even between grid points."""
    for power in (3, 5, 7, 9):
        exact = limit("double_turn", power, at.AttackConfig())
        assert 50 / power < exact[0] < TABLE[power][1][0] - 0.5
    assert at.AttackConfig().radius_range_m == (5.0, 65.0)


# ----------------------------------------------------------------------------------------------
# Hand-built scenes.


def road_scenario(tv_speed_mps: float = 10.0) -> Scenario:
    """A straight 7 m wide two-lane road along x; the TV drives along y = 0 at `tv_speed_mps`,
    agent 1 ahead of it at x = 20 .. 45 m (in the bent part), agent 2 behind at x = -60 .. -35.

        ----------------------------------------  y = 3.5
        2 2 2 >        TV TV TV *>   1 1 1 1 >    y = 0 / -1.75
        ----------------------------------------  y = -3.5
    """
    steps = np.arange(-19, 31) * 0.1
    tv = np.stack([tv_speed_mps * steps, np.zeros_like(steps)], -1)
    ahead = np.stack([20 + 5 * (steps + 1.9), np.full_like(steps, -1.75)], -1)
    behind = np.stack([-60 + 5 * (steps + 1.9), np.full_like(steps, 1.75)], -1)
    lanes = graph(a=(line((-150.0, 0.0), (250.0, 0.0), 2.0), ()))
    area = shapely.box(-150.0, -3.5, 250.0, 3.5)
    tracks = np.stack([tv, ahead, behind])
    return Scenario(
        scenario_id=f"road-{tv_speed_mps}",
        tracks_xy=tracks,
        tracks_valid=np.ones(tracks.shape[:2], bool),
        agent_types=np.full(3, int(AgentType.VEHICLE)),
        tv_index=0,
        lanes=lanes,
        drivable_area=area,
    )


SLOW = build_scene(road_scenario(5.0), SMALL)
FAST = build_scene(road_scenario(30.0), SMALL)


def test_long_drivable_edges_are_split_so_the_shear_bends_them():
    """The 400 m road has 4 polygon edges; the scene splits them to at most 2 m."""
    mask = np.asarray(FAST.drivable_edge_mask)
    edges = np.asarray(FAST.drivable_edges)[mask]
    length = np.linalg.norm(edges[:, 1] - edges[:, 0], axis=-1)
    assert len(edges) == 2 * (150 + 4) and length.max() <= 2.0 + 1e-4
    # A budget too small for 2 m raises the length instead, covering the same polygon.
    tight = build_scene(road_scenario(30.0), dataclasses.replace(SMALL, max_drivable_edges=64))
    assert int(tight.drivable_edge_mask.sum()) <= 64
    raw = build_scene(road_scenario(30.0), dataclasses.replace(SMALL, max_drivable_edge_m=None))
    assert int(raw.drivable_edge_mask.sum()) == 4
    ring = np.asarray(tight.drivable_edges)[np.asarray(tight.drivable_edge_mask)]
    assert shapely.Polygon(ring[:, 0]).area == pytest.approx(300 * 7.0, rel=1e-5)


@pytest.mark.parametrize("attack", at.ATTACKS)
def test_histories_behind_the_border_are_untouched(attack):
    for scene, power in ((SLOW, 9), (SLOW, -4), (FAST, 1)):
        out, info = at.perturb_scene(scene, attack, power)
        before, after = np.asarray(scene.agent_xy), np.asarray(out.agent_xy)
        behind = np.asarray(scene.agent_valid) & (before[..., 0] < B)
        behind[0] = False  # the TV is scaled when too fast
        np.testing.assert_array_equal(after[behind], before[behind])
        np.testing.assert_array_equal(out.agent_heading[behind], scene.agent_heading[behind])
        # The TV's history shape is kept: scaled by s about its current position (0, 0).
        np.testing.assert_allclose(after[0], float(info.scale) * before[0], atol=1e-5)
        # Agent 1 is in the bent part: sheared, not slowed.
        np.testing.assert_allclose(after[1], at.shear(before[1], attack, power), atol=1e-5)
    assert float(at.perturb_scene(SLOW, attack, 9)[1].scale) == 1.0


def test_fast_tv_is_slowed_to_the_lateral_limit_and_its_ground_truth_retimed():
    """At 30 m/s into a P = 9 smooth turn (v_max 8.4 m/s), s = v_max / 30; the pseudo ground
    truth follows the sheared path y = f(x) with every step s times as long."""
    out, info = at.perturb_scene(FAST, "smooth_turn", 9)
    v_max = limit("smooth_turn", 9, at.AttackConfig())[1]
    assert float(info.tv_speed_mps) == pytest.approx(30.0, rel=1e-4)
    assert float(info.speed_limit_mps) == pytest.approx(v_max, rel=1e-6)
    assert float(info.scale) == pytest.approx(v_max / 30.0, rel=1e-4)
    s = float(info.scale)
    hist = np.asarray(out.tv_history)
    assert np.linalg.norm(hist[-1] - hist[-2]) / 0.1 == pytest.approx(v_max, rel=1e-4)
    np.testing.assert_allclose(np.asarray(out.agent_velocity[0, -1]), [v_max, 0.0], rtol=1e-3)

    gt = np.asarray(out.tv_future)
    f = profile(gt[:, 0], "smooth_turn", 9)[0]
    np.testing.assert_allclose(gt[:, 1], f, atol=0.02)  # on the sheared lane centre
    sheared = np.asarray(at.shear(FAST.tv_future, "smooth_turn", 9))
    steps = np.linalg.norm(np.diff(np.concatenate([[[0, 0]], gt]), axis=0), axis=1)
    old = np.linalg.norm(np.diff(np.concatenate([[[0, 0]], sheared]), axis=0), axis=1)
    np.testing.assert_allclose(steps, s * old, rtol=0.01)
    # As the original: the first future point stays where the shear put it.
    keep = dataclasses.replace(at.AttackConfig(), retime_first_step=False)
    first = np.asarray(at.perturb_scene(FAST, "smooth_turn", 9, config=keep)[0].tv_future)
    np.testing.assert_allclose(first[0], sheared[0], atol=1e-5)
    # Other agents' futures are only sheared.
    np.testing.assert_allclose(
        out.future_xy[1], at.shear(FAST.future_xy[1], "smooth_turn", 9), atol=1e-5
    )


def test_slow_tv_keeps_its_speed_and_its_ground_truth_is_the_sheared_one():
    out, info = at.perturb_scene(SLOW, "ripple_road", -9)
    assert float(info.scale) == 1.0
    np.testing.assert_allclose(
        out.tv_future, at.shear(SLOW.tv_future, "ripple_road", -9), atol=1e-4
    )


def test_lanes_and_their_yaw_follow_the_shear():
    out, _ = at.perturb_scene(SLOW, "double_turn", 6)
    mask = np.asarray(SLOW.lane_point_mask)
    np.testing.assert_allclose(
        np.asarray(out.lane_xy)[mask], np.asarray(at.shear(SLOW.lane_xy, "double_turn", 6))[mask]
    )
    for lane in np.flatnonzero(np.asarray(SLOW.lane_mask)):
        pts = np.asarray(out.lane_xy[lane])[mask[lane]]
        np.testing.assert_allclose(
            out.lane_orientation[lane][mask[lane]], polyline_yaw(pts), atol=1e-5
        )
        assert np.all(np.asarray(out.lane_orientation[lane])[~mask[lane]] == 0.0)
    # Along the sheared lane y = f(x), the yaw is atan f', to the difference quotients' error:
    # only at interior points (the ends of a piece are one-sided) away from the jumps of f''.
    interior = mask & np.roll(mask, 1, axis=1) & np.roll(mask, -1, axis=1)
    interior[:, [0, -1]] = False
    lane_x = np.asarray(out.lane_xy)[..., 0]
    interior &= np.min(np.abs(lane_x[..., None] - np.array([5.0, 15.0, 25.0])), axis=-1) > 2.1
    yaw = np.asarray(out.lane_orientation)[interior]
    want = np.arctan(profile(lane_x[interior], "double_turn", 6)[1])
    np.testing.assert_allclose(yaw, want, atol=0.01)


@settings(max_examples=60, deadline=None)
@given(
    x=st.floats(-200.0, 200.0),
    y=st.floats(-200.0, 200.0),
    attack=st.sampled_from(at.ATTACKS),
    power=st.sampled_from(POWERS) | st.floats(-9.0, 9.0).filter(lambda p: abs(p) >= 0.1),
)
def test_the_inverse_map_undoes_the_shear(x, y, attack, power):
    p = np.array([[x, y]], np.float32)
    there = at.shear(p, attack, power)
    assert float(there[0, 0]) == np.float32(x)
    np.testing.assert_allclose(at.unshear(there, attack, power), p, atol=1e-4)
    np.testing.assert_allclose(at.shear(at.unshear(p, attack, power), attack, power), p, atol=1e-4)


def close(a, b):
    np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5)


def test_jit_and_vmap_over_powers_scenes_and_attacks():
    jitted = jax.jit(at.perturb_scene, static_argnames=("attack", "config"))
    jax.tree_util.tree_map(
        close, jitted(FAST, "ripple_road", -3), at.perturb_scene(FAST, "ripple_road", -3)
    )

    # Scenes x powers, as the benchmark takes them: a slow and a fast TV, each with its own
    # scale (nothing is carried from one scene or power to the next).
    grid, info = jax.vmap(lambda s: at.perturb_all_powers(s, "ripple_road"))(
        stack_scenes([SLOW, FAST])
    )
    grid, info = jax.tree_util.tree_map(np.asarray, (grid, info))  # index on the host
    assert grid.future_xy.shape == (2, 18) + FAST.future_xy.shape and info.scale.shape == (2, 18)
    for b, scene in enumerate((SLOW, FAST)):
        for g in (0, POWERS.index(-3), 17):
            one = at.perturb_scene(scene, "ripple_road", POWERS[g])
            jax.tree_util.tree_map(lambda a, w, b=b, g=g: close(a[b, g], w), (grid, info), one)
    assert np.all(info.scale[0] == 1.0) and np.all(info.scale[1] < 1.0)
    # The scale depends on the power only through the limit: |P| and -|P| agree.
    np.testing.assert_allclose(info.scale[:, :9][:, ::-1], info.scale[:, 9:], rtol=1e-6)

    # Over attacks, by int index.
    per_attack = jax.vmap(lambda k: at.perturb_scene(FAST, k, 7))(jnp.arange(3))
    for k, name in enumerate(at.ATTACKS):
        close(np.asarray(per_attack[0].future_xy)[k], at.perturb_scene(FAST, name, 7)[0].future_xy)


def test_bad_input_names_the_argument():
    with pytest.raises(ValueError, match="attack 'sharp_turn' is unknown"):
        at.perturb_scene(SLOW, "sharp_turn", 3)
    with pytest.raises(ValueError, match="attack is 3"):
        at.perturb_scene(SLOW, 3, 3)
    with pytest.raises(ValueError, match="power is 0"):
        at.perturb_scene(SLOW, "smooth_turn", 0)
    with pytest.raises(ValueError, match="power is 10"):
        at.shear(np.zeros((1, 2)), "smooth_turn", 10)
    with pytest.raises(ValueError, match="power is nan"):
        at.speed_limit("ripple_road", float("nan"))
    bad = SLOW.replace(agent_xy=np.asarray(SLOW.agent_xy).copy())
    bad.agent_xy[1, 3, 0] = np.nan
    with pytest.raises(InputError, match=r"scene.agent_xy\[1, 3, 0\]"):
        at.perturb_scene(bad, "smooth_turn", 3)
    with pytest.raises(ValueError, match="jax.vmap it over a batch"):
        at.perturb_all_powers(stack_scenes([SLOW, FAST]), "ripple_road")
    assert at.attack_index("double-turn") == 1  # the original code's spelling


# ----------------------------------------------------------------------------------------------
# Real scenes.


def sumo_scenes(count: int):
    from sdwrap.data.shards import MANIFEST_NAME, ShardReader
    from sdwrap.training.data import shard_directory

    folder = shard_directory("sumo:", "val")
    if not (folder / MANIFEST_NAME).exists():
        pytest.skip("the SUMO val shards are not cached (python experiments/train.py makes them)")
    # Spread over the networks of the validation split; the records hold build_scene(s).
    reader = ShardReader(folder)
    return [reader[i].example.scene for i in range(0, min(2000, len(reader)), 2000 // count)]


def check_pseudo_gt_on_perturbed_area(scene, attack):
    """Every pseudo ground-truth waypoint whose original is on the drivable area is on the
    perturbed one, and its un-sheared image is on the original area."""
    batch, info = at.perturb_all_powers(scene, attack)
    valid = np.asarray(scene.future_valid[0])
    was_on = np.asarray(on_area(scene.tv_future, scene.drivable_edges, scene.drivable_edge_mask))
    keep = valid & was_on
    assert keep.sum() >= 25
    on = jax.vmap(on_area)(batch.future_xy[:, 0], batch.drivable_edges, batch.drivable_edge_mask)
    assert np.asarray(on)[:, keep].all(), attack
    back = jax.vmap(lambda xy, p: at.unshear(xy, attack, p))(
        batch.future_xy[:, 0], jnp.asarray(POWERS, jnp.float32)
    )
    on_original = jax.vmap(on_area, in_axes=(0, None, None))(
        back, scene.drivable_edges, scene.drivable_edge_mask
    )
    assert np.asarray(on_original)[:, keep].all(), attack
    return batch, info


def test_perturbed_sumo_scenes_keep_their_pseudo_ground_truth_on_the_perturbed_drivable_area():
    scenes = sumo_scenes(4)
    assert max(int(s.drivable_edge_mask.sum()) for s in scenes) > 300
    for scene, attack in itertools.product(scenes, at.ATTACKS):
        batch, info = check_pseudo_gt_on_perturbed_area(scene, attack)
        assert np.all(np.asarray(info.scale) <= 1.0)
    # The centreline search runs on the perturbed map and follows the pseudo ground truth.
    for scene in scenes:
        out, _ = at.perturb_scene(scene, "smooth_turn", 9)
        lines = find_centrelines(jax.tree_util.tree_map(np.asarray, out))
        assert not bool(lines.is_fallback)
        gt = np.asarray(out.tv_future)
        dist = np.linalg.norm(gt[None, :, None] - lines.xy[:, None], axis=-1)
        dist = np.where(lines.point_mask[:, None], dist, np.inf).min(-1)  # (N, Tf)
        best = np.where(lines.mask, dist.mean(-1), np.inf).min()
        assert best < 2.0


@pytest.mark.skipif(not AV2_SAMPLE.exists(), reason="AV2 sample not available")
def test_perturbed_av2_sample_keeps_its_pseudo_ground_truth_on_the_perturbed_drivable_area():
    from sdwrap.data.av2 import load_scenario

    scene = build_scene(load_scenario(AV2_SAMPLE))
    for attack in at.ATTACKS:
        check_pseudo_gt_on_perturbed_area(scene, attack)


def _sheared_x_axis(kind, power):
    """(x, f(x), arc length from the TV) along the sheared x axis, float64 on a dense grid."""
    x = np.linspace(0.0, 80.0, 160_001)
    f = np.asarray(at.lateral_profile(jnp.asarray(x, jnp.float32), kind, power)[0], np.float64)
    return x, f, np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(x), np.diff(f)))])


def _at_arc(axis, arc_m):
    x, f, arc = axis
    return np.array([np.interp(arc_m, arc, x), np.interp(arc_m, arc, f)])


@pytest.mark.parametrize("convention", sorted(at.CONVENTIONS))
def test_an_oracle_on_the_sheared_lane_misses_the_pseudo_ground_truth_by_its_extra_arc(convention):
    """The oracle: a noise-free TV at v0 = 10 m/s on a straight road drives the sheared lane at
    the slowed arc speed s v0. The pseudo ground truth is the sheared original future re-timed
    by s, so it keeps the original's x-progress and runs ahead along a bend by s times the extra
    arc length sqrt(1 + f'^2) adds. Its endpoint must sit at that analytic point (this fails if
    the re-timing changes), and the oracle misses it by more than 2 m on a share of the
    smooth-turn powers: perturbed minADE and MR1 cannot reach 0 even for a perfect lane
    follower (README, "What perturbed minADE and MR1 can say")."""
    config = at.CONVENTIONS[convention]
    lanes = graph(road=(line((-60, 0), (150, 0)), ()))
    scene = build_scene(scenario(lanes), SceneConfig(max_agents=4, max_lanes=64))
    v0, steps = 10.0, scene.future_xy.shape[1]
    misses = []
    for power in at.SIGNED_POWERS:
        bent, info = at.perturb_scene(scene, "smooth_turn", power, config=config)
        s = float(info.scale)
        keep = 0.0 if config.retime_first_step else v0 * 0.1  # the first step as it was
        axis = _sheared_x_axis("smooth_turn", power)
        x_end = v0 * 0.1 * steps  # the original endpoint: x-progress, kept by the shear
        arc_end = np.interp(x_end, axis[0], axis[2])
        expected = _at_arc(axis, keep + s * (arc_end - keep))
        pseudo = np.asarray(bent.future_xy[0, -1], np.float64)
        np.testing.assert_allclose(pseudo, expected, atol=0.05, err_msg=f"power {power}")
        oracle = _at_arc(axis, keep + s * (x_end - keep))
        misses.append(np.linalg.norm(pseudo - oracle))
    misses, powers = np.asarray(misses), np.abs(at.SIGNED_POWERS)
    # The README's figures: more than 2 m for |P| >= 6 (8 of 18 powers), about 5 m at |P| = 9.
    np.testing.assert_array_equal(misses > 2.0, powers >= 6, err_msg=str(misses.round(2)))
    assert 4.8 < misses.max() < 5.2 and misses.min() < 0.2
