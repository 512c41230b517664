"""Tests of sdwrap.aggregate: masks, NMS spacing (hypothesis, against a plain Python greedy
oracle), normalisation, the UP / LS / privileged identities, k-means on separated clusters,
the Ward ranking, the GS shortfall rule, the rankings by hit probability and by expected
endpoint error (against oracles, frame-free), and jit + vmap over a batch with 0..N_max valid
centrelines. Every variant is called jitted."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from sdwrap import aggregate as ag
from sdwrap import metrics
from sdwrap.scene import Prediction
from sdwrap.wrapper import Candidates

N, K, TF = 4, 6, 8
PRIOR = jnp.array([0.1, 0.2, 0.3, 0.4])


def candidates(rng, line_mask, mode_mask=None, n=N, k=K, tf=TF, garbage=np.nan):
    """Random-walk trajectories with distinct endpoints and p(t | C) over the valid modes.

    Ineligible candidates (masked mode or centreline) hold `garbage` trajectories and a large
    probability, which no variant may use.
    """
    line_mask = np.asarray(line_mask, bool)
    mode_mask = np.ones((n, k), bool) if mode_mask is None else np.asarray(mode_mask, bool)
    mode_mask = mode_mask & line_mask[:, None]
    steps = rng.normal(0.0, 1.0, (n, k, tf, 2)) + np.array([1.5, 0.0])
    traj = np.cumsum(steps, axis=2).astype(np.float32)
    p = rng.uniform(0.1, 1.0, (n, k)) * mode_mask
    p = p / np.maximum(p.sum(-1, keepdims=True), 1e-12)
    traj = np.where(mode_mask[..., None, None], traj, garbage)
    p = np.where(mode_mask, p, 5.0)
    return Candidates(
        trajectories=jnp.asarray(traj, jnp.float32),
        probabilities=jnp.asarray(p, jnp.float32),
        mode_mask=jnp.asarray(mode_mask),
        centreline_mask=jnp.asarray(line_mask),
    )


def run(variant, c, prior=PRIOR, index=1, **options):
    """`aggregate` jitted with the variant and options static."""
    f = jax.jit(functools.partial(ag.aggregate, variant, **options))
    return f(c, prior=prior, centreline_index=jnp.asarray(index))


def expected_modes(variant, c):
    """Static number of output modes of each variant."""
    n, k = c.mode_mask.shape
    return {"up_all": n * k, "privileged": k}.get(variant, ag.K_HAT)


def assert_well_formed(pred, modes):
    traj, p, mask = map(np.asarray, (pred.trajectories, pred.probabilities, pred.mode_mask))
    assert traj.shape[0] == p.shape[0] == mask.shape[0] == modes
    assert np.all(np.isfinite(traj)) and np.all(np.isfinite(p))
    assert np.all(p >= 0) and np.all(p[~mask] == 0) and np.all(traj[~mask] == 0)
    if mask.any():
        np.testing.assert_allclose(p[mask].sum(), 1.0, atol=1e-5)


# ----------------------------------------------------------------------------------------------
# Masks.

LINE_MASK = [True, False, True, True]
MODE_MASK = np.ones((N, K), bool)
MODE_MASK[0, [1, 4]] = False
MODE_MASK[3, 5] = False


@pytest.mark.parametrize("variant", list(ag.VARIANTS))
def test_masked_candidates_never_contribute(variant):
    """Garbage (NaN or huge values, large probabilities, prior mass) in ineligible candidates
    changes nothing, and every selected mode is an eligible candidate."""
    outs = []
    for garbage in (np.nan, 1e6):
        c = candidates(np.random.default_rng(0), LINE_MASK, MODE_MASK, garbage=garbage)
        prior = jnp.array([0.1, 0.8, 0.05, 0.05])  # most mass on the masked centreline 1
        out = run(variant, c, prior, index=2)
        assert_well_formed(out, expected_modes(variant, c))
        outs.append(out)
    for a, b in zip(jax.tree.leaves(outs[0]), jax.tree.leaves(outs[1]), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    if variant == "km":  # centroids are means, not members; their invariance is checked above
        return
    eligible = np.asarray(c.mode_mask) & np.asarray(c.centreline_mask)[:, None]
    pool = np.asarray(c.trajectories)[eligible]
    out = outs[0]
    for traj in np.asarray(out.trajectories)[np.asarray(out.mode_mask)]:
        assert np.any(np.all(pool == traj, axis=(1, 2)))


def test_centreline_prior_masks_and_renormalises():
    c = candidates(np.random.default_rng(1), LINE_MASK)
    prior = jax.jit(ag.centreline_prior)
    np.testing.assert_allclose(prior(c, jnp.array([0.2, 0.5, 0.1, 0.1])), [0.5, 0, 0.25, 0.25])
    np.testing.assert_allclose(
        prior(c, jnp.zeros(N)), [1 / 3, 0, 1 / 3, 1 / 3]
    )  # all zero: uniform
    np.testing.assert_allclose(prior(c, None), [1 / 3, 0, 1 / 3, 1 / 3])
    none = candidates(np.random.default_rng(1), [False] * N)
    np.testing.assert_array_equal(prior(none, PRIOR), np.zeros(N))


# ----------------------------------------------------------------------------------------------
# Probabilities.


@pytest.mark.parametrize("variant", list(ag.VARIANTS))
@pytest.mark.parametrize("valid", [1, 2, 4])
def test_probabilities_sum_to_one(variant, valid):
    c = candidates(np.random.default_rng(valid), [i < valid for i in range(N)], MODE_MASK)
    out = run(variant, c, index=0)
    assert_well_formed(out, expected_modes(variant, c))
    assert np.asarray(out.mode_mask).any()


def test_up_all_is_conditional_over_valid_count():
    c = candidates(np.random.default_rng(2), LINE_MASK, MODE_MASK)
    out = jax.jit(ag.uniform_prior_all)(c)
    eligible = np.asarray(c.mode_mask) & np.asarray(c.centreline_mask)[:, None]
    expected = np.where(eligible, np.asarray(c.probabilities), 0.0) / 3
    np.testing.assert_allclose(out.probabilities, expected.reshape(-1), rtol=1e-6)
    np.testing.assert_array_equal(out.mode_mask, eligible.reshape(-1))


# ----------------------------------------------------------------------------------------------
# UP, LS and privileged.


def sorted_modes(c, line):
    """Centreline `line`'s modes and p(t | C), most probable first."""
    order = np.argsort(-np.asarray(c.probabilities[line]), kind="stable")
    return np.asarray(c.trajectories[line])[order], np.asarray(c.probabilities[line])[order]


