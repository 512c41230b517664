"""MultiPath++ as Konev's MPA reimplementation codes it, in Flax NNX, behind the `Model` contract.

Shape legend: Th history steps (the last is the current step), Tf future steps, A agents (the TV
at index 0), O = A - 1 other agents (or `max_other_agents`), L lane pieces of Pl points,
S road segments (L * (Pl - 1), or `max_road_segments`), K modes, E = 2 * lstm_size + mcg_size
the history embedding, R = road_size, Dd = 2 * E + R the decoder width. No batch axis: the model
reads ONE scene; batches and centrelines are a `jax.vmap` outside.

Layer by layer (`../shared/specs/models.md` 2.5-2.7; paper widths in brackets):

    TV history ----> HistoryEncoder: LSTM(state) [64], LSTM(state diff) [64],
                     MLP [29->32->64->128] + MCG over the Th steps [128]   -> tv (E=256)
    others     ----> HistoryEncoder, own weights                           -> others (O, E)
    tv         ----> MCG [256] (set of one, context ones)                  -> target (E)
    others, tv ----> MCG [256] with context tv, masked max over others     -> interaction (E)
    segments   ----> MLP [8->32->64->128]; MCG [128] with context
                     MLP [2E->256->128](target, interaction), masked max   -> road (R)
    anchors (K, Dd) -> MCG [640] with context [target, interaction, road], then
                     MLP [640->512->5 Tf+1]: means (Tf, 2), covariance (a, b, c) (Tf,), logit

The output lives in a normalised space, (xy - output_mean_m) / output_scale_m, as in MPA: the
covariance of step t of mode k is the MacKay form

    Sigma = e^c [[e^a cosh b, sinh b], [sinh b, e^-a cosh b]],   det Sigma = e^(2c),

and the loss is the full-mixture negative log-likelihood of the TV's future, a logsumexp over the
modes of log pi_k + sum_t log N(y_t; mu_kt, Sigma_kt) over valid steps (the constant log 2 pi per
step is left out, as MPA does).

Inputs (`featurize`), built in JAX from whatever `Scene` is given, so that the same code is MPP on
a Cartesian scene and MPP-SD on a Frenet scene (there positions are (s, d), headings are relative
to the path tangent and a lane point's orientation is its curvature instead of its yaw):

    state (Th, 9):      x, y, heading, speed, valid, agent-type one-hot (4); times valid
    state diff (Th-1, 9): dx, dy, d heading (wrapped), d speed, valid_t valid_t+1, type (4);
                        times that validity
    mcg input (Th, 29): state + one-hot of the time step
    segment (S, 8):     for a lane segment [P, Q] with p its point closest to the frame origin:
                        |p|, p / |p| (2), (Q - P) / |Q - P| (2), |Q - P|, |Q - p|, orientation
                        of the lane at P (yaw or curvature)

Continuous columns are standardised with constants measured on the SUMO train split in the
Cartesian TV frame (`FeatureStats`, `measure_feature_stats`) and clipped to +-15, as MPA does
with its WOMD constants; both frames share them, since the model must not know its frame.
Compared with MPA on WOMD, box sizes and is_sdc are not in a `Scene` and the map has only lane
centrelines, so the 20 WOMD road types give way to the lane orientation.

Quirks of MPA, each behind an option, every default reproducing MPA:
  `running_mean="mpa"`: MCG's "running mean" is prev + new / i (a harmonically weighted sum);
    "mean" gives the true running mean (prev * i + new) / (i + 1).
  `per_element_context=True`: the interaction and road MCGs gate every agent or segment by its
    own context and pool across the set only at the end (MPA feeds them as sets of one); False
    pools the context over the set in every block, as the MultiPath++ paper describes.
  `remask_mcg_input=False`: the MCG input of invalid steps keeps its standardised zero,
    (0 - mean) / std, instead of being zeroed like the LSTM inputs.
Additions: `covariance_bound` softly bounds a, b and c (B tanh(x / B)) against the non-finite
covariances reported for MPA (issue MPA#17); None turns it off. MPA's history-masking
augmentation (`history_mask_prob`, 0.15) runs in `loss` when it is given an rng.

No layer needs batch statistics (MPA's final configs have no BatchNorm), so none is replaced.
Linear layers, LSTMs and anchors use PyTorch's default U(+-1/sqrt(fan_in)) initialisation, and
the LSTM has PyTorch's two bias vectors, so the `paper` config has MPA's parameter count.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx, struct

from sdwrap.frenet import wrap_angle
from sdwrap.metrics import mode_errors
from sdwrap.models.base import Model, no_graph
from sdwrap.models.nnx_functional import functional
from sdwrap.scene import AgentType, Prediction, Scene, SceneConfig

NUM_AGENT_TYPES = len(AgentType)
STATE_FEATURES = 4 + 1 + NUM_AGENT_TYPES  # x, y, heading, speed; valid; type one-hot
DIFF_FEATURES = 4 + 1 + NUM_AGENT_TYPES  # dx, dy, dheading, dspeed; valid; type one-hot
ROAD_FEATURES = 8
_CLIP = 15.0  # MPA clips standardised inputs to [-15, 15]
_EPS = 1e-6  # MPA divides by (std + 1e-6)


# ----------------------------------------------------------------------------------------------
# Configuration.


@dataclasses.dataclass(frozen=True)
class FeatureStats:
    """Means and standard deviations of the continuous input columns (one-hots and validity flags
    are left as they are). Measured by `measure_feature_stats` on 2,000 scenes (every 10th) of
    the SUMO train split in the Cartesian TV frame; the TV and the other agents have their own
    constants, as in MPA. Orders: state (x, y, heading, speed), diff (dx, dy, dheading, dspeed),
    road (|p|, p / |p| (2), direction (2), length, |Q - p|, orientation).
    """

    tv_state_mean: tuple[float, ...] = (-11.0, -0.032, 0.0094, 12.0)
    tv_state_std: tuple[float, ...] = (9.9, 2.0, 0.3, 6.5)
    tv_diff_mean: tuple[float, ...] = (1.1, 0.0045, -0.00023, -0.014)
    tv_diff_std: tuple[float, ...] = (0.68, 0.26, 0.16, 0.73)
    other_state_mean: tuple[float, ...] = (4.6, 1.8, 0.0082, 7.6)
    other_state_std: tuple[float, ...] = (49.0, 32.0, 1.3, 7.0)
    other_diff_mean: tuple[float, ...] = (0.24, 0.0027, -0.00019, -0.029)
    other_diff_std: tuple[float, ...] = (0.88, 0.55, 0.15, 1.1)
    road_mean: tuple[float, ...] = (110.0, 0.12, 0.032, 0.095, -0.0017, 2.0, 0.99, -0.0022)
    road_std: tuple[float, ...] = (65.0, 0.79, 0.6, 0.75, 0.66, 0.074, 0.98, 1.8)


@dataclasses.dataclass(frozen=True)
class MultiPathConfig:
    """Widths, depths, input selection and the quirk options of MultiPath++ (MPA).

    The `paper` preset is MPA's `final_RoP_Cov_Single` config; `small` shrinks widths, depths and
    input set sizes for CPU, never the structure.
    """

    num_history: int = 20
    num_future: int = 30
    num_modes: int = 6
    lstm_size: int = 64
    mcg_size: int = 128  # the history encoders' MCG (and so E = 2 * lstm_size + mcg_size)
    road_size: int = 128  # polyline encoder output and road MCG width
    encoder_hidden: tuple[int, ...] = (32, 64)  # hidden widths of the input MLPs
    aggregation_hidden: tuple[int, ...] = (256,)  # MLP [2E -> ... -> R] for the road context
    decoder_hidden: tuple[int, ...] = (512,)  # MLP [Dd -> ... -> 5 Tf + 1]
    mcg_blocks: int = 5
    mcg_mlp_layers: int = 3
    # Input sets: None keeps every other agent / every lane segment of the scene.
    max_other_agents: int | None = None
    max_road_segments: int | None = None
    # Quirk options (defaults reproduce MPA) and additions; see the module docstring.
    running_mean: str = "mpa"
    per_element_context: bool = True
    remask_mcg_input: bool = False
    covariance_bound: float | None = 10.0
    history_mask_prob: float = 0.15
    # Output normalisation: the mean TV future position over all steps on the SUMO train split
    # (MPA uses the WOMD 8 s mean) and MPA's scale of 10 m.
    output_mean_m: tuple[float, float] = (17.4, 0.0)
    output_scale_m: float = 10.0
    normalise_inputs: bool = True
    stats: FeatureStats = FeatureStats()
    # "mixture": MPA's full-mixture NLL; "winner_takes_all": the NLL of the mode closest to the
    # ground truth (least ADE) plus the cross-entropy of the logits towards that mode, as the
    # original MultiPath's hard anchor assignment and MTR. Under the mixture NLL the weights
    # learn which Gaussian explains the future best, which for the summed 30-step likelihood
    # favours broad modes; WTA trains them to say which mode's mean is closest.
    # "mixture_with_classifier": the full-mixture NLL trains the means and covariances (the
    # weights enter it as constants), and the cross-entropy towards the mode whose endpoint is
    # closest trains the weights: every mode keeps the mixture's soft regression, and the
    # weights learn what MR1 and the top-1 rank score. Measured against "mixture" (small, 12
    # epochs, generator version 4, 500 val scenes, 2026-12-21): Cartesian MR1 72.4 -> 66.2%,
    # top-1 rank 2.15 -> 1.93, minADE 0.956 -> 0.954 m, ORP 4.0 -> 4.6%; but through the
    # wrapper MultiPath++-SD's minADE 0.697 -> 0.751 m and MR1 74.2 -> 75.0%, so it is an
    # option, not the default.
    # "winner_takes_all" against "mixture" at the reproduce budget (24 epochs, generator version
    # 4, 500 val scenes, 2026-12-22): minADE 0.790 -> 0.684 m, minFDE 1.666 -> 1.429 m, ORP 4.4
    # -> 4.4%, MR1 60.8 -> 60.0%, top-1 rank 1.83 -> 1.52; on the turns (left 2.565 -> 1.609 m,
    # right 2.141 -> 1.417 m) the modes no longer bend together. `sdwrap.zoo.MODEL_OVERRIDES`
    # trains the Cartesian reproduce rows with it. In the frame of C* (MultiPath++-SD) it is
    # worse: after 12-14 of 20 epochs minADE 0.804 against 0.771 m, minFDE 1.618 against 1.463,
    # MR1 69.5 against 67.9% (mean of the three), so the SD twin and the small budget keep MPA's
    # mixture NLL.
    loss: str = "mixture"
    # A second head scores the modes for the prediction's probabilities: an MLP over each mode's
    # decoder embedding and mean trajectory, both behind a stop-gradient, trained by the
    # cross-entropy towards the mode whose endpoint is closest to the ground truth. The
    # mixture's own weights stay in the loss above, so the regression's gradients are those it
    # has without the head. Why: under the mixture NLL MultiPath++-SD's weights are near uniform
    # (top three 0.23 / 0.22 / 0.20) and its top mode's endpoint rank averages 1.70 (reproduce
    # budget, 500 val scenes, 2026-12-22); the two losses that train the weights towards the
    # closest mode, "winner_takes_all" and "mixture_with_classifier", also change the
    # regression, and in the frame of C* that cost minADE (see above). Measured for
    # MultiPath++-SD at the reproduce budget (20 epochs, same data and seed, 2026-12-22): the
    # head's training cross-entropy fell only from log 6 = 1.79 to 1.66 (the mean of the last
    # epoch), its probabilities stayed near uniform (top three 0.27 / 0.24 / 0.19), and the top
    # mode's rank went 1.70 -> 1.89 after greedy sampling (own heads 1.70 -> 1.85), MR1 56.8 ->
    # 63.6%. (minADE 0.650 -> 0.687 m, not explained: the head leaves the regression's
    # gradients alone, but shifts part of the initial draw and shares the gradient clip.)
    # Along C* the six modes are speed profiles (lateral endpoint spread under 1 m), and which
    # of them ends closest is barely in the features at this budget, so the head is off.
    ranking_head: bool = False

    @property
    def history_size(self) -> int:
        """E: the width of one agent's history embedding."""
        return 2 * self.lstm_size + self.mcg_size

    @property
    def decoder_size(self) -> int:
        """Dd: the width of the final embedding and of the anchors."""
        return 2 * self.history_size + self.road_size


