"""Wrap your own motion predictor with sdwrap: train it in the frame of C*, evaluate it wrapped.

    python examples/wrap_your_model.py [--data=sumo:] [--train_seconds=60] [--max_scenes=200]

The predictor below is an ordinary few-layer MLP written for ONE scene in whatever frame it is
handed. It knows nothing about Frenet frames, and this file only uses `import sdwrap` (plus the
`data` function, which reads the preprocessed scenes). The recipe:

1. Train in the frame of C*: each training scene is moved into the Frenet frame of the centreline
   closest to its ground truth (`training_centreline`, `frame_of_training_centreline`), and the
   loss is the model's usual loss on `scene.future_xy[0]` there.
2. Predict with the wrapper: `wrap_predict` runs the model once per centreline the TV could follow
   and maps the trajectories back to Cartesian. `greedy_sampling` reduces the N * K candidates to
   6 modes. Without a lane scorer its p(C) is uniform, so the row is labelled "uniform prior".
3. Score on original and perturbed scenes, as `sdwrap.benchmark` does: displacement against the
   perturbed scene's pseudo ground truth, with the centrelines searched again on the perturbed
   map, and off-road after `unshear` against the ORIGINAL drivable area. The benchmark takes the
   worst of all 18 powers per scene; here a few powers are averaged, to keep it quick.

The first run generates the embedded SUMO data, which takes about 20 minutes for the train split.
"""

import math
import time

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax
from absl import app, flags

import sdwrap

FLAGS = flags.FLAGS
flags.DEFINE_string("data", "sumo:", "SOURCE:PATH; sumo: is the embedded data (made on first use)")
flags.DEFINE_string("train_shards", "", "a shard directory to train on instead of --data's")
flags.DEFINE_string("val_shards", "", "a shard directory to evaluate on instead of --data's")
flags.DEFINE_float("train_seconds", 60.0, "training time after the first (compiling) step")
flags.DEFINE_integer("steps", 100_000, "at most this many training steps")
flags.DEFINE_integer("batch_size", 32, "training scenes per step")
flags.DEFINE_integer("max_scenes", 200, "validation scenes to score")
flags.DEFINE_integer("hidden", 128, "width of the MLP's hidden layers")
flags.DEFINE_list("powers", ["-5", "5"], "signed attack powers (1..9 in size) to average over")

K = 6  # modes per prediction (per centreline, once wrapped)
SCALE_M = 10.0  # coordinates enter and leave the MLP in units of 10 m, so it sees O(1) numbers
NEAREST_LANES = 8  # lane pieces the MLP reads, nearest to the TV first
MODEL_ROW = "MLP-SD, GS (uniform prior)"


def data(data: str, split: str, max_scenarios: int, directory: str = ""):
    """Data: the preprocessed scenes of one split of `data` (built and cached on first use), or
    of an already-built shard `directory`. This is the one place outside `import sdwrap`.
    Record i's `.example` holds a `Scene` and its `Centrelines`, found when it was built."""
    from sdwrap.data.shards import ShardReader
    from sdwrap.training.data import prepared_shards

    return ShardReader(directory or prepared_shards(data, split, max_scenarios=max_scenarios))


def load(reader, indices):
    """(scenes, centrelines) of some records, stacked along a leading batch axis B."""
    examples = [reader[int(i)].example for i in indices]
    return jax.tree.map(lambda *x: np.stack(x), *[(e.scene, e.centrelines) for e in examples])


# --- The model: nothing here knows about centrelines or frames. ---------------------------------


class MLP(nn.Module):
    hidden: int
    num_future: int

    @nn.compact
    def __call__(self, x):
        for _ in range(3):
            x = nn.relu(nn.Dense(self.hidden)(x))
        out = nn.Dense(K * (self.num_future * 2 + 1))(x)
        offsets = out[:-K].reshape(K, self.num_future, 2)
        return offsets, out[-K:]  # (K, Tf, 2) in units of SCALE_M, (K,) mode logits


