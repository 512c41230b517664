"""Throughput of the jitted `sdwrap.to_frenet` against NumPy and shapely, measured in one run.

Workload (../shared/specs/frenet_performance.md, B.1): B = 64 scenes x 8 centrelines x 200
vertices (0.75 m spacing, a straight run then a 90 degree turn, 2 cm vertex jitter), 2,000 query
points per scene uniform in a 160 m x 160 m box; every point is projected onto every centreline
of its scene (1,024,000 point-centreline projections per pass).

Rows: sdwrap (packed-key fori_loop over blocks of 32 segments, then the interpolated-normal
refinement in chunks of the points, float32); a naive JAX formulation (vmap over points, argmin
over a materialised point-segment tensor); a NumPy vectorised nearest-segment reference (float64,
per-scene broadcasting); shapely 2's vectorised `line_locate_point` + interpolation. Slow
baselines are timed on a subset of scenes and reported as rates. Errors are against the same
transform in float64 (jax x64) and, for d, against the NumPy nearest-segment reference.

    python benchmarks/frenet_speed.py [--scenes=64] [--points=2000] [--repeats=15]
"""

from __future__ import annotations

import os
import time

import jax
import jax.numpy as jnp
import numpy as np
import shapely
from absl import app, flags

import sdwrap
from sdwrap import console, frenet, huge_pages, xla_cpu

FLAGS = flags.FLAGS
flags.DEFINE_integer("scenes", 64, "scenes B")
flags.DEFINE_integer("centrelines", 8, "centrelines per scene")
flags.DEFINE_integer("vertices", 200, "vertices per centreline")
flags.DEFINE_integer("points", 2000, "query points per scene")
flags.DEFINE_integer("repeats", 15, "timed calls of each JAX row, in turn (median reported)")
flags.DEFINE_integer("baseline_scenes", 8, "scenes timed for the NumPy and shapely rows")
flags.DEFINE_integer("seed", 0, "workload seed")


def make_workload(rng, scenes, lines, vertices, points):
    """(B, K, M, 2) centrelines and (B, Q, 2) query points as in frenet_performance.md B.1."""
    spacing = 0.75
    out = np.zeros((scenes, lines, vertices, 2))
    for b in range(scenes):
        for k in range(lines):
            straight = rng.uniform(10, 40)
            kappa = rng.choice([0, 1 / 12, -1 / 12, 1 / 25, -1 / 25, 1 / 60, -1 / 60])
            kappa *= rng.uniform(0.8, 1.2)
            s = np.arange(vertices) * spacing
            turn_len = np.pi / 2 / abs(kappa) if kappa else np.inf
            curv = np.where((s > straight) & (s < straight + turn_len), kappa, 0.0)
            heading = np.concatenate([[0.0], np.cumsum(curv[:-1]) * spacing])
            xy = np.zeros((vertices, 2))
            xy[1:, 0] = np.cumsum(np.cos(heading[:-1])) * spacing
            xy[1:, 1] = np.cumsum(np.sin(heading[:-1])) * spacing
            if k == 1:  # one lane offset 3.5 m
                normal = np.stack([-np.sin(heading), np.cos(heading)], -1)
                xy = xy + 3.5 * normal
            out[b, k] = xy + rng.normal(0, 0.02, xy.shape)
    pts = rng.uniform([-80, -80], [80, 80], (scenes, points, 2))
    return out, pts


def numpy_reference(points, lines):
    """Nearest-segment (s, d) with extrapolated ends; (K, Q, S) broadcasting in float64."""
    a = lines[:, :-1]  # (K, S, 2)
    v = lines[:, 1:] - a
    length = np.linalg.norm(v, axis=-1)
    s0 = np.concatenate([np.zeros((len(lines), 1)), np.cumsum(length, 1)[:, :-1]], 1)
    w = points[None, :, None, :] - a[:, None]  # (K, Q, S, 2)
    t = np.einsum("kqsc,ksc->kqs", w, v) / (length**2)[:, None]
    lo = np.zeros(t.shape[-1])
    lo[0] = -np.inf
    hi = np.ones(t.shape[-1])
    hi[-1] = np.inf
    t = np.clip(t, lo, hi)
    e = w - t[..., None] * v[:, None]
    d2 = np.sum(e * e, -1)
    j = np.argmin(d2, -1)  # (K, Q)
    kk = np.arange(len(lines))[:, None]
    tj = np.take_along_axis(t, j[..., None], -1)[..., 0]
    ej = np.take_along_axis(e, j[..., None, None], 2)[:, :, 0]
    vj = v[kk, j]
    s = s0[kk, j] + tj * length[kk, j]
    d = np.sign(vj[..., 0] * ej[..., 1] - vj[..., 1] * ej[..., 0]) * np.linalg.norm(ej, axis=-1)
    return s, d


