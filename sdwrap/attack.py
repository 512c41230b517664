"""Scene-attack perturbations (Bahari et al., CVPR 2022) of a TV-frame `Scene`.

Shape legend (as in `sdwrap.scene`): `...` any leading dims, A agents, Th history steps, Tf future
steps, L lane pieces, Pl points per lane piece, E drivable-area edges, G = 18 signed powers.

Every attack is a lateral shear in the TV frame (x forward, y left, TV at the origin),

    T(x, y) = (x, y + f(x)),        T^-1(x, y) = (x, y - f(x)),        f(x) = 0 for x < b,

with u = x - b and the signed power P (> 0 bends the road to the left, < 0 to the right), and
the constants of scene-attack's `main.py` (../shared/specs/scene_attack.md, section 1):

  smooth_turn   g(u) = a u^n for 0 <= u < L, continued along its tangent for u >= L, with
                a = P / (n L^n): g(L) = P / n and slope P / L after (P/3 and P/10 for n = 3,
                L = 10 m);
  double_turn   g(u) - g(u - d): the same turn, then back; straight again, shifted by P d / L
                (= P metres for d = 10 m) from u = d + L on;
  ripple_road   P (1 - cos(2 pi u / l)), between 0 and 2 P, period l = 60 m, for u >= 0;

b = 5 m, n = 3, L = 10 m, d = 10 m. The benchmark grid is P in +-1..+-9 (`SIGNED_POWERS`).

`perturb_scene` applies one (attack, power) to a whole scene: every agent's history, velocity,
heading and future, the lane points (their yaw recomputed from the sheared points) and the
drivable-area edges, so the perturbed map is self-consistent and `find_centrelines` runs on it.
The TV is slowed to the 0.7 g lateral limit of the bent road (`speed_limit`): its history is
scaled about its current position and its future, the pseudo ground truth, is re-timed along
the sheared path by the same factor. Nothing is carried between calls (the original's stale
scale factor is not reproduced). For off-road checks against the original map, un-shear the
predictions (`unshear`): T is area preserving and bijective, so this is exactly a check on the
sheared map.

The attack kind is an int index into `ATTACKS` handled as an array: a name or a Python int is
checked and converted on the host, a traced int array is taken as is (clipped to 0..2). All
three profiles are evaluated elementwise and one is selected, so one compiled function serves
every attack, and attacks, powers and scenes can all be `jax.vmap`ped. `AttackConfig` is static.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from sdwrap import metrics
from sdwrap.checks import check_finite
from sdwrap.scene import Prediction, Scene

__all__ = [
    "ATTACKS",
    "MAX_POWER",
    "SIGNED_POWERS",
    "AttackConfig",
    "AttackInfo",
    "attack_index",
    "CONVENTIONS",
    "DEFAULT_CONVENTION",
    "convention_config",
    "lateral_profile",
    "perturb_all_powers",
    "perturb_scene",
    "shear",
    "speed_limit",
    "perturbed_metrics",
    "unshear",
]

ATTACKS = ("smooth_turn", "double_turn", "ripple_road")
MAX_POWER = 9
SIGNED_POWERS = tuple(range(-MAX_POWER, 0)) + tuple(range(1, MAX_POWER + 1))
_FLAT_RADIUS_M = 1e12  # the original's radius where the curvature is zero


@dataclasses.dataclass(frozen=True)
class AttackConfig:
    """Constants of the attacks and of the speed correction (static under jit).

    border_m: b, where every attack starts; turn_exponent: n (>= 2); turn_length_m: L, the
      length of the polynomial part of a turn (hard-coded to 10 m in the original);
    double_turn_gap_m: d, from the start of a double turn's first bend to its second;
    ripple_wavelength_m: l;
    friction, gravity_mps2: mu and g of the lateral limit v_max = sqrt(mu g R_min);
    radius_samples: R_min is the minimum over this many x in `radius_range_m` (100 in the
      original). The sharpest point of a double turn, the end of its second bend (R = 50 / P),
      falls between two of them: with exact f' the 100 samples give 52.2, 17.8, 10.7, 7.7 and
      6.0 m for P = 1, 3, 5, 7, 9 (spec table, "exact" column: a dense grid, 50 / P);
    code_derivative_bug: use the original's f' of a turn past its bend, (n - 1) n a instead of
      n a L^(n-1) (spec 1.2), in R_min only; it makes the double turn's second bend look wider.
      The geometry always uses the exact f';
    dt_s: step of the history, for the TV speed v0 = |h[-1] - h[-2]| / dt;
    retime_first_step: re-time the pseudo ground truth from the TV's current position, so every
      future step is slowed; False keeps the first future point where the shear put it, as the
      original does (its first step then keeps the old speed);
    path_substeps: linear sub-steps per future step on which the sheared path is traced.
    """

    border_m: float = 5.0
    turn_exponent: int = 3
    turn_length_m: float = 10.0
    double_turn_gap_m: float = 10.0
    ripple_wavelength_m: float = 60.0
    friction: float = 0.7
    gravity_mps2: float = 9.8
    radius_samples: int = 100
    code_derivative_bug: bool = False
    dt_s: float = 0.1
    retime_first_step: bool = True
    path_substeps: int = 8

    def __post_init__(self):
        if self.turn_exponent < 2:
            raise ValueError(f"turn_exponent is {self.turn_exponent}; expected an int >= 2")
        if self.radius_samples < 2 or self.path_substeps < 1:
            raise ValueError("radius_samples must be >= 2 and path_substeps >= 1")

    @property
    def radius_range_m(self) -> tuple[float, float]:
        """(lo, hi) of the R_min grid: from b to the end of the longest attack's bends, as the
        original's min(borders) .. max(b + L, b + 2 L + d, b + l) (5 .. 65 m by default)."""
        b, L = self.border_m, self.turn_length_m
        ends = (L, 2 * L + self.double_turn_gap_m, self.ripple_wavelength_m)
        return b, b + max(ends)