def test_uniform_prior_with_one_valid_centreline_gives_its_modes():
    c = candidates(np.random.default_rng(3), [False, False, True, False])
    out = jax.jit(ag.uniform_prior)(c)
    traj, p = sorted_modes(c, 2)
    np.testing.assert_array_equal(out.trajectories, traj)
    np.testing.assert_allclose(out.probabilities, p, rtol=1e-6)
    assert np.all(out.mode_mask)


def test_lane_scoring_with_one_hot_prior_equals_privileged():
    c = candidates(np.random.default_rng(4), [True, True, True, False])
    ls = jax.jit(ag.lane_scoring)(c, jnp.array([0.0, 1.0, 0.0, 0.0]))
    star = jax.jit(ag.privileged)(c, jnp.asarray(1))
    for a, b in zip(jax.tree.leaves(ls), jax.tree.leaves(star), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6)
    traj, p = sorted_modes(c, 1)
    np.testing.assert_array_equal(star.trajectories, traj)
    np.testing.assert_allclose(star.probabilities, p, rtol=1e-6)


def test_lane_scoring_ranks_by_marginal():
    """Two centrelines, prior 0.9 / 0.1: the top mode of the likely one comes first."""
    c = candidates(np.random.default_rng(5), [True, True, False, False])
    out = jax.jit(ag.lane_scoring)(c, jnp.array([0.9, 0.1, 0.0, 0.0]))
    marginal = np.asarray(c.probabilities[:2]) * np.array([[0.9], [0.1]])
    top = np.sort(marginal.reshape(-1))[::-1][: ag.K_HAT]
    np.testing.assert_allclose(out.probabilities, top / top.sum(), rtol=1e-5)


