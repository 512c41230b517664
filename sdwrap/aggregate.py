"""Output aggregation: reduce the wrapper's N * K candidates to a fixed number of modes.

Shape legend (as in `sdwrap.wrapper`): N centrelines, K modes per centreline, P = N * K
candidates, Tf future steps, K-hat output modes.

The Frenet wrapper returns `Candidates`: K trajectories per centreline with p(t | C). Public
benchmarks want a fixed number of modes, so each variant of the paper's appendix table
(Output Aggregation; Privileged prior, Uniform prior, Lane scoring, Clustering, Greedy sampling)
is one function here from one scene's padded `Candidates` to a `Prediction`:

  "up"          `uniform_prior`       p(C) uniform over the valid centrelines, top K-hat by p(t)
  "up_all"      `uniform_prior_all`   every candidate (K-hat = N * K) with p(t), unsorted
  "ls"          `lane_scoring`        p(C) from the lane scorer, top K-hat by p(t)
  "gs"          `greedy_sampling`     LS followed by greedy endpoint NMS (the paper's method)
  "km"          `clustering`          k-means of the candidates, p from the cluster's inverse rank
  "privileged"  `privileged`          only the centreline C* closest to the ground truth

where p(t) = p(C) p(t | C). `aggregate(name, ...)` dispatches on these names.

Conventions shared by every variant:
  * A candidate is eligible iff its mode and its centreline are both valid. Ineligible
    candidates never become an output mode, never carry mass and never move a k-means centroid;
    their arrays may hold anything, NaN included (they are replaced before any arithmetic).
  * The output has a fixed number of modes (static: K-hat, N * K, or K). Slots that cannot be
    filled (fewer eligible candidates than slots) are masked, with zero trajectories and zero
    probability, so no NaN is ever produced. With no valid centreline every mode is masked and
    all probabilities are 0 (the metrics then return NaN for the scene, meaning "undefined").
  * Output probabilities are non-negative and sum to 1 over the valid output modes (the
    `Prediction` contract), renormalised with `sdwrap.metrics.renormalise_probabilities`.
  * The K-hat variants order their modes best first (mode 0 is the top-1 mode); masked slots
    come last.
  * Every function is pure and jittable (k_hat, iterations, time_stride and fill static),
    vmappable over scenes, and has no Python branching on array values: a scene with any number
    of valid centrelines, zero included, runs the same program for a fixed N_max.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
from jax import lax

from sdwrap.metrics import MISS_THRESHOLD_M, renormalise_probabilities
from sdwrap.scene import Prediction
from sdwrap.wrapper import Candidates

K_HAT = 6
NMS_RADIUS_M = 1.0
KMEANS_ITERATIONS = 20  # as Deo et al.'s released clustering (max_iter=20)
KMEANS_TIME_STRIDE = 3  # Deo et al. cluster every 3rd step; centroids use all steps

__all__ = [
    "K_HAT",
    "NMS_RADIUS_M",
    "VARIANTS",
    "aggregate",
    "centreline_prior",
    "clustering",
    "greedy_nms",
    "greedy_sampling",
    "kmeans",
    "lane_scoring",
    "marginal_probabilities",
    "privileged",
    "rank_by_expected_error",
    "rank_by_hit_probability",
    "uniform_prior",
    "uniform_prior_all",
    "ward_ranks",
]


# ----------------------------------------------------------------------------------------------
# Probabilities.


def _eligible(c: Candidates) -> jax.Array:
    """(N, K) bool: valid mode of a valid centreline."""
    return (
        jnp.asarray(c.mode_mask).astype(bool) & jnp.asarray(c.centreline_mask).astype(bool)[:, None]
    )


def centreline_prior(c: Candidates, prior: jax.Array | None = None) -> jax.Array:
    """(N,) p(C): `prior` (uniform when None) over the centrelines with an eligible mode.

    Masked centrelines (and valid ones without a valid mode, which could not spend it) get 0
    whatever `prior` says there; the rest is renormalised to sum to 1. Negative entries count
    as 0; if the valid entries sum to 0 the prior falls back to uniform over them. All zero when
    no centreline is valid.
    """
    has_mode = jnp.any(_eligible(c), axis=-1)
    p = jnp.ones(has_mode.shape) if prior is None else jnp.maximum(jnp.asarray(prior), 0.0)
    return renormalise_probabilities(p, has_mode)


def marginal_probabilities(c: Candidates, prior: jax.Array | None = None) -> jax.Array:
    """(N, K) p(t) = p(C) p(t | C); 0 at ineligible candidates; sums to 1 if any is eligible.

    p(t | C) is renormalised over each centreline's valid modes first, which is a no-op for the
    wrapper's output and keeps the marginal a distribution for any model.
    """
    conditional = renormalise_probabilities(c.probabilities, _eligible(c))
    return centreline_prior(c, prior)[:, None] * conditional


def _flatten(c: Candidates, p: jax.Array):
    """Candidates as (P, Tf, 2) trajectories (0 where ineligible), (P,) p(t), (P,) eligible."""
    n, k, tf, _ = c.trajectories.shape
    eligible = _eligible(c).reshape(n * k)
    # `where`, not a multiplication: padding may be NaN, and NaN * 0 is NaN.
    traj = jnp.where(eligible[:, None, None], c.trajectories.reshape(n * k, tf, 2), 0.0)
    return traj, jnp.where(eligible, p.reshape(n * k), 0.0), eligible


def _prediction(traj: jax.Array, p: jax.Array, mask: jax.Array) -> Prediction:
    """A `Prediction` with masked slots zeroed and p renormalised over the valid modes."""
    return Prediction(
        trajectories=jnp.where(mask[:, None, None], traj, 0.0),
        probabilities=renormalise_probabilities(p, mask),
        mode_mask=mask,
    )


def _top(traj: jax.Array, p: jax.Array, eligible: jax.Array, k: int) -> Prediction:
    """The k eligible candidates of highest p (ties: lower index first), best first."""
    if traj.shape[0] < k:  # static: fewer candidates than slots, pad with ineligible ones
        pad = k - traj.shape[0]
        traj = jnp.concatenate([traj, jnp.zeros((pad, *traj.shape[1:]), traj.dtype)])
        p = jnp.concatenate([p, jnp.zeros(pad, p.dtype)])
        eligible = jnp.concatenate([eligible, jnp.zeros(pad, bool)])
    # -inf puts ineligible candidates behind every eligible one, zero-probability ones included.
    _, idx = lax.top_k(jnp.where(eligible, p, -jnp.inf), k)
    return _prediction(traj[idx], p[idx], eligible[idx])


# ----------------------------------------------------------------------------------------------
# Prior-based selection: UP, UP-all, LS, privileged.


def uniform_prior(c: Candidates, k_hat: int = K_HAT) -> Prediction:
    """UP: p(C) uniform over the valid centrelines; the top `k_hat` candidates by p(t).

    Returns trajectories (k_hat, Tf, 2), probabilities (k_hat,) (p(t) renormalised over the
    chosen modes), mode_mask (k_hat,).
    """
    return lane_scoring(c, None, k_hat)


def uniform_prior_all(c: Candidates) -> Prediction:
    """UP-all (K-hat = N * K): every candidate with p(t) = p(t | C) / N_valid.

    Returns trajectories (N * K, Tf, 2), probabilities (N * K,), mode_mask (N * K,) in candidate
    order (not sorted): output mode i comes from centreline i // K, as in
    `sdwrap.wrapper.predict_along_centrelines`.
    """
    traj, p, eligible = _flatten(c, marginal_probabilities(c))
    return _prediction(traj, p, eligible)


def lane_scoring(c: Candidates, prior: jax.Array | None, k_hat: int = K_HAT) -> Prediction:
    """LS: p(C) from the lane scorer, the top `k_hat` candidates by p(t) = p(C) p(t | C).

    prior: (N,) p(C), e.g. the lane scorer's softmax; masked centrelines never get mass and the
      rest is renormalised (see `centreline_prior`). None: uniform (= `uniform_prior`).
    Candidates of a centreline with zero prior stay eligible but rank after every candidate with
    mass; they are only chosen when fewer than `k_hat` candidates have mass.

    Returns trajectories (k_hat, Tf, 2), probabilities (k_hat,) (p(t) renormalised over the
    chosen modes), mode_mask (k_hat,), best first.
    """
    traj, p, eligible = _flatten(c, marginal_probabilities(c, prior))
    return _top(traj, p, eligible, k_hat)


def privileged(c: Candidates, centreline_index: jax.Array) -> Prediction:
    """The privileged prior (*): only centreline C* (the one closest to the ground truth).

    centreline_index: () int, C*, e.g. from `sdwrap.centrelines.training_centreline`. An index
      of a masked centreline (or out of range) gives every mode masked.

    Returns C*'s own K modes: trajectories (K, Tf, 2), probabilities (K,) = p(t | C*),
    mode_mask (K,), sorted best first. An upper bound on what a perfect lane scorer achieves.
    """
    n, k = c.probabilities.shape
    one_hot = jnp.arange(n) == jnp.asarray(centreline_index)
    only = c.replace(centreline_mask=jnp.asarray(c.centreline_mask).astype(bool) & one_hot)
    return lane_scoring(only, None, k)


# ----------------------------------------------------------------------------------------------
# Greedy sampling: LS + endpoint NMS.


def greedy_nms(
    endpoints: jax.Array,
    scores: jax.Array,
    eligible: jax.Array,
    k_hat: int = K_HAT,
    radius_m: float = NMS_RADIUS_M,
    fill: bool = True,
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Greedy non-maximum suppression of endpoints, `k_hat` picks in a `lax.fori_loop`.

    Each pick takes the highest-scoring available candidate and suppresses every candidate whose
    endpoint lies within `radius_m` of its endpoint (distance <= radius_m, itself included), so
    any two NMS picks are more than `radius_m` apart. When no candidate is available any more
    and `fill` is set, the remaining picks take the suppressed candidates in score order
    (ties: lower index); without `fill`, or once every eligible candidate is taken, the
    remaining picks are empty.

    Args:
      endpoints: (P, 2) candidate endpoints [m].
      scores: (P,) e.g. p(t); higher is picked first (ties: lower index).
      eligible: (P,) bool; ineligible candidates are never picked and suppress nothing.
      k_hat: static number of picks.
      radius_m: suppression radius [m], >= 0.
      fill: static, whether to fill the picks left after NMS from the suppressed candidates.

    Returns:
      indices (k_hat,) int32 into P, in pick order (0 where empty); chosen (k_hat,) bool,
      non-empty picks; by_nms (k_hat,) bool, picks made by NMS (not by filling), a prefix.
    """
    n = scores.shape[0]
    eligible = jnp.asarray(eligible).astype(bool)

    def pick(j, state):
        indices, chosen, by_nms, available, taken = state
        use_nms = jnp.any(available)
        pool = available | (~use_nms & eligible & ~taken) if fill else available
        i = jnp.argmax(jnp.where(pool, scores, -jnp.inf))
        ok = jnp.any(pool)
        near = jnp.linalg.norm(endpoints - endpoints[i], axis=-1) <= radius_m
        this = (jnp.arange(n) == i) & ok
        available = available & ~(near & ok) & ~this
        return (
            indices.at[j].set(i.astype(jnp.int32)),
            chosen.at[j].set(ok),
            by_nms.at[j].set(use_nms),
            available,
            taken | this,
        )

    init = (
        jnp.zeros(k_hat, jnp.int32),
        jnp.zeros(k_hat, bool),
        jnp.zeros(k_hat, bool),
        eligible,
        jnp.zeros(n, bool),
    )
    indices, chosen, by_nms, _, _ = lax.fori_loop(0, k_hat, pick, init)
    return indices, chosen, by_nms


