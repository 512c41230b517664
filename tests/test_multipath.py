"""MultiPath++ (MPA): parameter count, the Model contract under jit and vmap, frames, padding,
the mixture likelihood and an overfit run."""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
import shapely
from roads import NUM_FUTURE, NUM_HISTORY, SPEED_MPS, arc, graph, lane_area, line, then_straight

from sdwrap.centrelines import find_centrelines
from sdwrap.frenet import scene_to_frenet
from sdwrap.metrics import mode_errors
from sdwrap.models.multipath import (
    CONFIGS,
    InputWidths,
    Mixture,
    abstract_params,
    covariance,
    featurize,
    mixture_nll,
    mixture_with_classifier_loss,
    multipath_model,
    winner_takes_all_nll,
)
from sdwrap.models.nnx_functional import parameter_count
from sdwrap.scene import AgentType, Scenario, SceneConfig, build_scene, to_device

SCENE = SceneConfig(max_agents=8, max_lanes=32)
TINY = CONFIGS["tiny"]


def traffic_scenario(turn_rad: float) -> Scenario:
    r"""The TV at 10 m/s on a road that bends `turn_rad` 10 m ahead, with two other agents:

                   ___ bend (radius 30 m)
    2 -> (cyclist)  TV ->  1 ->      1: a car 15 m ahead at the same speed
    |<- 20 m ->|    0     15 m       2: a cyclist 20 m behind at 5 m/s, first
                                        5 history steps not tracked
    """
    approach = line((-80, 0), (10, 0))
    bend = arc((10, 0), 0.0, 30.0, turn_rad) if turn_rad else line((10, 0), (40, 0))
    lanes = graph(
        approach=(approach, ("bend",)),
        bend=(bend, ("exit",)),
        exit=(then_straight(bend, 80.0), ()),
    )
    steps = np.arange(NUM_HISTORY + NUM_FUTURE) - (NUM_HISTORY - 1)
    t = steps * 0.1
    tracks = np.zeros((3, len(steps), 2))
    tracks[0, :, 0] = SPEED_MPS * t
    tracks[1, :, 0] = 15.0 + SPEED_MPS * t
    tracks[2, :, 0] = -20.0 + 5.0 * t
    valid = np.ones(tracks.shape[:2], bool)
    valid[2, :5] = False
    return Scenario(
        scenario_id=f"traffic_{turn_rad:.2f}",
        tracks_xy=tracks,
        tracks_valid=valid,
        agent_types=np.array([AgentType.VEHICLE, AgentType.VEHICLE, AgentType.CYCLIST]),
        tv_index=0,
        lanes=lanes,
        drivable_area=lane_area(lanes) if turn_rad else shapely.Polygon(),
        num_history=NUM_HISTORY,
    )


@pytest.fixture(scope="module")
def scenes():
    """(straight, curved) scenes of SCENE's shape, on the device."""
    return tuple(to_device(build_scene(traffic_scenario(t), SCENE)) for t in (0.0, math.pi / 2))


@pytest.fixture(scope="module")
def tiny_model():
    return multipath_model(TINY, SCENE)


@pytest.fixture(scope="module")
def train_step(scenes, tiny_model):
    """A jitted Adam step on the batch of both scenes, with MPA's history masking:
    (params, opt_state, rng) -> (params, opt_state, loss, diagnostics, grads). Shared by the
    tests so that it compiles once."""
    model = tiny_model
    batch = jax.tree.map(lambda *x: jnp.stack(x), *scenes)
    tx = optax.adam(3e-3)

    def batch_loss(p, rng):
        rngs = jax.random.split(rng, 2)
        loss, aux = jax.vmap(model.loss, in_axes=(None, 0, None, 0))(p, batch, None, rngs)
        return loss.mean(), aux

    @jax.jit
    def step(p, opt, rng):
        (loss, aux), grads = jax.value_and_grad(batch_loss, has_aux=True)(p, rng)
        updates, opt = tx.update(grads, opt, p)
        return optax.apply_updates(p, updates), opt, loss, aux, grads

    return tx, step