CONFIGS = {
    "paper": MultiPathConfig(),
    "small": MultiPathConfig(
        lstm_size=32,
        mcg_size=32,
        road_size=32,
        encoder_hidden=(32,),
        aggregation_hidden=(64,),
        decoder_hidden=(128,),
        mcg_blocks=3,
        max_other_agents=16,
        max_road_segments=256,
    ),
    # For tests: the smallest widths that keep every part.
    "tiny": MultiPathConfig(
        lstm_size=8,
        mcg_size=8,
        road_size=8,
        encoder_hidden=(8,),
        aggregation_hidden=(16,),
        decoder_hidden=(16,),
        mcg_blocks=2,
        mcg_mlp_layers=2,
        max_other_agents=8,
        max_road_segments=64,
    ),
}


@dataclasses.dataclass(frozen=True)
class InputWidths:
    """Feature widths the network is built for. `ours` is what `featurize` makes; `womd` is MPA's
    WOMD feature set (13 / 11 / 24 / 27 columns, 11 history and 80 future steps), kept only to
    check the parameter count against MPA's."""

    state: int
    diff: int
    mcg: int
    road: int
    num_future: int

    @classmethod
    def ours(cls, config: MultiPathConfig) -> InputWidths:
        return cls(
            state=STATE_FEATURES,
            diff=DIFF_FEATURES,
            mcg=STATE_FEATURES + config.num_history,
            road=ROAD_FEATURES,
            num_future=config.num_future,
        )

    @classmethod
    def womd(cls) -> InputWidths:
        return cls(state=13, diff=11, mcg=24, road=27, num_future=80)


