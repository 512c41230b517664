"""Frenet transform: analytic cases, round trips, conventions, batching, degenerate input."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import shapely
from hypothesis import given, settings
from hypothesis import strategies as st

import sdwrap
from sdwrap import frenet

to_frenet = jax.jit(sdwrap.to_frenet)
from_frenet = jax.jit(sdwrap.from_frenet)


def arc(radius, start, stop, count):
    """Circle of `radius` centred at (0, radius): passes the origin heading +x, turns left."""
    angle = np.linspace(start, stop, count)
    return np.stack([radius * np.sin(angle), radius - radius * np.cos(angle)], -1)


def test_straight_line_gives_x_as_s_and_y_as_d():
    r"""
      y
      |   p=(3, 2): s = 3, d = +2 (left)
    --o-------------> x   centreline from (-10, 0) to (40, 0)
      |   q=(5,-1): s = 5, d = -1 (right)
    """
    line = np.stack([np.linspace(-10, 40, 51), np.zeros(51)], -1)
    pts = np.array([[3.0, 2.0], [5.0, -1.0], [0.0, 0.0], [-25.0, 1.0], [70.0, -3.0]])
    sd = np.asarray(to_frenet(pts, line))
    np.testing.assert_allclose(sd, pts, atol=1e-5)  # also past both ends (extrapolated)


def test_circular_arc_gives_arc_length_and_radial_offset():
    """On a circle of radius R: s = R * angle, d = R - r (r = distance to the centre)."""
    radius = 30.0
    line = arc(radius, -0.3, 2.5, 900)  # 0.1 m spacing
    angle = np.array([0.0, 0.5, 1.0, 2.0])
    r = np.array([30.0, 26.0, 33.0, 20.0])
    pts = np.stack([r * np.sin(angle), radius - r * np.cos(angle)], -1)
    sd = np.asarray(to_frenet(pts, line))
    np.testing.assert_allclose(sd[:, 0], radius * angle, atol=2e-3)
    np.testing.assert_allclose(sd[:, 1], radius - r, atol=2e-3)


def test_s_is_zero_at_the_tv_and_negative_behind_it():
    line = arc(25.0, -1.0, 1.5, 200)
    sd = np.asarray(to_frenet(np.array([[0.0, 0.0], [-5.0, 0.0]]), line))
    assert abs(sd[0, 0]) < 1e-5 and abs(sd[0, 1]) < 1e-3  # the chord sagitta
    assert sd[1, 0] < -4.0


def test_origin_argument_moves_s_zero():
    line = np.stack([np.linspace(0, 50, 26), np.zeros(26)], -1)
    sd = sdwrap.to_frenet(np.array([[20.0, 1.0]]), line, origin=jnp.array([12.0, -3.0]))
    np.testing.assert_allclose(np.asarray(sd), [[8.0, 1.0]], atol=1e-5)


def test_outside_of_a_corner_is_not_collapsed_onto_the_vertex():
    r"""Points on a quarter circle around the corner of an L-shaped line get distinct s.

           |
           |  (segment 2, going up)
    -------+    . . . points at 3 m from the corner, in the wedge between the normals
           (corner at (10, 0))
    Nearest-segment projection maps the whole wedge to s = 10; interpolated normals do not.
    """
    line = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]])
    angle = np.linspace(-np.pi / 2 + 0.05, -0.05, 9)
    pts = np.stack([10 + 3 * np.cos(angle), 3 * np.sin(angle)], -1)
    sd = np.asarray(to_frenet(pts, line))
    assert np.all(np.diff(sd[:, 0]) > 0.01)
    back = np.asarray(from_frenet(sd, line))
    np.testing.assert_allclose(back, pts, atol=1e-4)


def smooth_polyline(rng, count=160, spacing=1.0, max_curvature=1 / 15):
    """A random smooth polyline: heading integrates a smooth curvature profile (< 1/15 1/m)."""
    s = np.arange(count) * spacing
    kappa = np.zeros(count)
    for _ in range(3):
        amp = rng.uniform(-1, 1) * max_curvature / 3
        kappa += amp * np.sin(2 * np.pi * s / rng.uniform(30, 200) + rng.uniform(0, 6.3))
    heading = np.concatenate([[0.0], np.cumsum(kappa[:-1] * spacing)])
    xy = np.zeros((count, 2))
    xy[1:, 0] = np.cumsum(np.cos(heading[:-1]) * spacing)
    xy[1:, 1] = np.cumsum(np.sin(heading[:-1]) * spacing)
    xy -= xy[count // 4]
    return xy


def local_radius(xy):
    """Radius of curvature at each vertex of a polyline (inf where straight)."""
    kappa = np.abs(np.asarray(frenet.polyline_curvature(jnp.asarray(xy), jnp.ones(len(xy), bool))))
    return np.where(kappa > 1e-9, 1 / np.maximum(kappa, 1e-9), np.inf)


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_round_trip_within_a_millimetre_inside_half_the_radius(seed):
    """from_frenet(to_frenet(p)) == p for |d| < R/2 on both sides of every bend."""
    rng = np.random.default_rng(seed)
    xy = smooth_polyline(rng)
    radius = local_radius(xy)
    line = shapely.LineString(xy)
    i = rng.integers(2, len(xy) - 3, 256)
    lam = rng.uniform(0, 1, 256)
    foot = xy[i] + lam[:, None] * (xy[i + 1] - xy[i])
    tangent = xy[i + 1] - xy[i]
    normal = (
        np.stack([-tangent[:, 1], tangent[:, 0]], -1) / np.linalg.norm(tangent, axis=1)[:, None]
    )
    near_radius = np.minimum.reduce([radius[i - 1], radius[i], radius[i + 1], radius[i + 2]])
    d = rng.uniform(-1, 1, 256) * np.minimum(near_radius / 2, 20.0)
    pts = foot + d[:, None] * normal
    # Keep points whose nearest part of the line is the local one (no far part is closer).
    closest = shapely.distance(shapely.points(pts), line)
    keep = closest > np.abs(d) - 0.05
    pts32 = pts.astype(np.float32)
    sd = np.asarray(to_frenet(pts32, xy.astype(np.float32)))
    back = np.asarray(from_frenet(sd, xy.astype(np.float32)))
    err = np.linalg.norm(back - pts32, axis=-1)[keep]
    assert keep.sum() > 150
    assert err.max() < 1e-3, f"max round-trip error {err.max():.2e} m"
    # And d is the lateral offset to within the interpolated-normal approximation.
    assert np.all(np.abs(sd[keep, 1] - d[keep]) < 0.05 + 0.02 * np.abs(d[keep]))


@settings(max_examples=15, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_inverse_then_forward_recovers_s_and_d(seed):
    rng = np.random.default_rng(seed)
    xy = smooth_polyline(rng).astype(np.float32)
    radius = local_radius(xy)
    s_tv = float(np.asarray(to_frenet(np.zeros((1, 2), np.float32), xy))[0, 0])
    s = rng.uniform(-30, 110, 128).astype(np.float32)
    d = (rng.uniform(-1, 1, 128) * min(np.min(radius) / 2, 8.0)).astype(np.float32)
    sd = np.stack([s, d], -1)
    pts = np.asarray(from_frenet(sd, xy))
    line = shapely.LineString(xy)
    keep = shapely.distance(shapely.points(pts), line) > np.abs(d) - 0.05
    got = np.asarray(to_frenet(pts, xy))
    np.testing.assert_allclose(got[keep], sd[keep], atol=2e-3)
    assert abs(s_tv) < 1e-4


def test_sign_convention_left_is_positive():
    line = arc(20.0, -0.5, 1.5, 120) * [1.0, -1.0]  # a right turn
    left_of_start = np.array([[0.0, 1.5]])
    assert float(to_frenet(left_of_start, line)[0, 1]) > 0


def test_vmap_over_scenes_and_over_centrelines_equals_a_loop():
    rng = np.random.default_rng(0)
    lines = np.stack([smooth_polyline(rng, 120) for _ in range(4)]).astype(np.float32)
    pts = rng.uniform(-40, 60, (4, 300, 2)).astype(np.float32)
    batched = jax.jit(jax.vmap(sdwrap.to_frenet))(pts, lines)
    loop = np.stack([np.asarray(to_frenet(pts[b], lines[b])) for b in range(4)])
    np.testing.assert_allclose(np.asarray(batched), loop, atol=1e-4)
    per_line = jax.jit(jax.vmap(sdwrap.to_frenet, in_axes=(None, 0)))(pts[0], lines)
    loop = np.stack([np.asarray(to_frenet(pts[0], lines[n])) for n in range(4)])
    np.testing.assert_allclose(np.asarray(per_line), loop, atol=1e-4)
    inverse = jax.jit(jax.vmap(sdwrap.from_frenet))(batched, lines)
    assert inverse.shape == pts.shape


def test_many_points_refined_in_chunks_equal_few_points_at_a_time():
    """Above 512 points the refinement runs in chunks (a loop), padded to equal sizes."""
    rng = np.random.default_rng(5)
    lines = np.stack([smooth_polyline(rng, 150) for _ in range(3)]).astype(np.float32)
    pts = rng.uniform(-60, 90, (1999, 2)).astype(np.float32)  # 7 chunks, the last one padded
    assert len(pts) // frenet._CHUNK_POINTS >= 2
    chunked = np.asarray(jax.jit(jax.vmap(sdwrap.to_frenet, in_axes=(None, 0)))(pts, lines))
    few = np.stack(
        [
            np.concatenate(
                [np.asarray(to_frenet(pts[i : i + 200], line)) for i in range(0, 1999, 200)]
            )
            for line in lines
        ]
    )
    np.testing.assert_allclose(chunked, few, atol=1e-4)
    # The chunked path is differentiable as well.
    grad = jax.jit(jax.grad(lambda p: jnp.sum(sdwrap.to_frenet(p, lines[0]) ** 2)))(pts)
    assert np.all(np.isfinite(np.asarray(grad))) and np.abs(np.asarray(grad)).sum() > 0


def test_gradients_are_finite():
    rng = np.random.default_rng(1)
    line = jnp.asarray(smooth_polyline(rng, 100), jnp.float32)
    pts = jnp.asarray(rng.uniform(-20, 40, (64, 2)), jnp.float32)

    def loss(points, centreline):
        sd = sdwrap.to_frenet(points, centreline)
        return jnp.sum(sd**2) + jnp.sum(sdwrap.from_frenet(sd, centreline) ** 2)

    gp, gc = jax.jit(jax.grad(loss, argnums=(0, 1)))(pts, line)
    assert np.all(np.isfinite(np.asarray(gp))) and np.all(np.isfinite(np.asarray(gc)))
    assert np.abs(np.asarray(gp)).sum() > 0


def test_s_and_d_are_invariant_under_a_rigid_motion_of_the_scene():
    rng = np.random.default_rng(2)
    line = smooth_polyline(rng, 120)
    pts = rng.uniform(-20, 50, (200, 2))
    angle, shift = 0.7, np.array([1234.5, -987.25])
    rot = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])

    def move(x):
        return x @ rot.T + shift

    base = np.asarray(sdwrap.to_frenet(pts, line))
    # float64 path via numpy inputs cast in the call: compare after centring on the new origin.
    moved = np.asarray(
        sdwrap.to_frenet(
            (move(pts) - shift).astype(np.float32),
            (move(line) - shift).astype(np.float32),
        )
    )
    np.testing.assert_allclose(moved, base, atol=2e-4)


def test_masked_and_repeated_vertices_are_ignored():
    line = np.stack([np.linspace(0, 30, 31), np.zeros(31)], -1)
    pts = np.array([[5.0, 1.0], [25.0, -2.0]])
    ref = np.asarray(to_frenet(pts - [10, 0], line - [10, 0]))
    noisy = np.concatenate([line[:10], line[9:10], line[9:10], [[1e6, 1e6]], line[10:]])
    mask = np.ones(len(noisy), bool)
    mask[12] = False  # a masked outlier in the middle
    got = np.asarray(sdwrap.to_frenet(pts - [10, 0], noisy - [10, 0], mask))
    np.testing.assert_allclose(got, ref, atol=1e-5)


def test_nan_padded_centreline_uses_its_finite_prefix():
    line = np.full((40, 2), np.nan)
    line[:20] = np.stack([np.linspace(-5, 14, 20), np.zeros(20)], -1)
    sd = np.asarray(to_frenet(np.array([[3.0, 1.0]]), line))
    np.testing.assert_allclose(sd, [[3.0, 1.0]], atol=1e-5)


def test_degenerate_centreline_gives_nan_not_garbage():
    """Fewer than two distinct valid points define no frame: the documented result is NaN."""
    one_point = np.array([[1.0, 2.0], [1.0, 2.0], [5.0, 5.0]])
    mask = np.array([True, True, False])
    sd = np.asarray(sdwrap.to_frenet(np.array([[0.0, 0.0]]), one_point, mask))
    assert np.all(np.isnan(sd))
    assert not bool(frenet.frame_is_valid(one_point, mask))
    xy = np.asarray(sdwrap.from_frenet(np.array([[0.0, 0.0]]), one_point, mask))
    assert np.all(np.isnan(xy))
    with pytest.raises(sdwrap.InputError, match="distinct"):
        sdwrap.validate(one_point, mask)


def test_nan_query_points_give_nan_and_leave_the_rest_alone():
    line = np.stack([np.linspace(0, 30, 31), np.zeros(31)], -1) - [10, 0]
    pts = np.array([[np.nan, 0.0], [3.0, 1.0]])
    sd = np.asarray(to_frenet(pts, line))
    assert np.all(np.isnan(sd[0]))
    np.testing.assert_allclose(sd[1], [3.0, 1.0], atol=1e-5)


def test_validate_names_the_field_and_index():
    line = np.stack([np.linspace(0, 30, 31), np.zeros(31)], -1)
    lines = np.stack([line, line])
    lines[1, 7, 1] = np.inf
    with pytest.raises(sdwrap.InputError, match=r"centrelines\[1\]\[7, 1\]"):
        sdwrap.validate(lines)
    with pytest.raises(sdwrap.InputError, match="empty"):
        sdwrap.validate(np.zeros((0, 2)))


def test_headings_and_velocities_are_relative_to_the_path_tangent():
    line = arc(20.0, -0.5, 2.0, 300)
    frame = frenet.make_frame(jnp.asarray(line, jnp.float32))
    angle = 1.0  # on the arc the tangent yaw equals the angle
    p = np.array([[20 * np.sin(angle), 20 - 20 * np.cos(angle)]], np.float32)
    _, yaw = frenet.project(frame, p)
    np.testing.assert_allclose(np.asarray(yaw), [angle], atol=1e-3)


def test_curvature_of_a_circle_is_one_over_the_radius():
    line = jnp.asarray(arc(25.0, 0.0, 1.0, 50), jnp.float32)
    kappa = np.asarray(frenet.polyline_curvature(line, jnp.ones(50, bool)))
    np.testing.assert_allclose(kappa[1:-1], 1 / 25.0, rtol=1e-3)
    right = np.asarray(
        frenet.polyline_curvature(-line * jnp.array([-1.0, 1.0]), jnp.ones(50, bool))
    )
    assert np.all(right[1:-1] < 0)


def test_gradients_are_finite_with_padded_and_repeated_vertices():
    line = np.zeros((60, 2), np.float32)
    line[:40, 0] = np.linspace(-10, 30, 40)
    line[40:] = line[39]  # padding repeats the last point
    mask = np.arange(60) < 45

    def loss(centreline):
        sd = sdwrap.to_frenet(jnp.array([[3.0, 1.0], [50.0, -2.0]]), centreline, mask)
        kappa = frenet.polyline_curvature(centreline, jnp.asarray(mask))
        return jnp.sum(sd**2) + jnp.sum(kappa**2)

    grad = np.asarray(jax.jit(jax.grad(loss))(jnp.asarray(line)))
    assert np.all(np.isfinite(grad))


def test_scene_to_frenet_straightens_a_curved_road():
    r"""A TV driving along a left bend of radius 30 m, on the lane's centreline:

         .-'   in the Frenet frame of that lane the TV sits at s = 0, d = 0 with heading 0,
       .'      its velocity is (10, 0), its history has s < 0, and the lane's orientation
    TV         slot carries the curvature 1/30 instead of the yaw.
    """
    from roads import arc, graph, lane_area, scenario

    from sdwrap.centrelines import find_centrelines
    from sdwrap.scene import build_scene, to_device

    bend = arc((0.0, 0.0), 0.0, 30.0, 2.5)  # 1 m spacing: 10 m/s at 10 Hz
    bend = bend - bend[40]  # the TV's current position is vertex 40
    lanes = graph(road=(bend, ()))
    history = bend[21:41]
    scene = to_device(
        build_scene(
            scenario(lanes, history_xy=history, drivable=lane_area(lanes), future_xy=bend[41:71])
        )
    )
    found = find_centrelines(scene)
    local = jax.jit(sdwrap.scene_to_frenet)(scene, found.xy[0], found.point_mask[0])
    np.testing.assert_allclose(np.asarray(local.agent_xy[0, -1]), [0.0, 0.0], atol=0.05)
    assert float(local.agent_xy[0, 0, 0]) < -15
    np.testing.assert_allclose(np.asarray(local.agent_xy[0, :, 1]), 0.0, atol=0.1)
    np.testing.assert_allclose(np.asarray(local.agent_heading[0, 5:]), 0.0, atol=0.05)
    np.testing.assert_allclose(np.asarray(local.agent_velocity[0, 5:, 0]), 10.0, atol=0.3)
    np.testing.assert_allclose(np.asarray(local.future_xy[0, :, 1]), 0.0, atol=0.1)
    kappa = np.asarray(local.lane_orientation)[np.asarray(scene.lane_point_mask)]
    assert np.median(kappa) == pytest.approx(1 / 30, rel=0.05)
    assert not np.asarray(local.drivable_edge_mask).any()
    # The frame the wrapper maps predictions back with is the one `make_frame` builds at the TV.
    local_again, frame = jax.jit(frenet.scene_and_frame)(scene, found.xy[0], found.point_mask[0])
    make = jax.jit(lambda xy, m, tv: frenet.make_frame(xy, m, origin=tv))
    expected = make(found.xy[0], found.point_mask[0], scene.agent_xy[0, -1])
    same = functools.partial(np.testing.assert_allclose, rtol=1e-6, atol=1e-5)
    jax.tree.map(same, frame, expected)
    jax.tree.map(same, local_again, local)
