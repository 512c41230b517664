"""Frenet argument checks: bad shapes and dtypes name the argument, low-precision inputs are
upcast, map-scale coordinates warn, and random valid inputs agree with a float64 reference."""

import re
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import sdwrap
from sdwrap import frenet
from sdwrap.frenet import FrenetPrecisionWarning

LINE = np.stack([np.linspace(-10, 40, 50), np.zeros(50)], -1)  # s = x, d = y
fwd, inv = jax.jit(sdwrap.to_frenet), jax.jit(sdwrap.from_frenet)  # shared compiled shapes
CENTRELINE = r"expected \(M, 2\) with M >= 2 \(one polyline; vmap for batches\)"


def arc(radius, start, stop, count):
    """Left-turning circle of `radius` centred at (0, radius), through the origin heading +x."""
    angle = np.linspace(start, stop, count)
    return np.stack([radius * np.sin(angle), radius - radius * np.cos(angle)], -1)


# --- the bad calls of the issue ---------------------------------------------------------------


def test_a_centreline_with_three_columns_is_refused_not_nan():
    """Argoverse 2 stores (M, 3) centrelines (with z): they used to give all NaN."""
    line = np.concatenate([LINE, np.zeros((50, 1))], 1)
    message = r"to_frenet: centreline has shape \(50, 3\); " + CENTRELINE
    with pytest.raises(ValueError, match=message):
        sdwrap.to_frenet(np.array([[3.0, 1.0]]), line)
    with pytest.raises(ValueError, match=r"from_frenet: centreline has shape \(50, 3\)"):
        sdwrap.from_frenet(np.array([[3.0, 1.0]]), line)
    with pytest.raises(ValueError, match=r"make_frame: centreline has shape \(50, 3\)"):
        sdwrap.make_frame(line)


@pytest.mark.parametrize(
    "shape", [(50,), (3, 50, 2), (1, 2), (0, 2), ()], ids=["M", "BM2", "one", "empty", "scalar"]
)
def test_a_centreline_of_the_wrong_rank_or_length_names_it(shape):
    line = np.ones(shape)
    message = rf"to_frenet: centreline has shape {re.escape(str(shape))}; " + CENTRELINE
    with pytest.raises(ValueError, match=message):
        sdwrap.to_frenet(np.array([[3.0, 1.0]]), line)


@pytest.mark.parametrize("shape", [(4, 3), (), (4, 1), (2, 0)], ids=["P3", "scalar", "P1", "20"])
def test_points_of_the_wrong_shape_name_the_argument(shape):
    message = (
        rf"to_frenet: points has shape {re.escape(str(shape))}; expected \(2,\) or \(\.\.\., 2\)"
    )
    with pytest.raises(ValueError, match=message):
        sdwrap.to_frenet(np.ones(shape), LINE)
    with pytest.raises(ValueError, match=r"from_frenet: sd has shape"):
        sdwrap.from_frenet(np.ones(shape), LINE)
    frame = jax.eval_shape(sdwrap.make_frame, LINE)
    with pytest.raises(ValueError, match=r"project: points has shape"):
        jax.eval_shape(frenet.project, frame, np.ones(shape))


def test_a_mask_or_origin_of_the_wrong_shape_names_it():
    pts = np.array([[3.0, 1.0]])
    with pytest.raises(
        ValueError, match=r"to_frenet: mask has shape \(49,\); expected \(M,\) = \(50,\)"
    ):
        sdwrap.to_frenet(pts, LINE, np.ones(49, bool))
    with pytest.raises(ValueError, match=r"to_frenet: mask has shape \(50, 2\)"):
        sdwrap.to_frenet(pts, LINE, np.ones((50, 2), bool))
    with pytest.raises(ValueError, match=r"to_frenet: origin has shape \(3,\); expected \(2,\)"):
        sdwrap.to_frenet(pts, LINE, origin=np.zeros(3))
    with pytest.raises(ValueError, match=r"make_frame: origin has shape \(1, 2\); expected \(2,\)"):
        sdwrap.make_frame(LINE, origin=np.zeros((1, 2)))
    with pytest.raises(ValueError, match=r"frame_is_valid: mask has shape \(3,\)"):
        frenet.frame_is_valid(LINE, np.ones(3, bool))


