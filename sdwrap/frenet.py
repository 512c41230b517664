"""The Frenet transform: Cartesian (x, y) <-> (s, d) along a reference polyline.

Shape legend: P query points, M polyline vertices, S = M - 1 segments.

The projection uses normals interpolated along each segment (as commonroad-clcs does) instead of
plain nearest-segment projection. Vertex normals are the bisectors of the adjacent segment
normals; inside segment k at parameter lam in [0, 1] the frame is

    r(lam) = c_k + lam (c_{k+1} - c_k),     n(lam) = normalise((1 - lam) n_k + lam n_{k+1}),

and a point p = r(lam) + d n(lam) has s = s_k + lam |c_{k+1} - c_k| - s_origin. This map is
continuous and invertible wherever |d| is below the local radius of curvature on the inner side
(in particular in the band |d| < R/2), including the outside of bends where nearest-segment
projection collapses whole wedges of points onto a vertex. Before the first and after the last
vertex the end segments are extended straight (linear extrapolation, constant normal).

Algorithm (see ../shared/specs/frenet_performance.md for the measurements behind it):
1. a `lax.fori_loop` over blocks of 32 segments with a running minimum of a packed integer key
   (the float bit pattern of the squared distance to the segment, its low ceil(log2 2S) bits
   replaced by a tie-break rank) finds the nearest segment; the rank counts segments away from
   the origin's segment, alternately ahead and behind, so near-ties (within a relative
   2^-(23 - 9) of d^2 for S = 199 in float32) resolve to the part of the line closest to the
   origin: the paper's smallest-|s| rule, exact for uniformly resampled centrelines;
2. the interpolated-normal foot point (a quadratic in lam) is solved exactly on the segment
   whose end normals enclose the point: the nearest one, or its previous (next) one if the point
   lies behind (beyond) the normal line at the nearest segment's first (last) vertex, the
   straight extensions when they are end segments. Within the band that foot is the unique one.
   Where that segment has no foot point (far beyond the band on the inside of a tight bend) it
   falls back to the nearest-segment projection. Many points are refined in chunks of at least
   256 (a `lax.fori_loop`), so that the temporaries stay small.

Beyond the band, on the inside of a bend where many parts of the line are nearly equidistant,
float32 and float64 may pick different parts (`benchmarks/frenet_speed.py` counts them); the
frame is not a valid chart there, as any Frenet frame is not.

Conventions: d > 0 to the left of the driving direction; s = 0 at the projection of `origin`
(default (0, 0), the TV in a TV-centred scene). Masked vertices are ignored (they may sit
anywhere in the array); consecutive vertices closer than 0.1 mm are merged. A polyline with fewer
than two distinct valid vertices defines no frame: every output is NaN (`frame_is_valid` tells
beforehand; `sdwrap.validate` raises on the host). Points with NaN coordinates give NaN.

All functions are pure and jittable, written for one polyline and lifted with `jax.vmap`.

Arguments are checked when traced, from static shapes and dtypes only (free under `jit`; under
`vmap` the functions see the unbatched shapes): a ValueError (shape) or TypeError (dtype) names
the function, the argument, its shape and the expected one. Shapes: points / sd (2,) or (..., 2);
centreline (M, 2) with M >= 2 (one polyline; vmap for batches); mask (M,) bool-like (nonzero is
valid; a scalar broadcasts); origin (2,).

Dtypes: the computation runs in the centreline's floating dtype when that is float32 (or float64
with x64 enabled); float16, bfloat16 and integer centrelines are upcast to float32 at entry (the
default float dtype with x64 enabled), and points, sd and origin are cast to that dtype. Results
come out in it, float32 for float16/bfloat16 input: they are not cast back, since float16 cannot
resolve s to better than 0.25 m beyond 256 m.

Precision: float32 coordinates are spaced more than 1 cm apart beyond |x| = 2^17 m = 1.3e5 m;
at UTM scale (x ~ 5e5 m, y ~ 4.5e6 m) s loses up to 2.6 m and d up to 0.6 m. Pass coordinates in
a local frame: every host-side entry point (`sdwrap.scene.build_scene` and the data loaders)
recentres on the TV in float64 before casting to float32; do the same (subtract the TV position
in float64) before calling these functions on raw map coordinates. Called with concrete (not
traced) float32 coordinates beyond that scale, `to_frenet`, `from_frenet`, `make_frame`,
`project` and `scene_to_frenet` warn (`FrenetPrecisionWarning`, through `warnings.warn`, so by
default once per calling line). Traced arguments (under `jit` or `vmap`) are not looked at,
so compiled calls stay silent; only concrete arrays closed over by a traced function are, once,
when it is traced.
"""

from __future__ import annotations

import functools
import math
import warnings
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from sdwrap.scene import Scene

MERGE_DISTANCE_M = 1e-4
_TINY = 1e-12
_SEGMENTS_PER_STEP = 32
# The refinement runs over the points in up to _MAX_CHUNKS chunks of at least _CHUNK_POINTS:
# its temporaries then stay small (cache-resident, no fresh pages per call).
_CHUNK_POINTS = 256
_MAX_CHUNKS = 8
# Beyond this magnitude float32 coordinates are spaced 2^-6 m = 1.6 cm apart (7.8 mm below it).
FAR_COORDINATE_M = 2.0**17
_CENTRELINE_SHAPE = "(M, 2) with M >= {} (one polyline; vmap for batches)"
_POINTS_SHAPE = "(2,) or (..., 2)"


