"""Temperature calibration of mode probabilities.

Shape legend: N examples, K modes, Tf future steps.

A predictor whose mode scores are not trained as a likelihood gives probabilities that only
rank the modes. LaneGCN is one: its max-margin term stops pushing a mode down once its score is
`margin` (0.2) below the best mode's, so a softmax over those scores leaves a mode that is
almost never the best with a large share. ORP weights trajectories by probability, so such
modes decide it. Temperature scaling is the standard remedy (Guo et al., "On Calibration of
Modern Neural Networks", ICML 2017). It uses

    p_k(T) = p_k^(1/T) / sum_j p_j^(1/T)     (= softmax(scores / T) for p = softmax(scores)),

with the one parameter T fitted by maximum likelihood of the mode that was actually best (the
min-FDE mode, the one LaneGCN's loss trains) on training scenes. It keeps the ranking of one
prediction's modes, so its minADE, minFDE, MR1 and HOR do not change; across the N centrelines
of the wrapper it changes p(C) p(t|C), so greedy sampling may keep other candidates. T = 1
leaves p as it is.

`temperature_scale` and `fit_data` are pure JAX; `fit_temperature` runs on the host (SciPy).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
from scipy import optimize

from sdwrap import metrics
from sdwrap.scene import Prediction

# Bounds of the fitted inverse temperature 1/T: wide enough for any real model, finite so that
# degenerate data (every best mode also the top-scored one) gives a sharp but defined result.
MIN_INVERSE_TEMPERATURE = 1e-2
MAX_INVERSE_TEMPERATURE = 1e2
_LOG_FLOOR = -1e4  # log of a zero probability: exp(_LOG_FLOOR / T) underflows to 0 for T <= 1e2


def _log_probabilities(probabilities, mode_mask):
    p = metrics.renormalise_probabilities(probabilities, mode_mask)
    return jnp.where(p > 0, jnp.log(jnp.where(p > 0, p, 1.0)), _LOG_FLOOR)


def temperature_scale(pred: Prediction, temperature) -> Prediction:
    """`pred` with probabilities p^(1/T), renormalised over the valid modes (jittable).

    Masked modes keep probability 0; the trajectories and the ranking are unchanged.
    """
    logp = _log_probabilities(pred.probabilities, pred.mode_mask)
    z = jnp.where(pred.mode_mask, logp / jnp.asarray(temperature, logp.dtype), -jnp.inf)
    p = jax.nn.softmax(z, axis=-1, where=pred.mode_mask)
    return pred.replace(probabilities=jnp.where(pred.mode_mask, p, 0.0))


def fit_data(pred: Prediction, future_xy, future_valid) -> dict[str, jax.Array]:
    """What `fit_temperature` needs from one prediction of the TV and its ground truth.

    pred: K modes (K, Tf, 2) in the frame of `future_xy` (Tf, 2) / `future_valid` (Tf,).
    Returns log_probs (K,), mode_mask (K,), best () (the min-FDE valid mode), ok () (a valid
    ground-truth step and a valid mode exist).
    """
    _, fde, defined = metrics.mode_errors(
        pred.trajectories, future_xy, future_valid, pred.mode_mask
    )
    mask = jnp.asarray(pred.mode_mask, bool)
    return {
        "log_probs": _log_probabilities(pred.probabilities, mask),
        "mode_mask": mask,
        "best": jnp.argmin(jnp.where(mask, fde, jnp.inf)).astype(jnp.int32),
        "ok": defined & jnp.any(mask),
    }


def _nll(inverse_temperature, log_probs, mode_mask, best):
    z = np.where(mode_mask, inverse_temperature * log_probs, -np.inf)
    top = np.max(z, axis=-1, keepdims=True)
    log_norm = top[:, 0] + np.log(np.sum(np.exp(z - top), axis=-1))
    return float(np.mean(log_norm - np.take_along_axis(z, best[:, None], -1)[:, 0]))


def fit_temperature(data: dict[str, np.ndarray]) -> dict[str, float]:
    """The maximum-likelihood temperature of stacked `fit_data` (leading axis N).

    The negative log-likelihood is convex in 1/T (a log-sum-exp of functions linear in it),
    so a bounded scalar search over log(1/T) finds its minimum.
    Returns temperature, nll (at it), nll_at_1 (uncalibrated) and examples (used).
    Raises ValueError if no example is usable.
    """
    ok = np.asarray(data["ok"], bool)
    if not ok.any():
        raise ValueError("fit_temperature: no example has a valid ground truth and a valid mode")
    log_probs = np.asarray(data["log_probs"], np.float64)[ok]
    mode_mask = np.asarray(data["mode_mask"], bool)[ok]
    best = np.asarray(data["best"], np.int64)[ok]
    result = optimize.minimize_scalar(
        lambda u: _nll(math.exp(u), log_probs, mode_mask, best),
        bounds=(math.log(MIN_INVERSE_TEMPERATURE), math.log(MAX_INVERSE_TEMPERATURE)),
        method="bounded",
        options={"xatol": 1e-4},
    )
    inverse = math.exp(result.x)
    return {
        "temperature": 1.0 / inverse,
        "nll": _nll(inverse, log_probs, mode_mask, best),
        "nll_at_1": _nll(1.0, log_probs, mode_mask, best),
        "examples": float(ok.sum()),
    }


__all__ = ["fit_data", "fit_temperature", "temperature_scale"]
