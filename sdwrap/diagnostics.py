"""Mode diagnostics: which of a predictor's K modes are useful, and whether its probabilities rank
them. Pure, jittable functions of one `Prediction` and its `Scene` (vmap over scenes);
`summarise_modes` turns a stack of their results into per-mode numbers on the host.

The numbers behind the "modes" questions of the benchmark: a mode that is never the min-FDE mode
is dead weight; a most probable mode whose endpoint-error rank averages near (K - 1) / 2 means
the probabilities carry no information about which mode is right (MR1 then tracks a random
mode); a probability that correlates with the distance a mode travels means the weights
encode speed, not correctness.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from sdwrap import metrics
from sdwrap.scene import Prediction, Scene


def mode_diagnostics(
    prediction: Prediction, scene: Scene, dt_s: float = 0.1
) -> dict[str, jax.Array]:
    """Per-scene mode facts of the TV (agent 0); `dt_s` is the step of the scenes (10 Hz for
    every source).

    Returns:
      'winner' () int32: the valid mode of least FDE (-1 without ground truth or valid mode);
      'top1' () int32: the most probable valid mode;
      'top1_rank' () float: how many valid modes have a strictly smaller FDE than the most
        probable mode (0 = it is the best; NaN where undefined);
      'fde' (K,): each mode's FDE at the last valid ground-truth step (inf for masked modes);
      'endpoint' (K, 2): each mode's last waypoint; 'travel' (K,): its path length [m];
      'probability' (K,): renormalised over the valid modes; 'mode_mask' (K,);
      'tv_speed' (): the TV's speed at the last history step [m/s];
      'cv_rank' () float: the FDE rank (as 'top1_rank') of the mode whose endpoint is nearest
        the TV's constant-velocity endpoint: a ranking by the TV's own kinematics, against
        which the model's probabilities are measured.
    """
    traj = jnp.asarray(prediction.trajectories, jnp.float32)
    mask = jnp.asarray(prediction.mode_mask).astype(bool)
    _, fde, defined = metrics.mode_errors(traj, scene.future_xy[0], scene.future_valid[0], mask)
    fde = jnp.where(mask, fde, jnp.inf)
    defined = defined & jnp.any(mask)
    one_hot, _ = metrics.top1_mode(prediction.probabilities, mask)
    top_fde = jnp.sum(jnp.where(one_hot, fde, 0.0))
    rank = jnp.sum(mask & (fde < top_fde)).astype(jnp.float32)
    steps = jnp.linalg.norm(jnp.diff(traj, axis=-2), axis=-1)
    start = jnp.linalg.norm(traj[:, 0], axis=-1)  # from the TV's current position (origin)
    velocity = scene.agent_velocity[0, -1]
    cv_end = scene.agent_xy[0, -1] + velocity * dt_s * traj.shape[-2]
    cv_gap = jnp.where(mask, jnp.linalg.norm(traj[:, -1] - cv_end, axis=-1), jnp.inf)
    cv_fde = fde[jnp.argmin(cv_gap)]
    return {
        "winner": jnp.where(defined, jnp.argmin(fde), -1).astype(jnp.int32),
        "top1": jnp.argmax(one_hot).astype(jnp.int32),
        "top1_rank": jnp.where(defined, rank, jnp.nan),
        "fde": fde,
        "endpoint": traj[:, -1],
        "travel": start + jnp.sum(steps, axis=-1),
        "probability": metrics.renormalise_probabilities(prediction.probabilities, mask),
        "mode_mask": mask,
        "tv_speed": jnp.linalg.norm(velocity),
        "cv_rank": jnp.where(defined, jnp.sum(mask & (fde < cv_fde)).astype(jnp.float32), jnp.nan),
    }


NEAR_TIE_M = 0.5


def summarise_modes(
    values: dict[str, np.ndarray], near_tie_m: float = NEAR_TIE_M
) -> dict[str, object]:
    """Host-side summary of stacked `mode_diagnostics` results (leading axis: scenes).

    Returns: 'scenes' (with a winner); 'win_share' (K,) the share of those scenes in which each
    mode is the min-FDE mode; 'top1_share' (K,) in which it is the most probable one (one mode
    near 100%: the weights hardly depend on the scene); 'endpoint_mean' / 'endpoint_std' (K, 2)
    of each mode's endpoint;
    'mean_probability' (K,); 'sorted_probability' (K,) the mean of each scene's probabilities
    sorted high to low (near-equal rows: the weights hardly depend on the scene);
    'top1_rank' its mean (random ranking: (K - 1) / 2); 'prob_travel_corr' the mean over scenes
    of the Pearson correlation between the modes' probabilities and their path lengths;
    'cv_rank' the mean rank of the mode nearest the constant-velocity endpoint;
    'top1_rank_beyond_tie' the top-1 rank counting only the modes that end more than
    `near_tie_m` closer than the most probable one (how much of the rank near-ties make);
    'top1_rank_hittable' the top-1 rank over the scenes whose best mode ends within `MISS_M`
    (where the ranking decides MR1, and where LaneGCN's official hinge trains the scores: its
    `cls_th` is the same 2 m) and 'hittable' their share; 'mr1' the share whose most
    probable mode ends more than `MISS_M` off (the benchmark's MR1 of these predictions).
    """
    winner = np.asarray(values["winner"])
    mask = np.asarray(values["mode_mask"])
    k = mask.shape[-1]
    have = winner >= 0
    scenes = int(have.sum())
    win_share = np.bincount(winner[have], minlength=k)[:k] / max(scenes, 1)
    fde, top1, top_fde, rank = _scored(values, have)
    top1_share = np.bincount(top1, minlength=k)[:k] / max(scenes, 1)
    endpoint = np.where(mask[..., None], np.asarray(values["endpoint"]), np.nan)
    p = np.where(mask, np.asarray(values["probability"]), np.nan)
    travel = np.where(mask, np.asarray(values["travel"]), np.nan)
    beyond_tie = np.sum(fde < top_fde[:, None] - near_tie_m, axis=1)
    hittable = np.min(fde, axis=1) <= MISS_M
    return {
        "scenes": scenes,
        "win_share": win_share,
        "top1_share": top1_share,
        "endpoint_mean": np.nanmean(endpoint[have], axis=0),
        "endpoint_std": np.nanstd(endpoint[have], axis=0),
        "mean_probability": np.nanmean(p[have], axis=0),
        "sorted_probability": np.nanmean(-np.sort(-np.nan_to_num(p[have], nan=-1.0)), axis=0),
        "top1_rank": float(np.nanmean(rank)),
        "prob_travel_corr": _mean_row_correlation(p[have], travel[have]),
        "cv_rank": float(np.nanmean(np.asarray(values["cv_rank"])[have])),
        "top1_rank_beyond_tie": float(np.mean(beyond_tie)) if scenes else float("nan"),
        "top1_rank_hittable": float(np.mean(rank[hittable])) if hittable.any() else float("nan"),
        "hittable": float(np.mean(hittable)) if scenes else float("nan"),
        "mr1": float(np.mean(top_fde > MISS_M)) if scenes else float("nan"),
    }


def _scored(values: dict[str, np.ndarray], have: np.ndarray):
    """Of the scenes `have`: each mode's FDE (S, K), the most probable mode (S,), its FDE (S,)
    and its endpoint-error rank (S,)."""
    fde = np.asarray(values["fde"])[have]
    top1 = np.asarray(values["top1"])[have]
    top_fde = np.take_along_axis(fde, top1[:, None], axis=1)[:, 0]
    return fde, top1, top_fde, np.asarray(values["top1_rank"])[have]


def _mean_row_correlation(a: np.ndarray, b: np.ndarray) -> float:
    """Mean over rows of the Pearson correlation of a[i] and b[i] over their finite entries;
    rows where either is constant are left out."""
    values = []
    for x, y in zip(a, b, strict=True):
        keep = np.isfinite(x) & np.isfinite(y)
        x, y = x[keep], y[keep]
        if x.size >= 2 and np.std(x) > 1e-9 and np.std(y) > 1e-9:
            values.append(np.corrcoef(x, y)[0, 1])
    return float(np.mean(values)) if values else float("nan")


SPEED_BINS_MPS = (0.0, 5.0, 10.0, 15.0)
MISS_M = metrics.MISS_THRESHOLD_M


def misses_by_speed(values: dict[str, np.ndarray], bins=SPEED_BINS_MPS) -> list[dict]:
    """Per TV speed bin [bins[i], bins[i + 1]) (the last open): the share of scenes in it, MR1
    (the most probable mode ends more than 2 m off), the best mode's miss rate (the floor a
    perfect ranking would leave MR1 at) and the mean top-1 rank. Endpoint errors grow with the
    distance travelled, so a dataset of faster TVs misses more at the same 2 m threshold."""
    winner = np.asarray(values["winner"])
    have = winner >= 0
    fde, _, top_fde, rank = _scored(values, have)
    speed = np.asarray(values["tv_speed"])[have]
    best_fde = np.min(fde, axis=1)
    rows = []
    edges = (*bins, np.inf)
    for lo, hi in zip(edges[:-1], edges[1:], strict=True):
        pick = (speed >= lo) & (speed < hi)
        n = int(pick.sum())
        rows.append({
            "low_mps": float(lo), "high_mps": float(hi), "scenes": n,
            "share": n / max(int(have.sum()), 1),
            "mr1": float(np.mean(top_fde[pick] > MISS_M)) if n else float("nan"),
            "best_mode_miss": float(np.mean(best_fde[pick] > MISS_M)) if n else float("nan"),
            "top1_rank": float(np.mean(rank[pick])) if n else float("nan"),
        })  # fmt: skip
    return rows