def shapely_projection(points, lines):
    """shapely 2: s by line_locate_point, d by the cross product with the local tangent."""
    geoms = shapely.linestrings(lines)
    pts = shapely.points(points)
    s = shapely.line_locate_point(geoms[:, None], pts[None, :])
    foot = shapely.get_coordinates(shapely.line_interpolate_point(geoms[:, None], s)).reshape(
        s.shape + (2,)
    )
    ahead = shapely.get_coordinates(
        shapely.line_interpolate_point(geoms[:, None], s + 1e-3)
    ).reshape(s.shape + (2,))
    t = ahead - foot
    e = points[None] - foot
    d = np.sign(t[..., 0] * e[..., 1] - t[..., 1] * e[..., 0]) * np.linalg.norm(e, axis=-1)
    return s, d


def naive_jax(points, line):
    """vmap over points, argmin over a materialised segment axis (the slow formulation)."""
    a, v = line[:-1], line[1:] - line[:-1]
    length = jnp.linalg.norm(v, axis=-1)
    s0 = jnp.concatenate([jnp.zeros(1), jnp.cumsum(length)[:-1]])

    def one(p):
        w = p - a
        t = jnp.clip(jnp.sum(w * v, -1) / length**2, 0.0, 1.0)
        e = w - t[:, None] * v
        j = jnp.argmin(jnp.sum(e * e, -1))
        d = jnp.sign(v[j, 0] * e[j, 1] - v[j, 1] * e[j, 0]) * jnp.linalg.norm(e[j])
        return jnp.stack([s0[j] + t[j] * length[j], d])

    return jax.vmap(one)(points)


def _timed(fn, repeats):
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return float(np.median(times))


def _interleaved(fns: dict, repeats: int) -> dict[str, list[float]]:
    """Seconds per call of each function, timed in turn `repeats` times after a warm-up of
    each: a change in the machine's load in the middle of the run reaches every row alike."""
    for fn in fns.values():
        fn()
    times = {name: [] for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            start = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - start)
    return times


