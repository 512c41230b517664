"""Tests of sdwrap.metrics: hand-computed cases, masks, batch dims, and the jittable off-road
test against the exact shapely oracle. Every metric is called under `jax.jit`."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import shapely

from sdwrap import metrics
from sdwrap.scene import (
    Lane,
    Prediction,
    Scenario,
    SceneConfig,
    _boundary_edges,
    build_scene,
    stack_scenes,
)

min_ade = jax.jit(metrics.min_ade)
min_fde = jax.jit(metrics.min_fde)
ade_at_min_fde = jax.jit(metrics.ade_at_min_fde)
miss_rate_top1 = jax.jit(metrics.miss_rate_top1)
mied = jax.jit(metrics.mied)
renormalise_probabilities = jax.jit(metrics.renormalise_probabilities)
on_drivable_area = jax.jit(metrics.on_drivable_area, static_argnames="edge_chunk")
off_road_probability = jax.jit(metrics.off_road_probability, static_argnames="edge_chunk")
sor_hor_top1 = jax.jit(metrics.sor_hor_top1, static_argnames="edge_chunk")
soft_off_road = jax.jit(metrics.soft_off_road)
hard_off_road = jax.jit(metrics.hard_off_road)
prediction_metrics = jax.jit(metrics.prediction_metrics)


def edges_of(area: shapely.Geometry, pad_to: int | None = None, rng=None):
    """(E, 2, 2) float32 boundary edges of every ring and their mask, optionally padded with
    random garbage edges (masked out) up to `pad_to`."""
    edges = _boundary_edges(area).astype(np.float32)
    mask = np.ones(len(edges), bool)
    if pad_to is not None:
        rng = rng or np.random.default_rng(0)
        garbage = rng.uniform(-100, 100, (pad_to - len(edges), 2, 2)).astype(np.float32)
        edges = np.concatenate([edges, garbage])
        mask = np.concatenate([mask, np.zeros(len(garbage), bool)])
    return edges, mask


# ----------------------------------------------------------------------------------------------
# Displacement metrics and MR1.

# Ground truth along x; mode 0 is 1 m to the left all the way, mode 1 is exact until the end,
# where it is 3 m to the left:
#
#   y
#   3 |                 1
#   1 | 0     0     0     0
#   0 | g/1   g/1   g/1   g
#     +--1-----2-----3-----4--> x
GT = np.array([[1.0, 0.0], [2.0, 0.0], [3.0, 0.0], [4.0, 0.0]], np.float32)
GT_VALID = np.ones(4, bool)
TWO_MODES = np.stack([GT + [0.0, 1.0], np.concatenate([GT[:3], [[4.0, 3.0]]])]).astype(np.float32)


def test_min_ade_is_the_best_modes_mean_error_and_min_fde_the_best_endpoint():
    """Mode 0: ADE 1, FDE 1. Mode 1: ADE 3/4, FDE 3. minADE and minFDE come from different
    modes; the Argoverse/LaneGCN "minADE" is the ADE of the min-FDE mode, 1."""
    mask = np.ones(2, bool)
    assert float(min_ade(TWO_MODES, GT, GT_VALID, mask)) == pytest.approx(0.75)
    assert float(min_fde(TWO_MODES, GT, GT_VALID, mask)) == pytest.approx(1.0)
    assert float(ade_at_min_fde(TWO_MODES, GT, GT_VALID, mask)) == pytest.approx(1.0)


def test_masked_modes_never_count_in_displacement_metrics():
    """A perfect third mode that is masked out changes nothing; NaN padding is harmless."""
    perfect = GT[None]
    nan_mode = np.full_like(perfect, np.nan)
    traj = np.concatenate([TWO_MODES, perfect, nan_mode])
    mask = np.array([True, True, False, False])
    assert float(min_ade(traj, GT, GT_VALID, mask)) == pytest.approx(0.75)
    assert float(min_fde(traj, GT, GT_VALID, mask)) == pytest.approx(1.0)
    assert float(ade_at_min_fde(traj, GT, GT_VALID, mask)) == pytest.approx(1.0)
    assert float(min_ade(traj, GT, GT_VALID, ~mask & [True, True, True, False])) == 0.0


def test_min_fde_is_taken_at_the_last_valid_gt_step():
    """With the last gt step invalid (and NaN), the endpoint is step 2, where mode 1 is exact:
    minFDE 0, and ADE averages the 3 valid steps only (mode 1: 0, mode 0: 1)."""
    gt = GT.copy()
    gt[3] = np.nan
    valid = np.array([True, True, True, False])
    mask = np.ones(2, bool)
    assert float(min_fde(TWO_MODES, gt, valid, mask)) == 0.0
    assert float(min_ade(TWO_MODES, gt, valid, mask)) == 0.0
    assert float(ade_at_min_fde(TWO_MODES, gt, valid, mask)) == 0.0


def test_metrics_are_nan_without_valid_gt_or_valid_modes():
    mask = np.ones(2, bool)
    no_gt = np.zeros(4, bool)
    for fn in (min_ade, min_fde, ade_at_min_fde):
        assert np.isnan(fn(TWO_MODES, GT, no_gt, mask))
        assert np.isnan(fn(TWO_MODES, GT, GT_VALID, ~mask))
    assert np.isnan(miss_rate_top1(TWO_MODES, [0.5, 0.5], GT, no_gt, mask))
    assert np.isnan(mied(TWO_MODES, ~mask))


def test_mr1_is_a_miss_when_the_most_probable_modes_endpoint_is_beyond_2m():
    """Endpoint errors: mode 0 1 m (hit), mode 1 3 m (miss). MR1 follows the top-1 mode only."""
    mask = np.ones(2, bool)
    assert float(miss_rate_top1(TWO_MODES, np.array([0.4, 0.6]), GT, GT_VALID, mask)) == 1.0
    assert float(miss_rate_top1(TWO_MODES, np.array([0.6, 0.4]), GT, GT_VALID, mask)) == 0.0
    # A higher threshold turns the miss into a hit; exactly at the threshold is not a miss.
    assert float(miss_rate_top1(TWO_MODES, [0.4, 0.6], GT, GT_VALID, mask, 3.5)) == 0.0
    assert float(miss_rate_top1(TWO_MODES, [0.4, 0.6], GT, GT_VALID, mask, 3.0)) == 0.0


def test_mr1_top1_is_the_most_probable_valid_mode():
    """A masked mode with the highest probability is never the top-1."""
    traj = np.concatenate([TWO_MODES, GT[None] + [0.0, 10.0]])
    probs = np.array([0.3, 0.2, 0.5])
    assert float(miss_rate_top1(traj, probs, GT, GT_VALID, np.array([True, True, True]))) == 1.0
    assert float(miss_rate_top1(traj, probs, GT, GT_VALID, np.array([True, True, False]))) == 0.0


# ----------------------------------------------------------------------------------------------
# MIED.


def endpoints(*xy):
    """Trajectories [K, 2, 2] that start at the origin and end at the given endpoints."""
    ends = np.array(xy, np.float32)
    return np.stack([np.zeros_like(ends), ends], axis=1)


def test_mied_is_the_mean_distance_of_endpoints_to_their_mean():
    """Endpoints on a unit circle around (0, 0): MIED 1. Two endpoints 4 m apart: 2 (the
    paper's definition, not the 4 m pairwise distance). (0,0), (0,0), (3,0): mean (1,0),
    distances 1, 1, 2: 4/3."""
    circle = endpoints((1, 0), (-1, 0), (0, 1), (0, -1))
    assert float(mied(circle, np.ones(4, bool))) == pytest.approx(1.0)
    assert float(mied(endpoints((0, 0), (4, 0)), np.ones(2, bool))) == pytest.approx(2.0)
    three = endpoints((0, 0), (0, 0), (3, 0))
    assert float(mied(three, np.ones(3, bool))) == pytest.approx(4 / 3)
    assert float(mied(endpoints((5, 5)), np.ones(1, bool))) == 0.0


def test_mied_ignores_masked_modes():
    traj = endpoints((0, 0), (4, 0), (100, 100), (np.nan, np.nan))
    assert float(mied(traj, np.array([True, True, False, False]))) == pytest.approx(2.0)


# ----------------------------------------------------------------------------------------------
# Batch dims: every metric against a per-example numpy reference.


def reference_metrics(traj, probs, gt, valid, mask, threshold_m=2.0):
    """Straightforward per-example numpy versions of the displacement metrics, MR1 and MIED."""
    k_valid = np.flatnonzero(mask)
    t_valid = np.flatnonzero(valid)
    out = {}
    if len(k_valid):
        ends = traj[k_valid, -1]
        out["mied"] = np.linalg.norm(ends - ends.mean(0), axis=-1).mean()
    else:
        out["mied"] = np.nan
    if not len(k_valid) or not len(t_valid):
        return out | {key: np.nan for key in ("min_ade", "min_fde", "ade_at_min_fde", "mr1")}
    err = np.linalg.norm(traj[k_valid][:, t_valid] - gt[t_valid], axis=-1)
    ade, fde = err.mean(-1), err[:, -1]
    top = np.argmax(probs[k_valid])
    return out | {
        "min_ade": ade.min(),
        "min_fde": fde.min(),
        "ade_at_min_fde": ade[np.argmin(fde)],
        "mr1": float(fde[top] > threshold_m),
    }


def test_metrics_accept_leading_batch_dims():
    rng = np.random.default_rng(1)
    b1, b2, k, t = 3, 4, 5, 6
    traj = rng.normal(0, 3, (b1, b2, k, t, 2)).astype(np.float32)
    gt = rng.normal(0, 3, (b1, b2, t, 2)).astype(np.float32)
    valid = rng.random((b1, b2, t)) < 0.7
    mask = rng.random((b1, b2, k)) < 0.7
    probs = rng.random((b1, b2, k)).astype(np.float32)
    valid[0, 0] = False  # no gt at all
    mask[0, 1] = False  # no mode at all
    got = {
        "min_ade": min_ade(traj, gt, valid, mask),
        "min_fde": min_fde(traj, gt, valid, mask),
        "ade_at_min_fde": ade_at_min_fde(traj, gt, valid, mask),
        "mr1": miss_rate_top1(traj, probs, gt, valid, mask),
        "mied": mied(traj, mask),
    }
    for key, value in got.items():
        assert value.shape == (b1, b2), key
        want = np.array(
            [
                [
                    reference_metrics(traj[i, j], probs[i, j], gt[i, j], valid[i, j], mask[i, j])[
                        key
                    ]
                    for j in range(b2)
                ]
                for i in range(b1)
            ]
        )
        np.testing.assert_allclose(np.asarray(value), want, rtol=1e-5, atol=1e-5, err_msg=key)


def test_shared_mode_mask_broadcasts_over_the_batch():
    traj = np.stack([TWO_MODES, TWO_MODES[::-1]])
    gt = np.stack([GT, GT])
    out = min_ade(traj, gt, np.ones((2, 4), bool), np.array([True, False]))
    np.testing.assert_allclose(np.asarray(out), [1.0, 0.75])


def test_wrong_shapes_raise_value_error():
    mask = np.ones(2, bool)
    with pytest.raises(ValueError, match="trajectories"):
        metrics.min_ade(np.zeros((2, 4, 3)), GT, GT_VALID, mask)
    with pytest.raises(ValueError, match="gt has shape"):
        metrics.min_ade(TWO_MODES, GT[:3], GT_VALID, mask)
    with pytest.raises(ValueError, match="mode_mask"):
        metrics.min_fde(TWO_MODES, GT, GT_VALID, np.ones(3, bool))
    with pytest.raises(ValueError, match="probabilities"):
        metrics.miss_rate_top1(TWO_MODES, np.ones(3), GT, GT_VALID, mask)
    with pytest.raises(ValueError, match="broadcast"):
        metrics.min_ade(np.zeros((3, 2, 4, 2)), np.zeros((2, 4, 2)), GT_VALID, mask)
    with pytest.raises(ValueError, match="edges"):
        metrics.on_drivable_area(np.zeros((5, 2)), np.zeros((4, 2)), np.ones(4, bool))
    with pytest.raises(ValueError, match="points"):
        metrics.on_drivable_area(np.zeros((5, 3)), np.zeros((4, 2, 2)), np.ones(4, bool))


# ----------------------------------------------------------------------------------------------
# Off-road test.

# A 4 x 4 square road with a 2 x 2 hole (a roundabout island):
#
#   y
#   4 +-----------+
#     |  drivable |
#   3 |   +---+   |
#     |   |   |   |     (the island is off-road)
#   1 |   +---+   |
#     |           |
#   0 +-----------+
#     0   1   3   4  x
SQUARE_WITH_HOLE = shapely.Polygon(
    [(0, 0), (4, 0), (4, 4), (0, 4)], holes=[[(1, 1), (1, 3), (3, 3), (3, 1)]]
)


def test_on_drivable_area_square_with_hole_and_closed_boundary():
    """Interior, island, outside; and points exactly on the outer edges, the island's edges
    and vertices, which count as drivable (the closed area, like shapely.intersects_xy)."""
    edges, mask = edges_of(SQUARE_WITH_HOLE)
    cases = {
        (0.5, 0.5): True,
        (3.5, 2.0): True,
        (2.0, 2.0): False,  # on the island
        (5.0, 5.0): False,
        (-0.5, 2.0): False,
        (0.0, 2.0): True,  # left edge
        (4.0, 2.0): True,  # right edge
        (2.0, 0.0): True,  # bottom edge
        (2.0, 4.0): True,  # top edge
        (1.0, 2.0): True,  # island edge
        (3.0, 2.0): True,
        (2.0, 3.0): True,
        (0.0, 0.0): True,  # vertices
        (4.0, 4.0): True,
        (1.0, 1.0): True,
        (4.0, 1.0): True,  # a ray along the island's bottom edge, then on the outer edge
        (2.0, 1.0 + 1e-6): False,  # just inside the island
        (4.0 + 1e-6, 2.0): False,
    }
    points = np.array(list(cases), np.float32)
    got = np.asarray(on_drivable_area(points, edges, mask))
    np.testing.assert_array_equal(got, list(cases.values()))
    np.testing.assert_array_equal(
        metrics.on_drivable_area_exact(points, SQUARE_WITH_HOLE), list(cases.values())
    )
    # The interior-only oracle drops exactly the boundary points.
    interior = metrics.on_drivable_area_exact(points, SQUARE_WITH_HOLE, boundary_is_drivable=False)
    on_boundary = shapely.intersects_xy(SQUARE_WITH_HOLE.boundary, points[:, 0], points[:, 1])
    np.testing.assert_array_equal(interior, np.array(list(cases.values())) & ~on_boundary)


def test_rays_through_vertices_are_counted_once():
    r"""The +x ray of each point (*) runs exactly through vertices: through the diamond's
    vertex (1, 0), where the boundary crosses y = 0 (counted once), and through the notch
    vertex (1, 0) of the second polygon, where the boundary only touches y = 0 from above
    (counted 0 or 2 times). Half-open edges in y get both right.

          diamond                    notched
           (0,1)             (-3,2)            (3,2)
           /   \               |`--..         / |
      (-1,0) *  (1,0)          |     `--.. /    |
           \   /               |  *  ----(1,0)--|--> ray
           (0,-1)            (-3,-1)-----------(3,-1)
    """
    diamond = shapely.Polygon([(0, -1), (1, 0), (0, 1), (-1, 0)])
    notched = shapely.Polygon([(-3, -1), (3, -1), (3, 2), (1, 0), (-3, 2)])
    for area, cases in (
        (diamond, {(-0.5, 0.0): True, (-2.0, 0.0): False, (0.0, 0.0): True}),
        (notched, {(-2.5, 0.0): True, (-4.0, 0.0): False, (2.0, 0.0): True, (0.0, 2.0): False}),
    ):
        points = np.array(list(cases), np.float32)
        got = np.asarray(on_drivable_area(points, *edges_of(area)))
        np.testing.assert_array_equal(got, list(cases.values()), err_msg=str(area))
        np.testing.assert_array_equal(metrics.on_drivable_area_exact(points, area), got)


def random_star(rng, centre, radius, n):
    """A simple star-shaped polygon around `centre` with radii in [radius/2, radius] and
    jittered, evenly spread angles, so that for n >= 5 it contains the disc of radius / 4."""
    angles = (np.arange(n) + rng.uniform(-0.25, 0.25, n)) * (2 * np.pi / n)
    radii = rng.uniform(0.5, 1.0, n) * radius
    return np.asarray(centre) + np.stack([np.cos(angles), np.sin(angles)], -1) * radii[:, None]


def random_area(seed: int) -> shapely.Geometry:
    """A union of star polygons, each with a star hole around its centre, minus a few random
    stars: rings with holes, overlapping parts merged, often several disjoint parts."""
    rng = np.random.default_rng(seed)
    parts = []
    for _ in range(rng.integers(2, 5)):
        centre = rng.uniform(-30, 30, 2)
        radius = rng.uniform(8, 20)
        hole = random_star(rng, centre, 0.24 * radius, int(rng.integers(3, 9)))
        shell = random_star(rng, centre, radius, int(rng.integers(5, 25)))
        parts.append(shapely.Polygon(shell, holes=[hole]))
        assert parts[-1].is_valid
    area = shapely.union_all(parts)
    for _ in range(rng.integers(0, 3)):
        cut = random_star(rng, rng.uniform(-30, 30, 2), rng.uniform(2, 6), 6)
        area = area.difference(shapely.Polygon(cut))
    return area


@pytest.mark.parametrize("seed", range(8))
def test_on_drivable_area_agrees_with_shapely_on_random_polygons_with_holes(seed):
    """Random points, away from the boundary by more than float32 rounding, against the exact
    oracle; padded garbage edges are masked out, and the chunking does not matter."""
    area = random_area(seed)
    assert any(len(p.interiors) for p in shapely.get_parts(area))
    rng = np.random.default_rng(100 + seed)
    edges, mask = edges_of(area, pad_to=400, rng=rng)
    x0, y0, x1, y1 = area.bounds
    points = rng.uniform([x0 - 5, y0 - 5], [x1 + 5, y1 + 5], (3000, 2))
    points = points.astype(np.float32)
    far = shapely.distance(area.boundary, shapely.points(points)) > 1e-3
    want = metrics.on_drivable_area_exact(points, area)[far]
    assert 0.1 < want.mean() < 0.9
    got = np.asarray(on_drivable_area(points, edges, mask))
    np.testing.assert_array_equal(got[far], want)
    got = np.asarray(on_drivable_area(points, edges, mask, edge_chunk=7))  # 400 = 57 * 7 + 1
    np.testing.assert_array_equal(got[far], want)


def test_on_drivable_area_of_a_multipolygon_union():
    """A crossroads (two overlapping road boxes, merged) and a disjoint car park. The merged
    union's rings give the right answer in the overlap; the raw boxes' edges would cancel there
    under even-odd, which is why the edges must be of the union.

        y
       10       +--+
                |  |
        1  +----+--+----+      +----+
           |    |XX|    |      |park|
       -1  +----+--+----+      +----+
                |  |
      -10       +--+
          -10  -1  1   10     20    30  x
    """
    road_x, road_y = shapely.box(-10, -1, 10, 1), shapely.box(-1, -10, 1, 10)
    park = shapely.box(20, -1, 30, 1)
    union = shapely.union_all([road_x, road_y, park])
    assert union.geom_type == "MultiPolygon"
    points = np.array([[0, 0], [5, 0], [0, -5], [5, 5], [25, 0], [15, 0], [0.5, 9.5]], np.float32)
    want = np.array([True, True, True, False, True, False, True])
    edges, mask = edges_of(union)
    np.testing.assert_array_equal(np.asarray(on_drivable_area(points, edges, mask)), want)
    np.testing.assert_array_equal(metrics.on_drivable_area_exact(points, union), want)
    raw = np.concatenate([edges_of(g)[0] for g in (road_x, road_y, park)])
    got_raw = np.asarray(on_drivable_area(points, raw, np.ones(len(raw), bool)))
    assert not got_raw[0]  # the overlap: crossed twice


def test_on_drivable_area_batches_points_and_per_example_edges():
    """Points [B, K, P, 2] against shared edges, and points [B, P, 2] against edges [B, E, 2, 2]
    (each scene its own map, padded to the same E) match per-example calls; vmap works too."""
    rng = np.random.default_rng(3)
    areas = [random_area(10), random_area(11)]
    padded = [edges_of(a, pad_to=300, rng=rng) for a in areas]
    edges = np.stack([e for e, _ in padded])
    mask = np.stack([m for _, m in padded])
    points = rng.uniform(-50, 50, (2, 3, 40, 2)).astype(np.float32)
    shared = np.asarray(on_drivable_area(points, edges[0], mask[0]))
    assert shared.shape == (2, 3, 40)
    np.testing.assert_array_equal(shared, metrics.on_drivable_area_exact(points, areas[0]))
    flat = points.reshape(2, 120, 2)
    per_scene = np.asarray(on_drivable_area(flat, edges, mask))
    for b in range(2):
        np.testing.assert_array_equal(per_scene[b], on_drivable_area(flat[b], edges[b], mask[b]))
    vmapped = jax.jit(jax.vmap(metrics.on_drivable_area))(flat, edges, mask)
    np.testing.assert_array_equal(np.asarray(vmapped), per_scene)


def test_an_edge_limit_past_the_last_valid_edge_gives_the_same_answer_and_one_short_does_not():
    """`edge_limit` stops the loop after the chunks below it: at or past the last valid edge
    the answer is the full one (also a limit inside a chunk, and per batch under vmap, with
    scenes of different sizes), short of it the edges beyond are left out."""
    rng = np.random.default_rng(7)
    areas = [random_area(20), random_area(21)]
    padded = [edges_of(a, pad_to=600, rng=rng) for a in areas]
    edges = np.stack([e for e, _ in padded])
    mask = np.stack([m for _, m in padded])
    sizes = mask.sum(-1)
    assert sizes[0] != sizes[1] and sizes.max() < 600
    limit = metrics.edge_limit_of(mask)
    assert limit == sizes.max()
    points = np.stack([rng.uniform(a.bounds[:2], a.bounds[2:], (500, 2)) for a in areas]).astype(
        np.float32
    )
    full = np.asarray(on_drivable_area(points, edges, mask))
    assert 0.1 < full.mean() < 0.9
    step = jax.jit(
        jax.vmap(
            lambda p, e, m, n: on_drivable_area(p, e, m, edge_chunk=32, edge_limit=n),
            in_axes=(0, 0, 0, None),
        )
    )
    for n in (limit, limit + 5, 600, 10_000):
        np.testing.assert_array_equal(np.asarray(step(points, edges, mask, n)), full, str(n))
    short = np.asarray(step(points, edges, mask, sizes.min() // 2))
    assert (short != full).any()
    # Not chunk-aligned: only the last valid edge's chunk is cut.
    assert limit % 32 != 0
    np.testing.assert_array_equal(
        np.asarray(on_drivable_area(points[0], edges[0], mask[0], edge_limit=int(sizes[0]))),
        full[0],
    )
    assert metrics.edge_limit_of(np.zeros((3, 8), bool)) == 0
    assert metrics.edge_limit_of(np.eye(4, 8, 2, dtype=bool)) == 6
    with pytest.raises(ValueError, match="edge_chunk"):
        on_drivable_area(points[0], edges[0], mask[0], edge_chunk=1 << 15)


def test_the_boundary_test_is_the_same_for_every_point_on_an_edge_line_whatever_the_fusion():
    """A point on the boundary counts as drivable by the exact equality of the cross product's
    two products. The midpoints of skewed float32 edges are on the line in float arithmetic
    for some edges and not for others; the test must not depend on how XLA fuses (a fused
    multiply-add rounds one product and not the other), so the jitted, vmapped and eager
    answers agree, and agree with the float32 products computed in NumPy."""
    rng = np.random.default_rng(11)
    a = rng.uniform(-60, 60, (200, 2)).astype(np.float32)
    b = (a + rng.uniform(-2, 2, (200, 2))).astype(np.float32)
    edges = np.stack([a, b], 1)
    mid = ((a + b) / np.float32(2)).astype(np.float32)
    # Each edge twice: its crossings cancel, so a point is on the boundary or outside.
    lhs = (b[:, 0] - a[:, 0]) * (mid[:, 1] - a[:, 1])
    rhs = (b[:, 1] - a[:, 1]) * (mid[:, 0] - a[:, 0])
    want = lhs == rhs
    assert 0 < want.sum() < len(want)
    one = lambda p, e: on_drivable_area(p[None], jnp.stack([e, e]), np.ones(2, bool))[0]  # noqa: E731
    eager = np.array([bool(one(mid[i], edges[i])) for i in range(len(mid))])
    jitted = np.asarray(jax.jit(jax.vmap(one))(mid, edges))
    np.testing.assert_array_equal(eager, want)
    np.testing.assert_array_equal(jitted, want)


def test_no_drivable_edges_means_everything_is_off_road():
    points = np.zeros((3, 2), np.float32)
    got = on_drivable_area(points, np.zeros((0, 2, 2), np.float32), np.zeros(0, bool))
    np.testing.assert_array_equal(np.asarray(got), [False, False, False])
    inside = points + 0.5
    assert bool(on_drivable_area(inside, *edges_of(SQUARE_WITH_HOLE))[0])
    masked = on_drivable_area(inside, edges_of(SQUARE_WITH_HOLE)[0], np.zeros(8, bool))
    np.testing.assert_array_equal(np.asarray(masked), [False, False, False])


# ----------------------------------------------------------------------------------------------
# ORP, SOR, HOR on a straight road.

# A straight road 4 m wide; three modes drive 50 m along it. Mode 1 turns left and leaves the
# road in its last waypoints:
#
#   y
#   5 |                                  . 1
#   2 +===============================.=========+  road edge
#   0 |  0 ---------------------------------->  |
#  -2 |  2 --------------------------------->   |
#  -2 +=========================================+  road edge
#     -10                                50     100  x
ROAD = shapely.box(-10, -2, 100, 2)
T = 10
_X = np.linspace(0, 50, T)
STAY = np.stack([_X, np.zeros(T)], -1)
LEAVE = np.stack([_X, np.linspace(0, 5, T)], -1)  # y > 2 from step 4 on: 6 of 10 waypoints
STAY_RIGHT = np.stack([_X, np.full(T, -1.5)], -1)
ROAD_MODES = np.stack([STAY, LEAVE, STAY_RIGHT]).astype(np.float32)
ROAD_EDGES, ROAD_EDGE_MASK = edges_of(ROAD)


def test_orp_counts_probability_of_modes_leaving_the_road():
    probs = np.array([0.5, 0.3, 0.2], np.float32)
    mask = np.ones(3, bool)
    orp = off_road_probability(ROAD_MODES, probs, mask, ROAD_EDGES, ROAD_EDGE_MASK)
    assert float(orp) == pytest.approx(0.3)
    staying = ROAD_MODES[[0, 2, 2]]
    orp = off_road_probability(staying, probs, mask, ROAD_EDGES, ROAD_EDGE_MASK)
    assert float(orp) == 0.0


def test_orp_renormalises_probabilities_over_valid_modes():
    """Mode 2 masked: p = (0.2, 0.2) over the valid modes renormalises to (0.5, 0.5); any scale
    of the probabilities gives the same ORP; a masked off-road mode never counts."""
    mask = np.array([True, True, False])
    for scale in (1.0, 10.0):
        probs = scale * np.array([0.2, 0.2, 0.6], np.float32)
        orp = off_road_probability(ROAD_MODES, probs, mask, ROAD_EDGES, ROAD_EDGE_MASK)
        assert float(orp) == pytest.approx(0.5)
    masked_leaver = np.array([True, False, True])
    orp = off_road_probability(
        ROAD_MODES, [0.2, 0.7, 0.1], masked_leaver, ROAD_EDGES, ROAD_EDGE_MASK
    )
    assert float(orp) == 0.0
    np.testing.assert_allclose(
        np.asarray(renormalise_probabilities(np.array([0.2, 0.2, 0.6]), mask)), [0.5, 0.5, 0.0]
    )
    np.testing.assert_allclose(
        np.asarray(renormalise_probabilities(np.zeros(3), mask)), [0.5, 0.5, 0.0]
    )


def test_orp_only_tests_valid_waypoints():
    """Mode 1 leaves the road from step 4; masking steps 4.. keeps it on the road."""
    waypoints = np.ones((3, T), bool)
    waypoints[1, 4:] = False
    probs = np.array([0.5, 0.3, 0.2], np.float32)
    orp = off_road_probability(
        ROAD_MODES, probs, np.ones(3, bool), ROAD_EDGES, ROAD_EDGE_MASK, waypoints
    )
    assert float(orp) == 0.0


def test_orp_is_batched():
    traj = np.stack([ROAD_MODES, ROAD_MODES[[0, 2, 2]]])
    probs = np.array([[0.5, 0.3, 0.2], [0.5, 0.3, 0.2]], np.float32)
    orp = off_road_probability(traj, probs, np.ones((2, 3), bool), ROAD_EDGES, ROAD_EDGE_MASK)
    np.testing.assert_allclose(np.asarray(orp), [0.3, 0.0], rtol=1e-6)


def test_sor_and_hor_of_the_top1_mode():
    """Top-1 = mode 1 (leaves: 6 of 10 waypoints off): SOR 0.6, HOR 1. Top-1 = mode 0: 0, 0."""
    mask = np.ones(3, bool)
    sor, hor = sor_hor_top1(ROAD_MODES, [0.2, 0.7, 0.1], mask, ROAD_EDGES, ROAD_EDGE_MASK)
    assert (float(sor), float(hor)) == (pytest.approx(0.6), 1.0)
    sor, hor = sor_hor_top1(ROAD_MODES, [0.7, 0.2, 0.1], mask, ROAD_EDGES, ROAD_EDGE_MASK)
    assert (float(sor), float(hor)) == (0.0, 0.0)
    assert float(soft_off_road(LEAVE, ROAD_EDGES, ROAD_EDGE_MASK)) == pytest.approx(0.6)
    assert float(hard_off_road(LEAVE, ROAD_EDGES, ROAD_EDGE_MASK)) == 1.0
    first_half = np.arange(T) < 5  # steps 0..4: only step 4 is off
    assert float(soft_off_road(LEAVE, ROAD_EDGES, ROAD_EDGE_MASK, first_half)) == pytest.approx(0.2)
    # The most probable mode is masked: mode 0 is the top-1.
    sor, hor = sor_hor_top1(
        ROAD_MODES, [0.2, 0.7, 0.1], [True, False, True], ROAD_EDGES, ROAD_EDGE_MASK
    )
    assert (float(sor), float(hor)) == (0.0, 0.0)


# ----------------------------------------------------------------------------------------------
# prediction_metrics and summarise on real Scenes.


def straight_road_scenario(yaw: float, origin=(1000.0, 2000.0)) -> Scenario:
    """A TV at 10 m/s along a 4 m wide straight road heading `yaw`, in a city-like frame."""
    th, tf, dt = 5, 6, 0.1
    along = 10.0 * dt * np.arange(-th + 1, tf + 1)
    direction = np.array([np.cos(yaw), np.sin(yaw)])
    normal = np.array([-np.sin(yaw), np.cos(yaw)])
    to_world = lambda s, d: np.asarray(origin) + s[..., None] * direction + d[..., None] * normal  # noqa: E731
    road = shapely.Polygon(
        to_world(np.array([-50.0, 100.0, 100.0, -50.0]), np.array([-2.0, -2, 2, 2]))
    )
    lane = Lane("l0", to_world(np.array([-50.0, 100.0]), np.zeros(2)))
    return Scenario(
        scenario_id=f"straight-{yaw}",
        tracks_xy=to_world(along, np.zeros_like(along))[None],
        tracks_valid=np.ones((1, th + tf), bool),
        agent_types=np.array([0]),
        tv_index=0,
        lanes={"l0": lane},
        drivable_area=road,
        num_history=th,
        dt_s=dt,
    )


CONFIG = SceneConfig(max_agents=2, max_lanes=16, lane_points=11, max_drivable_edges=8)


def road_prediction(scene) -> Prediction:
    """Mode 0 is the ground truth; mode 1 veers left off the road (y = 0, 1, 2.5, 4, 6, 8:
    4 of 6 waypoints off, endpoint 8 m off); mode 2 is masked and far away."""
    gt = np.asarray(scene.future_xy[0])
    veer = gt + np.stack([np.zeros(6), [0.0, 1.0, 2.5, 4.0, 6.0, 8.0]], -1)
    far = gt + 50.0
    return Prediction(
        trajectories=np.stack([gt, veer, far]).astype(np.float32),
        probabilities=np.array([0.3, 0.7, 0.0], np.float32),
        mode_mask=np.array([True, True, False]),
    )


def test_prediction_metrics_of_one_scene():
    """Top-1 (p = 0.7) veers off: MR1 1, ORP 0.7, SOR 4/6, HOR 1; mode 0 is exact: minADE =
    minFDE = 0; endpoints 8 m apart: MIED 4."""
    scene = build_scene(straight_road_scenario(yaw=0.3), CONFIG)
    out = prediction_metrics(road_prediction(scene), scene)
    want = {
        "min_ade": 0.0,
        "ade_at_min_fde": 0.0,
        "min_fde": 0.0,
        "mr1": 1.0,
        "orp": 0.7,
        "mied": 4.0,
        "sor": 4 / 6,
        "hor": 1.0,
    }
    assert set(out) == set(want)
    for key, value in want.items():
        assert out[key].shape == ()
        assert float(out[key]) == pytest.approx(value, abs=1e-5), key


def test_prediction_metrics_of_a_batch_match_single_scenes_and_summarise():
    scenes = [build_scene(straight_road_scenario(yaw), CONFIG) for yaw in (0.3, -2.0)]
    predictions = [road_prediction(s) for s in scenes]
    # The second TV drives straight along its road: all modes on-road, top-1 exact.
    predictions[1] = predictions[1].replace(probabilities=np.array([0.9, 0.1, 0.0], np.float32))
    singles = [prediction_metrics(p, s) for p, s in zip(predictions, scenes, strict=True)]
    batch = prediction_metrics(stack_scenes(predictions), stack_scenes(scenes))
    for key, value in batch.items():
        assert value.shape == (2,)
        np.testing.assert_allclose(
            np.asarray(value), [float(s[key]) for s in singles], rtol=1e-6, err_msg=key
        )
    summary = metrics.summarise(batch)
    assert summary == metrics.summarise(singles)
    assert summary["num_scenes"] == 2.0
    assert summary["orp_pct"] == pytest.approx(100 * (0.7 + 0.1) / 2, rel=1e-5)
    assert summary["mr1_pct"] == pytest.approx(50.0)
    assert summary["hor_pct"] == pytest.approx(50.0)
    assert summary["sor_pct"] == pytest.approx(100 * (4 / 6) / 2, rel=1e-5)
    assert summary["min_ade_m"] == pytest.approx(0.0, abs=1e-5)
    assert summary["mied_m"] == pytest.approx(4.0, rel=1e-5)


def test_prediction_metrics_rejects_mismatched_batches():
    scene = build_scene(straight_road_scenario(0.0), CONFIG)
    batch = stack_scenes([road_prediction(scene)] * 2)
    with pytest.raises(ValueError, match="leading dims"):
        metrics.prediction_metrics(batch, scene)
    short = road_prediction(scene).replace(trajectories=np.zeros((3, 5, 2), np.float32))
    with pytest.raises(ValueError, match="future steps"):
        metrics.prediction_metrics(short, scene)


def test_summarise_skips_undefined_entries():
    """A scene without ground truth has NaN displacement metrics but still counts for ORP."""
    results = [
        {"min_ade": jnp.array(1.0), "orp": jnp.array(0.2)},
        {"min_ade": jnp.array(jnp.nan), "orp": jnp.array(0.4)},
    ]
    summary = metrics.summarise(results)
    assert summary["min_ade_m"] == 1.0
    assert summary["orp_pct"] == pytest.approx(30.0)
    assert summary["num_scenes"] == 2.0
    assert summary["num_scenes_with_gt"] == 1.0
    assert np.isnan(metrics.summarise({"mied": jnp.array([jnp.nan])})["mied_m"])