# The two ways of timing the pseudo ground truth and of computing R_min (`AttackConfig`):
# "scene_attack" reproduces scene-attack's released code (its f' of a turn past the bend in
# R_min, the first future step kept where the shear put it), so that perturbed-scene numbers
# compare with the paper's Table II; "exact" uses the exact f' and re-times every step.
CONVENTIONS = {
    "scene_attack": AttackConfig(code_derivative_bug=True, retime_first_step=False),
    "exact": AttackConfig(),
}
DEFAULT_CONVENTION = "scene_attack"


def convention_config(name: str) -> AttackConfig:
    """The `AttackConfig` of a named convention (`CONVENTIONS`)."""
    if name not in CONVENTIONS:
        raise ValueError(f"attack convention {name!r}: expected one of {', '.join(CONVENTIONS)}")
    return CONVENTIONS[name]


@struct.dataclass
class AttackInfo:
    """What the speed correction found, per perturbed scene (leading dims `...`).

    scale: the factor s <= 1 applied to the TV's speed; speed_limit_mps: v_max;
    min_radius_m: R_min; tv_speed_mps: v0, the TV's speed at the current step.
    """

    scale: jax.Array
    speed_limit_mps: jax.Array
    min_radius_m: jax.Array
    tv_speed_mps: jax.Array


# ----------------------------------------------------------------------------------------------
# Host-side checks.


def _is_traced(x) -> bool:
    return isinstance(x, jax.core.Tracer)


def attack_index(attack) -> int | jax.Array:
    """The index into `ATTACKS` of a name ('smooth_turn', or 'smooth-turn' as in the original
    code) or an int; a traced int array passes through unchecked."""
    if isinstance(attack, str):
        name = attack.replace("-", "_")
        if name not in ATTACKS:
            raise ValueError(f"attack {attack!r} is unknown; choose from {', '.join(ATTACKS)}")
        return ATTACKS.index(name)
    if _is_traced(attack):
        return attack
    index = np.asarray(attack)
    if not np.issubdtype(index.dtype, np.integer) or np.any((index < 0) | (index >= len(ATTACKS))):
        raise ValueError(f"attack is {attack!r}; expected a name in {ATTACKS} or an int index 0..2")
    return int(index) if index.ndim == 0 else jnp.asarray(index, jnp.int32)


def _check_power(power) -> None:
    if _is_traced(power):
        return
    p = np.asarray(power, np.float64)
    if not np.all(np.isfinite(p)):
        raise ValueError(f"power is {power!r}; it must be finite")
    if np.any(p == 0):
        raise ValueError(
            "power is 0, which leaves the scene as it is; the attack grid is +-1..+-9 (use the "
            "original scene for power 0)"
        )
    if np.any(np.abs(p) > MAX_POWER):
        raise ValueError(f"power is {power!r}; expected 0 < |power| <= {MAX_POWER}")