def test_paper_config_has_mpa_parameter_count():
    """MPA's final_RoP_Cov_Single without its unused MHA (models.md 2.9): 18,259,985 with the
    WOMD feature widths; our feature set (9 / 9 / 29 / 8 columns, 30 future steps) gives
    18,128,375."""
    assert parameter_count(abstract_params("paper", InputWidths.womd())) == 18_259_985
    assert parameter_count(abstract_params("paper")) == 18_128_375
    assert (
        parameter_count(abstract_params("small")) < parameter_count(abstract_params("paper")) / 10
    )


def test_forward_and_backward_under_jit_and_vmap(scenes, tiny_model, train_step):
    model = tiny_model
    batch = jax.tree.map(lambda *x: jnp.stack(x), *scenes)
    params = jax.jit(model.init)(jax.random.key(0), scenes[0], None)
    pred = jax.jit(jax.vmap(model.apply, in_axes=(None, 0, None)))(params, batch, None)
    assert pred.trajectories.shape == (2, TINY.num_modes, NUM_FUTURE, 2)
    assert np.all(np.isfinite(pred.trajectories))
    np.testing.assert_allclose(np.sum(pred.probabilities, -1), 1.0, rtol=1e-5)
    assert np.all(pred.mode_mask)

    tx, step = train_step
    _, _, loss, aux, grads = step(params, tx.init(params), jax.random.key(1))
    assert np.isfinite(loss) and np.all(np.isfinite(aux["min_ade_m"]))
    leaves = jax.tree.leaves(grads)
    assert all(np.all(np.isfinite(g)) for g in leaves)
    # Every parameter takes part: the anchors, both encoders and the road branch.
    assert all(float(jnp.abs(g).sum()) > 0 for g in leaves)


def test_cartesian_and_frenet_scenes_both_run_and_agree_on_a_straight_road(scenes, tiny_model):
    r"""The model cannot tell its frame. On a straight road through the TV the Frenet frame is the
    Cartesian one (s = x, d = y, heading and curvature 0), so MPP and MPP-SD predict alike; on the
    bend both run, and the road inputs differ (curvature instead of yaw, straightened lanes).

        straight:  ----TV---->----------      bend:  ----TV-->--.
                                                                 \
    """
    model = tiny_model
    params = model.init(jax.random.key(0), scenes[0], None)
    apply = jax.jit(model.apply)
    to_frenet = jax.jit(scene_to_frenet)
    features = jax.jit(featurize, static_argnums=1)
    results = []
    for scene in scenes:
        found = find_centrelines(scene)
        frenet = to_frenet(scene, found.xy[0], found.point_mask[0])
        cart, sd = apply(params, scene, None), apply(params, frenet, None)
        assert np.all(np.isfinite(sd.trajectories)) and np.all(np.isfinite(sd.probabilities))
        results.append((cart, sd, features(scene, TINY), features(frenet, TINY)))
    (cart, sd, _, _), (_, _, f_cart, f_sd) = results
    np.testing.assert_allclose(sd.trajectories, cart.trajectories, atol=2e-3)
    np.testing.assert_allclose(sd.probabilities, cart.probabilities, atol=1e-4)
    assert np.max(np.abs(f_sd.road - f_cart.road)) > 1.0


def _pad(scene, agents: int, lanes: int, seed: int = 0):
    """`scene` with `agents` agent and `lanes` lane slots, the new ones filled with random
    values (types and validity flags included) behind false agent and lane masks."""
    rng = np.random.default_rng(seed)

    def grow(x, size, mask_value=None):
        x = np.asarray(x)
        shape = (size - x.shape[0],) + x.shape[1:]
        if x.dtype == bool:
            extra = rng.random(shape) < 0.5 if mask_value is None else np.full(shape, mask_value)
        elif np.issubdtype(x.dtype, np.integer):
            extra = rng.integers(0, len(AgentType), shape).astype(x.dtype)
        else:
            extra = rng.normal(0, 50, shape).astype(x.dtype)
        return np.concatenate([x, extra])

    a, ln = agents, lanes

    def no_links(x):  # padded lanes link nowhere
        x = np.asarray(x)
        return np.concatenate([x, np.full((ln - x.shape[0],) + x.shape[1:], -1, x.dtype)])

    return to_device(
        scene.replace(
            agent_xy=grow(scene.agent_xy, a),
            agent_valid=grow(scene.agent_valid, a),
            agent_heading=grow(scene.agent_heading, a),
            agent_velocity=grow(scene.agent_velocity, a),
            agent_type=grow(scene.agent_type, a),
            agent_mask=grow(scene.agent_mask, a, False),
            future_xy=grow(scene.future_xy, a),
            future_valid=grow(scene.future_valid, a),
            lane_xy=grow(scene.lane_xy, ln),
            lane_point_mask=grow(scene.lane_point_mask, ln),
            lane_mask=grow(scene.lane_mask, ln, False),
            lane_orientation=grow(scene.lane_orientation, ln),
            lane_successors=no_links(scene.lane_successors),
            lane_predecessors=no_links(scene.lane_predecessors),
            lane_left=no_links(scene.lane_left),
            lane_right=no_links(scene.lane_right),
        )
    )