LOSSES = ("mixture", "winner_takes_all", "mixture_with_classifier")


def resolve_config(config: str | MultiPathConfig) -> MultiPathConfig:
    if isinstance(config, MultiPathConfig):
        cfg = config
    elif config in CONFIGS:
        cfg = CONFIGS[config]
    else:
        raise ValueError(
            f"unknown MultiPath++ config {config!r}; choose from {', '.join(CONFIGS)} "
            "or pass a MultiPathConfig"
        )
    if cfg.running_mean not in ("mpa", "mean"):
        raise ValueError(
            f"MultiPathConfig.running_mean={cfg.running_mean!r}; choose 'mpa' (MPA's prev + "
            "new / i) or 'mean' (the true running mean)"
        )
    if cfg.loss not in LOSSES:
        raise ValueError(f"MultiPathConfig.loss={cfg.loss!r}; choose from {', '.join(LOSSES)}")
    return cfg


# ----------------------------------------------------------------------------------------------
# Layers (NNX). Each works on arrays whose last axis is the feature axis.


def _torch_uniform(fan_in: int):
    """PyTorch's default init of linear weights and biases (and of LSTMs with fan_in = H)."""
    bound = 1.0 / math.sqrt(fan_in)

    def init(key, shape, dtype=jnp.float32):
        return jax.random.uniform(key, shape, dtype, -bound, bound)

    return init


def _linear(din: int, dout: int, rngs: nnx.Rngs) -> nnx.Linear:
    init = _torch_uniform(din)
    return nnx.Linear(din, dout, kernel_init=init, bias_init=init, rngs=rngs)


class MLP(nnx.Module):
    """Linear layers [w0 -> w1 -> ... -> wn] with ReLU between them, none after the last
    (MPA's `NormalMLP`; with widths (D,) * 4 it is the 3-layer MLP inside a CG block).
    `pre_activation` applies a ReLU to the input first."""

    def __init__(self, widths: Sequence[int], *, pre_activation: bool = False, rngs: nnx.Rngs):
        self.pre_activation = pre_activation
        self.num_layers = len(widths) - 1
        for i in range(self.num_layers):
            setattr(self, f"linear{i}", _linear(widths[i], widths[i + 1], rngs))

    def __call__(self, x):
        if self.pre_activation:
            x = jax.nn.relu(x)
        for i in range(self.num_layers):
            if i:
                x = jax.nn.relu(x)
            x = getattr(self, f"linear{i}")(x)
        return x