def _check_scene(scene: Scene) -> None:
    """One scene (its per-example shape under vmap), finite wherever valid when concrete."""
    if scene.agent_xy.ndim != 3:
        raise ValueError(
            f"scene.agent_xy has shape {scene.agent_xy.shape}; the attack takes one scene "
            "(A, Th, 2), jax.vmap it over a batch"
        )
    fields = (
        ("agent_xy", "agent_valid"),
        ("agent_velocity", "agent_valid"),
        ("agent_heading", "agent_valid"),
        ("future_xy", "future_valid"),
        ("lane_xy", "lane_point_mask"),
        ("drivable_edges", "drivable_edge_mask"),
    )
    for name, mask in fields:
        values, valid = getattr(scene, name), getattr(scene, mask)
        if not (_is_traced(values) or _is_traced(valid)):
            check_finite(f"scene.{name}", values, valid)


# ----------------------------------------------------------------------------------------------
# The lateral profiles.


def _turn(u, a, cfg: AttackConfig, code_bug: bool):
    """g, g', g'' of the smooth turn at u = x - b (any shape), coefficient a."""
    n, L = cfg.turn_exponent, cfg.turn_length_m
    bend = (u >= 0) & (u < L)
    after = u >= L
    w = jnp.clip(u, 0.0, L)  # keeps the unused branches finite
    slope_after = (n - 1) * n * a if code_bug else n * a * L ** (n - 1)
    g = jnp.where(
        after, n * a * L ** (n - 1) * u - (n - 1) * a * L**n, jnp.where(bend, a * w**n, 0)
    )
    g1 = jnp.where(after, slope_after, jnp.where(bend, n * a * w ** (n - 1), 0))
    g2 = jnp.where(bend, n * (n - 1) * a * w ** (n - 2), 0)
    return g, g1, g2


def _profiles(x, kind, power, cfg: AttackConfig, code_bug: bool = False):
    """(f, f', f'') at x (any shape) of attack `kind` (int or int array) with power P."""
    x = jnp.asarray(x)
    power = jnp.asarray(power, x.dtype)
    u = x - cfg.border_m
    a = power / (cfg.turn_exponent * cfg.turn_length_m**cfg.turn_exponent)
    smooth = _turn(u, a, cfg, code_bug)
    second = _turn(u - cfg.double_turn_gap_m, a, cfg, code_bug)
    double = tuple(p - q for p, q in zip(smooth, second, strict=True))
    k = 2 * math.pi / cfg.ripple_wavelength_m
    on = u >= 0
    phase = k * jnp.maximum(u, 0.0)
    ripple = (
        jnp.where(on, power * (1 - jnp.cos(phase)), 0),
        jnp.where(on, power * k * jnp.sin(phase), 0),
        jnp.where(on, power * k**2 * jnp.cos(phase), 0),
    )
    kind = jnp.clip(jnp.asarray(kind, jnp.int32), 0, len(ATTACKS) - 1)
    return tuple(
        jnp.where(kind == 0, s, jnp.where(kind == 1, d, r))
        for s, d, r in zip(smooth, double, ripple, strict=True)
    )


def lateral_profile(x, attack, power, *, config: AttackConfig = AttackConfig()):
    """The lateral offset f and its exact derivatives f', f'' at x.

    Args:
      x: [...] longitudinal TV-frame coordinates [m].
      attack: a name in `ATTACKS`, an int index, or a (traced) int array.
      power: signed power P, a scalar (or an array broadcasting against x).

    Returns:
      (f, f', f''), each [...] ([m], [-], [1/m]).
    """
    _check_power(power)
    return _profiles_jit(x, attack_index(attack), power, config)


def shear(xy, attack, power, *, config: AttackConfig = AttackConfig()) -> jax.Array:
    """T(x, y) = (x, y + f(x)) of [..., 2] TV-frame points."""
    _check_power(power)
    return _shear_jit(xy, attack_index(attack), power, config)


def unshear(xy, attack, power, *, config: AttackConfig = AttackConfig()) -> jax.Array:
    """T^-1(x, y) = (x, y - f(x)) of [..., 2] points, e.g. predictions [..., K, Tf, 2] made in
    a perturbed scene, to be checked against the original scene's drivable area."""
    _check_power(power)
    return _shear_jit(xy, attack_index(attack), -jnp.asarray(power), config)