def greedy_sampling(
    c: Candidates,
    prior: jax.Array | None,
    k_hat: int = K_HAT,
    radius_m: float = NMS_RADIUS_M,
    fill: bool = True,
) -> Prediction:
    """GS (the paper's headline aggregation): LS scores, then greedy endpoint NMS.

    p(t) = p(C) p(t | C) as in `lane_scoring`; `greedy_nms` then repeatedly takes the most
    probable remaining candidate and removes every candidate whose endpoint (step Tf - 1) is
    within `radius_m` (1.0 m) of it, until `k_hat` (6) are chosen.

    Shortfall: when fewer than `k_hat` candidates survive the suppression, the remaining slots
    are filled (with `fill`, the default) from the suppressed candidates in order of p(t), so GS
    reports `k_hat` modes whenever there are at least `k_hat` eligible candidates, like every
    other K-hat = 6 row of the table (the paper: "repeated until K = 6 trajectories are
    selected"); the NMS picks come first, the filled ones after them. Only with fewer than
    `k_hat` eligible candidates are slots masked. `fill=False` masks every slot NMS leaves empty,
    so all valid endpoints are more than `radius_m` apart.

    Probabilities: each chosen mode keeps its own p(t), renormalised to sum to 1 over the chosen
    modes (suppressed mass is dropped, not added to the suppressor: the paper says nothing of
    merging).

    prior: (N,) p(C) from the lane scorer; None: uniform (GS on a uniform prior).
    Returns trajectories (k_hat, Tf, 2), probabilities (k_hat,), mode_mask (k_hat,).
    """
    traj, p, eligible = _flatten(c, marginal_probabilities(c, prior))
    indices, chosen, _ = greedy_nms(traj[:, -1], p, eligible, k_hat, radius_m, fill)
    return _prediction(traj[indices], p[indices], chosen)