@pytest.mark.parametrize(
    "config",
    [
        TINY,
        dataclasses.replace(
            TINY,
            per_element_context=False,
            running_mean="mean",
            remask_mcg_input=True,
            max_other_agents=None,
            max_road_segments=None,
        ),
    ],
    ids=["mpa_quirks_capped_sets", "paper_pooling_all_sets"],
)
def test_padded_agents_and_lanes_do_not_change_the_prediction(scenes, config):
    scene = scenes[1]
    padded = _pad(scene, agents=12, lanes=40)
    model = multipath_model(config, SCENE)
    padded_model = multipath_model(config, dataclasses.replace(SCENE, max_agents=12, max_lanes=40))
    params = model.init(jax.random.key(3), scene, None)
    pred = jax.jit(model.apply)(params, scene, None)
    pred_padded = jax.jit(padded_model.apply)(params, padded, None)
    np.testing.assert_allclose(pred_padded.trajectories, pred.trajectories, rtol=1e-5, atol=1e-4)
    np.testing.assert_allclose(pred_padded.probabilities, pred.probabilities, rtol=1e-5, atol=1e-6)


def _direct_nll(logits, mean, a, b, c, target, valid):
    """The mixture NLL in float64 with explicit 2x2 covariances, inverses and log-determinants."""
    log_pi = logits - np.log(np.sum(np.exp(logits - logits.max()))) - logits.max()
    per_mode = []
    for k in range(len(logits)):
        total = log_pi[k]
        for t in np.flatnonzero(valid):
            sigma = np.exp(c[k, t]) * np.array(
                [
                    [np.exp(a[k, t]) * np.cosh(b[k, t]), np.sinh(b[k, t])],
                    [np.sinh(b[k, t]), np.exp(-a[k, t]) * np.cosh(b[k, t])],
                ]
            )
            d = target[t] - mean[k, t]
            total += -0.5 * d @ np.linalg.inv(sigma) @ d - 0.5 * np.log(np.linalg.det(sigma))
        per_mode.append(total)
    per_mode = np.array(per_mode)
    return -(per_mode.max() + np.log(np.sum(np.exp(per_mode - per_mode.max()))))


def _random_mixture(seed: int, k: int = 3, tf: int = 4):
    """float64 (logits, mean, a, b, c), a target and a validity mask (step 0 valid), and the
    float32 `Mixture` of the same parameters."""
    rng = np.random.default_rng(seed)
    logits = rng.normal(size=k)
    mean = rng.normal(size=(k, tf, 2))
    a, b, c = (rng.normal(0, 0.7, size=(k, tf)) for _ in range(3))
    target = rng.normal(size=(tf, 2))
    valid = rng.random(tf) < 0.7
    valid[0] = True
    params = (logits, mean, a, b, c)
    arrays = [jnp.asarray(x, jnp.float32) for x in params]
    return params, target, valid, Mixture(*arrays, scores=arrays[0])


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_mixture_nll_matches_a_direct_float64_computation(seed):
    (logits, mean, a, b, c), target, valid, mix = _random_mixture(seed)
    got = jax.jit(mixture_nll)(mix, jnp.asarray(target, jnp.float32), jnp.asarray(valid))
    want = _direct_nll(logits, mean, a, b, c, target, valid)
    assert float(got) == pytest.approx(want, rel=1e-5, abs=1e-5)
    sigma = np.asarray(covariance(*(jnp.asarray(x, jnp.float32) for x in (a, b, c))))
    np.testing.assert_allclose(np.linalg.det(sigma), np.exp(2 * c), rtol=1e-4)