class FrenetPrecisionWarning(UserWarning):
    """Concrete float32 coordinates beyond 1.3e5 m, where their spacing exceeds 1 cm."""


def _as_array(fn, name, x) -> jax.Array:
    """`jnp.asarray(x)` (tracers pass through), with an error naming the argument."""
    try:
        return jnp.asarray(x)
    except (TypeError, ValueError) as e:
        raise TypeError(
            f"{fn}: {name} is not an array of numbers ({type(x).__name__}): {e}"
        ) from None


def _compute_dtype(fn, name, dtype) -> np.dtype:
    """The floating dtype that coordinates of `dtype` are computed in (float16 etc. upcast)."""
    dtype = np.dtype(dtype)
    if jnp.issubdtype(dtype, jnp.floating):
        if dtype.itemsize >= 4:
            return jax.dtypes.canonicalize_dtype(dtype)
        return np.dtype(np.float32)
    if jnp.issubdtype(dtype, jnp.integer):
        return jax.dtypes.canonicalize_dtype(np.float64)  # float32 unless x64 is enabled
    raise TypeError(
        f"{fn}: {name} has dtype {dtype}; expected real floating-point or integer coordinates"
    )


def _coordinates(fn, name, x, dtype=None) -> jax.Array:
    """(2,) or (..., 2) coordinates cast to `dtype` (default: their own compute dtype)."""
    x = _as_array(fn, name, x)
    if x.ndim == 0 or x.shape[-1] != 2:
        raise ValueError(f"{fn}: {name} has shape {tuple(x.shape)}; expected {_POINTS_SHAPE}")
    cast = _compute_dtype(fn, name, x.dtype)
    return x.astype(cast if dtype is None else dtype)


def _centreline(fn, centreline, min_vertices=2) -> jax.Array:
    """A (M, 2) centreline in its compute dtype."""
    xy = _as_array(fn, "centreline", centreline)
    if xy.ndim != 2 or xy.shape[1] != 2 or xy.shape[0] < min_vertices:
        expected = _CENTRELINE_SHAPE.format(min_vertices)
        raise ValueError(f"{fn}: centreline has shape {tuple(xy.shape)}; expected {expected}")
    return xy.astype(_compute_dtype(fn, "centreline", xy.dtype))


def _mask(fn, mask, num_vertices):
    """None or a bool-like (M,) mask (a scalar or (1,) broadcasts, as `jnp` would)."""
    if mask is None:
        return None
    mask = _as_array(fn, "mask", mask)
    if mask.shape not in ((), (1,), (num_vertices,)):
        raise ValueError(
            f"{fn}: mask has shape {tuple(mask.shape)}; expected (M,) = ({num_vertices},), "
            "one flag per centreline vertex"
        )
    dtype = mask.dtype
    if not any(jnp.issubdtype(dtype, kind) for kind in (jnp.bool_, jnp.integer, jnp.floating)):
        raise TypeError(f"{fn}: mask has dtype {dtype}; expected bool (or 0/1 numbers)")
    return mask


def _origin(fn, origin, dtype) -> jax.Array:
    if origin is None:
        return jnp.zeros(2, dtype)
    origin = _as_array(fn, "origin", origin)
    if origin.shape != (2,):
        raise ValueError(f"{fn}: origin has shape {tuple(origin.shape)}; expected (2,)")
    _compute_dtype(fn, "origin", origin.dtype)  # rejects bool / complex
    return origin.astype(dtype)


def _host_values(x, dtype):
    """x as a NumPy `dtype` array when its value is concrete (not traced), else None."""
    if x is None or isinstance(x, jax.core.Tracer):
        return None
    if isinstance(x, jax.Array) and not x.is_fully_addressable:
        return None
    try:  # lists may hold tracers
        return np.asarray(x, dtype)
    except (jax.errors.JAXTypeError, jax.errors.ConcretizationTypeError, TypeError, ValueError):
        return None


def _warn_if_far(fn, dtype, named, mask=None, stacklevel=3) -> None:
    """Warn (on the host, concrete values only) about float32 coordinates beyond 1.3e5 m.

    dtype: the compute dtype (nothing to warn about in float64). named: {argument name: the
    argument as passed, already checked}; `mask` selects the rows of "centreline" to look at.
    Traced arguments (under jit or vmap) are skipped: their values are unknown. One warning per
    call, naming every argument that is too far out; its text depends only on the function and
    those names, so Python's default filter shows it once per calling line.
    """
    if np.dtype(dtype) != np.float32:
        return
    far = []
    for name, x in named.items():
        values = _host_values(x, np.float64)
        if values is None or values.size == 0:
            continue
        if name == "centreline":
            valid = _host_values(mask, bool)
            if valid is not None:
                values = values[np.broadcast_to(valid, values.shape[:1])]
        values = np.abs(values[np.isfinite(values)])
        if values.size and values.max() >= FAR_COORDINATE_M:
            far.append(name)
    if far:
        warnings.warn(
            f"{fn}: {', '.join(far)} coordinates reach |x| >= 1.3e5 m, where float32 values are "
            "spaced more than 1 cm apart (at UTM scale s and d lose metres); recentre in float64 "
            "before the call, e.g. subtract the TV position from every coordinate argument",
            FrenetPrecisionWarning,
            stacklevel=stacklevel,
        )