def test_unusable_dtypes_name_the_argument():
    pts = np.array([[3.0, 1.0]])
    with pytest.raises(TypeError, match=r"to_frenet: centreline has dtype complex64"):
        sdwrap.to_frenet(pts, LINE.astype(np.complex64))
    with pytest.raises(TypeError, match=r"to_frenet: points has dtype bool"):
        sdwrap.to_frenet(pts > 0, LINE)
    with pytest.raises(TypeError, match=r"to_frenet: origin has dtype bool"):
        sdwrap.to_frenet(pts, LINE, origin=np.array([True, False]))
    with pytest.raises(TypeError, match=r"to_frenet: points is not an array"):
        sdwrap.to_frenet([[1.0, 2.0], [3.0]], LINE)


def test_errors_are_raised_when_traced_under_jit_and_vmap_with_unbatched_shapes():
    line3 = np.zeros((4, 50, 3), np.float32)
    with pytest.raises(ValueError, match=r"to_frenet: centreline has shape \(4, 50, 3\)"):
        jax.jit(sdwrap.to_frenet)(np.zeros((5, 2)), line3)
    with pytest.raises(ValueError, match=r"to_frenet: centreline has shape \(50, 3\)"):
        jax.vmap(sdwrap.to_frenet)(np.zeros((4, 5, 2)), line3)
    with pytest.raises(ValueError, match=r"from_frenet: sd has shape \(5, 3\)"):
        jax.jit(jax.vmap(sdwrap.from_frenet))(np.zeros((4, 5, 3)), np.zeros((4, 50, 2)))


# --- dtypes -----------------------------------------------------------------------------------


@pytest.mark.parametrize("dtype", [jnp.float16, jnp.bfloat16], ids=["float16", "bfloat16"])
def test_half_precision_inputs_give_the_float32_answer(dtype):
    """float16 gave s = -4 for a point at s = 10 (two halves bitcast into one int32 key) and
    crashed for any other number of points."""
    line = LINE.astype(dtype)  # rounded vertices stay on y = 0: s = x and d = y exactly
    pts = np.array([[10.0, 1.0], [3.5, -1.25], [27.25, 2.5]], dtype)
    for count in (2, 3):
        sd = fwd(pts[:count], line)
        assert sd.dtype == jnp.float32
        np.testing.assert_allclose(np.asarray(sd), pts[:count].astype(np.float32), atol=1e-4)
    back = inv(pts, line)
    assert back.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(back), pts.astype(np.float32), atol=1e-4)
    frame = jax.eval_shape(sdwrap.make_frame, line, origin=np.array([2.0, 0.0], dtype))
    assert frame.vertices.dtype == jnp.float32


def test_integer_inputs_are_upcast():
    line = np.stack([np.arange(-10, 40), np.zeros(50, int)], -1)
    sd = fwd(np.array([[3, 1], [5, -2], [7, 0]]), line, origin=np.array([1, 0]))
    assert sd.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(sd), [[2.0, 1.0], [4.0, -2.0], [6.0, 0.0]], atol=1e-5)


# --- precision at map scale -------------------------------------------------------------------
# Most checks trace with `jax.eval_shape` around a closure: the closed-over arrays stay concrete,
# so the host-side check runs exactly as in an eager call, without compiling or computing.

TV = np.array([512_345.25, 4_512_345.75])  # UTM-like position (float64)


def utm_inputs():
    line = arc(40.0, -0.5, 1.5, 50) + TV
    pts = TV + np.array([[5.0, 1.0], [20.0, 4.0], [-8.0, -1.0]])
    return pts, line