def test_privileged_on_masked_centreline_is_empty():
    c = candidates(np.random.default_rng(6), LINE_MASK)
    out = jax.jit(ag.privileged)(c, jnp.asarray(1))
    assert_well_formed(out, K)
    assert not np.asarray(out.mode_mask).any()


# ----------------------------------------------------------------------------------------------
# Greedy NMS and GS.

P = 24
GRID = [v / 2 for v in range(-6, 7)]  # half-metre grid: exact distances, ties at the radius


def greedy_oracle(endpoints, scores, eligible, k_hat, radius, fill):
    """Plain Python greedy NMS, the specification `greedy_nms` must match pick for pick."""
    available = [i for i in range(len(scores)) if eligible[i]]
    picks, nms = [], []
    while available and len(picks) < k_hat:
        best = max(available, key=lambda i: (scores[i], -i))
        picks.append(best)
        nms.append(True)
        dist = np.linalg.norm(endpoints - endpoints[best], axis=-1)
        available = [i for i in available if i != best and dist[i] > radius]
    rest = [i for i in range(len(scores)) if eligible[i] and i not in picks]
    rest.sort(key=lambda i: (-scores[i], i))
    while fill and rest and len(picks) < k_hat:
        picks.append(rest.pop(0))
        nms.append(False)
    return picks, nms


greedy_nms = jax.jit(ag.greedy_nms, static_argnames=("k_hat", "fill"))


@settings(max_examples=150, deadline=None)
@given(
    endpoints=hnp.arrays(np.float32, (P, 2), elements=st.sampled_from(GRID)),
    scores=hnp.arrays(np.float32, P, elements=st.sampled_from([0.0, 0.125, 0.25, 0.5, 1.0])),
    eligible=hnp.arrays(bool, P),
    radius=st.sampled_from([0.0, 0.5, 1.0, 1.5, 2.5]),
    fill=st.booleans(),
)
def test_nms_never_keeps_close_endpoints(endpoints, scores, eligible, radius, fill):
    idx, chosen, by_nms = greedy_nms(
        endpoints, scores, eligible, k_hat=6, radius_m=radius, fill=fill
    )
    idx, chosen, by_nms = map(np.asarray, (idx, chosen, by_nms))
    kept = endpoints[idx[by_nms]]
    dist = np.linalg.norm(kept[:, None] - kept[None], axis=-1)
    assert np.all(dist[~np.eye(len(kept), dtype=bool)] > radius)
    assert np.all(eligible[idx[chosen]]) and len(set(idx[chosen])) == chosen.sum()
    picks, nms = greedy_oracle(endpoints, scores, eligible, 6, radius, fill)
    assert list(idx[chosen]) == picks and list(by_nms[chosen]) == nms
    assert not np.any(by_nms & ~chosen) and np.all(chosen[: chosen.sum()])