def features(scene: sdwrap.Scene) -> jax.Array:
    """One scene -> a flat vector: the TV's history and current velocity, and the points of the
    lane pieces nearest to it. Padding is zeroed and its masks are inputs too. In the frame of
    a centreline the TV history is (s, d) and the lanes around it are nearly straight, which is
    what makes so simple a model work; the same code reads a Cartesian scene."""
    valid = scene.agent_valid[0]
    history = jnp.where(valid[:, None], scene.agent_xy[0], 0.0)
    distance = jnp.linalg.norm(scene.lane_xy - scene.agent_xy[0, -1], axis=-1)
    distance = jnp.where(scene.lane_point_mask, distance, jnp.inf).min(-1)  # (L,)
    _, nearest = jax.lax.top_k(-distance, NEAREST_LANES)
    lane_mask = scene.lane_point_mask[nearest]
    lanes = jnp.where(lane_mask[..., None], scene.lane_xy[nearest], 0.0)
    parts = [history / SCALE_M, valid, scene.agent_velocity[0, -1] / SCALE_M, lanes / SCALE_M]
    return jnp.concatenate([jnp.ravel(p).astype(jnp.float32) for p in parts + [lane_mask]])


def outputs(model: MLP, params, scene: sdwrap.Scene):
    """(K, Tf, 2) trajectories in the scene's frame and (K,) logits."""
    offsets, logits = model.apply(params, features(scene))
    # Offsets from the current position: the MLP only has to learn the motion.
    return scene.agent_xy[0, -1] + SCALE_M * offsets, logits


def predict(model: MLP, params, scene: sdwrap.Scene) -> sdwrap.Prediction:
    """The model protocol: one scene in, K trajectories with probabilities out."""
    trajectories, logits = outputs(model, params, scene)
    return sdwrap.Prediction(trajectories, jax.nn.softmax(logits), jnp.ones(K, bool))


def loss(model: MLP, params, scene: sdwrap.Scene) -> jax.Array:
    """Winner-takes-all: Huber error of the mode closest to the TV's future, plus the
    cross-entropy that teaches the logits to pick that mode."""
    trajectories, logits = outputs(model, params, scene)
    gt, valid = scene.future_xy[0], scene.future_valid[0]
    error = optax.huber_loss(trajectories, gt).sum(-1)  # (K, Tf)
    per_mode = jnp.sum(error * valid, -1) / jnp.maximum(valid.sum(), 1)
    best = jnp.argmin(per_mode)
    return jnp.where(valid.any(), per_mode[best] - jax.nn.log_softmax(logits)[best], 0.0)


# --- Training in the frame of C*. ----------------------------------------------------------------


def frame_of_c_star(scene: sdwrap.Scene, lines: sdwrap.Centrelines) -> sdwrap.Scene:
    """The scene, ground truth included, in the Frenet frame of C*: the centreline closest to
    the TV's future, so the model learns to predict along (and relative to) a lane."""
    index = sdwrap.training_centreline(lines, scene.future_xy[0], scene.future_valid[0])
    return sdwrap.frame_of_training_centreline(scene, lines.xy, lines.point_mask, index)


def make_train_step(model: MLP, optimiser):
    def batch_loss(params, scenes):
        return jnp.mean(jax.vmap(lambda s: loss(model, params, s))(scenes))

    @jax.jit
    def step(params, opt_state, scenes, lines):
        frenet = jax.vmap(frame_of_c_star)(scenes, lines)  # no parameters: outside the gradient
        value, grads = jax.value_and_grad(batch_loss)(params, frenet)
        updates, opt_state = optimiser.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state, value

    return step


# --- Evaluation: CA as it is, the MLP through the wrapper. ---------------------------------------


def make_predict_all(model: MLP):
    """Jitted (params, scene, its centrelines) -> {row: Prediction} in the scene's Cartesian
    frame. One compilation serves original and perturbed scenes alike."""

    def wrapped(params, scene, lines):
        candidates = sdwrap.wrap_predict(
            lambda s: predict(model, params, s), scene, lines.xy, lines.point_mask, lines.mask
        )
        return sdwrap.greedy_sampling(candidates, None)  # None: p(C) uniform, no lane scorer

    @jax.jit
    def predict_all(params, scene, lines):
        return {"CA": sdwrap.constant_acceleration(scene), MODEL_ROW: wrapped(params, scene, lines)}

    return predict_all


score = jax.jit(sdwrap.prediction_metrics)
# Scene-attack's protocol: displacement against the perturbed scene's pseudo ground truth,
# off-road after the inverse shear on the ORIGINAL map. The attack and power are traced, so one
# compilation serves them all.
score_perturbed = jax.jit(sdwrap.perturbed_metrics)