def test_map_scale_coordinates_warn_once_per_call_with_the_fix():
    pts, line = utm_inputs()
    with pytest.warns(FrenetPrecisionWarning, match="recentre in float64") as record:
        far = np.asarray(sdwrap.to_frenet(pts, line))  # a real eager call
    assert len(record) == 1
    assert str(record[0].message).startswith("to_frenet: points, centreline coordinates reach")
    assert record[0].filename == __file__  # attributed to the caller
    # The fix: recentre in float64 before the call; then no warning, and float32 is exact enough.
    local = np.asarray(fwd(pts - TV, line - TV))
    assert np.abs(far - local).max() > 0.01
    with warnings.catch_warnings():
        warnings.simplefilter("error", FrenetPrecisionWarning)
        jax.eval_shape(lambda: sdwrap.to_frenet(pts - TV, line - TV))
    frame = jax.eval_shape(sdwrap.make_frame, line - TV)
    for fn, call in (
        ("from_frenet: centreline", lambda: sdwrap.from_frenet(local, line)),
        ("make_frame: origin", lambda: sdwrap.make_frame(line - TV, origin=TV)),
        ("project: points", lambda f: frenet.project(f, pts)),
    ):
        with pytest.warns(FrenetPrecisionWarning, match=f"^{fn} coordinates reach") as record:
            jax.eval_shape(call, frame) if fn.startswith("project") else jax.eval_shape(call)
        assert len(record) == 1


def test_the_default_filter_shows_the_warning_once_per_calling_line():
    pts, line = utm_inputs()
    for action, expected in (("default", 1), ("always", 3)):
        with warnings.catch_warnings(record=True) as record:
            warnings.simplefilter(action, FrenetPrecisionWarning)
            for _ in range(3):
                jax.eval_shape(lambda: sdwrap.to_frenet(pts, line))  # a new lambda: a new trace
        assert len([w for w in record if w.category is FrenetPrecisionWarning]) == expected


def test_no_warning_under_jit_or_vmap_below_the_threshold_or_for_masked_vertices():
    pts, line = utm_inputs()
    garbage = LINE.copy()
    garbage[7] = 1e7
    mask = np.arange(50) != 7
    near = LINE + [1.2e5, -1.2e5]  # float32 spacing 7.8 mm: fine
    with warnings.catch_warnings():
        warnings.simplefilter("error", FrenetPrecisionWarning)
        fwd(pts, line)  # traced arguments: values unknown
        # Batched arguments are tracers inside vmap, even when the batch is concrete.
        jax.eval_shape(
            lambda: jax.vmap(sdwrap.to_frenet)(np.stack([pts] * 2), np.stack([line] * 2))
        )
        jax.eval_shape(lambda: sdwrap.to_frenet(near[:3], near))
        jax.eval_shape(lambda: sdwrap.to_frenet(LINE[:3], garbage, mask))
        nan_padded = np.where(np.arange(50)[:, None] < 45, LINE, np.nan)
        jax.eval_shape(lambda: sdwrap.to_frenet(LINE[:3], nan_padded))
    far = LINE + [1.4e5, 0.0]
    with pytest.warns(FrenetPrecisionWarning, match="^to_frenet: points, centreline coordinates"):
        jax.eval_shape(lambda: sdwrap.to_frenet(far[:3], far))
    with pytest.warns(FrenetPrecisionWarning, match="^to_frenet: centreline coordinates"):
        jax.eval_shape(lambda: sdwrap.to_frenet(LINE[:3], garbage))  # unmasked this time


# --- valid calls keep working -----------------------------------------------------------------