def perturbed_metrics(
    prediction: Prediction,
    perturbed: Scene,
    attack,
    power,
    original_edges,
    original_edge_mask,
    *,
    config: AttackConfig = AttackConfig(),
    edge_limit: jax.Array | int | None = None,
) -> dict[str, jax.Array]:
    """`metrics.prediction_metrics` of a prediction made in a perturbed scene, by scene-attack's
    protocol: displacement metrics against the perturbed scene's pseudo ground truth, off-road
    metrics (ORP, SOR, HOR) of the trajectories mapped back by `unshear` onto the ORIGINAL
    drivable area (edges [..., E, 2, 2] and mask [..., E] of the unperturbed scene;
    `edge_limit` bounds the valid edges' indices, see `metrics.on_drivable_area`).

    `attack` may be a traced index (`attack_index`) and `power` a traced scalar, so that one
    compilation serves every attack and power.
    """
    out = metrics.prediction_metrics(prediction, perturbed, off_road=False)
    back = unshear(prediction.trajectories, attack, power, config=config)
    out.update(
        metrics.off_road_metrics(
            back, prediction.probabilities, prediction.mode_mask, original_edges,
            original_edge_mask, edge_limit=edge_limit,
        )
    )  # fmt: skip
    return out


def _shear(xy, kind, power, cfg: AttackConfig) -> jax.Array:
    # f is odd in P, so the inverse shear is the shear with -P.
    xy = jnp.asarray(xy)
    f = _profiles(xy[..., 0], kind, power, cfg)[0]
    return xy.at[..., 1].add(f)


def speed_limit(attack, power, *, config: AttackConfig = AttackConfig()):
    """R_min and v_max = sqrt(mu g R_min) of an attack (spec 1.5).

    The radius of the graph y = f(x) is R = (1 + f'^2)^(3/2) / |f''| (1e12 where f'' = 0), taken
    at `config.radius_samples` x spread evenly over `config.radius_range_m`. The grid is built in
    float64 on the host (as numpy's linspace in the original), so grid points that land exactly
    on a branch point of f (x = 25 m, the end of the double turn) fall on the same side.

    Returns:
      (min_radius_m, speed_limit_mps), scalars (or the shape of `power`).
    """
    _check_power(power)
    return _speed_limit_jit(attack_index(attack), power, config)


def _speed_limit(kind, power, cfg: AttackConfig):
    lo, hi = cfg.radius_range_m
    x = jnp.asarray(np.linspace(lo, hi, cfg.radius_samples), jnp.float32)
    power = jnp.asarray(power, jnp.float32)[..., None]
    _, f1, f2 = _profiles(x, kind, power, cfg, code_bug=cfg.code_derivative_bug)
    curvature = jnp.abs(f2) / (1 + f1**2) ** 1.5
    flat = curvature == 0
    radius = jnp.where(flat, _FLAT_RADIUS_M, 1 / jnp.where(flat, 1.0, curvature))
    r_min = jnp.min(radius, axis=-1)
    return r_min, jnp.sqrt(cfg.friction * cfg.gravity_mps2 * r_min)


_profiles_jit = jax.jit(_profiles, static_argnames=("cfg", "code_bug"))
_shear_jit = jax.jit(_shear, static_argnames="cfg")
_speed_limit_jit = jax.jit(_speed_limit, static_argnames="cfg")


# ----------------------------------------------------------------------------------------------
# The scene.


def _profile_parts(parts, kind, power, cfg: AttackConfig):
    """[(f, f')] at the x of each [..., 2] array in `parts`, each [...].

    One evaluation over all the points of a scene: the three profiles and their selection are
    then one set of ops for XLA to compile rather than one per array.
    """
    flat = jnp.concatenate([p[..., 0].reshape(-1) for p in parts])
    f, f1, _ = _profiles(flat, kind, power, cfg)
    splits = np.cumsum([p[..., 0].size for p in parts])[:-1]
    shapes = [p.shape[:-1] for p in parts]
    return [
        (a.reshape(shape), b.reshape(shape))
        for a, b, shape in zip(jnp.split(f, splits), jnp.split(f1, splits), shapes, strict=True)
    ]


def _lift(xy, valid, f):
    """[..., 2] points with f added to y where valid."""
    return jnp.where(valid[..., None], xy.at[..., 1].add(f), xy)


def _polyline_yaw(xy, mask):
    """[..., Pl] tangent yaw of [..., Pl, 2] polylines by central differences (one-sided at the
    ends of each valid run), as `sdwrap.scene.polyline_yaw`; 0 where masked."""
    nxt_ok = jnp.pad(mask[..., 1:], [(0, 0)] * (mask.ndim - 1) + [(0, 1)])
    prv_ok = jnp.pad(mask[..., :-1], [(0, 0)] * (mask.ndim - 1) + [(1, 0)])
    nxt = jnp.where(nxt_ok[..., None], jnp.roll(xy, -1, axis=-2), xy)
    prv = jnp.where(prv_ok[..., None], jnp.roll(xy, 1, axis=-2), xy)
    d = nxt - prv
    return jnp.where(mask, jnp.arctan2(d[..., 1], d[..., 0]), 0.0)