@struct.dataclass
class FrenetFrame:
    """Precomputed segment tables of one reference polyline.

    vertices (M, 2): valid vertices first (padding repeats the last valid one);
    normals (M, 2): unit vertex normals; seg_s0 (S,): arc length at each segment start;
    seg_length (S,); num_vertices (): number of distinct valid vertices;
    s_origin (): arc length of the origin's projection; rank_to_segment (S,) int32.
    """

    vertices: jax.Array
    normals: jax.Array
    seg_s0: jax.Array
    seg_length: jax.Array
    num_vertices: jax.Array
    s_origin: jax.Array
    origin_segment: jax.Array

    @property
    def valid(self) -> jax.Array:
        return self.num_vertices >= 2

    @property
    def last_segment(self) -> jax.Array:
        return jnp.maximum(self.num_vertices - 2, 0)


def _safe_div(num, den):
    ok = jnp.abs(den) > _TINY
    return jnp.where(ok, num / jnp.where(ok, den, 1.0), 0.0)


def _normalise(x, y):
    norm2 = x * x + y * y
    inv = jnp.where(norm2 > _TINY, jax.lax.rsqrt(jnp.maximum(norm2, _TINY)), 0.0)
    return x * inv, y * inv, norm2 * inv


def _compact(xy, keep):
    """Move the kept rows to the front (stable); returns rows and their count."""
    m = xy.shape[0]
    target = jnp.where(keep, jnp.cumsum(keep) - 1, m)  # dropped rows land past the end
    out = jnp.zeros((m + 1,) + xy.shape[1:], xy.dtype).at[target].set(xy)
    return out[:m], jnp.sum(keep).astype(jnp.int32)


def _tables(centreline, mask):
    """Compacted vertices, unit vertex normals, segment lengths and arc lengths."""
    xy = jnp.asarray(centreline)
    m = xy.shape[0]
    if mask is None:
        mask = jnp.all(jnp.isfinite(xy), axis=-1)
    mask = jnp.asarray(mask, bool) & jnp.all(jnp.isfinite(xy), axis=-1)
    xy, n = _compact(jnp.where(mask[:, None], xy, 0.0), mask)
    step = jnp.linalg.norm(jnp.diff(xy, axis=0), axis=-1)
    idx = jnp.arange(m)
    keep = (idx < n) & ((idx == 0) | (jnp.concatenate([jnp.ones(1), step]) > MERGE_DISTANCE_M))
    xy, n = _compact(xy, keep)
    last = jnp.maximum(n - 1, 0)
    xy = jnp.where((idx < n)[:, None], xy, xy[last])

    v = xy[1:] - xy[:-1]
    seg_valid = jnp.arange(m - 1) < n - 1
    nx, ny, length = _normalise(-v[:, 1], v[:, 0])
    length = jnp.where(seg_valid, length, 0.0)
    # Vertex normals: bisector of the two adjacent segment normals; one-sided at the ends.
    prev_x = jnp.concatenate([nx[:1], nx])
    prev_y = jnp.concatenate([ny[:1], ny])
    next_x = jnp.concatenate([nx, nx[-1:]])
    next_y = jnp.concatenate([ny, ny[-1:]])
    at_start = idx == 0
    at_end = idx >= n - 1
    next_x = jnp.where(at_end, prev_x, next_x)
    next_y = jnp.where(at_end, prev_y, next_y)
    prev_x = jnp.where(at_start, next_x, prev_x)
    prev_y = jnp.where(at_start, next_y, prev_y)
    bx, by, bnorm = _normalise(prev_x + next_x, prev_y + next_y)
    # A full reversal has no bisector: keep the outgoing segment's normal.
    bx = jnp.where(bnorm > 1e-6, bx, next_x)
    by = jnp.where(bnorm > 1e-6, by, next_y)
    seg_s0 = jnp.concatenate([jnp.zeros(1, length.dtype), jnp.cumsum(length)[:-1]])
    return xy, jnp.stack([bx, by], -1), seg_s0, length, n


def _clamp_to_segment(lam, k, last):
    """Clamp a segment parameter to [0, 1], except past the ends of the line (extrapolation)."""
    return jnp.clip(lam, jnp.where(k == 0, -jnp.inf, 0.0), jnp.where(k == last, jnp.inf, 1.0))