class LSTM(nnx.Module):
    """One-layer LSTM with PyTorch's gate layout (i, f, g, o), two bias vectors and zero initial
    state, run over every step (invalid steps are zero-filled inputs, as in MPA).

    x (..., T, F) -> the output at the last step (..., H).
    """

    def __init__(self, din: int, hidden: int, rngs: nnx.Rngs):
        init = _torch_uniform(hidden)
        self.hidden = hidden
        self.input = nnx.Linear(din, 4 * hidden, kernel_init=init, bias_init=init, rngs=rngs)
        self.recurrent = nnx.Linear(hidden, 4 * hidden, kernel_init=init, bias_init=init, rngs=rngs)

    def __call__(self, x):
        # The input projection of all steps is one matmul; only h @ W_hh stays in the loop.
        # Shape: (T, ..., 4H), time first for the scan.
        gates_in = jnp.moveaxis(self.input(x), -2, 0)
        w_hh = self.recurrent.kernel[...]
        b_hh = self.recurrent.bias[...]
        h0 = jnp.zeros(gates_in.shape[1:-1] + (self.hidden,), gates_in.dtype)

        def step(carry, g_in):
            h, c = carry
            i, f, g, o = jnp.split(g_in + h @ w_hh + b_hh, 4, axis=-1)
            c = jax.nn.sigmoid(f) * c + jax.nn.sigmoid(i) * jnp.tanh(g)
            h = jax.nn.sigmoid(o) * jnp.tanh(c)
            return (h, c), None

        (h, _), _ = jax.lax.scan(step, (h0, h0), gates_in)
        return h


def masked_max(x, mask, axis: int = -2):
    """Max of x over `axis` where mask is true; 0 where nothing is (torch_scatter's empty-segment
    value, where `jax.ops.segment_max` would give -inf). mask None takes every element."""
    if mask is None:
        return jnp.max(x, axis=axis)
    m = jnp.expand_dims(mask, -1)
    out = jnp.max(jnp.where(m, x, -jnp.inf), axis=axis)
    return jnp.where(jnp.any(m, axis=axis), out, 0.0)


class MCG(nnx.Module):
    """Multi-context gating: `blocks` context-gating blocks with MPA's running aggregation.

    Block i: s_i = MLP_s(s_bar) * MLP_c(c_bar) and c_i = max of s_i over the set, then
    s_bar += s_i / i and c_bar += c_i / i (running_mean="mpa"), starting from s_bar = s and
    c_bar = c. The first block's context MLP is the identity when `identity_first_context`.
    """

    def __init__(
        self,
        size: int,
        *,
        blocks: int,
        mlp_layers: int,
        identity_first_context: bool,
        running_mean: str,
        rngs: nnx.Rngs,
    ):
        self.blocks = blocks
        self.running_mean = running_mean
        self.identity_first_context = identity_first_context
        widths = (size,) * (mlp_layers + 1)
        for i in range(blocks):
            setattr(self, f"set_mlp{i}", MLP(widths, rngs=rngs))
            if i or not identity_first_context:
                setattr(self, f"context_mlp{i}", MLP(widths, rngs=rngs))

    def _update(self, mean, new, i):
        if self.running_mean == "mpa":
            return mean + new / i  # MPA's (prev * i + new) / i
        return (mean * i + new) / (i + 1)

    def __call__(self, s, c, mask=None, *, per_element: bool = False):
        """s (..., n, D) set; c (..., D) context shared by the set; mask (..., n) or None.

        per_element=False pools the context over the set in every block. per_element=True is
        MPA's treatment of agents and road segments: every element is a set of its own that
        starts from a copy of c, so its context is its own gated features.
        Returns (s_bar (..., n, D), c_bar (..., D), or (..., n, D) when per_element).
        """
        s_bar, c_bar = s, c[..., None, :] if per_element else c
        for i in range(self.blocks):
            context = c_bar
            if i or not self.identity_first_context:
                context = getattr(self, f"context_mlp{i}")(context)
            if not per_element:
                context = context[..., None, :]
            s_new = getattr(self, f"set_mlp{i}")(s_bar) * context
            c_new = s_new if per_element else masked_max(s_new, mask)
            s_bar = self._update(s_bar, s_new, i + 1)
            c_bar = self._update(c_bar, c_new, i + 1)
        return s_bar, c_bar


class HistoryEncoder(nnx.Module):
    """MPA's `HistoryEncoder`: [LSTM(state), LSTM(diff), MCG over the steps of MLP(mcg input)].

    state (..., Th, Fs), diff (..., Th-1, Fd), mcg (..., Th, Fm) -> (..., E). The MCG starts
    from a context of ones, and its pooling over the steps is unmasked, as in MPA.
    """

    def __init__(self, config: MultiPathConfig, widths: InputWidths, rngs: nnx.Rngs):
        cfg = config
        self.state_lstm = LSTM(widths.state, cfg.lstm_size, rngs)
        self.diff_lstm = LSTM(widths.diff, cfg.lstm_size, rngs)
        self.mcg_linear = MLP((widths.mcg, *cfg.encoder_hidden, cfg.mcg_size), rngs=rngs)
        self.mcg = MCG(
            cfg.mcg_size,
            blocks=cfg.mcg_blocks,
            mlp_layers=cfg.mcg_mlp_layers,
            identity_first_context=True,
            running_mean=cfg.running_mean,
            rngs=rngs,
        )

    def __call__(self, state, diff, mcg):
        steps = self.mcg_linear(mcg)
        ones = jnp.ones(steps.shape[:-2] + steps.shape[-1:], steps.dtype)
        _, pooled = self.mcg(steps, ones)
        return jnp.concatenate([self.state_lstm(state), self.diff_lstm(diff), pooled], -1)


@struct.dataclass
class Features:
    """Model inputs of one scene (see `featurize`).

    tv_state (Th, Fs), tv_diff (Th-1, Fd), tv_mcg (Th, Fm); other_state (O, Th, Fs),
    other_diff (O, Th-1, Fd), other_mcg (O, Th, Fm), other_mask (O,); road (S, Fr), road_mask (S,).
    """

    tv_state: jax.Array
    tv_diff: jax.Array
    tv_mcg: jax.Array
    other_state: jax.Array
    other_diff: jax.Array
    other_mcg: jax.Array
    other_mask: jax.Array
    road: jax.Array
    road_mask: jax.Array


