"""Evaluation metrics: minADE / minFDE, MR1, ORP and MIED of the paper, SOR / HOR of scene-attack.

Shape legend (as in `sdwrap.scene`): `...` any leading batch dims, K modes, T future time steps,
P query points, E drivable-area boundary edges.

Every metric is a pure JAX function over padded arrays with masks: jittable, no Python
branching on array values, and batched by broadcasting over the leading `...` dims (the
`...` of different arguments must broadcast against each other; shapes are checked on the
host at trace time and a wrong one raises `ValueError`). Per-example results have shape `...`.

Conventions:
  * Masked modes (`mode_mask` False) never count: not in a minimum, not as the top-1 mode, not
    in an endpoint mean, not in ORP. Masked ground-truth steps (`gt_valid` False) are ignored;
    padding may hold anything, NaN included.
  * A metric that is undefined for an example is NaN: the displacement metrics and MR1 where
    the example has no valid ground-truth step or no valid mode, ORP / MIED / SOR / HOR where
    it has no valid mode (SOR also where the evaluated trajectory has no valid waypoint).
    `summarise` skips NaN entries.
  * "Endpoint" of the ground truth is its last VALID step; the predicted endpoint it is
    compared with (minFDE, MR1) is the prediction at that same step. MIED uses the
    predictions' own last step T - 1.
  * Probabilities are only used through `renormalise_probabilities` (ORP) or an argmax over
    valid modes (top-1 for MR1, SOR, HOR), so they need not sum to one over the valid modes.
  * Off-road tests use the closed drivable area: a point exactly on a boundary edge (to
    float rounding of the edge's cross product) is ON the drivable area, as with
    `shapely.intersects_xy`; see `on_drivable_area`.

All coordinates must be in one Cartesian frame (for a Frenet-wrapped model: after mapping the
prediction back to the scene's Cartesian TV frame) and in metres.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np
import shapely

from sdwrap.scene import Prediction, Scene

# MR1's miss threshold: a miss is a top-1 endpoint error strictly above it (Argoverse's 2 m).
MISS_THRESHOLD_M = 2.0

__all__ = [
    "MISS_THRESHOLD_M",
    "ade_at_min_fde",
    "edge_limit_of",
    "hard_off_road",
    "mied",
    "min_ade",
    "min_fde",
    "miss_rate_top1",
    "off_road_probability",
    "off_road_waypoints",
    "on_drivable_area",
    "on_drivable_area_exact",
    "prediction_metrics",
    "renormalise_probabilities",
    "soft_off_road",
    "sor_hor_top1",
    "summarise",
    "top1_mode",
]

# ----------------------------------------------------------------------------------------------
# Host-side shape checks (static shapes, run at trace time).


def _float(x) -> jax.Array:
    a = jnp.asarray(x)
    return a if jnp.issubdtype(a.dtype, jnp.floating) else a.astype(jnp.float32)


def _check_broadcast(batch: tuple[int, ...], shape: tuple[int, ...], what: str) -> None:
    try:
        np.broadcast_shapes(batch, shape)
    except ValueError:
        raise ValueError(
            f"{what} has leading dims {shape}, which do not broadcast against the "
            f"trajectories' leading dims {batch}"
        ) from None


def _check_trajectories(trajectories: jax.Array) -> tuple[tuple[int, ...], int, int]:
    """(batch, K, T) of trajectories [..., K, T, 2]."""
    shape = trajectories.shape
    if len(shape) < 3 or shape[-1] != 2:
        raise ValueError(f"trajectories have shape {shape}; expected (..., K, T, 2)")
    return shape[:-3], shape[-3], shape[-2]


def _check_per_mode(name: str, x: jax.Array, batch: tuple[int, ...], k: int) -> None:
    if x.ndim < 1 or x.shape[-1] != k:
        raise ValueError(f"{name} has shape {x.shape}; expected (..., K) with K={k}")
    _check_broadcast(batch, x.shape[:-1], name)


def _check_gt(gt: jax.Array, gt_valid: jax.Array, batch: tuple[int, ...], t: int) -> None:
    if gt.ndim < 2 or gt.shape[-2:] != (t, 2):
        raise ValueError(f"gt has shape {gt.shape}; expected (..., T, 2) with T={t}")
    if gt_valid.ndim < 1 or gt_valid.shape[-1] != t:
        raise ValueError(f"gt_valid has shape {gt_valid.shape}; expected (..., T) with T={t}")
    _check_broadcast(batch, gt.shape[:-2], "gt")
    _check_broadcast(batch, gt_valid.shape[:-1], "gt_valid")


def _waypoint_mask(waypoint_mask, shape: tuple[int, ...]) -> jax.Array:
    """waypoint_mask broadcast to `shape` ([..., K, T] or [..., T]); all True when None."""
    if waypoint_mask is None:
        return jnp.ones(shape, bool)
    m = jnp.asarray(waypoint_mask).astype(bool)
    try:
        return jnp.broadcast_to(m, np.broadcast_shapes(m.shape, shape))
    except ValueError:
        raise ValueError(
            f"waypoint_mask has shape {m.shape}, which does not broadcast to the waypoints' "
            f"shape {shape}"
        ) from None


# ----------------------------------------------------------------------------------------------
# Mode selection and probabilities.


def top1_mode(probabilities: jax.Array, mode_mask: jax.Array) -> tuple[jax.Array, jax.Array]:
    """The most probable valid mode.

    Args:
      probabilities: [..., K] mode probabilities (or any scores: only their order matters).
      mode_mask: [..., K] bool, False for padded modes.

    Returns:
      one_hot: [..., K] bool, True at the valid mode of highest probability (the first such
        mode on ties; mode 0 where no mode is valid).
      has_mode: [...] bool, whether any mode is valid.
    """
    p = _float(probabilities)
    mask = jnp.asarray(mode_mask).astype(bool)
    scores = jnp.where(mask, p, -jnp.inf)
    best = jnp.argmax(scores, axis=-1)
    one_hot = jnp.arange(p.shape[-1]) == best[..., None]
    return one_hot, jnp.any(mask, axis=-1)


def renormalise_probabilities(probabilities: jax.Array, mode_mask: jax.Array) -> jax.Array:
    """[..., K] probabilities renormalised to sum to one over the valid modes.

    Args:
      probabilities: [..., K] non-negative mode probabilities (need not sum to one).
      mode_mask: [..., K] bool, False for padded modes.

    Returns:
      [..., K]: zero at masked modes, `p_k / sum_valid p` at valid ones; uniform over the valid
      modes where their probabilities sum to zero; all zero where no mode is valid.
    """
    p = _float(probabilities)
    mask = jnp.asarray(mode_mask).astype(bool)
    p = jnp.where(mask, p, 0.0)
    total = jnp.sum(p, axis=-1, keepdims=True)
    count = jnp.sum(mask, axis=-1, keepdims=True)
    uniform = mask / jnp.maximum(count, 1).astype(p.dtype)
    return jnp.where(total > 0, p / jnp.where(total > 0, total, 1.0), uniform)


# ----------------------------------------------------------------------------------------------
# Displacement metrics.


def mode_errors(trajectories, gt, gt_valid, mode_mask=None):
    """Per-mode ADE [..., K] and FDE [..., K] (at the last valid gt step), and whether the
    example has any valid gt step [...]; checks the shapes (of `mode_mask` too, if given)."""
    traj = _float(trajectories)
    gt = _float(gt)
    valid = jnp.asarray(gt_valid).astype(bool)
    batch, k, t = _check_trajectories(traj)
    _check_gt(gt, valid, batch, t)
    if mode_mask is not None:
        _check_per_mode("mode_mask", jnp.asarray(mode_mask), batch, k)
    dx = traj[..., 0] - gt[..., None, :, 0]
    dy = traj[..., 1] - gt[..., None, :, 1]
    step_valid = valid[..., None, :]
    dist = jnp.sqrt(jnp.where(step_valid, dx * dx + dy * dy, 0.0))  # [..., K, T]
    count = jnp.sum(valid, axis=-1)
    ade = jnp.sum(dist, axis=-1) / jnp.maximum(count, 1)[..., None].astype(dist.dtype)
    last = t - 1 - jnp.argmax(valid[..., ::-1], axis=-1)  # last valid step (T - 1 if none)
    at_last = (jnp.arange(t) == last[..., None])[..., None, :]
    fde = jnp.sum(jnp.where(at_last, dist, 0.0), axis=-1)
    return ade, fde, count > 0


def _min_over_modes(values, mode_mask, defined):
    mask = jnp.asarray(mode_mask).astype(bool)
    best = jnp.min(jnp.where(mask, values, jnp.inf), axis=-1)
    return jnp.where(defined & jnp.any(mask, axis=-1), best, jnp.nan)


def min_ade(
    trajectories: jax.Array, gt: jax.Array, gt_valid: jax.Array, mode_mask: jax.Array
) -> jax.Array:
    """minADE: the minimum over valid modes of the mean Euclidean error over valid gt steps.

    This is the independent `min_k ADE_k` (the paper's tables); see `ade_at_min_fde` for the
    Argoverse / LaneGCN variant.

    Args:
      trajectories: [..., K, T, 2] predicted positions [m].
      gt: [..., T, 2] ground-truth positions [m].
      gt_valid: [..., T] bool, valid ground-truth steps.
      mode_mask: [..., K] bool, valid modes.

    Returns:
      [...] minADE [m]; NaN without a valid gt step or a valid mode.
    """
    ade, _, defined = mode_errors(trajectories, gt, gt_valid, mode_mask)
    return _min_over_modes(ade, mode_mask, defined)


def min_fde(
    trajectories: jax.Array, gt: jax.Array, gt_valid: jax.Array, mode_mask: jax.Array
) -> jax.Array:
    """minFDE: the minimum over valid modes of the error at the last VALID gt step.

    Args:
      trajectories: [..., K, T, 2] predicted positions [m].
      gt: [..., T, 2] ground-truth positions [m].
      gt_valid: [..., T] bool, valid ground-truth steps.
      mode_mask: [..., K] bool, valid modes.

    Returns:
      [...] minFDE [m]; NaN without a valid gt step or a valid mode.
    """
    _, fde, defined = mode_errors(trajectories, gt, gt_valid, mode_mask)
    return _min_over_modes(fde, mode_mask, defined)


def _ade_at_min_fde(ade, fde, mode_mask, defined):
    mask = jnp.asarray(mode_mask).astype(bool)
    best = jnp.argmin(jnp.where(mask, fde, jnp.inf), axis=-1)
    one_hot = jnp.arange(fde.shape[-1]) == best[..., None]
    value = jnp.sum(jnp.where(one_hot, ade, 0.0), axis=-1)
    return jnp.where(defined & jnp.any(mask, axis=-1), value, jnp.nan)


def ade_at_min_fde(
    trajectories: jax.Array, gt: jax.Array, gt_valid: jax.Array, mode_mask: jax.Array
) -> jax.Array:
    """The ADE of the valid mode with minimum FDE (the Argoverse API's and LaneGCN's "minADE").

    Args:
      trajectories: [..., K, T, 2] predicted positions [m].
      gt: [..., T, 2] ground-truth positions [m].
      gt_valid: [..., T] bool, valid ground-truth steps.
      mode_mask: [..., K] bool, valid modes.

    Returns:
      [...] ADE [m] of the min-FDE mode (the first such mode on ties); NaN without a valid gt
      step or a valid mode.
    """
    ade, fde, defined = mode_errors(trajectories, gt, gt_valid, mode_mask)
    return _ade_at_min_fde(ade, fde, mode_mask, defined)


def _miss_top1(fde, one_hot, has_mode, defined, threshold_m):
    top_fde = jnp.sum(jnp.where(one_hot, fde, 0.0), axis=-1)
    miss = (top_fde > threshold_m).astype(fde.dtype)
    return jnp.where(defined & has_mode, miss, jnp.nan)


def miss_rate_top1(
    trajectories: jax.Array,
    probabilities: jax.Array,
    gt: jax.Array,
    gt_valid: jax.Array,
    mode_mask: jax.Array,
    threshold_m: float = MISS_THRESHOLD_M,
) -> jax.Array:
    """MR1 per example: whether the most probable valid mode misses the gt endpoint.

    Args:
      trajectories: [..., K, T, 2] predicted positions [m].
      probabilities: [..., K] mode probabilities (only their order over valid modes matters).
      gt: [..., T, 2] ground-truth positions [m].
      gt_valid: [..., T] bool, valid ground-truth steps.
      mode_mask: [..., K] bool, valid modes.
      threshold_m: miss threshold [m]; a miss is an endpoint error strictly above it.

    Returns:
      [...] float 1.0 (miss) or 0.0, comparing at the last valid gt step; NaN without a valid
      gt step or a valid mode. Its mean over scenes is the MR1 of the paper.
    """
    batch, k, _ = _check_trajectories(jnp.asarray(trajectories))
    _check_per_mode("probabilities", jnp.asarray(probabilities), batch, k)
    _check_per_mode("mode_mask", jnp.asarray(mode_mask), batch, k)
    _, fde, defined = mode_errors(trajectories, gt, gt_valid)
    one_hot, has_mode = top1_mode(probabilities, mode_mask)
    return _miss_top1(fde, one_hot, has_mode, defined, threshold_m)


def mied(trajectories: jax.Array, mode_mask: jax.Array) -> jax.Array:
    """MIED: the mean distance of the valid modes' endpoints to their mean endpoint.

    The paper's definition ("the average distance of all predicted endpoints to the mean
    endpoint"), unweighted by probability. (It is not the mean pairwise endpoint distance:
    two endpoints 4 m apart give 2 m here.)

    Args:
      trajectories: [..., K, T, 2] predicted positions [m]; the endpoint is step T - 1.
      mode_mask: [..., K] bool, valid modes.

    Returns:
      [...] MIED [m]; 0 for a single valid mode, NaN without a valid mode.
    """
    traj = _float(trajectories)
    batch, k, _ = _check_trajectories(traj)
    mask = jnp.asarray(mode_mask).astype(bool)
    _check_per_mode("mode_mask", mask, batch, k)
    ex = jnp.where(mask, traj[..., -1, 0], 0.0)
    ey = jnp.where(mask, traj[..., -1, 1], 0.0)
    count = jnp.sum(mask, axis=-1)
    n = jnp.maximum(count, 1).astype(ex.dtype)
    mx = jnp.sum(ex, axis=-1) / n
    my = jnp.sum(ey, axis=-1) / n
    d = jnp.sqrt((ex - mx[..., None]) ** 2 + (ey - my[..., None]) ** 2)
    value = jnp.sum(jnp.where(mask, d, 0.0), axis=-1) / n
    return jnp.where(count > 0, value, jnp.nan)


# ----------------------------------------------------------------------------------------------
# Off-road tests.


_BOUNDARY_BIT = 16


def on_drivable_area(
    points: jax.Array,
    edges: jax.Array,
    edge_mask: jax.Array,
    *,
    edge_chunk: int = 32,
    edge_limit: jax.Array | int | None = None,
) -> jax.Array:
    """Whether points lie on the drivable area, by the even-odd (crossing-number) rule.

    A ray from each point towards +x is tested against every valid boundary edge; the point is
    inside when it crosses an odd number of them. The edges must hold every ring (exteriors and
    holes) of the drivable-area UNION, as `Scene.drivable_edges` does: the edges of overlapping,
    un-merged polygons would make their overlap count as outside. Ring orientation and order of
    edges do not matter.

    Boundary convention: the drivable area is closed. A point on an edge (the two products of
    its cross product with the edge equal in floating point, and inside the edge's bounding
    box), vertices included, is on the drivable area, as with `shapely.intersects_xy`. Away
    from edges the crossing test uses the half-open rule (an edge spans y in [min, max)), so a
    ray through a vertex is counted once.

    Edges are scanned in chunks of `edge_chunk` with a `lax.fori_loop`, carrying a parity and
    an on-boundary flag per point, so memory is O(points * edge_chunk) rather than
    O(points * E).

    Args:
      points: [..., P, 2] query points [m].
      edges: [E, 2, 2] boundary segments (edge, start/end, xy) [m], or [..., E, 2, 2] per example
        with leading dims broadcasting against the points' leading dims.
      edge_mask: [E] (or [..., E]) bool, valid edges; padded edges are ignored.
      edge_chunk: static number of edges handled per loop step, below 2^15 (32 was the
        fastest on CPU for 32 x 180 points against 2048 edges).
      edge_limit: optional () int (may be traced): no valid edge has an index at or past it,
        so the loop stops after the chunks below it and the padded slots beyond cost nothing.
        A limit below a valid edge's index leaves that edge out. Under `jax.vmap` pass it
        unbatched (one limit for the batch, e.g. the largest of its scenes): a batched limit
        gives the same results but runs every scene to the batch's largest.

    Returns:
      [..., P] bool, True on the (closed) drivable area. All False when E = 0.
    """
    points = _float(points)
    edges = _float(edges)
    if points.ndim < 2 or points.shape[-1] != 2:
        raise ValueError(f"points have shape {points.shape}; expected (..., P, 2)")
    if edges.ndim < 3 or edges.shape[-2:] != (2, 2):
        raise ValueError(f"edges have shape {edges.shape}; expected (..., E, 2, 2)")
    if not 1 <= edge_chunk < 1 << (_BOUNDARY_BIT - 1):
        raise ValueError(
            f"edge_chunk is {edge_chunk}; expected a positive int below {1 << (_BOUNDARY_BIT - 1)}"
        )
    mask = jnp.asarray(edge_mask).astype(bool)
    try:
        mask = jnp.broadcast_to(mask, edges.shape[:-2])
    except ValueError:
        raise ValueError(
            f"edge_mask has shape {mask.shape}; expected (..., E) matching edges {edges.shape}"
        ) from None
    try:
        batch = np.broadcast_shapes(points.shape[:-2], edges.shape[:-3])
    except ValueError:
        raise ValueError(
            f"edges' leading dims {edges.shape[:-3]} do not broadcast against the points' "
            f"leading dims {points.shape[:-2]}"
        ) from None
    dtype = jnp.result_type(points.dtype, edges.dtype)
    points, edges = points.astype(dtype), edges.astype(dtype)
    out_shape = tuple(batch) + (points.shape[-2],)
    num_edges = edges.shape[-3]
    if num_edges == 0:
        return jnp.zeros(out_shape, bool)

    chunk = min(edge_chunk, num_edges)
    num_chunks = -(-num_edges // chunk)
    pad = num_chunks * chunk - num_edges
    if pad:
        edges = jnp.pad(edges, [(0, 0)] * (edges.ndim - 3) + [(0, pad), (0, 0), (0, 0)])
        mask = jnp.pad(mask, [(0, 0)] * (mask.ndim - 1) + [(0, pad)])

    def chunked(x):  # [..., E'] -> [num_chunks, ..., chunk]
        x = x.reshape(x.shape[:-1] + (num_chunks, chunk))
        return jnp.moveaxis(x, -2, 0)

    ax, ay = edges[..., 0, 0], edges[..., 0, 1]
    bx, by = edges[..., 1, 0], edges[..., 1, 1]
    per_edge = (
        ax,
        ay,
        by,
        bx - ax,
        by - ay,
        jnp.minimum(ax, bx),
        jnp.maximum(ax, bx),
        jnp.minimum(ay, by),
        jnp.maximum(ay, by),
        mask,
    )
    xs = tuple(chunked(x) for x in per_edge)
    px = points[..., :, 0, None]  # [..., P, 1]
    py = points[..., :, 1, None]

    def step(i, carry):
        parity, boundary = carry
        e = (jax.lax.dynamic_index_in_dim(x, i, keepdims=False) for x in xs)
        e_ax, e_ay, e_by, e_dx, e_dy, x_lo, x_hi, y_lo, y_hi, valid = (v[..., None, :] for v in e)
        # The cross product of a->b with a->p (> 0: p left of a->b) as its two products,
        # compared rather than subtracted: the sign and the zero test are those of the
        # difference, and no fused multiply-add can round one product and not the other.
        lhs = e_dx * (py - e_ay)
        rhs = e_dy * (px - e_ax)
        spans = (py > e_ay) != (py > e_by)  # half-open in y; False for horizontal edges
        # For a spanning edge, the +x ray crosses it iff the point is on the side of a->b that
        # faces -x: left of an upward edge, right of a downward one.
        crossing = valid & spans & ((lhs > rhs) == (e_dy > 0))
        on_edge = valid & (lhs == rhs) & (px >= x_lo) & (px <= x_hi) & (py >= y_lo) & (py <= y_hi)
        # One reduction for both: the chunk's crossings in the low bits, its boundary hits from
        # bit 16 (`edge_chunk` is capped below 2^15). As two reductions, XLA recomputed the
        # products in a second pass over the chunk (1.5x the time).
        hits = crossing.astype(jnp.int32) + (on_edge.astype(jnp.int32) << _BOUNDARY_BIT)
        count = jnp.sum(hits, axis=-1)
        return parity ^ ((count & 1) == 1), boundary | (count >= 1 << _BOUNDARY_BIT)

    if edge_limit is None:
        steps = num_chunks
    else:
        limit = jnp.clip(jnp.asarray(edge_limit, jnp.int32), 0, num_edges)
        steps = (limit + chunk - 1) // chunk
    init = (jnp.zeros(out_shape, bool), jnp.zeros(out_shape, bool))
    parity, boundary = jax.lax.fori_loop(0, steps, step, init)
    return parity | boundary


def edge_limit_of(edge_mask) -> int:
    """The `edge_limit` of a batch, on the host: one past the last valid edge of any of its
    scenes (edge_mask [..., E]); 0 without a valid edge."""
    mask = np.asarray(edge_mask, bool)
    if mask.ndim == 0:
        raise ValueError("edge_mask is a scalar; expected (..., E)")
    valid = mask.reshape(-1, mask.shape[-1]).any(axis=0)
    return int(np.flatnonzero(valid)[-1]) + 1 if valid.any() else 0


def on_drivable_area_exact(
    points, area: shapely.Geometry, *, boundary_is_drivable: bool = True
) -> np.ndarray:
    """Host-side oracle for `on_drivable_area`, exact in float64 (shapely 2, vectorised).

    Args:
      points: [..., 2] query points (numpy or anything array-like) [m].
      area: polygonal shapely geometry (Polygon, MultiPolygon, ...) of the drivable area. It is
        prepared in place (`shapely.prepare`), which only speeds up later queries.
      boundary_is_drivable: True (the default, `on_drivable_area`'s convention) uses
        `shapely.intersects_xy` (closed area); False uses `shapely.contains_xy` (interior only).

    Returns:
      np bool [...], True on the drivable area. All False for an empty geometry.
    """
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim < 1 or pts.shape[-1] != 2:
        raise ValueError(f"points have shape {pts.shape}; expected (..., 2)")
    if area is None or area.is_empty:
        return np.zeros(pts.shape[:-1], bool)
    shapely.prepare(area)
    query = shapely.intersects_xy if boundary_is_drivable else shapely.contains_xy
    return np.asarray(query(area, pts[..., 0], pts[..., 1]), bool)


def off_road_waypoints(
    trajectories: jax.Array,
    edges: jax.Array,
    edge_mask: jax.Array,
    *,
    edge_chunk: int = 32,
    edge_limit: jax.Array | int | None = None,
) -> jax.Array:
    """Whether each waypoint is off the drivable area (`~on_drivable_area`).

    Args:
      trajectories: [..., K, T, 2] predicted positions [m].
      edges: [E, 2, 2] or [..., E, 2, 2] drivable-area boundary edges [m] (see
        `on_drivable_area`); leading dims broadcast against the trajectories' `...`.
      edge_mask: [E] or [..., E] bool, valid edges.
      edge_chunk: static, see `on_drivable_area`.
      edge_limit: optional bound on the valid edges' indices, see `on_drivable_area`.

    Returns:
      [..., K, T] bool, True off-road.
    """
    traj = _float(trajectories)
    _check_trajectories(traj)
    shape = traj.shape
    flat = traj.reshape(shape[:-3] + (shape[-3] * shape[-2], 2))
    on = on_drivable_area(flat, edges, edge_mask, edge_chunk=edge_chunk, edge_limit=edge_limit)
    return ~on.reshape(on.shape[:-1] + shape[-3:-1])


def _orp_from_off_road(off, probabilities, mode_mask, waypoint_mask):
    wmask = _waypoint_mask(waypoint_mask, off.shape)
    leaves = jnp.any(off & wmask, axis=-1)  # [..., K]
    p = renormalise_probabilities(probabilities, mode_mask)
    orp = jnp.sum(jnp.where(leaves, p, 0.0), axis=-1)
    return jnp.where(jnp.any(jnp.asarray(mode_mask).astype(bool), axis=-1), orp, jnp.nan)


def off_road_probability(
    trajectories: jax.Array,
    probabilities: jax.Array,
    mode_mask: jax.Array,
    edges: jax.Array,
    edge_mask: jax.Array,
    waypoint_mask: jax.Array | None = None,
    *,
    edge_chunk: int = 32,
) -> jax.Array:
    """ORP per example: the summed probability of valid modes with any waypoint off-road.

    `ORP = sum_k p_k 1[exists t: w_kt off the drivable area]` over valid modes, with `p`
    renormalised over the valid modes first (`renormalise_probabilities`), so ORP is in [0, 1]
    whatever the scale of the given probabilities. Only valid waypoints are tested. The mean over
    scenes times 100 is the paper's ORP [%].

    Args:
      trajectories: [..., K, T, 2] predicted positions [m].
      probabilities: [..., K] non-negative mode probabilities.
      mode_mask: [..., K] bool, valid modes.
      edges: [E, 2, 2] or [..., E, 2, 2] drivable-area boundary edges [m].
      edge_mask: [E] or [..., E] bool, valid edges.
      waypoint_mask: [..., K, T] bool (broadcastable, e.g. [..., 1, T] for one mask for all
        modes), valid waypoints; None: all.
      edge_chunk: static, see `on_drivable_area`.

    Returns:
      [...] ORP in [0, 1]; NaN without a valid mode.
    """
    traj = _float(trajectories)
    batch, k, _ = _check_trajectories(traj)
    _check_per_mode("probabilities", jnp.asarray(probabilities), batch, k)
    _check_per_mode("mode_mask", jnp.asarray(mode_mask), batch, k)
    off = off_road_waypoints(traj, edges, edge_mask, edge_chunk=edge_chunk)
    return _orp_from_off_road(off, probabilities, mode_mask, waypoint_mask)


def _sor_hor_from_off_road(off, waypoint_mask):
    """SOR and HOR [...] of trajectories whose waypoints' off-road flags are off [..., T]."""
    wmask = _waypoint_mask(waypoint_mask, off.shape)
    count = jnp.sum(wmask, axis=-1)
    off_count = jnp.sum(off & wmask, axis=-1)
    sor = off_count / jnp.maximum(count, 1).astype(jnp.float32)
    sor = jnp.where(count > 0, sor, jnp.nan)
    hor = (off_count > 0).astype(jnp.float32)
    return sor, hor


def soft_and_hard_off_road(
    trajectory: jax.Array,
    edges: jax.Array,
    edge_mask: jax.Array,
    waypoint_mask: jax.Array | None = None,
    *,
    edge_chunk: int = 32,
) -> tuple[jax.Array, jax.Array]:
    """scene-attack's SOR and HOR of one trajectory.

    Args:
      trajectory: [..., T, 2] positions [m].
      edges: [E, 2, 2] or [..., E, 2, 2] drivable-area boundary edges [m].
      edge_mask: [E] or [..., E] bool, valid edges.
      waypoint_mask: [..., T] bool, valid waypoints; None: all.
      edge_chunk: static, see `on_drivable_area`.

    Returns:
      ([...] SOR, the fraction of (valid) waypoints off-road in [0, 1], NaN without a valid
      waypoint; [...] HOR, 1.0 if any (valid) waypoint is off-road, else 0.0).
    """
    traj = _float(trajectory)
    if traj.ndim < 2 or traj.shape[-1] != 2:
        raise ValueError(f"trajectory has shape {traj.shape}; expected (..., T, 2)")
    off = ~on_drivable_area(traj, edges, edge_mask, edge_chunk=edge_chunk)
    return _sor_hor_from_off_road(off, waypoint_mask)


def soft_off_road(trajectory, edges, edge_mask, waypoint_mask=None, *, edge_chunk=32):
    """SOR of one trajectory; see `soft_and_hard_off_road`."""
    return soft_and_hard_off_road(
        trajectory, edges, edge_mask, waypoint_mask, edge_chunk=edge_chunk
    )[0]


def hard_off_road(trajectory, edges, edge_mask, waypoint_mask=None, *, edge_chunk=32):
    """HOR of one trajectory; see `soft_and_hard_off_road`."""
    return soft_and_hard_off_road(
        trajectory, edges, edge_mask, waypoint_mask, edge_chunk=edge_chunk
    )[1]


def _select_mode(x, one_hot):
    """x [..., K, T(, ...)] -> [..., T(, ...)] at the one-hot mode [..., K]."""
    sel = one_hot.reshape(one_hot.shape + (1,) * (x.ndim - one_hot.ndim))
    return jnp.sum(jnp.where(sel, x, jnp.zeros((), x.dtype)), axis=one_hot.ndim - 1)


def sor_hor_top1(
    trajectories: jax.Array,
    probabilities: jax.Array,
    mode_mask: jax.Array,
    edges: jax.Array,
    edge_mask: jax.Array,
    waypoint_mask: jax.Array | None = None,
    *,
    edge_chunk: int = 32,
) -> tuple[jax.Array, jax.Array]:
    """SOR and HOR of the most probable valid mode (scene-attack evaluates LaneGCN's top-1).

    Args:
      trajectories: [..., K, T, 2] predicted positions [m].
      probabilities: [..., K] mode probabilities (only their order over valid modes matters).
      mode_mask: [..., K] bool, valid modes.
      edges: [E, 2, 2] or [..., E, 2, 2] drivable-area boundary edges [m].
      edge_mask: [E] or [..., E] bool, valid edges.
      waypoint_mask: [..., K, T] bool (broadcastable), valid waypoints; None: all.
      edge_chunk: static, see `on_drivable_area`.

    Returns:
      (sor [...], hor [...]): SOR in [0, 1] and HOR in {0, 1} of the top-1 mode; both NaN
      without a valid mode, SOR NaN also when the top-1 mode has no valid waypoint.
    """
    traj = _float(trajectories)
    batch, k, t = _check_trajectories(traj)
    _check_per_mode("probabilities", jnp.asarray(probabilities), batch, k)
    _check_per_mode("mode_mask", jnp.asarray(mode_mask), batch, k)
    one_hot, has_mode = top1_mode(probabilities, mode_mask)
    top = _select_mode(traj, jnp.broadcast_to(one_hot, batch + (k,)))
    wmask = _waypoint_mask(waypoint_mask, traj.shape[:-1])
    top_wmask = _select_mode(wmask, jnp.broadcast_to(one_hot, wmask.shape[:-1]))
    off = ~on_drivable_area(top, edges, edge_mask, edge_chunk=edge_chunk)
    sor, hor = _sor_hor_from_off_road(off, top_wmask)
    return jnp.where(has_mode, sor, jnp.nan), jnp.where(has_mode, hor, jnp.nan)


# ----------------------------------------------------------------------------------------------
# Scene-level convenience.


def prediction_metrics(
    prediction: Prediction,
    scene: Scene,
    *,
    miss_threshold_m: float = MISS_THRESHOLD_M,
    edge_chunk: int = 32,
    off_road: bool = True,
    edge_limit: jax.Array | int | None = None,
) -> dict[str, jax.Array]:
    """All per-scene metrics of the TV (agent 0) for one scene or a batch of scenes.

    The prediction must be in the scene's Cartesian TV frame (map a Frenet-frame prediction
    back first). Off-road is tested against `scene.drivable_edges` for every waypoint of every
    valid mode; the ground truth is `scene.future_xy[..., 0, :, :]` where
    `scene.future_valid[..., 0, :]`. Jittable: `jax.jit(prediction_metrics)(prediction, scene)`.

    Args:
      prediction: trajectories [..., K, Tf, 2], probabilities [..., K], mode_mask [..., K].
      scene: a `Scene` with the same leading dims `...` (none for one scene, (B,) for a batch).
      miss_threshold_m: MR1 threshold [m].
      edge_chunk: static, see `on_drivable_area`.
      off_road: static; False leaves out 'orp', 'sor' and 'hor' (and the drivable-area test,
        the costly part), for a caller that checks the off-road metrics against another map
        with `off_road_metrics` (the scene attack checks them on the original one).
      edge_limit: optional bound on the valid drivable edges' indices (`edge_limit_of`), see
        `on_drivable_area`.

    Returns:
      dict of [...] arrays: 'min_ade', 'ade_at_min_fde', 'min_fde' [m], 'mr1' (0/1), 'orp'
      ([0, 1]), 'mied' [m], 'sor' ([0, 1]), 'hor' (0/1) of the top-1 mode; NaN where
      undefined (see the module docstring). `summarise` turns them into table numbers.
    """
    traj = _float(prediction.trajectories)
    batch, k, t = _check_trajectories(traj)
    future = jnp.asarray(scene.future_xy)
    if future.ndim < 3 or future.shape[:-3] != batch:
        raise ValueError(
            f"scene.future_xy has shape {future.shape} and prediction.trajectories "
            f"{traj.shape}: expected the same leading dims (..., A, Tf, 2) / (..., K, Tf, 2)"
        )
    if future.shape[-2] != t:
        raise ValueError(
            f"the prediction has {t} future steps but the scene has {future.shape[-2]}"
        )
    probabilities = _float(prediction.probabilities)
    mode_mask = jnp.asarray(prediction.mode_mask).astype(bool)
    _check_per_mode("prediction.probabilities", probabilities, batch, k)
    _check_per_mode("prediction.mode_mask", mode_mask, batch, k)
    gt = future[..., 0, :, :]
    gt_valid = jnp.asarray(scene.future_valid)[..., 0, :]

    ade, fde, defined = mode_errors(traj, gt, gt_valid)
    one_hot, has_mode = top1_mode(probabilities, mode_mask)
    out = {
        "min_ade": _min_over_modes(ade, mode_mask, defined),
        "ade_at_min_fde": _ade_at_min_fde(ade, fde, mode_mask, defined),
        "min_fde": _min_over_modes(fde, mode_mask, defined),
        "mr1": _miss_top1(fde, one_hot, has_mode, defined, miss_threshold_m),
        "mied": mied(traj, mode_mask),
    }
    if off_road:
        out.update(off_road_metrics(
            traj, probabilities, mode_mask, scene.drivable_edges, scene.drivable_edge_mask,
            edge_chunk=edge_chunk, edge_limit=edge_limit,
        ))  # fmt: skip
    return out


def off_road_metrics(
    trajectories,
    probabilities,
    mode_mask,
    edges,
    edge_mask,
    *,
    edge_chunk: int = 32,
    edge_limit: jax.Array | int | None = None,
) -> dict[str, jax.Array]:
    """'orp', 'sor', 'hor' of `prediction_metrics` for trajectories [..., K, Tf, 2] against a
    drivable area given by its edges [..., E, 2, 2]: on its own, so that predictions made in a
    perturbed scene can be checked, mapped back, against the original map."""
    traj = _float(trajectories)
    probabilities = _float(probabilities)
    mode_mask = jnp.asarray(mode_mask).astype(bool)
    one_hot, has_mode = top1_mode(probabilities, mode_mask)
    off = off_road_waypoints(traj, edges, edge_mask, edge_chunk=edge_chunk, edge_limit=edge_limit)
    sor, hor = _sor_hor_from_off_road(_select_mode(off, one_hot), None)
    return {
        "orp": _orp_from_off_road(off, probabilities, mode_mask, None),
        "sor": jnp.where(has_mode, sor, jnp.nan),
        "hor": jnp.where(has_mode, hor, jnp.nan),
    }


# Summary name and scale per metric: percentages like the paper's (and scene-attack's) tables.
_SUMMARY = {
    "min_ade": ("min_ade_m", 1.0),
    "ade_at_min_fde": ("ade_at_min_fde_m", 1.0),
    "min_fde": ("min_fde_m", 1.0),
    "mr1": ("mr1_pct", 100.0),
    "orp": ("orp_pct", 100.0),
    "mied": ("mied_m", 1.0),
    "sor": ("sor_pct", 100.0),
    "hor": ("hor_pct", 100.0),
}


def summarise(
    results: Mapping[str, jax.Array] | Sequence[Mapping[str, jax.Array]],
) -> dict[str, float]:
    """Means over scenes of `prediction_metrics` results, in the units of the paper's tables.

    Args:
      results: one dict of per-scene arrays (a batch, any shape) or a sequence of such dicts
        (single scenes or batches), e.g. `[prediction_metrics(p, s) for p, s in ...]`.

    Returns:
      dict of floats: 'min_ade_m', 'ade_at_min_fde_m', 'min_fde_m', 'mied_m' [m];
      'mr1_pct', 'orp_pct', 'sor_pct', 'hor_pct' [%] (100 x the mean of the 0/1 or [0, 1]
      values); other keys are averaged under their own name. Each mean skips NaN (undefined)
      entries and is NaN when all are. 'num_scenes' counts all scenes, 'num_scenes_with_gt'
      those with a defined minADE (when 'min_ade' is present).
    """
    if isinstance(results, Mapping):
        results = [results]
    if not results:
        raise ValueError("summarise needs at least one result")
    keys = list(results[0])
    for r in results[1:]:
        if list(r) != keys:
            raise ValueError(f"results have different keys: {keys} and {list(r)}")
    summary: dict[str, float] = {}
    num_scenes = 0
    for key in keys:
        values = np.concatenate([np.ravel(np.asarray(r[key], np.float64)) for r in results])
        num_scenes = max(num_scenes, values.size)
        defined = values[~np.isnan(values)]
        name, scale = _SUMMARY.get(key, (key, 1.0))
        summary[name] = float(scale * defined.mean()) if defined.size else float("nan")
        if key == "min_ade":
            summary["num_scenes_with_gt"] = float(defined.size)
    summary["num_scenes"] = float(num_scenes)
    return summary