def _dense_path(now_xy, future_xy, future_valid, substeps: int):
    """(Tf * substeps + 1, 2): the TV's current position then its future, before the shear,
    linearly subdivided; invalid steps take the last valid point, so they add no length."""
    pts = jnp.concatenate([now_xy[None], future_xy])
    valid = jnp.concatenate([jnp.ones(1, bool), future_valid])
    pts = pts[jax.lax.cummax(jnp.where(valid, jnp.arange(len(pts)), 0))]
    frac = jnp.arange(substeps, dtype=pts.dtype) / substeps
    dense = pts[:-1, None] + frac[:, None] * (pts[1:] - pts[:-1])[:, None]
    return jnp.concatenate([dense.reshape(-1, 2), pts[-1:]])


def _interp(t, arc, values):
    """(K, 2) `values` (n, 2) interpolated at arc lengths t (K,) along non-decreasing arc (n,);
    exact at the samples, repeated samples allowed."""
    i = jnp.clip(jnp.sum(arc[None] <= t[:, None], axis=1) - 1, 0, len(arc) - 2)
    a0, span = arc[i], arc[i + 1] - arc[i]
    w = jnp.clip(jnp.where(span > 0, (t - a0) / jnp.where(span > 0, span, 1.0), 0.0), 0.0, 1.0)
    return values[i] + w[:, None] * (values[i + 1] - values[i])


def _retime(path, scale, cfg: AttackConfig):
    """The pseudo ground truth (Tf, 2): the sheared dense TV path (`_dense_path`, then T)
    re-timed by `scale`.

    Deviation from the original (cubic splines x(t), y(t) through the sheared points and a chord
    bisection per step, spec 1.6): the path is the exact shear of the piecewise-linear future,
    traced on `path_substeps` sub-steps per step, and step i is placed at s times its arc length
    (from the current position, or from the first future point when not `retime_first_step`).
    It needs no iteration, follows the bent road between samples, and gives T(gt) exactly at
    s = 1; chord and arc of one 0.1 s step differ by well under 1 cm at these radii.
    """
    steps = jnp.linalg.norm(jnp.diff(path, axis=0), axis=-1)
    arc = jnp.concatenate([jnp.zeros(1, path.dtype), jnp.cumsum(steps)])
    m = cfg.path_substeps
    at_steps = arc[m::m]  # arc length at each future step, (Tf,)
    keep = 0.0 if cfg.retime_first_step else at_steps[0]
    return _interp(keep + scale * (at_steps - keep), arc, path)


def _perturb(scene: Scene, kind, power, cfg: AttackConfig) -> tuple[Scene, AttackInfo]:
    """`perturb_scene` for one scene, traced kind and power."""
    hist, future = jnp.asarray(scene.agent_xy), jnp.asarray(scene.future_xy)
    lanes, edges = jnp.asarray(scene.lane_xy), jnp.asarray(scene.drivable_edges)
    dtype = hist.dtype
    power = jnp.asarray(power, dtype)
    valid, future_valid = scene.agent_valid, scene.future_valid
    path = _dense_path(hist[0, -1], future[0], future_valid[0], cfg.path_substeps)
    parts = _profile_parts((hist, future, lanes, edges, path), kind, power, cfg)
    (f_hist, slope), (f_future, _), (f_lanes, _), (f_edges, _), (f_path, _) = parts

    # Velocities and headings of all agents go through the shear's Jacobian [[1, 0], [f', 1]].
    vel = jnp.asarray(scene.agent_velocity)
    vel = jnp.where(valid[..., None], vel.at[..., 1].add(slope * vel[..., 0]), vel)
    heading = jnp.asarray(scene.agent_heading)
    bent = jnp.arctan2(jnp.sin(heading) + slope * jnp.cos(heading), jnp.cos(heading))
    heading = jnp.where(valid, bent, heading)
    hist = _lift(hist, valid, f_hist)

    # Speed correction of the TV (spec 1.5): v0 from its last step, after the shear.
    r_min, v_max = _speed_limit(kind, power, cfg)
    tv, tv_valid = hist[0], valid[0]
    last_step = jnp.linalg.norm(tv[-1] - tv[-2]) / cfg.dt_s
    v0 = jnp.where(tv_valid[-2], last_step, jnp.linalg.norm(vel[0, -1]))
    scale = jnp.where(v0 > v_max, v_max / jnp.where(v0 > 0, v0, 1.0), 1.0).astype(dtype)
    now = tv[-1]
    hist = hist.at[0].set(jnp.where(tv_valid[:, None], now + scale * (tv - now), tv))
    vel = vel.at[0].multiply(scale)

    future = _lift(future, future_valid, f_future)
    pseudo = _retime(path.at[:, 1].add(f_path), scale, cfg)
    future = future.at[0].set(jnp.where(future_valid[0][:, None], pseudo, future[0]))
    lanes = _lift(lanes, scene.lane_point_mask, f_lanes)
    edges = _lift(
        edges, jnp.broadcast_to(scene.drivable_edge_mask[:, None], f_edges.shape), f_edges
    )
    yaw = _polyline_yaw(lanes, scene.lane_point_mask).astype(scene.lane_orientation.dtype)
    perturbed = scene.replace(
        agent_xy=hist,
        agent_heading=heading,
        agent_velocity=vel,
        future_xy=future,
        lane_xy=lanes,
        lane_orientation=yaw,
        drivable_edges=edges,
    )
    info = AttackInfo(scale=scale, speed_limit_mps=v_max, min_radius_m=r_min, tv_speed_mps=v0)
    return perturbed, info