# ----------------------------------------------------------------------------------------------
# Clustering (KM), after Deo et al. 2022 (PGP): k-means, centroids, inverse Ward rank.


def _sq_dist(x: jax.Array, centres: jax.Array) -> jax.Array:
    """(P, k) squared distances; elementwise rather than a matmul, which may run at reduced
    precision on accelerators and cancels badly for coordinates of tens of metres."""
    return jnp.sum((x[:, None, :] - centres[None, :, :]) ** 2, axis=-1)


def _members(x: jax.Array, centres: jax.Array, eligible: jax.Array) -> jax.Array:
    """(P, k) bool: eligible point p belongs to its nearest centre (ties: lower index)."""
    nearest = jnp.argmin(_sq_dist(x, centres), axis=-1)
    return (nearest[:, None] == jnp.arange(centres.shape[0])) & eligible[:, None]


def _cluster_means(x: jax.Array, member: jax.Array, fallback: jax.Array) -> jax.Array:
    """(k, D) member means; `fallback` for empty clusters."""
    count = jnp.sum(member, axis=0)
    sums = jnp.sum(jnp.where(member[:, :, None], x[:, None, :], 0.0), axis=0)
    return jnp.where(count[:, None] > 0, sums / jnp.maximum(count, 1)[:, None], fallback)


