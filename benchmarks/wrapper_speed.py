"""Per-scene latency of wrapped inference: N centrelines in one vmapped call against a loop.

    python benchmarks/wrapper_speed.py [--models=ca_sd,lanegcn_sd,mpp_sd] [--repeats=20]

For every model and N in {1, 2, 4, 6, 8}, on one real scene of the embedded SUMO val split
(its centrelines repeated to make up N, since latency does not depend on which lines they are):
  vmapped   one jitted call: Frenet transform of the scene into all N frames, the model, the
            back-projection and greedy-sampling aggregation (GS, K-hat = 6);
  loop      the same per centreline: one jitted call per frame from Python, then the same jitted
            aggregation over the stacked candidates;
  model     the model alone on N scenes already in their frames (one vmapped call);
  overhead  transform + back-projection + aggregation, i.e. vmapped minus model, as a share of
            the model's own time.
Times are medians over `--repeats` calls after a warm-up (compilation excluded), on this
machine's CPU. The learned models run with freshly initialised parameters of their `small`
config: latency does not depend on the weights. Target: vmapped at least 3x faster than the loop
at N = 6.
"""

from __future__ import annotations

import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np
from absl import app, flags

from sdwrap import aggregate, console, frenet, huge_pages, xla_cpu
from sdwrap.data.shards import ShardReader
from sdwrap.frenet import usable_centrelines
from sdwrap.models.constant_acceleration import ALONG_CENTRELINE, constant_acceleration
from sdwrap.scene import to_device
from sdwrap.training.data import prepared_shards
from sdwrap.wrapper import Candidates, predict_in_frame, wrap_predict

FLAGS = flags.FLAGS
flags.DEFINE_list("models", ["ca_sd", "lanegcn_sd", "mpp_sd"], "wrapped models to time")
flags.DEFINE_list("centrelines", ["1", "2", "4", "6", "8"], "values of N")
flags.DEFINE_integer("repeats", 20, "timed calls per measurement (median)")
flags.DEFINE_integer("scene_index", 0, "which val scene with at least one centreline")


def _median_seconds(fn, repeats: int) -> float:
    jax.block_until_ready(fn())
    times = []
    for _ in range(repeats):
        began = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - began)
    return statistics.median(times)


def _scene_and_lines(index: int):
    """A SUMO val scene whose centreline search found real lanes (not the fallback)."""
    seen = 0
    # The records hold build_scene and find_centrelines of every scene (default configs).
    for record in ShardReader(prepared_shards("sumo:", "val", workers=1)):
        scene, lines = record.example.scene, record.example.centrelines
        if lines.is_fallback:
            continue
        if seen == index:
            return scene, lines
        seen += 1
    raise ValueError("no usable val scene")


def _learned(name: str, scene):
    """(predict(scene) -> Prediction) of a learned model's small config with fresh params."""
    if name.startswith("lanegcn"):
        from sdwrap.models.lanegcn import lanegcn_model

        model = lanegcn_model("small")
    else:
        from sdwrap.models.multipath import multipath_model

        model = multipath_model("small")
    graph = model.graph_fn(jax.tree.map(np.asarray, scene))
    graph = None if graph is None else jax.tree.map(jnp.asarray, graph)
    params = model.init(jax.random.key(0), scene, graph)
    return lambda s: model.apply(params, s, graph)


def _predictor(name: str, scene):
    if name == "ca_sd":
        return lambda scene: constant_acceleration(scene, ALONG_CENTRELINE)
    return _learned(name, scene)


def _lines_of_size(lines, n: int):
    """N centrelines: the scene's valid ones, repeated as needed, all valid."""
    valid = np.flatnonzero(np.asarray(lines.mask))
    pick = valid[np.arange(n) % len(valid)]
    return (
        jnp.asarray(lines.xy[pick]),
        jnp.asarray(lines.point_mask[pick]),
        jnp.ones(n, bool),
    )


def measure(predict, scene, lines, n: int, repeats: int) -> dict[str, float]:
    xy, point_mask, mask = _lines_of_size(lines, n)

    @jax.jit
    def vmapped(scene, xy, point_mask, mask):
        return aggregate.greedy_sampling(wrap_predict(predict, scene, xy, point_mask, mask), None)

    one_frame = jax.jit(lambda scene, line, m: predict_in_frame(predict, scene, line, m))

    @jax.jit
    def aggregate_stacked(trajectories, probabilities, mode_mask, valid):
        return aggregate.greedy_sampling(
            Candidates(trajectories, probabilities, mode_mask & valid[:, None], valid), None
        )

    def loop():
        preds = [one_frame(scene, xy[i], point_mask[i]) for i in range(n)]
        return aggregate_stacked(
            jnp.stack([p.trajectories for p in preds]),
            jnp.stack([p.probabilities for p in preds]),
            jnp.stack([p.mode_mask for p in preds]),
            mask,
        )

    usable_xy, usable_mask, _ = usable_centrelines(xy, point_mask, mask)
    local = jax.jit(jax.vmap(lambda a, m: frenet.scene_to_frenet(scene, a, m)))(
        usable_xy, usable_mask
    )
    model_only = jax.jit(jax.vmap(predict))
    result = {
        "vmapped": _median_seconds(lambda: vmapped(scene, xy, point_mask, mask), repeats),
        "loop": _median_seconds(loop, repeats),
        "model": _median_seconds(lambda: model_only(local), repeats),
    }
    result["overhead"] = max(result["vmapped"] - result["model"], 0.0)
    return result


def main(argv):
    del argv
    scene_np, lines = _scene_and_lines(FLAGS.scene_index)
    scene = to_device(scene_np)
    print(
        f"scene {FLAGS.scene_index} of the SUMO val split, {int(np.sum(lines.mask))} centreline(s) "
        f"found; {jax.device_count()} {jax.default_backend()} device(s), median of "
        f"{FLAGS.repeats} calls\n"
    )
    print("| model | N | vmapped [ms] | loop [ms] | loop / vmapped | model alone [ms] | "
          "transform + aggregation [ms] | overhead / model |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|")
    for name in FLAGS.models:
        predict = _predictor(name, scene)
        for n in (int(v) for v in FLAGS.centrelines):
            r = measure(predict, scene, lines, n, FLAGS.repeats)
            ms = {k: 1e3 * v for k, v in r.items()}
            print(
                f"| {name} | {n} | {ms['vmapped']:.2f} | {ms['loop']:.2f} | "
                f"{r['loop'] / r['vmapped']:.1f}x | {ms['model']:.2f} | {ms['overhead']:.2f} | "
                f"{r['overhead'] / max(r['model'], 1e-12):.0%} |",
                flush=True,
            )


if __name__ == "__main__":
    huge_pages.reexec()
    xla_cpu.configure()
    console.quiet_libraries()
    app.run(main)