def test_greedy_sampling_shortfall():
    """Five endpoints within 0.5 m of (0, 0) and two far apart: NMS keeps 3, filling adds the
    3 most probable suppressed ones after them; without filling the rest is masked."""
    ends = np.array([[0, 0], [0.3, 0], [0, 0.4], [-0.2, 0.1], [0.1, -0.3], [10, 0], [20, 0]])
    p = np.array([0.3, 0.2, 0.15, 0.1, 0.05, 0.12, 0.08])
    traj = np.zeros((1, 8, TF, 2), np.float32)
    traj[0, :7] = ends[:, None, :] * np.linspace(0.1, 1.0, TF)[:, None]
    probs = np.zeros((1, 8), np.float32)
    probs[0, :7] = p
    c = Candidates(
        jnp.asarray(traj), jnp.asarray(probs), jnp.arange(8)[None] < 7, jnp.array([True])
    )
    gs = jax.jit(ag.greedy_sampling, static_argnames=("k_hat", "fill"))
    filled = gs(c, None)
    order = [0, 5, 6, 1, 2, 3]
    np.testing.assert_allclose(filled.trajectories[:, -1], ends[order])
    np.testing.assert_allclose(filled.probabilities, p[order] / p[order].sum(), rtol=1e-6)
    assert np.all(filled.mode_mask)
    strict = gs(c, None, fill=False)
    np.testing.assert_array_equal(strict.mode_mask, [True] * 3 + [False] * 3)
    np.testing.assert_allclose(strict.trajectories[:3, -1], ends[[0, 5, 6]])
    np.testing.assert_allclose(strict.probabilities[:3], p[[0, 5, 6]] / p[[0, 5, 6]].sum())


def test_greedy_sampling_endpoints_apart_without_fill():
    c = candidates(np.random.default_rng(7), [True, True, True, False])
    c = c.replace(trajectories=c.trajectories * 0.2)  # crowd the endpoints so NMS suppresses
    out = jax.jit(ag.greedy_sampling, static_argnames="fill")(c, PRIOR, fill=False)
    ends = np.asarray(out.trajectories[:, -1])[np.asarray(out.mode_mask)]
    dist = np.linalg.norm(ends[:, None] - ends[None], axis=-1)
    assert np.all(dist[~np.eye(len(ends), dtype=bool)] > ag.NMS_RADIUS_M)


# ----------------------------------------------------------------------------------------------
# Clustering.


def clustered_candidates(sizes, rng, noise=0.2):
    """Six clusters of straight trajectories fanning out over 180 degrees (endpoints 30 m from
    the origin, about 15 m apart), `sizes` members each, shuffled over 6 x 6 candidates."""
    angles = np.linspace(-np.pi / 2, np.pi / 2, len(sizes))
    t = np.linspace(0.1, 1.0, TF)[:, None]
    centres = 30.0 * t * np.stack([np.cos(angles), np.sin(angles)], -1)[:, None, :]
    label = np.repeat(np.arange(len(sizes)), sizes)
    rng.shuffle(label)
    traj = centres[label] + rng.normal(0.0, noise, (len(label), TF, 2))
    n = len(label) // K
    c = Candidates(
        jnp.asarray(traj.reshape(n, K, TF, 2), jnp.float32),
        jnp.full((n, K), 1.0 / K),
        jnp.ones((n, K), bool),
        jnp.ones(n, bool),
    )
    return c, label, traj


def test_kmeans_recovers_separated_clusters():
    sizes = [11, 9, 7, 5, 3, 1]
    c, label, traj = clustered_candidates(sizes, np.random.default_rng(8))
    out = jax.jit(ag.clustering)(c)
    assert_well_formed(out, ag.K_HAT)
    assert np.all(out.mode_mask)
    means = np.stack([traj[label == j].mean(0) for j in range(len(sizes))])
    found = np.asarray(out.trajectories)
    # Each true cluster mean is exactly one output centroid (the members are recovered exactly).
    err = np.abs(found[:, None] - means[None]).max(axis=(2, 3))
    np.testing.assert_array_equal(np.sort(err.argmin(1)), np.arange(6))
    assert err.min(1).max() < 1e-4
    inverse_rank = 1.0 / np.arange(1, 7)
    np.testing.assert_allclose(out.probabilities, inverse_rank / inverse_rank.sum(), rtol=1e-6)


def test_kmeans_fewer_candidates_than_clusters():
    c = candidates(np.random.default_rng(9), [True, False, False, False])
    c = c.replace(mode_mask=c.mode_mask & (jnp.arange(K) < 3))
    out = jax.jit(ag.clustering)(c)
    assert_well_formed(out, ag.K_HAT)
    np.testing.assert_array_equal(out.mode_mask, [True] * 3 + [False] * 3)
    for traj in np.asarray(out.trajectories[:3]):  # singleton clusters: the candidates themselves
        assert np.any(np.all(np.isclose(np.asarray(c.trajectories[0, :3]), traj), axis=(1, 2)))
    inverse_rank = 1.0 / np.arange(1, 4)
    np.testing.assert_allclose(out.probabilities[:3], inverse_rank / inverse_rank.sum(), rtol=1e-6)