def kmeans(
    x: jax.Array,
    eligible: jax.Array,
    seed_scores: jax.Array,
    k: int,
    iterations: int = KMEANS_ITERATIONS,
) -> jax.Array:
    """Lloyd's k-means over the eligible rows of x, deterministic and with a fixed iteration count.

    Seeding is farthest-point: the first centre is the eligible point of highest
    `seed_scores`, each next one the eligible point farthest from all centres so far. Once every
    eligible point is a centre (fewer distinct eligible points than k) the surplus seeds repeat
    a point; nearest-centre ties go to the lower index, so those surplus clusters stay empty.
    An empty cluster keeps its centre. There is no convergence test (fixed control flow).

    Args:
      x: (P, D) points; eligible: (P,) bool; seed_scores: (P,); k, iterations: static.

    Returns:
      member (P, k) bool: the final assignment (eligible points only).
    """
    eligible = jnp.asarray(eligible).astype(bool)
    first = jnp.argmax(jnp.where(eligible, seed_scores, -jnp.inf))

    def seed(j, state):
        centres, nearest = state
        i = jnp.argmax(jnp.where(eligible, nearest, -1.0))
        return centres.at[j].set(x[i]), jnp.minimum(nearest, jnp.sum((x - x[i]) ** 2, -1))

    centres0 = jnp.broadcast_to(x[first], (k, x.shape[1]))
    nearest0 = jnp.sum((x - x[first]) ** 2, axis=-1)
    centres, _ = lax.fori_loop(1, k, seed, (centres0, nearest0))

    def step(_, centres):
        return _cluster_means(x, _members(x, centres, eligible), centres)

    centres = lax.fori_loop(0, iterations, step, centres)
    return _members(x, centres, eligible)