@struct.dataclass
class Mixture:
    """The Gaussian mixture over the TV future, in normalised output space.

    logits (K,); mean (K, Tf, 2); a, b, c (K, Tf): the MacKay covariance parameters.
    """

    logits: jax.Array
    mean: jax.Array
    a: jax.Array
    b: jax.Array
    c: jax.Array
    # (K,) the scores the prediction's probabilities come from: the ranking head's, else logits.
    scores: jax.Array


class MultiPathPP(nnx.Module):
    """MPA's MultiPath++ (Single config): `Features` of one scene -> `Mixture`."""

    def __init__(self, config: MultiPathConfig, widths: InputWidths, *, rngs: nnx.Rngs):
        cfg = config
        e, r, dd = cfg.history_size, cfg.road_size, cfg.decoder_size
        self.config = cfg
        self.num_future = widths.num_future

        def mcg(size, identity_first_context=False):
            return MCG(
                size,
                blocks=cfg.mcg_blocks,
                mlp_layers=cfg.mcg_mlp_layers,
                identity_first_context=identity_first_context,
                running_mean=cfg.running_mean,
                rngs=rngs,
            )

        self.agent_history_encoder = HistoryEncoder(cfg, widths, rngs)
        self.interaction_history_encoder = HistoryEncoder(cfg, widths, rngs)
        self.history_mcg_encoder = mcg(e, identity_first_context=True)
        self.interaction_mcg_encoder = mcg(e)
        self.polyline_encoder = MLP((widths.road, *cfg.encoder_hidden, r), rngs=rngs)
        self.agent_and_interaction_linear = MLP(
            (2 * e, *cfg.aggregation_hidden, r), pre_activation=True, rngs=rngs
        )
        self.roadgraph_mcg_encoder = mcg(r)
        self.anchors = nnx.Param(_torch_uniform(dd)(rngs.params(), (cfg.num_modes, dd)))
        self.decoder_mcg = mcg(dd)
        self.decoder_mlp = MLP(
            (dd, *cfg.decoder_hidden, 5 * widths.num_future + 1), pre_activation=True, rngs=rngs
        )
        if cfg.ranking_head:
            self.ranking_head = MLP(
                (dd + 2 * widths.num_future, *cfg.decoder_hidden, 1),
                pre_activation=True,
                rngs=rngs,
            )

    def __call__(self, f: Features) -> Mixture:
        cfg = self.config
        per_element = cfg.per_element_context
        tv = self.agent_history_encoder(f.tv_state[None], f.tv_diff[None], f.tv_mcg[None])[0]
        others = self.interaction_history_encoder(f.other_state, f.other_diff, f.other_mcg)

        # The TV's own embedding: an MCG over a set of one, from a context of ones.
        _, target = self.history_mcg_encoder(tv[None], jnp.ones_like(tv))

        # Interactions: the others gated by the raw TV history embedding (not `target`), as
        # MPA does; then a max over the valid others (0 when there are none).
        _, inter = self.interaction_mcg_encoder(others, tv, f.other_mask, per_element=per_element)
        inter = self._pool(inter, f.other_mask, per_element)

        segments = self.polyline_encoder(f.road)
        road_context = self.agent_and_interaction_linear(jnp.concatenate([target, inter]))
        _, road = self.roadgraph_mcg_encoder(
            segments, road_context, f.road_mask, per_element=per_element
        )
        road = self._pool(road, f.road_mask, per_element)

        embedding = jnp.concatenate([target, inter, road])
        modes, _ = self.decoder_mcg(self.anchors[...], embedding)
        out = self.decoder_mlp(modes)
        tf = self.num_future
        a, b, c = out[:, 2 * tf : 3 * tf], out[:, 3 * tf : 4 * tf], out[:, 4 * tf : 5 * tf]
        if cfg.covariance_bound is not None:
            bound = cfg.covariance_bound
            a, b, c = (bound * jnp.tanh(x / bound) for x in (a, b, c))
        logits = out[:, 5 * tf]
        scores = logits
        if cfg.ranking_head:
            seen = jax.lax.stop_gradient(jnp.concatenate([modes, out[:, : 2 * tf]], -1))
            scores = self.ranking_head(seen)[:, 0]
        return Mixture(
            logits=logits,
            mean=out[:, : 2 * tf].reshape(-1, tf, 2),
            a=a,
            b=b,
            c=c,
            scores=scores,
        )

    @staticmethod
    def _pool(c_bar, mask, per_element: bool):
        if per_element:
            return masked_max(c_bar, mask)
        # The set-pooled context already summarises the set; an empty set gives 0 as MPA would.
        return jnp.where(jnp.any(mask), c_bar, 0.0)


# ----------------------------------------------------------------------------------------------
# Featurizer: pure JAX over one `Scene`, in whatever frame it is.


def _standardise(x, mean, std):
    """Standardise and clip the first len(mean) columns of x (..., F); the rest are flags and
    one-hots, which MPA leaves as they are (mean 0, std 1)."""
    mean = jnp.asarray(mean, x.dtype)
    std = jnp.asarray(std, x.dtype)
    n = mean.shape[0]
    head = jnp.clip((x[..., :n] - mean) / (std + _EPS), -_CLIP, _CLIP)
    return jnp.concatenate([head, x[..., n:]], -1)