def test_valid_calls_under_jit_and_vmap():
    pts = np.array([[3.0, 1.0], [4.0, 1.0], [5.0, -1.0]])
    sd = fwd(pts, LINE, np.ones(50, np.int32), origin=[1.0, 0.0])  # int mask, list origin
    np.testing.assert_allclose(np.asarray(sd), pts - [1.0, 0.0], atol=1e-5)
    lines = np.stack([LINE, LINE + [0.0, 1.0], LINE + [0.0, -2.0]]).astype(np.float32)
    masks = np.ones((3, 50), bool)
    per_line = jax.jit(jax.vmap(sdwrap.to_frenet, in_axes=(None, 0, 0)))(pts[:1], lines, masks)
    np.testing.assert_allclose(
        np.asarray(per_line)[:, 0], [[3.0, 1.0], [3.0, 0.0], [3.0, 3.0]], atol=1e-5
    )
    assert np.all(np.asarray(jax.jit(jax.vmap(frenet.frame_is_valid))(lines, masks)))
    is_valid = jax.jit(frenet.frame_is_valid)
    assert not bool(is_valid(LINE[:1])) and not bool(is_valid(LINE[:0]))
    # Shapes only (traced, not compiled): any leading shape, lists, a scalar mask.
    for shape in [(2,), (3, 4, 2), (0, 2)]:
        assert jax.eval_shape(sdwrap.to_frenet, np.ones(shape), LINE).shape == shape
    assert jax.eval_shape(sdwrap.from_frenet, np.ones(2), LINE).shape == (2,)
    listed = jax.eval_shape(
        lambda: sdwrap.to_frenet([[3.0, 1.0]], LINE.tolist(), True, origin=[1, 0])
    )
    assert listed.shape == (1, 2) and listed.dtype == jnp.float32
    frame = jax.eval_shape(sdwrap.make_frame, lines[0], masks[0], origin=jnp.zeros(2))
    sd, yaw = jax.eval_shape(frenet.project, frame, np.ones(2))
    assert sd.shape == (2,) and yaw.shape == ()
    batched = jax.eval_shape(jax.vmap(sdwrap.to_frenet), np.ones((3, 7, 2)), lines)
    assert batched.shape == (3, 7, 2)


# --- properties -------------------------------------------------------------------------------

M_SLOTS, P = 24, 64


def random_case(seed):
    """A smooth random polyline in M_SLOTS slots (masked garbage and repeated vertices mixed in),
    points in its band, an origin on the line, and the compacted float64 polyline."""
    rng = np.random.default_rng(seed)
    k = int(rng.integers(2, 16))
    turn = rng.uniform(-0.1, 0.1, k)
    heading = rng.uniform(-np.pi, np.pi) + np.cumsum(turn)
    step = rng.uniform(0.5, 4.0, k - 1)[:, None] * np.stack(
        [np.cos(heading[:-1]), np.sin(heading[:-1])], -1
    )
    xy = rng.uniform(-300, 300, 2) + np.concatenate([np.zeros((1, 2)), np.cumsum(step, 0)])
    slots, mask = [], []
    for i, vertex in enumerate(xy):
        slots.append(vertex)
        mask.append(True)
        room = len(slots) + 1 + (k - 1 - i) <= M_SLOTS
        extra = rng.integers(0, 3) if room else 0
        if extra == 1:  # a masked garbage vertex
            slots.append(rng.choice([np.nan, 1e6, -3e4]) * np.ones(2))
            mask.append(False)
        elif extra == 2:  # a repeated vertex (merged)
            slots.append(vertex)
            mask.append(True)
    while len(slots) < M_SLOTS:
        slots.append(np.full(2, np.nan))
        mask.append(False)
    slots, mask = np.array(slots), np.array(mask)

    a, v = xy[:-1], np.diff(xy, axis=0)
    length = np.linalg.norm(v, axis=-1)
    s0 = np.concatenate([[0.0], np.cumsum(length)[:-1]])
    angle = np.abs(np.diff(np.unwrap(np.arctan2(v[:, 1], v[:, 0])))) if k > 2 else np.zeros(0)
    theta = np.concatenate([[0.0], angle, [0.0]])  # turning at each vertex
    radius = length / np.maximum(np.maximum(theta[:-1], theta[1:]), 1e-9)
    d_max = min(5.0, 0.4 * radius.min())
    # Points: feet at random arc length (3 m past both ends), offset along the segment normal.
    s_foot = rng.uniform(-3.0, length.sum() + 3.0, P)
    seg = np.clip(np.searchsorted(s0, s_foot, side="right") - 1, 0, k - 2)
    unit = v[seg] / length[seg, None]
    foot = a[seg] + (s_foot - s0[seg])[:, None] * unit
    d = rng.uniform(-1, 1, P) * d_max
    pts = foot + d[:, None] * np.stack([-unit[:, 1], unit[:, 0]], -1)
    j = int(rng.integers(0, k - 1))
    u = rng.uniform(0, 1)
    origin = a[j] + u * v[j]
    return slots, mask, pts, origin, xy, s0[j] + u * length[j], theta.max()