_perturb_jit = jax.jit(_perturb, static_argnames="cfg")


def perturb_scene(
    scene: Scene, attack, power, *, config: AttackConfig = AttackConfig()
) -> tuple[Scene, AttackInfo]:
    """Apply one attack with one signed power to one Cartesian TV-frame scene.

    Every valid agent position (history and future), velocity and heading, every valid lane
    point and every valid drivable-area edge end point is sheared; lane yaws are recomputed from
    the sheared points; topology, masks and the world origin are kept. The TV is then slowed to
    the attack's `speed_limit`: with v0 its speed at the current step (the last history step,
    |h[-1] - h[-2]| / dt, or |velocity| if h[-2] is missing) and s = min(1, v_max / v0), its
    history is scaled by s about its current position, its velocity by s, and its future is the
    pseudo ground truth (`_retime`). Other agents are only sheared, as in the original.

    Deviations from the original, all deliberate: the exact f' by default (the original's bug
    is `config.code_derivative_bug`); s computed afresh per call (the original never resets it);
    the first future step re-timed too (`config.retime_first_step`); headings and velocities
    carried through the shear (the original models read positions only); the pseudo ground truth
    traced on the exact sheared path (see `_retime`).

    Args:
      scene: a `Scene` (A, Th, ...) with numpy or jax leaves; under `jax.vmap` a batch of them.
      attack: a name in `ATTACKS`, an int index, or a traced int array (see the module docs).
      power: signed power P, 0 < |P| <= 9 (checked when concrete); a traced scalar under vmap.
      config: static constants.

    Returns:
      (perturbed scene, `AttackInfo`), jax leaves of the input's shapes and dtypes.

    Raises:
      ValueError naming `attack` or `power`, or `sdwrap.checks.InputError` naming the scene
      field that has a non-finite valid coordinate (checked when the leaves are concrete).
    """
    kind = attack_index(attack)
    _check_power(power)
    _check_scene(scene)
    # Fixed dtypes, so Python ints and floats share one compiled function.
    return _perturb_jit(
        scene, jnp.asarray(kind, jnp.int32), jnp.asarray(power, jnp.float32), config
    )


def perturb_all_powers(
    scene: Scene, attack, *, config: AttackConfig = AttackConfig()
) -> tuple[Scene, AttackInfo]:
    """The scene under every power of `SIGNED_POWERS` (-9..-1, 1..9) of one attack.

    Returns:
      (perturbed scenes with a leading axis G = 18, `AttackInfo` with leaves (G,)); entry g is
      `perturb_scene(scene, attack, SIGNED_POWERS[g])`. For a batch of scenes, `jax.vmap` this
      over the scene (attack as a name is then static).
    """
    kind = attack_index(attack)
    _check_scene(scene)
    powers = jnp.asarray(SIGNED_POWERS, jnp.float32)
    kind = jnp.asarray(kind, jnp.int32)
    return jax.vmap(lambda p: _perturb_jit(scene, kind, p, config))(powers)