def _agent_features(xy, heading, velocity, valid, agent_type, num_history: int):
    """Raw (unstandardised) per-agent features.

    xy (n, Th, 2), heading (n, Th), velocity (n, Th, 2), valid (n, Th) bool, agent_type (n,).
    Returns state (n, Th, Fs), diff (n, Th-1, Fd), their validities (n, Th), (n, Th-1).
    """
    v = valid.astype(xy.dtype)
    types = jax.nn.one_hot(agent_type, NUM_AGENT_TYPES, dtype=xy.dtype)  # -1 (padding) -> 0
    th = xy.shape[-2]
    if th != num_history:
        raise ValueError(
            f"scene has {th} history steps but MultiPathConfig.num_history={num_history}; "
            "set num_history to the scene's history length"
        )
    speed = jnp.sqrt(jnp.sum(velocity**2, -1))
    state = jnp.concatenate(
        [
            xy,
            heading[..., None],
            speed[..., None],
            v[..., None],
            jnp.broadcast_to(types[:, None], xy.shape[:-1] + (NUM_AGENT_TYPES,)),
        ],
        -1,
    )
    state = state * v[..., None]
    v_diff = v[:, 1:] * v[:, :-1]
    diff = jnp.concatenate(
        [
            xy[:, 1:] - xy[:, :-1],
            wrap_angle(heading[:, 1:] - heading[:, :-1])[..., None],
            (speed[:, 1:] - speed[:, :-1])[..., None],
            v_diff[..., None],
            jnp.broadcast_to(types[:, None], v_diff.shape + (NUM_AGENT_TYPES,)),
        ],
        -1,
    )
    diff = diff * v_diff[..., None]
    return state, diff, v, v_diff


def _road_features(lane_xy, lane_point_mask, lane_mask, lane_orientation):
    """Raw per-segment features of every consecutive point pair of every lane piece.

    lane_xy (L, Pl, 2), lane_point_mask (L, Pl), lane_mask (L,), lane_orientation (L, Pl).
    Returns features (L * (Pl-1), 8), mask (L * (Pl-1),), distance to the origin (same shape).
    """
    start, end = lane_xy[:, :-1], lane_xy[:, 1:]
    mask = lane_point_mask[:, :-1] & lane_point_mask[:, 1:] & lane_mask[:, None]
    seg = end - start
    length = jnp.sqrt(jnp.sum(seg**2, -1))
    safe_length = jnp.where(length > 1e-6, length, 1.0)
    # p: the point of the segment closest to the frame origin (the TV, or its projection).
    lam = jnp.clip(-jnp.sum(start * seg, -1) / safe_length**2, 0.0, 1.0)
    p = start + lam[..., None] * seg
    dist = jnp.sqrt(jnp.sum(p**2, -1))
    feats = jnp.concatenate(
        [
            dist[..., None],
            p / jnp.where(dist > 1e-6, dist, 1.0)[..., None],
            seg / safe_length[..., None],
            length[..., None],
            jnp.sqrt(jnp.sum((end - p) ** 2, -1))[..., None],
            lane_orientation[:, :-1, None],
        ],
        -1,
    )
    feats = jnp.where(mask[..., None], feats, 0.0)
    return feats.reshape(-1, ROAD_FEATURES), mask.reshape(-1), dist.reshape(-1)


def _raw_features(scene: Scene, config: MultiPathConfig, valid):
    """Unstandardised inputs: (tv (state, diff, v, v_diff), others (..., mask), road (...))."""
    xy, heading, vel, types = (
        scene.agent_xy,
        scene.agent_heading,
        scene.agent_velocity,
        scene.agent_type,
    )
    state, diff, v, v_diff = _agent_features(xy, heading, vel, valid, types, config.num_history)
    num_others = xy.shape[0] - 1
    if config.max_other_agents is not None:
        # Agents are stored nearest first (`build_scene`), an order that no frame changes.
        num_others = min(num_others, config.max_other_agents)
    sel = slice(1, 1 + num_others)
    other_mask = scene.agent_mask[sel] & jnp.any(valid[sel], -1)
    road, road_mask, dist = _road_features(
        scene.lane_xy, scene.lane_point_mask, scene.lane_mask, scene.lane_orientation
    )
    if config.max_road_segments is not None and config.max_road_segments < road.shape[0]:
        # The segments nearest to the frame origin (MPA keeps everything within 150 m).
        _, keep = jax.lax.top_k(-jnp.where(road_mask, dist, jnp.inf), config.max_road_segments)
        road, road_mask = road[keep], road_mask[keep]
    tv = (state[0], diff[0], v[0], v_diff[0])
    others = (state[sel], diff[sel], v[sel], v_diff[sel], other_mask)
    return tv, others, (road, road_mask)


def featurize(scene: Scene, config: MultiPathConfig, rng: jax.Array | None = None) -> Features:
    """Model inputs of one scene (see the module docstring for the columns).

    rng: when given and `history_mask_prob` > 0, drops each history validity flag with that
    probability before the features are built (MPA's training augmentation).
    """
    cfg = config
    valid = scene.agent_valid & scene.agent_mask[:, None]
    if rng is not None and cfg.history_mask_prob > 0:
        valid = valid & jax.random.bernoulli(rng, 1.0 - cfg.history_mask_prob, valid.shape)
    tv, others, (road, road_mask) = _raw_features(scene, cfg, valid)
    st = cfg.stats
    time = jnp.eye(cfg.num_history, dtype=road.dtype)

    def agent(state, diff, v, v_diff, state_mean, state_std, diff_mean, diff_std):
        mcg = jnp.concatenate([state, jnp.broadcast_to(time, state.shape[:-2] + time.shape)], -1)
        if cfg.normalise_inputs:
            state = _standardise(state, state_mean, state_std) * v[..., None]
            diff = _standardise(diff, diff_mean, diff_std) * v_diff[..., None]
            mcg = _standardise(mcg, state_mean, state_std)
        if cfg.remask_mcg_input:
            mcg = mcg * v[..., None]
        return state, diff, mcg

    tv_state, tv_diff, tv_mcg = agent(
        *tv, st.tv_state_mean, st.tv_state_std, st.tv_diff_mean, st.tv_diff_std
    )
    o_state, o_diff, o_mcg = agent(
        *others[:4], st.other_state_mean, st.other_state_std, st.other_diff_mean, st.other_diff_std
    )
    if cfg.normalise_inputs:
        road = _standardise(road, st.road_mean, st.road_std) * road_mask[:, None]
    return Features(
        tv_state=tv_state,
        tv_diff=tv_diff,
        tv_mcg=tv_mcg,
        other_state=o_state,
        other_diff=o_diff,
        other_mcg=o_mcg,
        other_mask=others[4],
        road=road,
        road_mask=road_mask,
    )