def reference_sd(pts, xy):
    """float64 nearest-point projection onto the polyline (ends extended straight)."""
    a, v = xy[:-1], np.diff(xy, axis=0)
    length2 = np.sum(v * v, -1)
    t = np.einsum("psc,sc->ps", pts[:, None] - a, v) / length2
    lo = np.where(np.arange(len(a)) == 0, -np.inf, 0.0)
    hi = np.where(np.arange(len(a)) == len(a) - 1, np.inf, 1.0)
    t = np.clip(t, lo, hi)
    e = pts[:, None] - (a + t[..., None] * v)
    dist = np.linalg.norm(e, axis=-1)
    k = np.argmin(dist, axis=1)
    rows = np.arange(len(pts))
    s0 = np.concatenate([[0.0], np.cumsum(np.sqrt(length2))[:-1]])
    s = s0[k] + t[rows, k] * np.sqrt(length2[k])
    cross = v[k, 0] * e[rows, k, 1] - v[k, 1] * e[rows, k, 0]
    return s, np.where(cross >= 0, 1.0, -1.0) * dist[rows, k]


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_random_valid_inputs_agree_with_a_float64_reference_in_the_band(seed):
    slots, mask, pts, origin, xy, s_origin, theta = random_case(seed)
    f32 = np.float32
    sd = np.asarray(fwd(pts.astype(f32), slots.astype(f32), mask, origin=origin.astype(f32)))
    s_ref, d_ref = reference_sd(pts, xy)
    # Interpolated normals tilt by up to half the turning angle from the segment normal: s moves
    # by up to |d| tan(theta / 2) from the nearest-point foot, d by up to |d| (sec(theta / 2) - 1).
    tol_s = 2e-3 + 1.25 * np.abs(d_ref) * np.tan(theta / 2)
    tol_d = 2e-3 + 1.25 * np.abs(d_ref) * (1 / np.cos(theta / 2) - 1)
    err_s = np.abs(sd[:, 0] - (s_ref - s_origin))
    err_d = np.abs(sd[:, 1] - d_ref)
    assert np.all(err_s <= tol_s), f"s off by {err_s.max():.2e} m (theta {theta:.3f})"
    assert np.all(err_d <= tol_d), f"d off by {err_d.max():.2e} m (theta {theta:.3f})"


def invalid_shape(valid):
    """Shapes of rank 0-3 with sides 0-4 that `valid` rejects."""
    return st.lists(st.integers(0, 4), max_size=3).map(tuple).filter(lambda s: not valid(s))


@settings(max_examples=40, deadline=None)
@given(
    st.sampled_from(["points", "centreline", "mask", "origin"]),
    st.sampled_from(["to_frenet", "from_frenet"]),
    st.data(),
)
def test_random_invalid_shapes_raise_an_error_naming_the_argument(name, fn, data):
    rules = {
        "points": lambda s: len(s) >= 1 and s[-1] == 2,
        "centreline": lambda s: len(s) == 2 and s[1] == 2 and s[0] >= 2,
        "mask": lambda s: s in ((), (1,), (4,)),
        "origin": lambda s: s == (2,),
    }
    shape = data.draw(invalid_shape(rules[name]), label="shape")
    args = {"points": np.zeros((3, 2)), "centreline": LINE[:4], "mask": None, "origin": None}
    args[name] = np.zeros(shape, bool if name == "mask" else np.float32)
    call = getattr(sdwrap, fn)
    label = "sd" if name == "points" and fn == "from_frenet" else name
    with pytest.raises(
        ValueError, match=rf"^{fn}: {label} has shape {re.escape(str(shape))}; expected"
    ):
        call(args["points"], args["centreline"], args["mask"], origin=args["origin"])