def test_kmeans_duplicates_leave_clusters_empty():
    """Six candidates on two distinct trajectories: two clusters, the others masked."""
    c = candidates(np.random.default_rng(10), [True, False, False, False])
    dup = jnp.where(
        (jnp.arange(K) % 2 == 0)[:, None, None], c.trajectories[0, 0], c.trajectories[0, 1]
    )
    out = jax.jit(ag.clustering)(c.replace(trajectories=c.trajectories.at[0].set(dup)))
    np.testing.assert_array_equal(out.mode_mask, [True] * 2 + [False] * 4)
    np.testing.assert_allclose(out.probabilities[:2], [2 / 3, 1 / 3], rtol=1e-6)


def test_ward_ranks():
    """A (5 members) and B (2) are close, C (6) far: B merges into A first and takes rank 3;
    then C, smaller than A + B, takes rank 2 although it is the largest cluster. Empty: k + 1."""
    centres = jnp.array([[0.0, 0.0], [1.0, 0.0], [100.0, 0.0], [0.0, 0.0]])
    ranks = jax.jit(ag.ward_ranks)(centres, jnp.array([5, 2, 6, 0]))
    np.testing.assert_array_equal(ranks, [1, 3, 2, 5])


# ----------------------------------------------------------------------------------------------
# jit + vmap over a batch with 0..N_max valid centrelines.


@pytest.mark.parametrize("variant", list(ag.VARIANTS))
def test_jit_vmap_batch(variant):
    rng = np.random.default_rng(11)
    scenes = [candidates(rng, [i < v for i in range(N)], MODE_MASK) for v in range(N + 1)]
    batch = jax.tree.map(lambda *xs: jnp.stack(xs), *scenes)
    priors = jnp.asarray(rng.uniform(0.0, 1.0, (len(scenes), N)), jnp.float32)
    index = jnp.zeros(len(scenes), jnp.int32)
    f = functools.partial(ag.aggregate, variant)

    def one(c, prior, i):
        return f(c, prior=prior, centreline_index=i)

    out = jax.jit(jax.vmap(one))(batch, priors, index)
    single_scene = jax.jit(one)
    for s, c in enumerate(scenes):
        single = single_scene(c, priors[s], index[s])
        got = jax.tree.map(lambda x, s=s: x[s], out)
        assert_well_formed(got, expected_modes(variant, c))
        for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(single), strict=True):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-5)
    # No valid centreline: every mode masked, zero probability, zero trajectories, no NaN.
    empty = jax.tree.map(lambda x: x[0], out)
    assert not np.asarray(empty.mode_mask).any()
    assert not np.asarray(empty.probabilities).any() and not np.asarray(empty.trajectories).any()


def test_aggregate_dispatch_errors():
    c = candidates(np.random.default_rng(12), LINE_MASK)
    with pytest.raises(ValueError, match="unknown"):
        ag.aggregate("nope", c)
    for name in ("ls", "gs"):
        with pytest.raises(ValueError, match="prior"):
            ag.aggregate(name, c)
    with pytest.raises(ValueError, match="centreline_index"):
        ag.aggregate("privileged", c)


def _prediction_ending_at(ends, p, mask, garbage=np.nan):
    """Straight-line modes from the origin to `ends` (K, 2); masked modes hold `garbage`."""
    ends = np.asarray(ends, np.float32)
    traj = np.linspace(0.0, 1.0, TF, dtype=np.float32)[None, :, None] * ends[:, None]
    mask = np.asarray(mask, bool)
    traj = np.where(mask[:, None, None], traj, garbage)
    return Prediction(jnp.asarray(traj), jnp.asarray(p, jnp.float32), jnp.asarray(mask))