def measure_feature_stats(scenes: Scene, config: MultiPathConfig) -> FeatureStats:
    """Means and standard deviations of the continuous input columns over the valid entries of
    a batch of scenes (leading axis B), rounded to two significant digits, to replace the
    defaults on another dataset."""
    valid = scenes.agent_valid & scenes.agent_mask[..., None]
    tv, others, (road, road_mask) = jax.vmap(lambda s, v: _raw_features(s, config, v))(
        scenes, valid
    )

    def stats(x, mask, n):
        x = np.asarray(x)[np.asarray(mask, bool)][:, :n].astype(np.float64)
        mean, std = x.mean(0), x.std(0)
        return tuple(float(f"{m:.2g}") for m in mean), tuple(float(f"{s:.2g}") for s in std)

    fields = {}
    for name, (state, diff, v, v_diff) in (("tv", tv), ("other", others[:4])):
        fields[f"{name}_state_mean"], fields[f"{name}_state_std"] = stats(state, v > 0, 4)
        fields[f"{name}_diff_mean"], fields[f"{name}_diff_std"] = stats(diff, v_diff > 0, 4)
    fields["road_mean"], fields["road_std"] = stats(road, road_mask, ROAD_FEATURES)
    return FeatureStats(**fields)


# ----------------------------------------------------------------------------------------------
# The mixture and its likelihood.


def covariance(a, b, c):
    """(..., 2, 2) MacKay covariance e^c [[e^a cosh b, sinh b], [sinh b, e^-a cosh b]]."""
    ch, sh = jnp.cosh(b), jnp.sinh(b)
    row0 = jnp.stack([jnp.exp(a) * ch, sh], -1)
    row1 = jnp.stack([sh, jnp.exp(-a) * ch], -1)
    return jnp.exp(c)[..., None, None] * jnp.stack([row0, row1], -2)


def mixture_nll(mixture: Mixture, target, valid):
    """Full-mixture negative log-likelihood of one trajectory, in the mixture's space.

    target (Tf, 2), valid (Tf,). -logsumexp_k [log_softmax(logits)_k - sum_t valid_t (q_kt / 2
    + c_kt)] with the closed forms det Sigma = e^(2c) and q = dx^T Sigma^-1 dx, Sigma^-1 =
    e^-c [[e^-a cosh b, -sinh b], [-sinh b, e^a cosh b]]; the constant log 2 pi per step is
    omitted (as in MPA).
    """
    log_lik = jax.nn.log_softmax(mixture.logits) + _mode_log_likelihoods(mixture, target, valid)
    return -jax.nn.logsumexp(log_lik)


def _mode_log_likelihoods(m: Mixture, target, valid):
    """(K,) log-likelihood of the trajectory under each mode's Gaussians (no log 2 pi)."""
    d = target[None] - m.mean  # (K, Tf, 2)
    dx, dy = d[..., 0], d[..., 1]
    ch, sh = jnp.cosh(m.b), jnp.sinh(m.b)
    quad = jnp.exp(-m.c) * (
        jnp.exp(-m.a) * ch * dx**2 - 2 * sh * dx * dy + jnp.exp(m.a) * ch * dy**2
    )
    step = 0.5 * quad + m.c
    return -jnp.sum(jnp.where(valid[None], step, 0.0), -1)


def mixture_with_classifier_loss(mixture: Mixture, target, valid, endpoint_winner):
    """The mixture NLL with the weights held constant, plus the cross-entropy of the logits
    towards mode `endpoint_winner`: gradients reach the Gaussians only through the first term
    and the logits only through the second."""
    held = mixture.replace(logits=jax.lax.stop_gradient(mixture.logits))
    regression = mixture_nll(held, target, valid)
    return regression - jax.nn.log_softmax(mixture.logits)[endpoint_winner]


def winner_takes_all_nll(mixture: Mixture, target, valid, winner):
    """The NLL of mode `winner` alone plus the cross-entropy of the logits towards it."""
    log_p = jax.nn.log_softmax(mixture.logits)
    return -(log_p[winner] + _mode_log_likelihoods(mixture, target, valid)[winner])


# ----------------------------------------------------------------------------------------------
# The functional `Model`.