def ward_ranks(centres: jax.Array, counts: jax.Array) -> jax.Array:
    """(k,) int32 rank of each cluster, 1 best, by Ward merging as in Deo et al. 2022.

    Repeatedly merge the two non-empty clusters with the least Ward cost
    n_a n_b / (n_a + n_b) * |c_a - c_b| (Deo et al.'s released code uses the centroid distance,
    not its square); the smaller of the two (ties: the first in index order) takes the worst
    rank still free, the merged cluster lives on with the weighted mean centre. The last one
    standing gets rank 1. Empty clusters get rank k + 1.

    Args:
      centres: (k, D) cluster centres; counts: (k,) member counts.
    """
    k = counts.shape[0]
    counts = counts.astype(centres.dtype)
    active = counts > 0
    ranks = jnp.where(active, 1, k + 1).astype(jnp.int32)
    off_diagonal = ~jnp.eye(k, dtype=bool)

    def merge(_, state):
        centres, counts, active, ranks, free = state
        dist = jnp.sqrt(_sq_dist(centres, centres))
        n_a, n_b = counts[:, None], counts[None, :]
        cost = n_a * n_b / jnp.maximum(n_a + n_b, 1.0) * dist
        pair = active[:, None] & active[None, :] & off_diagonal
        flat = jnp.argmin(jnp.where(pair, cost, jnp.inf))
        a, b = flat // k, flat % k  # a < b: the cost is symmetric and argmin takes the first
        ok = jnp.any(pair)
        loser = jnp.where(counts[a] <= counts[b], a, b)
        winner = a + b - loser
        total = counts[winner] + counts[loser]
        merged = (counts[winner] * centres[winner] + counts[loser] * centres[loser]) / jnp.maximum(
            total, 1.0
        )
        centres = jnp.where(ok, centres.at[winner].set(merged), centres)
        counts = jnp.where(ok, counts.at[winner].set(total), counts)
        active = jnp.where(ok, active.at[loser].set(False), active)
        ranks = jnp.where(ok, ranks.at[loser].set(free), ranks)
        return centres, counts, active, ranks, free - ok.astype(jnp.int32)

    free = jnp.sum(active).astype(jnp.int32)
    state = (centres, counts, active, ranks, free)
    return lax.fori_loop(0, k - 1, merge, state)[3]


def clustering(
    c: Candidates,
    k_hat: int = K_HAT,
    iterations: int = KMEANS_ITERATIONS,
    time_stride: int = KMEANS_TIME_STRIDE,
) -> Prediction:
    """KM: k-means of the eligible N * K trajectories into `k_hat` clusters (Deo et al. 2022).

    No prior is estimated: every eligible candidate counts once, whatever its probability.
    Trajectories are clustered as vectors of every `time_stride`-th step (Deo et al. use 3);
    `kmeans` is seeded deterministically by farthest-point from the most probable candidate
    under a uniform prior, and runs `iterations` (20) Lloyd steps.

    Output modes are the cluster centroids, the mean of each cluster's member trajectories over
    all Tf steps (as Deo et al.; a centroid is not itself a member, so it need not follow a
    lane). Probability: p ∝ 1 / rank with the Ward-merging rank of `ward_ranks`, normalised
    over the non-empty clusters. Clusters left empty (fewer than `k_hat` distinct eligible
    candidates) are masked.

    Returns trajectories (k_hat, Tf, 2), probabilities (k_hat,), mode_mask (k_hat,), best
    (rank 1) first.
    """
    traj, p, eligible = _flatten(c, marginal_probabilities(c))
    n, tf = traj.shape[:2]
    features = traj[:, ::time_stride].reshape(n, -1)
    member = kmeans(features, eligible, p, k_hat, iterations)
    counts = jnp.sum(member, axis=0)
    centroids = _cluster_means(traj.reshape(n, tf * 2), member, 0.0).reshape(k_hat, tf, 2)
    ranks = ward_ranks(_cluster_means(features, member, 0.0), counts)
    order = jnp.argsort(ranks, stable=True)
    valid = counts[order] > 0
    inverse_rank = jnp.where(valid, 1.0 / ranks[order], 0.0)
    return _prediction(centroids[order], inverse_rank, valid)


# ----------------------------------------------------------------------------------------------
# Ranking the output modes: by the probability of a hit, or by the expected endpoint error.


def _endpoint_mixture(prediction: Prediction) -> tuple[jax.Array, jax.Array, jax.Array]:
    """The predictor's mixture as point masses at its modes' endpoints: the valid-mode mask
    (K,), the probabilities renormalised over the valid modes (K,; 0 at masked ones) and the
    (K, K) distances between the endpoints."""
    mask = jnp.asarray(prediction.mode_mask).astype(bool)
    p = renormalise_probabilities(prediction.probabilities, mask)
    # Masked modes' trajectories may hold anything, NaN included.
    end = jnp.where(mask[:, None], prediction.trajectories[:, -1], 0.0)
    return mask, p, jnp.linalg.norm(end[:, None] - end[None], axis=-1)


def _least_first(cost: jax.Array, mask: jax.Array) -> jax.Array:
    """The mode order by `cost`, least first; stable, so equal costs keep the predictor's
    order; masked modes last."""
    return jnp.argsort(jnp.where(mask, cost, jnp.inf), stable=True)