rank_by_hit = jax.jit(ag.rank_by_hit_probability, static_argnames="radius_m")


def _assert_a_miss_becomes_a_hit(pred, out, gt_end_x):
    """Three valid modes then a masked one stay so, finite; a straight future ending at
    (gt_end_x, 0) is an MR1 miss for `pred`'s top mode and a hit for `out`'s."""
    assert list(np.asarray(out.mode_mask)) == [True, True, True, False]
    assert np.isfinite(np.asarray(out.trajectories)).all()
    gt = np.linspace(0.0, 1.0, TF, dtype=np.float32)[:, None] * np.float32([gt_end_x, 0.0])
    miss = jax.jit(metrics.miss_rate_top1)
    valid = np.ones(TF, bool)
    assert float(miss(pred.trajectories, pred.probabilities, gt, valid, pred.mode_mask)) == 1.0
    assert float(miss(out.trajectories, out.probabilities, gt, valid, out.mode_mask)) == 0.0


def test_hit_probability_puts_backed_modes_above_a_lone_more_probable_one():
    """Two modes 1 m apart (0.3 each) against a lone one (0.4): the pair's 0.6 within 2 m wins,
    so a future ending at the pair is a hit where the model's own top mode missed. A masked
    mode of NaN trajectory and large probability, next to the lone one, counts nowhere."""
    ends = [[10.0, 0.0], [30.0, 0.0], [31.0, 0.0], [10.5, 0.0]]
    pred = _prediction_ending_at(ends, [0.4, 0.3, 0.3, 5.0], [True, True, True, False])
    out = rank_by_hit(pred)
    np.testing.assert_allclose(out.probabilities, [0.6 / 1.6, 0.6 / 1.6, 0.4 / 1.6, 0.0], 1e-6)
    np.testing.assert_allclose(out.trajectories[:3, -1, 0], [30.0, 31.0, 10.0])
    _assert_a_miss_becomes_a_hit(pred, out, gt_end_x=30.5)


def _hit_oracle(ends, p, mask, radius):
    p = np.where(mask, p, 0.0) / p[mask].sum()
    dist = np.linalg.norm(ends[:, None] - ends[None], axis=-1)
    return np.array([p[mask & (dist[k] <= radius)].sum() if mask[k] else 0.0 for k in range(K)])


@settings(max_examples=100, deadline=None)
@given(
    ends=hnp.arrays(np.float32, (K, 2), elements=st.sampled_from([-3.0, 0.0, 1.5, 2.0, 4.0])),
    p=hnp.arrays(np.float32, K, elements=st.sampled_from([0.125, 0.25, 0.5, 1.0])),
    mask=hnp.arrays(bool, K).filter(np.any),
    # No distance between the grid's endpoints equals a radius, so rounding in the rigid
    # motion cannot move a mode across it.
    radius=st.sampled_from([0.0, 1.0, 2.2, 3.3]),
    angle=st.floats(-np.pi, np.pi),
)
def test_hit_probability_is_the_mass_within_the_radius_and_ignores_the_frame(
    ends, p, mask, radius, angle
):
    """Against a plain oracle: each valid mode's share of the valid probability ending within
    `radius` of it, renormalised, sorted best first with the valid modes in front; the same
    numbers after rotating and shifting the whole prediction (a rigid motion keeps distances)."""
    out = rank_by_hit(_prediction_ending_at(ends, p, mask), radius_m=radius)
    hit = _hit_oracle(ends, p, mask, radius)
    got = np.asarray(out.probabilities)
    np.testing.assert_allclose(np.sort(got)[::-1], np.sort(hit / hit.sum())[::-1], atol=1e-6)
    assert np.all(np.diff(got) <= 1e-7) and list(np.asarray(out.mode_mask)) == sorted(
        mask, reverse=True
    )
    kept = np.asarray(out.trajectories)[: mask.sum(), -1]
    assert sorted(map(tuple, kept)) == sorted(map(tuple, ends[mask]))
    c, s = np.cos(angle), np.sin(angle)
    moved = _prediction_ending_at(ends @ np.float32([[c, s], [-s, c]]) + 7.0, p, mask)
    np.testing.assert_allclose(rank_by_hit(moved, radius_m=radius).probabilities, got, atol=1e-5)