def test_mixture_nll_of_one_unit_gaussian_is_half_the_squared_error():
    d = np.array([[1.0, 2.0], [0.5, -1.0], [9.0, 9.0]], np.float32)
    zeros = jnp.zeros((1, 3))
    mix = Mixture(jnp.zeros(1), jnp.zeros((1, 3, 2)), zeros, zeros, zeros, jnp.zeros(1))
    got = mixture_nll(mix, jnp.asarray(d), jnp.array([True, True, False]))
    assert float(got) == pytest.approx(0.5 * (5.0 + 1.25), rel=1e-6)


@pytest.mark.parametrize("seed", [0, 1])
def test_winner_takes_all_is_the_winners_nll_plus_its_cross_entropy(seed):
    """Against the float64 mixture NLL of the winning mode alone (its weight set to one) plus
    -log softmax(logits)[winner]; the other modes' Gaussians do not enter."""
    (logits, mean, a, b, c), target, valid, mix = _random_mixture(seed)
    k = len(logits)
    for winner in range(k):
        got = winner_takes_all_nll(mix, jnp.asarray(target, jnp.float32), valid, winner)
        one = [x[winner : winner + 1] for x in (mean, a, b, c)]
        own = _direct_nll(np.zeros(1), *one, target, valid)
        log_p = logits - logits.max() - np.log(np.sum(np.exp(logits - logits.max())))
        assert float(got) == pytest.approx(own - log_p[winner], rel=1e-5, abs=1e-5)
        moved = mix.replace(mean=mix.mean.at[(winner + 1) % k].add(5.0))
        again = winner_takes_all_nll(moved, jnp.asarray(target, jnp.float32), valid, winner)
        assert float(again) == pytest.approx(float(got), rel=1e-6)


@pytest.mark.parametrize("seed", [0, 1])
def test_mixture_with_classifier_trains_gaussians_by_the_nll_and_weights_by_the_endpoint(seed):
    """Its value is the mixture NLL plus -log softmax(logits)[winner]; its gradient reaches the
    logits only through the cross-entropy and the Gaussians only through the mixture NLL."""
    _, target, valid, mix = _random_mixture(seed)
    target, valid = jnp.asarray(target, jnp.float32), jnp.asarray(valid)
    winner = 1
    got = mixture_with_classifier_loss(mix, target, valid, winner)
    log_p = jax.nn.log_softmax(mix.logits)
    assert float(got) == pytest.approx(float(mixture_nll(mix, target, valid) - log_p[winner]))
    grads = jax.grad(mixture_with_classifier_loss)(mix, target, valid, winner)
    np.testing.assert_allclose(
        grads.logits, jax.nn.softmax(mix.logits) - jax.nn.one_hot(winner, 3), atol=1e-6
    )
    nll_grads = jax.grad(mixture_nll)(mix, target, valid)
    for field in ("mean", "a", "b", "c"):
        np.testing.assert_allclose(getattr(grads, field), getattr(nll_grads, field), atol=1e-6)


@pytest.mark.parametrize("loss_name", ["winner_takes_all", "mixture_with_classifier"])
def test_the_alternative_losses_train(scenes, loss_name):
    """Either alternative loss is what training minimises (the mixture NLL is kept as a
    diagnostic) and it falls when overfitting two scenes; an unknown loss is named."""
    model = multipath_model(dataclasses.replace(TINY, loss=loss_name), SCENE)
    params = model.init(jax.random.key(0), scenes[0], None)
    batch = jax.tree.map(lambda *x: jnp.stack(x), *scenes)
    tx = optax.adam(3e-3)
    opt = tx.init(params)

    def batch_loss(p, rng):
        rngs = jax.random.split(rng, 2)
        losses, aux = jax.vmap(model.loss, in_axes=(None, 0, None, 0))(p, batch, None, rngs)
        return jnp.mean(losses), aux

    @jax.jit
    def step(p, o, rng):
        (loss, aux), grads = jax.value_and_grad(batch_loss, has_aux=True)(p, rng)
        updates, o = tx.update(grads, o, p)
        return optax.apply_updates(p, updates), o, loss, aux

    losses = []
    for i in range(150):
        params, opt, loss, aux = step(params, opt, jax.random.key(i))
        losses.append(float(loss))
    if loss_name == "winner_takes_all":
        assert np.allclose(aux["wta_nll"].mean(), losses[-1], rtol=1e-5)
    else:
        assert "min_fde_m" in aux and np.all(aux["min_fde_m"] >= 0)
    assert np.mean(losses[-10:]) < losses[0] - 10.0, (losses[0], losses[-10:])
    with pytest.raises(ValueError, match="loss='hinge'"):
        multipath_model(dataclasses.replace(TINY, loss="hinge"), SCENE)


