"""History dropout (the DO variants): what a dropped TV looks like to MultiPath++, and that the
drop is drawn per example in training and never at inference.

These hold on the code as it is: a slow MPP-DO is not a bug in how the dropped scene is built,
drawn or skipped at inference, but its training budget. Under the `small` recipe an MPP-DO model
still predicts the same (scene-independent) mixture with and without the history after 500
steps, where the full-history model already follows the TV's speed; it gets there after 1000.
"""

import jax
import jax.numpy as jnp
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from roads import DT_S, NUM_FUTURE, graph, line, scenario, straight_history

from sdwrap.models.base import Model
from sdwrap.models.multipath import CONFIGS, featurize
from sdwrap.scene import Prediction, SceneConfig, build_scene, to_device
from sdwrap.training.tasks import calibrated_prediction, drop_tv_history, model_input

SCENE = SceneConfig(max_agents=4, max_lanes=16, max_drivable_edges=64)
TINY = CONFIGS["tiny"]
SPEED = 3  # the speed column of MPP's state and MCG inputs (4: the validity flag)
LANES = graph(road=(line((-100, 0), (150, 0)), ()))
_featurize = jax.jit(lambda scene: featurize(scene, TINY))


def straight_scene(speed_mps: float):
    """The TV on a straight road at a constant `speed_mps`, its whole history tracked."""
    history = straight_history() * speed_mps / 10.0
    future = np.stack([speed_mps * DT_S * np.arange(1, NUM_FUTURE + 1), np.zeros(NUM_FUTURE)], -1)
    return to_device(build_scene(scenario(LANES, history, future), SCENE))


def standardised_speed(speed_mps: float) -> float:
    mean, std = TINY.stats.tv_state_mean[SPEED], TINY.stats.tv_state_std[SPEED]
    return float(np.clip((speed_mps - mean) / (std + 1e-6), -15.0, 15.0))


speeds = st.floats(0.5, 25.0, allow_nan=False)


@settings(max_examples=15, deadline=None)
@given(speed=speeds)
def test_a_dropped_tv_keeps_no_trace_of_its_history(speed):
    dropped = _featurize(drop_tv_history(straight_scene(speed)))
    # No velocities faked from zeroed steps: every step difference is masked out, and the
    # earlier steps are invalid (zero) in the LSTM input.
    assert not np.any(np.asarray(dropped.tv_diff))
    assert not np.any(np.asarray(dropped.tv_state)[:-1])
    assert np.asarray(dropped.tv_state)[-1, 4] == 1.0  # the current step stays valid
    # Nothing of the dropped history leaks: every dropped scene looks the same to the model.
    reference = _featurize(drop_tv_history(straight_scene(10.0)))
    for name in ("tv_state", "tv_diff", "tv_mcg"):
        np.testing.assert_allclose(getattr(dropped, name), getattr(reference, name), atol=1e-5)


@settings(max_examples=10, deadline=None)
@given(speed=st.floats(0.0, 25.0, allow_nan=False))
def test_measured_speeds_reach_the_model_unchanged(speed):
    f = _featurize(straight_scene(speed))
    expected = standardised_speed(speed)
    np.testing.assert_allclose(np.asarray(f.tv_state)[:, SPEED], expected, atol=1e-3)
    np.testing.assert_allclose(np.asarray(f.tv_mcg)[:, SPEED], expected, atol=1e-3)


def test_dropout_is_drawn_per_example_in_training_and_never_at_inference():
    scene = straight_scene(12.0)
    keys = jax.random.split(jax.random.key(0), 64)
    inputs = jax.vmap(lambda k: model_input(scene, "dropout", k))(keys)
    kept = np.asarray(inputs.agent_valid[:, 0].sum(-1))
    assert set(kept.tolist()) == {1, 20}
    assert 0.3 < np.mean(kept == 1) < 0.7

    # What the model is handed at inference: the TV history itself, as for "full".
    def history_seen(params, scene, graph):
        del params, graph
        k = jnp.ones((1,), bool)
        return Prediction(scene.agent_xy[0][None], k.astype(jnp.float32), k)

    seen = Model("history_seen", None, history_seen, None)
    for history, expected in (("dropout", scene.agent_xy[0]), ("full", scene.agent_xy[0])):
        got = calibrated_prediction(seen, None, scene, None, history).trajectories[0]
        np.testing.assert_array_equal(got, expected)
    got = calibrated_prediction(seen, None, scene, None, "none").trajectories[0]
    assert not np.any(got[:-1])