def nearest_segment(frame: FrenetFrame, px, py):
    """Index of the nearest segment per point: fori_loop with a packed (d^2, rank) int32 key."""
    num_segments = frame.seg_length.shape[0]
    bits = math.ceil(math.log2(2 * num_segments))
    low = (1 << bits) - 1
    last = frame.last_segment
    seg_valid = jnp.arange(num_segments) <= last
    # Padded segments sit far away, so their key loses without a select in the loop.
    ax = jnp.where(seg_valid, frame.vertices[:-1, 0], 1e18)
    ay = jnp.where(seg_valid, frame.vertices[:-1, 1], 1e18)
    vx = frame.vertices[1:, 0] - frame.vertices[:-1, 0]
    vy = frame.vertices[1:, 1] - frame.vertices[:-1, 1]
    inv_len2 = _safe_div(1.0, vx * vx + vy * vy)
    ux, uy = vx * inv_len2, vy * inv_len2
    offset = ax * ux + ay * uy  # t = p . u - a . u
    lo = jnp.where(jnp.arange(num_segments) == 0, -jnp.inf, 0.0)
    hi = jnp.where(jnp.arange(num_segments) == last, jnp.inf, 1.0)
    k0 = frame.origin_segment
    # Tie-break rank, unique per segment: 0 for the origin's segment, then alternately ahead
    # and behind, so near-ties resolve to the segment closest to the origin along the line.
    rank = 2 * jnp.abs(jnp.arange(num_segments) - k0) - (jnp.arange(num_segments) < k0)
    # Non-negative floats order like their bit patterns read as signed integers of equal width
    # (the public functions upcast float16 / bfloat16, whose 16-bit patterns would not fit).
    key_types = {np.dtype(np.float32): jnp.int32, np.dtype(np.float64): jnp.int64}
    if np.dtype(px.dtype) not in key_types:
        raise TypeError(f"nearest_segment: points of dtype {px.dtype}; expected float32/64")
    key_type = key_types[np.dtype(px.dtype)]
    rank = rank.astype(key_type)

    def body(k, best):
        t = jnp.clip(px * ux[k] + py * uy[k] - offset[k], lo[k], hi[k])
        ex = px - (ax[k] + t * vx[k])
        ey = py - (ay[k] + t * vy[k])
        key = (jax.lax.bitcast_convert_type(ex * ex + ey * ey, key_type) & ~low) | rank[k]
        return jnp.minimum(best, key)

    # One loop step handles a block of segments, so the running minimum makes one pass over
    # memory per block instead of per segment; the last block repeats the last segment (min is
    # idempotent), so there is no remainder loop. The block is an inner loop unrolled when it
    # is lowered, not in Python: the jaxpr holds the body once, so tracing under nested vmaps
    # (the benchmark's scenes x powers x centrelines) is 12x cheaper for the same HLO.
    steps = -(-num_segments // _SEGMENTS_PER_STEP)
    block = -(-num_segments // steps)

    def step(i, best):
        def segment(j, best):
            return body(jnp.minimum(i * block + j, num_segments - 1), best)

        return jax.lax.fori_loop(0, block, segment, best, unroll=True)

    init = jnp.full(px.shape, jnp.iinfo(key_type).max, key_type)
    best = jax.lax.fori_loop(0, steps, step, init)
    r = best & low
    return jnp.where(r % 2 == 0, k0 + r // 2, k0 - (r + 1) // 2).astype(jnp.int32)


class _Segment(NamedTuple):
    """Segments from (ax, ay) to (bx, by) with vertex normals n0, n1 and arc lengths s0, s1."""

    ax: jax.Array
    ay: jax.Array
    bx: jax.Array
    by: jax.Array
    n0x: jax.Array
    n0y: jax.Array
    n1x: jax.Array
    n1y: jax.Array
    s0: jax.Array
    s1: jax.Array


class _Candidate(NamedTuple):
    s_abs: jax.Array
    d: jax.Array
    dist2: jax.Array
    nx: jax.Array
    ny: jax.Array
    valid: jax.Array


def _vertex_table(frame: FrenetFrame) -> jax.Array:
    """(5, M) columns (x, y, nx, ny, s), component-major so gathered rows come out contiguous."""
    s_end = frame.seg_s0[-1:] + frame.seg_length[-1:]
    s_vertex = jnp.concatenate([frame.seg_s0, s_end])
    return jnp.concatenate([frame.vertices.T, frame.normals.T, s_vertex[None]], 0)


def _segment(row0, row1) -> _Segment:
    """The segment between two (5, ...) vertex rows of `_vertex_table`."""
    ax, ay, n0x, n0y, s0 = (row0[i] for i in range(5))
    bx, by, n1x, n1y, s1 = (row1[i] for i in range(5))
    return _Segment(ax, ay, bx, by, n0x, n0y, n1x, n1y, s0, s1)


def _foot(seg: _Segment, px, py, lam, valid, nx, ny) -> _Candidate:
    rx = seg.ax + lam * (seg.bx - seg.ax)
    ry = seg.ay + lam * (seg.by - seg.ay)
    nx, ny, _ = _normalise(nx, ny)
    ex, ey = px - rx, py - ry
    nx, ny = jnp.broadcast_to(nx, ex.shape), jnp.broadcast_to(ny, ex.shape)
    valid = jnp.broadcast_to(True if valid is None else valid, ex.shape)
    return _Candidate(
        s_abs=seg.s0 + lam * (seg.s1 - seg.s0),
        d=ex * nx + ey * ny,
        dist2=ex * ex + ey * ey,
        nx=nx,
        ny=ny,
        valid=valid,
    )


def _interpolated_foot(seg: _Segment, k, last, px, py) -> _Candidate:
    """Foot point of points on segment(s) k along the interpolated normals.

    Valid where it lies on the segment, or (k the first or last segment) on its straight
    extension past the end of the line, where the normal is the segment's own.
    """
    vx, vy = seg.bx - seg.ax, seg.by - seg.ay
    dnx, dny = seg.n1x - seg.n0x, seg.n1y - seg.n0y
    wx, wy = px - seg.ax, py - seg.ay
    # (w - lam v) x (n0 + lam dn) = 0  <=>  qa lam^2 + qb lam + qc = 0
    qa = -(vx * dny - vy * dnx)
    qb = (wx * dny - wy * dnx) - (vx * seg.n0y - vy * seg.n0x)
    qc = wx * seg.n0y - wy * seg.n0x
    disc = qb * qb - 4.0 * qa * qc
    # Safe square root: a zero discriminant (degenerate rows) must not give inf gradients.
    root = jnp.where(disc > _TINY, jnp.sqrt(jnp.where(disc > _TINY, disc, 1.0)), 0.0)
    # Numerically stable small root (tends to -qc/qb as the segment straightens).
    den = -qb - jnp.where(qb >= 0, 1.0, -1.0) * root
    lam = _safe_div(2.0 * qc, den)
    valid = (disc >= 0) & (lam >= -1e-6) & (lam <= 1.0 + 1e-6) & (jnp.abs(den) > _TINY)
    lam = jnp.clip(lam, 0.0, 1.0)
    lam_orthogonal = _safe_div(wx * vx + wy * vy, vx * vx + vy * vy)
    extension = ((k == 0) & (lam_orthogonal < 0)) | ((k == last) & (lam_orthogonal > 1))
    nx = jnp.where(extension, -vy, (1 - lam) * seg.n0x + lam * seg.n1x)
    ny = jnp.where(extension, vx, (1 - lam) * seg.n0y + lam * seg.n1y)
    lam = jnp.where(extension, lam_orthogonal, lam)
    return _foot(seg, px, py, lam, valid | extension, nx, ny)


def _straight_foot(seg: _Segment, px, py, lam, valid) -> _Candidate:
    """Foot point along the segment's own normal (the extensions past the ends)."""
    return _foot(seg, px, py, lam, valid, -(seg.by - seg.ay), seg.bx - seg.ax)


def _orthogonal_lam(seg: _Segment, px, py):
    vx, vy = seg.bx - seg.ax, seg.by - seg.ay
    return _safe_div((px - seg.ax) * vx + (py - seg.ay) * vy, vx * vx + vy * vy)


@functools.partial(jax.custom_jvp, nondiff_argnums=(0,))
def _materialised(fn, *args):
    """fn(*args), evaluated in a conditional branch that XLA cannot remove.

    XLA:CPU fuses gathers into their elementwise consumers and concatenations into their
    producers; either turns the refinement below into scalar code (3-5x slower here). It drops
    `optimization_barrier`s before fusion, but a conditional whose predicate comes out of one
    survives, and the results of its branch are materialised. The predicate is not batched, so
    under vmap it stays a conditional (a batched one becomes a select of both branches; a while
    loop with a batched trip count, the earlier barrier, cost a select copy of every result).
    Derivatives bypass it (custom JVP).
    """
    leaves, treedef = jax.tree.flatten(args)
    shapes = _output_shapes(fn, treedef, tuple(jax.typeof(x) for x in leaves))
    always = jax.lax.optimization_barrier(jnp.ones((), bool))

    def never(*_):
        return jax.tree_util.tree_map(lambda x: jnp.zeros(x.shape, x.dtype), shapes)

    return jax.lax.cond(always, fn, never, *args)


@functools.lru_cache(maxsize=512)
def _output_shapes(fn, treedef, avals):
    """`jax.eval_shape` of fn on arguments of these abstract values, cached: `_materialised`
    needs its output shapes on every trace, and tracing `_refine` once more for them cost a
    tenth of the scene-attack benchmark's run. fn must be a module-level function."""
    args = [jax.ShapeDtypeStruct(a.shape, a.dtype, weak_type=a.weak_type) for a in avals]
    return jax.eval_shape(fn, *jax.tree.unflatten(treedef, args))


def _identity(*args):
    return args


@_materialised.defjvp
def _materialised_jvp(fn, primals, tangents):
    out = _materialised(fn, *primals)
    return out, jax.jvp(fn, tuple(primals), tuple(tangents))[1]


def _gather_rows(table, indices):
    # The indices are clipped already: skipping XLA's bounds clamp makes the gather cheaper.
    return [table.at[:, i].get(mode="promise_in_bounds") for i in indices]


def _refine(frame: FrenetFrame, px, py, nearest):
    """(s, d, tangent yaw) of points (P,) given their nearest segment (P,).

    The interpolated-normal foot on the segment whose end normals enclose the point: the
    nearest segment, or its previous (next) one if the point lies behind (beyond) the normal
    line at its first (last) vertex; the straight end extensions included (past an end, stage
    1's extrapolated distance makes the end segment the nearest). Within the band that foot is
    the unique one. Where the segment has no foot point (far beyond the band on the inside of a
    tight bend), the nearest-segment projection.
    """
    table = _vertex_table(frame)
    last = frame.last_segment
    # Vertex rows, gathered from the component-major table as contiguous (5, P) arrays and
    # materialised (see `_materialised`): first the nearest segment's two ...
    row_a, row_b = _materialised(_gather_rows, table, [nearest, jnp.minimum(nearest + 1, last + 1)])
    near = _segment(row_a, row_b)
    behind = ((px - near.ax) * near.n0y - (py - near.ay) * near.n0x < 0) & (nearest > 0)
    beyond = ((px - near.bx) * near.n1y - (py - near.by) * near.n1x > 0) & (nearest < last)
    beyond = beyond & ~behind
    # ... then the one further vertex that the enclosing segment may need.
    (row_c,) = _materialised(
        _gather_rows,
        table,
        [jnp.clip(jnp.where(behind, nearest - 1, nearest + 2), 0, last + 1)],
    )
    k = jnp.where(behind, nearest - 1, jnp.where(beyond, nearest + 1, nearest))
    row_start = jnp.where(behind, row_c, jnp.where(beyond, row_b, row_a))
    row_end = jnp.where(behind, row_a, jnp.where(beyond, row_c, row_b))
    foot = _interpolated_foot(_segment(row_start, row_end), k, last, px, py)
    lam = _clamp_to_segment(_orthogonal_lam(near, px, py), nearest, last)
    fallback = _straight_foot(near, px, py, lam, None)
    best = _Candidate(*(jnp.where(foot.valid, f, b) for f, b in zip(foot, fallback, strict=True)))
    return best.s_abs - frame.s_origin, best.d, jnp.arctan2(-best.nx, best.ny)


def _project(frame: FrenetFrame, px, py, nearest):
    """(s, d, tangent yaw) of points (P,) given their nearest segment (P,), materialised."""
    return _materialised(_refine, frame, px, py, nearest)


def _project_in_chunks(frame: FrenetFrame, px, py, nearest):
    """`_project` over up to `_MAX_CHUNKS` consecutive chunks of the points (a `lax.fori_loop`).

    Chunk-sized temporaries stay in cache and need no fresh pages on every call (page faults
    were a quarter of the time of an unchunked pass). Each chunk is copied first (a
    `_materialised` identity): without the copy XLA fuses the chunk's dynamic slice into every
    consumer, which stops it vectorising them.
    """
    p = px.shape[0]
    n = max(1, min(p // _CHUNK_POINTS, _MAX_CHUNKS))
    if n == 1:
        return _project(frame, px, py, nearest)
    size = -(-p // n)
    padded = [jnp.pad(x, (0, n * size - p), mode="edge") for x in (px, py, nearest)]

    def one_chunk(i, out):
        start = i * size
        chunk = [jax.lax.dynamic_slice_in_dim(x, start, size) for x in padded]
        new = _project(frame, *_materialised(_identity, *chunk))
        pairs = zip(out, new, strict=True)
        return tuple(jax.lax.dynamic_update_slice_in_dim(o, v, start, 0) for o, v in pairs)

    empty = tuple(jnp.zeros(n * size, px.dtype) for _ in range(3))
    return tuple(o[:p] for o in jax.lax.fori_loop(0, n, one_chunk, empty))


def _build_frame(xy, mask, origin) -> FrenetFrame:
    """The numeric core of `make_frame` on checked (M, 2) vertices, mask and (2,) origin."""
    xy, normals, seg_s0, length, n = _tables(xy, mask)
    num_segments = length.shape[0]
    dtype = xy.dtype
    identity = jnp.arange(num_segments, dtype=jnp.int32)
    frame = FrenetFrame(
        vertices=xy,
        normals=normals,
        seg_s0=seg_s0,
        seg_length=length,
        num_vertices=n,
        s_origin=jnp.zeros((), dtype),
        origin_segment=jnp.zeros((), jnp.int32),
    )
    # The origin's projection: exact nearest segment over all segments (a single point).
    ox, oy = origin[None, 0], origin[None, 1]
    table = _vertex_table(frame)
    segments = _segment(table[:, :-1], table[:, 1:])
    last = frame.last_segment
    t = _clamp_to_segment(_orthogonal_lam(segments, ox, oy), identity, last)
    dist2 = _straight_foot(segments, ox, oy, t, None).dist2
    dist2 = jnp.where(identity <= last, dist2, jnp.inf)
    nearest = jnp.argmin(dist2)[None].astype(jnp.int32)
    s0, _, _ = _project(frame, ox, oy, nearest)
    s_origin = s0[0]
    origin_segment = jnp.clip(jnp.searchsorted(seg_s0, s_origin, side="right") - 1, 0, last)
    nan = jnp.asarray(jnp.nan, dtype)
    return frame.replace(
        s_origin=jnp.where(frame.valid, s_origin, nan),
        origin_segment=origin_segment.astype(jnp.int32),
    )


def _frame_arguments(fn, centreline, mask, origin):
    """Checked centreline (M, 2), mask and origin (2,), in the centreline's compute dtype."""
    xy = _centreline(fn, centreline)
    return xy, _mask(fn, mask, xy.shape[0]), _origin(fn, origin, xy.dtype)


def _project_points(frame: FrenetFrame, points) -> tuple[jax.Array, jax.Array]:
    """`project` on checked (..., 2) points of the frame's dtype."""
    px, py = points[..., 0].reshape(-1), points[..., 1].reshape(-1)
    nearest = nearest_segment(frame, px, py)
    s, d, yaw = _project_in_chunks(frame, px, py, nearest)
    nan = jnp.asarray(jnp.nan, s.dtype)
    s = jnp.where(frame.valid, s, nan)
    d = jnp.where(frame.valid, d, nan)
    sd = jnp.stack([s, d], -1).reshape(points.shape)
    return sd, yaw.reshape(points.shape[:-1])


def _unproject_points(frame: FrenetFrame, sd) -> tuple[jax.Array, jax.Array]:
    """`unproject` on checked (..., 2) (s, d) of the frame's dtype."""
    s = sd[..., 0].reshape(-1) + frame.s_origin
    d = sd[..., 1].reshape(-1)
    last = frame.last_segment
    seg = jnp.clip(jnp.searchsorted(frame.seg_s0, s, side="right") - 1, 0, last)
    lam = _safe_div(s - frame.seg_s0[seg], frame.seg_length[seg])
    a = frame.vertices[seg]
    v = frame.vertices[seg + 1] - a
    lc = jnp.clip(lam, 0.0, 1.0)
    n = (1 - lc)[:, None] * frame.normals[seg] + lc[:, None] * frame.normals[seg + 1]
    nx, ny, _ = _normalise(n[:, 0], n[:, 1])
    x = a[:, 0] + lam * v[:, 0] + d * nx
    y = a[:, 1] + lam * v[:, 1] + d * ny
    nan = jnp.asarray(jnp.nan, x.dtype)
    xy = jnp.stack([jnp.where(frame.valid, x, nan), jnp.where(frame.valid, y, nan)], -1)
    return xy.reshape(sd.shape), jnp.arctan2(-nx, ny).reshape(sd.shape[:-1])


def make_frame(centreline, mask=None, *, origin=None) -> FrenetFrame:
    """Build the `FrenetFrame` of a (M, 2) polyline, M >= 2, with optional (M,) bool-like mask.

    origin (2,): the point whose projection is s = 0 (default (0, 0)). Shapes and dtypes are
    checked when traced (ValueError / TypeError naming the argument); float16, bfloat16 and
    integer centrelines are upcast to float32, which the frame then holds. Coordinates should be
    local (float32 is spaced > 1 cm apart beyond 1.3e5 m): recentre map coordinates in float64
    first, as the host-side entry points do; concrete ones beyond that warn (module docstring).
    """
    xy, checked_mask, checked_origin = _frame_arguments("make_frame", centreline, mask, origin)
    _warn_if_far("make_frame", xy.dtype, {"centreline": centreline, "origin": origin}, mask)
    return _build_frame(xy, checked_mask, checked_origin)


def frame_is_valid(centreline, mask=None) -> jax.Array:
    """Whether the (M, 2) polyline has at least two distinct valid vertices (jittable).

    Also answers (False) for M < 2, where `make_frame` raises.
    """
    xy = _centreline("frame_is_valid", centreline, min_vertices=0)
    mask = _mask("frame_is_valid", mask, xy.shape[0])
    if xy.shape[0] == 0:
        return jnp.zeros((), bool)
    return _tables(xy, mask)[4] >= 2


def project(frame: FrenetFrame, points) -> tuple[jax.Array, jax.Array]:
    """Project (2,) or (..., 2) points: returns sd of the same shape and the tangent yaw (...,)
    at each foot point, in the frame's dtype (points are cast to it)."""
    checked = _coordinates("project", "points", points, frame.vertices.dtype)
    _warn_if_far("project", checked.dtype, {"points": points})
    return _project_points(frame, checked)


def unproject(frame: FrenetFrame, sd) -> tuple[jax.Array, jax.Array]:
    """Inverse: (2,) or (..., 2) (s, d) -> xy of the same shape and the tangent yaw (...,) at s."""
    return _unproject_points(frame, _coordinates("unproject", "sd", sd, frame.vertices.dtype))


def to_frenet(points, centreline, mask=None, *, origin=None) -> jax.Array:
    """Cartesian (P, 2) points -> (P, 2) (s, d) along a (M, 2) centreline with (M,) mask.

    points may be (2,) or have any leading shape (..., 2); the result has the same shape.
    `jax.vmap(to_frenet)(points[B, P, 2], centrelines[B, M, 2])` batches over scenes; vmap over
    centrelines with `in_axes=(None, 0)` for one scene. Shapes and dtypes are checked when traced
    (a ValueError / TypeError names the argument). The result is float32 for float32, float16,
    bfloat16 and integer centrelines (float16 / bfloat16 / integer inputs are upcast, not cast
    back), float64 only for float64 centrelines with x64 enabled.

    Precision: in float32 pass local coordinates (|x| below 1.3e5 m, where float32 spacing is
    1 cm): at UTM scale s loses up to 2.6 m and d 0.6 m. Recentre in float64 before the call
    (e.g. subtract the TV position from points, centreline and origin), as every host-side entry
    point does; concrete inputs beyond that scale warn (`FrenetPrecisionWarning`), traced ones
    cannot.
    """
    xy, checked_mask, checked_origin = _frame_arguments("to_frenet", centreline, mask, origin)
    checked = _coordinates("to_frenet", "points", points, xy.dtype)
    named = {"points": points, "centreline": centreline, "origin": origin}
    _warn_if_far("to_frenet", xy.dtype, named, mask)
    return _project_points(_build_frame(xy, checked_mask, checked_origin), checked)[0]


def from_frenet(sd, centreline, mask=None, *, origin=None) -> jax.Array:
    """(P, 2) (s, d) -> Cartesian (P, 2) along a (M, 2) centreline; inverse of `to_frenet`.

    sd may be (2,) or (..., 2). Argument checks, dtypes and precision as in `to_frenet`: the
    result is in the centreline's coordinates, so recentre those in float64 beforehand.
    """
    xy, checked_mask, checked_origin = _frame_arguments("from_frenet", centreline, mask, origin)
    sd = _coordinates("from_frenet", "sd", sd, xy.dtype)
    _warn_if_far("from_frenet", xy.dtype, {"centreline": centreline, "origin": origin}, mask)
    return _unproject_points(_build_frame(xy, checked_mask, checked_origin), sd)[0]


def wrap_angle(angle):
    return (angle + jnp.pi) % (2 * jnp.pi) - jnp.pi


def polyline_curvature(xy, mask) -> jax.Array:
    """(M,) signed curvature [1/m] at the vertices of a (M, 2) polyline with (M,) prefix mask.

    The turning angle between the adjacent segments divided by their mean length; 0 at the ends
    and at padded vertices. Positive for left turns.
    """
    v = xy[1:] - xy[:-1]
    seg_ok = mask[1:] & mask[:-1] & (jnp.sum(v * v, -1) > MERGE_DISTANCE_M**2)
    # Padded and repeated points are replaced before the norm and the angle, whose gradients
    # at a zero vector are NaN.
    v = jnp.where(seg_ok[:, None], v, jnp.array([1.0, 0.0], v.dtype))
    length = jnp.linalg.norm(v, axis=-1)
    yaw = jnp.arctan2(v[:, 1], v[:, 0])
    turn = wrap_angle(yaw[1:] - yaw[:-1])
    mean_len = 0.5 * (length[1:] + length[:-1])
    ok = seg_ok[1:] & seg_ok[:-1] & (mean_len > MERGE_DISTANCE_M)
    kappa = jnp.where(ok, _safe_div(turn, mean_len), 0.0)
    zero = jnp.zeros(1, kappa.dtype)
    return jnp.concatenate([zero, kappa, zero])


def usable_centrelines(xy, point_mask, mask):
    """Padded or degenerate centrelines are replaced by a straight dummy line and masked out, so
    that no NaN is ever formed (NaN would also poison gradients through the masks)."""
    xy, point_mask = jnp.asarray(xy), jnp.asarray(point_mask)
    valid = jnp.asarray(mask) & jax.vmap(frame_is_valid)(xy, point_mask)
    m = xy.shape[-2]
    dummy = jnp.stack([jnp.linspace(-1.0, 1.0, m), jnp.zeros(m)], -1).astype(xy.dtype)
    xy = jnp.where(valid[:, None, None], xy, dummy)
    point_mask = jnp.where(valid[:, None], point_mask, True)
    return xy, point_mask, valid


def scene_to_frenet(scene: Scene, centreline, mask=None) -> Scene:
    """Express a (single, Cartesian TV-frame) scene in the Frenet frame of `centreline`.

    Positions (histories, futures, lane points) become (s, d) with s = 0 at the TV's current
    position; agent headings become angles relative to the path tangent and velocities are
    rotated with it; lane orientation (yaw) is replaced by the lane's signed curvature. Masked
    entries are zeroed. The drivable area is not carried over (its edges are masked out): off-road
    checks run on predictions mapped back to Cartesian coordinates. centreline (M, 2) and mask
    (M,) are checked as in `to_frenet`.
    """
    return scene_and_frame(scene, centreline, mask)[0]


def scene_and_frame(scene: Scene, centreline, mask=None) -> tuple[Scene, FrenetFrame]:
    """`scene_to_frenet` and the `FrenetFrame` it used (origin at the TV), for a caller that maps
    predictions back with `unproject`: building the frame again would double its cost."""
    fn, origin = "scene_to_frenet", scene.agent_xy[0, -1]
    xy, checked_mask, checked_origin = _frame_arguments(fn, centreline, mask, origin)
    _warn_if_far(fn, xy.dtype, {"centreline": centreline}, mask)
    frame = _build_frame(xy, checked_mask, checked_origin)

    def points(xy, valid):
        sd, yaw = _project_points(frame, xy.reshape(-1, 2).astype(frame.vertices.dtype))
        sd = sd.reshape(xy.shape)
        yaw = yaw.reshape(xy.shape[:-1])
        return jnp.where(valid[..., None], sd, 0.0), yaw

    agent_sd, ref_yaw = points(scene.agent_xy, scene.agent_valid)
    c, s = jnp.cos(ref_yaw), jnp.sin(ref_yaw)
    vx, vy = scene.agent_velocity[..., 0], scene.agent_velocity[..., 1]
    velocity = jnp.stack([c * vx + s * vy, -s * vx + c * vy], -1)
    valid = scene.agent_valid
    future_sd, _ = points(scene.future_xy, scene.future_valid)
    lane_sd, _ = points(scene.lane_xy, scene.lane_point_mask)
    curvature = jax.vmap(polyline_curvature)(scene.lane_xy, scene.lane_point_mask)
    local = scene.replace(
        agent_xy=agent_sd,
        agent_heading=jnp.where(valid, wrap_angle(scene.agent_heading - ref_yaw), 0.0),
        agent_velocity=jnp.where(valid[..., None], velocity, 0.0),
        future_xy=future_sd,
        lane_xy=lane_sd,
        lane_orientation=jnp.where(scene.lane_point_mask, curvature, 0.0),
        drivable_edge_mask=jnp.zeros_like(scene.drivable_edge_mask),
    )
    return local, frame