def init_params(key: jax.Array, shapes) -> dict:
    """PyTorch's default initialisation of a parameter pytree of `shapes` (`abstract_params`):
    U(+-1/sqrt(fan_in)) for the weight and bias of each linear layer, U(+-1/sqrt(H)) for the
    LSTMs, U(+-1/sqrt(Dd)) for the anchors.

    The same distribution as the NNX constructors draw, but from one uniform draw sliced per
    leaf: XLA compiles every random call separately, and ~150 of them made `init` take 10-20 s
    on a CPU.
    """

    def bound(path, leaf):
        names = [p.key for p in path]
        if names[-1] == "anchors":
            return 1.0 / math.sqrt(leaf.shape[-1])
        parent = shapes
        for name in names[:-2]:
            parent = parent[name]
        if set(parent) == {"input", "recurrent"}:  # an LSTM: both matrices use 1/sqrt(H)
            return 1.0 / math.sqrt(parent["recurrent"]["kernel"].shape[0])
        return 1.0 / math.sqrt(parent[names[-2]]["kernel"].shape[0])

    bounds = jax.tree_util.tree_map_with_path(bound, shapes)
    leaves, treedef = jax.tree.flatten(shapes)
    sizes = [int(np.prod(x.shape)) for x in leaves]
    unit = jax.random.uniform(key, (sum(sizes),), jnp.float32, -1.0, 1.0)
    parts = jnp.split(unit, np.cumsum(sizes)[:-1])
    values = [
        p.reshape(x.shape) * b
        for p, x, b in zip(parts, leaves, jax.tree.leaves(bounds), strict=True)
    ]
    return jax.tree.unflatten(treedef, values)


def abstract_params(config: str | MultiPathConfig, widths: InputWidths | None = None):
    """Shapes of the parameter pytree, without allocating it (for counts and checkpoints)."""
    cfg = resolve_config(config)
    widths = InputWidths.ours(cfg) if widths is None else widths
    return functional(lambda rngs: MultiPathPP(cfg, widths, rngs=rngs)).shapes()


def multipath_model(
    config: str | MultiPathConfig = "small", scene_config: SceneConfig = SceneConfig()
) -> Model:
    """MultiPath++ as a `Model` of pure functions over one scene.

    params is the plain nested dict of the NNX module's parameters (`nnx.to_pure_dict`);
    `apply` rebuilds the module with `nnx.merge`. The prediction holds K = num_modes means
    (K, Tf, 2) in the scene's frame and the mixture weights; `loss` is the mixture NLL of the
    TV's future in normalised output space (diagnostics: nll, min_ade_m).
    """
    cfg = resolve_config(config)
    widths = InputWidths.ours(cfg)
    bridge = functional(lambda rngs: MultiPathPP(cfg, widths, rngs=rngs))
    out_mean = jnp.asarray(cfg.output_mean_m, jnp.float32)
    out_scale = cfg.output_scale_m

    def check(scene: Scene):
        lanes, points = scene.lane_xy.shape[-3:-1]
        if scene.agent_xy.ndim != 3 or lanes != scene_config.max_lanes:
            raise ValueError(
                f"multipath: expected one scene of SceneConfig(max_lanes={scene_config.max_lanes}"
                f") with agent_xy (A, Th, 2); got agent_xy {scene.agent_xy.shape} and lane_xy "
                f"{scene.lane_xy.shape} (vmap over batches, or pass the scene's SceneConfig)"
            )
        if points != scene_config.lane_points:
            raise ValueError(
                f"multipath: lane_xy has {points} points per lane, SceneConfig.lane_points="
                f"{scene_config.lane_points}"
            )

    def mixture(params, scene: Scene, rng=None) -> Mixture:
        check(scene)
        return bridge.bind(params)(featurize(scene, cfg, rng))

    def init(rng, scene: Scene, graph=None):
        del graph
        check(scene)
        # PyTorch's initialisation from the shapes, not NNX's per-layer random calls.
        return init_params(rng, bridge.shapes())

    def apply(params, scene: Scene, graph=None) -> Prediction:
        del graph
        m = mixture(params, scene)
        k = m.logits.shape[0]
        return Prediction(
            trajectories=m.mean * out_scale + out_mean,
            probabilities=jax.nn.softmax(m.scores),
            mode_mask=jnp.ones((k,), bool),
        )

    def loss(params, scene: Scene, graph=None, rng=None):
        del graph
        m = mixture(params, scene, rng)
        target = scene.future_xy[0]
        valid = scene.future_valid[0]
        ade, fde, _ = mode_errors(m.mean * out_scale + out_mean, target, valid)
        endpoint_winner = jnp.argmin(jax.lax.stop_gradient(fde))
        normalised = (target - out_mean) / out_scale
        nll = mixture_nll(m, normalised, valid)
        aux = {"nll": nll, "min_ade_m": jnp.min(ade)}
        if cfg.loss == "mixture":
            total = nll
        elif cfg.loss == "mixture_with_classifier":
            total = mixture_with_classifier_loss(m, normalised, valid, endpoint_winner)
            aux["min_fde_m"] = jnp.min(fde)
        else:
            winner = jnp.argmin(jax.lax.stop_gradient(ade))
            total = aux["wta_nll"] = winner_takes_all_nll(m, normalised, valid, winner)
        if cfg.ranking_head:
            aux["ranking_ce"] = -jax.nn.log_softmax(m.scores)[endpoint_winner]
            total = total + aux["ranking_ce"]
        return total, aux

    return Model(
        name="multipath", init=init, apply=apply, loss=loss, graph_fn=no_graph, config=cfg,
        # Only the full-mixture NLL trains the weights as a density's; the other losses and the
        # ranking head classify the mode closest to the ground truth.
        scores_nearest_mode=cfg.loss != "mixture" or cfg.ranking_head,
    )  # fmt: skip


__all__ = [
    "CONFIGS",
    "FeatureStats",
    "Features",
    "InputWidths",
    "MCG",
    "Mixture",
    "MultiPathConfig",
    "MultiPathPP",
    "abstract_params",
    "covariance",
    "featurize",
    "init_params",
    "measure_feature_stats",
    "mixture_nll",
    "mixture_with_classifier_loss",
    "multipath_model",
    "resolve_config",
    "winner_takes_all_nll",
]