def evaluate(predict_all, params, val_reader, max_scenes, powers) -> dict:
    """{row: {setting: summary}} on the first `max_scenes` validation scenes; each attack's
    numbers are the mean over `powers`."""
    per_setting: dict[str, list] = {"original": []}
    for i in range(min(max_scenes, len(val_reader))):
        example = val_reader[i].example
        scene = example.scene
        preds = predict_all(params, scene, example.centrelines)
        per_setting["original"].append({row: score(p, scene) for row, p in preds.items()})
        for attack in sdwrap.ATTACKS:
            for power in powers:
                bent, _ = sdwrap.perturb_scene(scene, attack, power)
                lines = sdwrap.find_centrelines(jax.device_get(bent))  # searched on the bent map
                at = np.int32(sdwrap.attack_index(attack)), np.float32(power)
                edges = scene.drivable_edges, scene.drivable_edge_mask  # the original map
                per_setting.setdefault(attack, []).append(
                    {row: score_perturbed(p, bent, *at, *edges)
                     for row, p in predict_all(params, bent, lines).items()}
                )  # fmt: skip
    rows = per_setting["original"][0]
    return {
        row: {
            setting: sdwrap.summarise([m[row] for m in ms]) for setting, ms in per_setting.items()
        }
        for row in rows
    }


def run(train_reader, val_reader, *, steps, batch_size, max_scenes, hidden, seed=0,
        train_seconds=None, powers=(-5, 5)) -> dict:  # fmt: skip
    """Train on `train_reader`, score on the first `max_scenes` of `val_reader`.

    Returns {"losses": per-step training losses, "results": {row: {setting: summary}} with the
    `sdwrap.summarise` numbers of each row on the original scenes and on each attack,
    "predict": the trained model, scene -> `Prediction` (to wrap), "predict_all": (scene, its
    centrelines) -> {row: Prediction}, jitted, as scored}.
    """
    first = train_reader[0].example.scene
    model = MLP(hidden, num_future=first.future_xy.shape[-2])
    params = model.init(jax.random.key(seed), features(first))
    optimiser = optax.chain(optax.clip_by_global_norm(1.0), optax.adam(1e-3))
    opt_state = optimiser.init(params)
    train_step = make_train_step(model, optimiser)

    rng = np.random.default_rng(seed)
    budget = math.inf if train_seconds is None else train_seconds
    losses, start = [], None
    while len(losses) < steps and (start is None or time.time() - start < budget):
        # Random records (with replacement): the reader reads and decodes them in about a ms.
        scenes, lines = load(train_reader, rng.integers(len(train_reader), size=batch_size))
        params, opt_state, value = train_step(params, opt_state, scenes, lines)
        losses.append(float(value))
        start = start or time.time()  # the clock starts after the compiling first step
        if len(losses) % 100 == 0:
            print(f"step {len(losses)}: loss {np.mean(losses[-100:]):.3f}", flush=True)

    predict_all = make_predict_all(model)
    return {
        "losses": losses,
        "results": evaluate(predict_all, params, val_reader, max_scenes, powers),
        "predict": lambda scene: predict(model, params, scene),
        "predict_all": lambda scene, lines: predict_all(params, scene, lines),
    }


def table(results: dict) -> str:
    """A markdown table: one row per model, minADE / minFDE [m] / ORP [%] per setting."""
    settings = list(next(iter(results.values())))
    lines = ["| model | " + " | ".join(settings) + " |", "|---" * (len(settings) + 1) + "|"]
    for row, by_setting in results.items():
        cells = [
            f"{s['min_ade_m']:.2f} / {s['min_fde_m']:.2f} / {s['orp_pct']:.1f}"
            for s in by_setting.values()
        ]
        lines.append(f"| {row} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv):
    del argv
    train = data(FLAGS.data, "train", 0, FLAGS.train_shards)
    val = data(FLAGS.data, "val", FLAGS.max_scenes, FLAGS.val_shards)
    out = run(
        train, val, steps=FLAGS.steps, batch_size=FLAGS.batch_size, max_scenes=FLAGS.max_scenes,
        hidden=FLAGS.hidden, train_seconds=FLAGS.train_seconds,
        powers=[int(p) for p in FLAGS.powers],
    )  # fmt: skip
    print(f"trained {len(out['losses'])} steps, loss {out['losses'][0]:.2f} -> "
          f"{np.mean(out['losses'][-10:]):.2f}")  # fmt: skip
    print("minADE / minFDE [m] / ORP [%]; attacks: the mean over powers", FLAGS.powers)
    print(table(out["results"]))


if __name__ == "__main__":
    app.run(main)