rank_by_error = jax.jit(ag.rank_by_expected_error)


def test_expected_error_puts_the_middle_of_a_spread_above_a_more_probable_end():
    """Three speed profiles along one path ending 4 m apart, the two ends more probable: the
    middle one's expected endpoint error (2.8 m against 4.0 m) puts it first, with the largest
    of the model's own probability values, so a future ending near it is a hit where the
    model's own top mode (the first end) missed. A masked NaN mode of large probability counts
    nowhere and stays last."""
    ends = [[20.0, 0.0], [24.0, 0.0], [28.0, 0.0], [24.5, 0.0]]
    pred = _prediction_ending_at(ends, [0.35, 0.3, 0.35, 5.0], [True, True, True, False])
    out = rank_by_error(pred)
    np.testing.assert_allclose(out.trajectories[:3, -1, 0], [24.0, 20.0, 28.0])
    np.testing.assert_allclose(out.probabilities, [0.35, 0.35, 0.3, 0.0], 1e-6)
    _assert_a_miss_becomes_a_hit(pred, out, gt_end_x=24.5)


def _expected_error_oracle(ends, p, mask):
    p = np.where(mask, p, 0.0) / p[mask].sum()
    dist = np.linalg.norm(ends[:, None].astype(np.float64) - ends[None], axis=-1)
    return (p[None] * dist).sum(-1)


@settings(max_examples=100, deadline=None)
@given(
    ends=hnp.arrays(np.float32, (K, 2), elements=st.sampled_from([-3.0, 0.0, 1.5, 2.0, 4.0])),
    p=hnp.arrays(np.float32, K, elements=st.sampled_from([0.125, 0.25, 0.5, 1.0])),
    mask=hnp.arrays(bool, K).filter(np.any),
    angle=st.floats(-np.pi, np.pi),
)
def test_expected_error_orders_the_modes_and_keeps_the_probability_values(ends, p, mask, angle):
    """Against a plain oracle: the valid modes come first, in non-decreasing expected endpoint
    error under the renormalised valid probabilities, carrying those probability values
    largest first; no trajectory is lost; a rigid motion of the whole prediction leaves the
    errors in order and the values as they were."""
    own = np.where(mask, p, 0.0) / p[mask].sum()
    out = rank_by_error(_prediction_ending_at(ends, p, mask))
    got = np.asarray(out.probabilities)
    np.testing.assert_allclose(got, np.sort(own)[::-1], atol=1e-6)
    assert list(np.asarray(out.mode_mask)) == sorted(mask, reverse=True)
    n = int(mask.sum())
    kept = np.asarray(out.trajectories)[:n, -1]
    assert sorted(map(tuple, kept)) == sorted(map(tuple, ends[mask]))
    error = _expected_error_oracle(ends, p, mask)
    by_end = {tuple(e): error[k] for k, e in enumerate(ends) if mask[k]}
    assert np.all(np.diff([by_end[tuple(e)] for e in kept]) >= -1e-5)
    c, s = np.cos(angle), np.sin(angle)
    moved = rank_by_error(
        _prediction_ending_at(ends @ np.float32([[c, s], [-s, c]]) + 7.0, p, mask)
    )
    np.testing.assert_allclose(moved.probabilities, got, atol=1e-6)
    back = (np.asarray(moved.trajectories)[:n, -1] - 7.0) @ np.float32([[c, -s], [s, c]])
    errors_back = [
        np.sum(own * np.linalg.norm(ends - e, axis=-1) * mask) for e in back.astype(np.float64)
    ]
    np.testing.assert_allclose(errors_back, [by_end[tuple(e)] for e in kept], atol=1e-4)