def test_the_ranking_head_learns_the_closest_endpoint_without_touching_the_regression(scenes):
    """Its cross-entropy has no gradient outside the head; the prediction's probabilities are
    its softmax; and overfitting one scene makes the mode whose endpoint is closest the most
    probable, apart from the mixture's own weights."""
    model = multipath_model(dataclasses.replace(TINY, ranking_head=True), SCENE)
    plain = multipath_model(TINY, SCENE)
    scene = scenes[1]
    params = model.init(jax.random.key(0), scene, None)
    assert set(params) - set(plain.init(jax.random.key(0), scene, None)) == {"ranking_head"}

    def ranking_ce(p):
        return model.loss(p, scene, None, None)[1]["ranking_ce"]

    grads = jax.grad(ranking_ce)(params)
    for name, tree in grads.items():
        norm = sum(float(jnp.sum(g**2)) for g in jax.tree.leaves(tree))
        assert (norm > 0) if name == "ranking_head" else (norm == 0), name

    tx = optax.adam(3e-3)
    opt = tx.init(params)

    @jax.jit
    def step(p, o):
        (loss, aux), g = jax.value_and_grad(model.loss, has_aux=True)(p, scene, None, None)
        updates, o = tx.update(g, o, p)
        return optax.apply_updates(p, updates), o, aux

    for _ in range(200):
        params, opt, aux = step(params, opt)
    pred = model.apply(params, scene, None)
    _, fde, _ = mode_errors(pred.trajectories, scene.future_xy[0], scene.future_valid[0])
    assert int(jnp.argmax(pred.probabilities)) == int(jnp.argmin(fde))
    assert float(aux["ranking_ce"]) < 0.3 * math.log(6)  # uniform scores give log 6
    ranker_free = {k: v for k, v in params.items() if k != "ranking_head"}
    mixture_weights = plain.apply(ranker_free, scene, None).probabilities
    assert not np.allclose(pred.probabilities, mixture_weights, atol=1e-3)


def test_loss_decreases_when_overfitting_two_scenes(scenes, tiny_model, train_step):
    tx, step = train_step
    params = tiny_model.init(jax.random.key(0), scenes[0], None)
    opt = tx.init(params)
    losses, ades = [], []
    for i in range(300):
        params, opt, loss, aux, _ = step(params, opt, jax.random.key(i))
        losses.append(float(loss))
        ades.append(float(aux["min_ade_m"].mean()))
    losses, ades = np.array(losses), np.array(ades)
    assert np.all(np.isfinite(losses))
    assert losses[-20:].mean() < losses[0] - 20.0, (losses[0], losses[-20:])
    assert ades[-20:].mean() < 0.5 * ades[0], (ades[0], ades[-20:])


def test_history_masking_drops_history_flags_only_when_given_an_rng(scenes):
    """MPA's augmentation zeroes each history validity flag with p = 0.15 in training."""
    scene = scenes[1]
    features = jax.jit(featurize, static_argnums=1)
    plain = features(scene, TINY, None)
    masked = features(scene, TINY, jax.random.key(5))
    dropped = np.asarray(plain.tv_state[:, 4] - masked.tv_state[:, 4])  # the validity column
    assert set(np.unique(dropped)) <= {0.0, 1.0} and 0 < dropped.sum() < 10
    off = features(scene, dataclasses.replace(TINY, history_mask_prob=0.0), jax.random.key(5))
    np.testing.assert_array_equal(off.tv_state, plain.tv_state)


def test_unknown_config_names_the_choices():
    with pytest.raises(ValueError, match="paper, small, tiny"):
        multipath_model("huge")