def rank_by_hit_probability(
    prediction: Prediction, radius_m: float = MISS_THRESHOLD_M
) -> Prediction:
    """The same modes ranked by the predictor's own probability that the future ends within
    `radius_m` of each mode's endpoint, best first; masked modes last, with probability 0.

    A mode's probability from a winner-takes-all score (LaneGCN's hinge, MultiPath++'s
    classification of the nearest anchor) is that of being the NEAREST mode, and modes that
    split one likely future between them (speed profiles along a lane, a few metres apart) each
    get a share of it, so the most probable one can be an outlier that no neighbour backs.
    MR1 asks instead whether the top mode ends within 2 m. Taking the mixture as point masses
    at the valid modes' endpoints e_j with probabilities p_j, that chance for mode k is
    sum_j p_j [|e_j - e_k| <= radius_m] (mode k itself included); these are renormalised over
    the valid modes. The default radius is MR1's own miss threshold, so no new parameter. The
    trajectories are only reordered: minADE, minFDE and MIED are unchanged. It is meant for
    such winner-takes-all scores: a mixture density's weights (MultiPath++'s full NLL) already
    price each component's own spread, which point masses leave out (its effect on the
    learned rows, on val and on held-out val scenes: the README's ranking section).

    Pure and jittable; vmap over scenes for a batch. Probabilities need not be normalised.
    """
    mask, p, dist = _endpoint_mixture(prediction)
    hit = jnp.where(mask, jnp.sum(jnp.where(dist <= radius_m, p[None], 0.0), axis=-1), 0.0)
    order = _least_first(-hit, mask)
    return _prediction(prediction.trajectories[order], hit[order], mask[order])


def rank_by_expected_error(prediction: Prediction) -> Prediction:
    """The same modes ranked by the endpoint error each would have under the predictor's own
    mixture, least first; the predictor's probability values, largest first, go with that
    order; masked modes last, with probability 0.

    Taking the mixture as point masses at the valid modes' endpoints e_j with probabilities
    p_j, mode k's expected endpoint error is sum_j p_j |e_j - e_k|, and the mode that
    minimises it (the weighted medoid) is the Bayes choice of a single mode for FDE: where the
    modes are speed profiles a few metres apart along one path it is the middle one, where
    the most probable may be an outlier at either end. It has no parameter, and only orders
    the modes: minADE, minFDE and MIED are unchanged, and the probability values are the
    predictor's own, so ORP changes only by which mode carries which of them. Unlike
    `rank_by_hit_probability` it does not depend on the scores being winner-takes-all (its
    effect on the learned rows, on val and on held-out val scenes: the README's ranking
    section).

    Pure and jittable; vmap over scenes for a batch. Probabilities need not be normalised.
    """
    mask, p, dist = _endpoint_mixture(prediction)
    order = _least_first(jnp.sum(p[None] * dist, axis=-1), mask)
    # Masked modes' p is 0, so the descending values put them last as well.
    values = -jnp.sort(-p)
    return _prediction(prediction.trajectories[order], values, mask[order])


# ----------------------------------------------------------------------------------------------
# Registry.

VARIANTS: dict[str, Callable[..., Prediction]] = {
    "up": uniform_prior,
    "up_all": uniform_prior_all,
    "ls": lane_scoring,
    "gs": greedy_sampling,
    "km": clustering,
    "privileged": privileged,
}

_NEEDS_PRIOR = ("ls", "gs")


def aggregate(
    variant: str,
    candidates: Candidates,
    *,
    prior: jax.Array | None = None,
    centreline_index: jax.Array | None = None,
    **options,
) -> Prediction:
    """One scene's candidates aggregated by the variant named `variant` (a key of `VARIANTS`).

    prior: (N,) p(C), required by "ls" and "gs" (so a table row is never silently a uniform
      prior; call `greedy_sampling(c, None)` for GS on a uniform prior), ignored otherwise.
    centreline_index: () int C*, required by "privileged", ignored otherwise.
    options: the variant's keyword options (k_hat, radius_m, fill, iterations, time_stride).

    `variant` and the options are static: jit with e.g.
    `jax.jit(functools.partial(aggregate, "gs", k_hat=6))`, and vmap over scenes likewise.
    """
    if variant not in VARIANTS:
        raise ValueError(f"unknown aggregation {variant!r}; expected one of {sorted(VARIANTS)}")
    if variant in _NEEDS_PRIOR:
        if prior is None:
            raise ValueError(f"aggregation {variant!r} needs a prior p(C) (N,)")
        return VARIANTS[variant](candidates, prior, **options)
    if variant == "privileged":
        if centreline_index is None:
            raise ValueError("aggregation 'privileged' needs centreline_index (C*)")
        return privileged(candidates, centreline_index, **options)
    return VARIANTS[variant](candidates, **options)
