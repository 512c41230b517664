"""Temperature calibration of mode probabilities (`sdwrap.calibration`)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sdwrap import calibration
from sdwrap.scene import Prediction


def _prediction(scores, mask=None, k=6, tf=4):
    scores = jnp.asarray(scores, jnp.float32)
    mask = jnp.ones(scores.shape, bool) if mask is None else jnp.asarray(mask)
    trajectories = jnp.zeros(scores.shape + (tf, 2))
    probabilities = jax.nn.softmax(jnp.where(mask, scores, -jnp.inf), axis=-1)
    return Prediction(trajectories, jnp.where(mask, probabilities, 0.0), mask)


def test_temperature_scaling_is_a_softmax_of_the_scores_over_the_temperature():
    scores = np.array([2.0, 1.8, 0.5, -1.0, 0.0, 1.0])
    pred = _prediction(scores)
    for t in (0.2, 1.0, 3.0):
        scaled = calibration.temperature_scale(pred, t)
        np.testing.assert_allclose(scaled.probabilities, jax.nn.softmax(scores / t), rtol=1e-5)
        # The ranking and the trajectories do not change.
        assert list(np.argsort(-scaled.probabilities)) == list(np.argsort(-scores))
        assert scaled.trajectories is pred.trajectories


def test_masked_modes_keep_zero_probability_and_the_rest_sums_to_one():
    mask = np.array([True, False, True, True, False, True])
    pred = _prediction(np.array([0.3, 5.0, 0.1, -0.2, 9.0, 0.0]), mask)
    scaled = jax.jit(calibration.temperature_scale)(pred, 0.25)
    p = np.asarray(scaled.probabilities)
    assert np.all(p[~mask] == 0) and np.isclose(p.sum(), 1.0)
    # A mode with zero probability stays at zero at any temperature.
    zero = pred.replace(probabilities=pred.probabilities.at[0].set(0.0))
    assert float(calibration.temperature_scale(zero, 10.0).probabilities[0]) == 0.0


def test_batched_scaling_equals_a_loop():
    rng = np.random.default_rng(0)
    pred = _prediction(rng.normal(size=(5, 6)))
    batched = jax.vmap(calibration.temperature_scale, in_axes=(0, None))(pred, 0.5)
    for i in range(5):
        one = calibration.temperature_scale(jax.tree.map(lambda x, i=i: x[i], pred), 0.5)
        np.testing.assert_allclose(batched.probabilities[i], one.probabilities, rtol=1e-6)


@pytest.mark.parametrize("true_temperature", [0.2, 1.0, 2.5])
def test_the_fit_recovers_the_temperature_that_generated_the_best_modes(true_temperature):
    """Best modes drawn from softmax(scores / T0) give back T0 (maximum likelihood)."""
    rng = np.random.default_rng(1)
    n, k = 6000, 6
    scores = rng.normal(size=(n, k))
    p_true = np.exp(scores / true_temperature)
    p_true /= p_true.sum(1, keepdims=True)
    best = np.array([rng.choice(k, p=row) for row in p_true])
    log_p = np.log(np.asarray(jax.nn.softmax(scores, axis=-1)))
    data = {"log_probs": log_p, "mode_mask": np.ones((n, k), bool), "best": best,
            "ok": np.ones(n, bool)}  # fmt: skip
    fitted = calibration.fit_temperature(data)
    assert fitted["temperature"] == pytest.approx(true_temperature, rel=0.1)
    assert fitted["nll"] <= fitted["nll_at_1"] + 1e-9
    assert fitted["examples"] == n


def test_fit_data_takes_the_min_fde_valid_mode_and_flags_examples_without_ground_truth():
    tf = 3
    ends = jnp.array([[0.0, 0.0], [9.0, 0.0], [10.0, 0.0], [4.0, 0.0]])
    trajectories = jnp.broadcast_to(ends[:, None], (4, tf, 2))
    mask = jnp.array([True, True, False, True])
    pred = Prediction(trajectories, jnp.array([0.4, 0.3, 0.0, 0.3]), mask)
    gt = jnp.full((tf, 2), 0.0).at[:, 0].set(10.0)
    valid = jnp.array([True, True, False])  # the endpoint is the last VALID step
    data = calibration.fit_data(pred, gt, valid)
    assert int(data["best"]) == 1  # mode 2 is exact but masked
    assert bool(data["ok"])
    np.testing.assert_allclose(np.exp(data["log_probs"][mask]), [0.4, 0.3, 0.3], rtol=1e-6)
    assert not bool(calibration.fit_data(pred, gt, jnp.zeros(tf, bool))["ok"])


def test_fitting_without_a_usable_example_is_refused():
    data = {"log_probs": np.zeros((2, 3)), "mode_mask": np.ones((2, 3), bool),
            "best": np.zeros(2, int), "ok": np.zeros(2, bool)}  # fmt: skip
    with pytest.raises(ValueError, match="no example"):
        calibration.fit_temperature(data)