def main(_):
    rng = np.random.default_rng(FLAGS.seed)
    B, K, M, Q = FLAGS.scenes, FLAGS.centrelines, FLAGS.vertices, FLAGS.points
    lines64, pts64 = make_workload(rng, B, K, M, Q)
    lines = jnp.asarray(lines64, jnp.float32)
    pts = jnp.asarray(pts64, jnp.float32)
    projections = B * K * Q

    # Shape: (B, Q, 2) x (B, K, M, 2) -> (B, K, Q, 2)
    per_scene = jax.vmap(sdwrap.to_frenet, in_axes=(None, 0))
    forward = jax.jit(jax.vmap(per_scene))
    per_scene_inv = jax.vmap(sdwrap.from_frenet, in_axes=(0, 0))
    inverse = jax.jit(jax.vmap(per_scene_inv))
    naive = jax.jit(jax.vmap(jax.vmap(naive_jax, in_axes=(None, 0))))

    def search_only(points, line):
        # Stage 1 of to_frenet alone (the nearest segment, no foot point), to show its share.
        frame = frenet.make_frame(line)
        return frenet.nearest_segment(frame, points[:, 0], points[:, 1])

    search = jax.jit(jax.vmap(jax.vmap(search_only, in_axes=(None, 0))))

    t0 = time.perf_counter()
    compiled = forward.lower(pts, lines).compile()
    compile_s = time.perf_counter() - t0
    sd = compiled(pts, lines).block_until_ready()
    inv_compiled = inverse.lower(sd, lines).compile()
    search_compiled = search.lower(pts, lines).compile()
    load_before = os.getloadavg()[0]
    jax_times = _interleaved(
        {
            "forward": lambda: compiled(pts, lines).block_until_ready(),
            "stage 1": lambda: search_compiled(pts, lines).block_until_ready(),
            "inverse": lambda: inv_compiled(sd, lines).block_until_ready(),
        },
        FLAGS.repeats,
    )
    load_after = os.getloadavg()[0]
    t_fwd, t_search, t_inv = (
        float(np.median(jax_times[k])) for k in ("forward", "stage 1", "inverse")
    )
    naive_compiled = naive.lower(pts, lines).compile()
    t_naive = _timed(lambda: naive_compiled(pts, lines).block_until_ready(), 3)

    nb = min(FLAGS.baseline_scenes, B)
    t_np = _timed(lambda: [numpy_reference(pts64[b], lines64[b]) for b in range(nb)], 1)
    t_shp = _timed(lambda: [shapely_projection(pts64[b], lines64[b]) for b in range(nb)], 1)

    # Accuracy: float32 vs the same transform in float64; d vs the NumPy reference.
    with jax.enable_x64(True):
        sd64 = np.asarray(
            jax.jit(jax.vmap(per_scene))(jnp.asarray(pts64[:nb]), jnp.asarray(lines64[:nb]))
        )
        back64 = np.asarray(jax.jit(jax.vmap(per_scene_inv))(sd64, jnp.asarray(lines64[:nb])))
    sd32 = np.asarray(sd[:nb])
    ds = np.abs(sd32[..., 0] - sd64[..., 0])
    dd = np.abs(sd32[..., 1] - sd64[..., 1])
    ref = np.stack([np.stack(numpy_reference(pts64[b], lines64[b]), -1) for b in range(nb)])
    dd_ref = np.abs(np.abs(sd64[..., 1]) - np.abs(ref[..., 1]))
    trip = np.linalg.norm(back64 - pts64[:nb, None], axis=-1)

    def rate(seconds, count=projections):
        return count / seconds / 1e6

    base_count = nb * K * Q
    np_rate = rate(t_np, base_count)

    def spread(key):  # the slowest and fastest call, as rates
        return f"{rate(max(jax_times[key])):.2f}-{rate(min(jax_times[key])):.2f}"

    rows = [
        ("sdwrap.to_frenet (blocked packed-key fori + chunked refinement), f32", rate(t_fwd),
         spread("forward")),
        ("  its stage 1 alone: packed-key nearest-segment search", rate(t_search),
         spread("stage 1")),
        ("sdwrap.from_frenet (inverse), f32", rate(t_inv), spread("inverse")),
        ("naive JAX vmap + argmin, f32", rate(t_naive), "-"),
        ("NumPy nearest-segment broadcast, f64", np_rate, "-"),
        ("shapely 2 line_locate_point + interpolate", rate(t_shp, base_count), "-"),
    ]  # fmt: skip
    print(f"\nworkload: {B} scenes x {K} centrelines x {M} vertices, {Q} points/scene")
    print(
        f"devices: {jax.devices()}, {os.cpu_count()} CPUs, forward compile {compile_s:.2f} s, "
        f"load average {load_before:.2f} before the timed JAX rows and {load_after:.2f} after"
    )
    print(
        f"the JAX rows: median and min-max of {FLAGS.repeats} calls each, timed in turn; "
        "the others: one pass over the baseline scenes\n"
    )
    print("| implementation | M proj/s (median) | min-max | x NumPy |")
    print("|---|---|---|---|")
    for name, r, minmax in rows:
        print(f"| {name} | {r:.2f} | {minmax} | {r / np_rate:.1f} |")
    print(f"\n| accuracy (first {nb} scenes) | value |")
    print("|---|---|")
    near = np.abs(sd64[..., 1]) < 10.0
    differ = (ds > 0.01) | (dd > 0.01)
    print(f"| max abs(s32 - s64), abs(d) < 10 m [m] | {ds[near].max():.2e} |")
    print(f"| max abs(d32 - d64), abs(d) < 10 m [m] | {dd[near].max():.2e} |")
    print(f"| pairs with s or d differing > 1 cm | {differ.mean():.3%} |")
    if differ.any():
        print(f"| smallest abs(d) among them [m] | {np.abs(sd64[..., 1])[differ].min():.1f} |")
    print(f"| max abs(s32 - s64), all [m] | {ds.max():.2e} |")
    print(f"| median abs(abs d - abs d_nearest-segment) vs NumPy [m] | {np.median(dd_ref):.2e} |")
    inside = np.abs(sd64[..., 1]) < 5.0
    print(f"| round trip f64, share of pairs > 1 mm | {np.mean(trip > 1e-3):.2%} |")
    print(f"| round trip f64, |d| < 5 m, share > 1 mm | {np.mean(trip[inside] > 1e-3):.2%} |")
    fwd = rate(t_fwd)
    print(f"\ntarget: >= 50x NumPy and >= 10 M proj/s: {fwd / np_rate:.0f}x, {fwd:.1f} M proj/s")


if __name__ == "__main__":
    huge_pages.reexec()
    xla_cpu.configure()
    console.quiet_libraries()
    app.run(main)
