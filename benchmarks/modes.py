"""Which modes of each row win, and whether its probabilities rank them.

    python benchmarks/modes.py [--models=mpp,mpp_sd,...] [--max_scenes=500] [--skip_scenes=0]
        [--data=sumo:]
        [--config=reproduce|small]

For every row, on `--max_scenes` scenes of the split (see the flag), two views:
  model   the predictor's own K modes in its training frame (the TV frame for a Cartesian row,
          the frame of the ground-truth centreline C* for an SD row), i.e. its anchors / heads;
  output  what the benchmark scores: the Cartesian prediction, or an SD row's K-hat = 6 after
          greedy sampling over its N x K candidates with the lane scorer's prior, ranked by
          `--ranking` (as in `benchmarks/scene_attack.py`: by default by the endpoint error
          each mode would have under the row's own mixture, `aggregate.rank_by_expected_error`);
          for a ranked SD row also "output, own ranking", the same before that ranking (a
          Cartesian row's is its model view).
Per view: how often each mode is the min-FDE mode, the mean endpoint-error rank of the most
probable mode (0 = best, random = 2.5 for six modes), the mean correlation between a mode's
probability and its path length, the mean sorted probabilities, and each mode's endpoint mean
and spread (x ahead, y to the left [m]). For rows with ranking probabilities, misses by the
TV's speed: MR1 beside the best mode's miss rate (the floor a perfect ranking leaves), per speed
bin, so a dataset of faster TVs shows as such. With an SD row, how far the futures move sideways
and backwards in the frame of C*, the TV's against those of the other actors LaneGCN
supervises (what an SD row's heads are trained on). Rows without a checkpoint are skipped
with a note. Writes <output_dir>/modes.md and modes.json.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from absl import app, flags

from sdwrap import benchmark, compile_cache, console, huge_pages, xla_cpu, zoo
from sdwrap.centrelines import training_centreline
from sdwrap.data import sources
from sdwrap.data.shards import ShardReader
from sdwrap.diagnostics import (
    MISS_M,
    NEAR_TIE_M,
    misses_by_speed,
    mode_diagnostics,
    summarise_modes,
)
from sdwrap.models.lanegcn import (
    SD_BACKWARD_MAX_M,
    SD_SIDEWAYS_MAX_M,
    backward_move,
    sideways_move,
)
from sdwrap.training.data import epoch_batches, evaluation_shards
from sdwrap.wrapper import frame_of_training_centreline

FLAGS = flags.FLAGS
flags.DEFINE_list("models", list(zoo.BASELINES + zoo.PREDICTORS), "rows")
flags.DEFINE_string(
    "data",
    "sumo:",
    "SOURCE:PATH (default sumo:, the embedded data); the sources: " + sources.describe_sources(),
)
flags.DEFINE_string(
    "split",
    "val",
    "train, val or test (sdwrap.data.splits: a source's train/ val/ test/ folders, else a hash "
    "split of its logs), or all: a source read whole, for transfer",
)
flags.DEFINE_integer(
    "max_scenes", 500,
    "scenes (0: all): the first ones of the embedded SUMO data, of a dataset in files or logs "
    "a sample across them (--sample_seed)",
)  # fmt: skip
flags.DEFINE_integer(
    "skip_scenes", 0,
    "leave out the first this many (e.g. 500: scenes held out from the README's tables, which "
    "take the first 500 val scenes)",
)  # fmt: skip
flags.DEFINE_integer("sample_seed", 0, "seed of the --max_scenes sample of a dataset's units")
flags.DEFINE_integer("batch_size", 16, "scenes per jitted batch")
flags.DEFINE_string("runs", str(zoo.DEFAULT_RUNS), "where trained runs live")
flags.DEFINE_enum(
    "config", "reproduce", [c for c in zoo.CONFIGS if c != "paper"],
    "the learned rows' budget, as in scene_attack.py: reproduce (the default, "
    "<runs>/reproduce/<name>) or small (<runs>/<name>)",
)  # fmt: skip
flags.DEFINE_enum(
    "ranking", zoo.DEFAULT_RANKING, list(zoo.RANKINGS),
    "how a learned row's output modes are ranked (`zoo.RANKINGS`, as in scene_attack.py)",
)  # fmt: skip
flags.DEFINE_string("output_dir", "results/modes", "modes.md and modes.json")


def _model_view(r: zoo.Restored):
    """An SD row's own K modes in the frame of C*, as it was trained."""

    def one(scene, lines, graph):
        star = training_centreline(lines, scene.future_xy[0], scene.future_valid[0])
        scene = frame_of_training_centreline(scene, lines.xy, lines.point_mask, star)
        return mode_diagnostics(r.predict(scene, graph), scene)

    return jax.jit(jax.vmap(one))


def _sideways_view():
    """Per scene, in the frame of C*: how far each agent moves sideways over its future (d at
    its last valid future step against d now) and whether it counts (heading along C*, as the
    actors LaneGCN supervises, valid now, a future of 2+ steps)."""

    def one(scene, lines, graph):
        del graph
        star = training_centreline(lines, scene.future_xy[0], scene.future_valid[0])
        f = frame_of_training_centreline(scene, lines.xy, lines.point_mask, star)
        last = jnp.max(jnp.where(f.future_valid, jnp.arange(f.future_valid.shape[1]), -1), 1)
        along = jnp.cos(f.agent_heading[:, -1]) >= 0
        return {
            "move_m": sideways_move(f.future_xy, f.future_valid, f.agent_xy[:, -1]),
            "back_m": backward_move(f.future_xy, f.future_valid, f.agent_xy[:, -1]),
            "counted": along & f.agent_valid[:, -1] & (last >= 1),
        }

    return jax.jit(jax.vmap(one))


def _sideways_rows(values) -> list[list[str]]:
    move, back, counted = values["move_m"], values["back_m"], values["counted"]
    rows = []
    for who, column in (("TV", slice(0, 1)), ("other actors heading along it", slice(1, None))):
        x = move[:, column][counted[:, column]]
        b = back[:, column][counted[:, column]]
        shares = [f"{100 * np.mean(x > m):.1f}" if x.size else "-" for m in SIDEWAYS_M]
        behind = f"{100 * np.mean(b > SD_BACKWARD_MAX_M):.2f}" if b.size else "-"
        rows.append([who, str(x.size), *shares, f"{x.mean():.2f}" if x.size else "-", behind])
    return rows


SIDEWAYS_M = (3.5, 7.5, 12.0)
OWN_RANKING = "output, own ranking"


def _output_view(entry: benchmark.Entry, prior):
    variant = "gs" if entry.wrapped else benchmark.UNWRAPPED

    def one(scene, lines, graph):
        pred = benchmark.predictions(entry, (variant,), prior, scene, lines, graph)[variant]
        return mode_diagnostics(pred, scene)

    return jax.jit(jax.vmap(one))


def _collect(steps, entry, reader, scenes: int, skip: int = 0) -> dict[str, dict[str, np.ndarray]]:
    """Each view's per-scene values on scenes skip .. skip + scenes - 1 of `reader`."""
    size = min(FLAGS.batch_size, scenes)
    batches = epoch_batches(reader, size, shuffle=False, pad_remainder=True)
    parts: dict[str, list[dict[str, np.ndarray]]] = {view: [] for view in steps}
    first = skip // size  # the batch holding scene `skip`; the ones before are not run
    for i, batch in enumerate(batches):
        if i >= math.ceil((skip + scenes) / size):
            break
        if i < first:
            continue
        keep = np.asarray(batch.example.mask)
        ex = batch.example
        graph = benchmark.batch_graphs(entry, ex.scene, keep.size)
        for view, step in steps.items():
            out = step(ex.scene, ex.centrelines, graph)
            parts[view].append({k: np.asarray(v)[keep] for k, v in out.items()})
    # The first and last batches may reach past the range: keep exactly its scenes.
    start = skip - first * size
    return {
        view: {k: np.concatenate([p[k] for p in ps])[start : start + scenes] for k in ps[0]}
        for view, ps in parts.items()
    }


def _fmt(values, digits=2) -> str:
    return " / ".join(f"{v:.{digits}f}" for v in np.ravel(values))


def main(argv):
    del argv
    wanted = FLAGS.max_scenes and FLAGS.max_scenes + FLAGS.skip_scenes
    reader = ShardReader(evaluation_shards(FLAGS.data, FLAGS.split, wanted, FLAGS.sample_seed))
    if FLAGS.skip_scenes >= len(reader):
        raise app.UsageError(f"--skip_scenes={FLAGS.skip_scenes}: the data has {len(reader)}")
    scenes = len(reader) - FLAGS.skip_scenes
    scenes = min(scenes, FLAGS.max_scenes) if FLAGS.max_scenes else scenes
    wants_sd = any(n.endswith("_sd") for n in FLAGS.models)
    prior = zoo.lane_scorer_prior(reader, FLAGS.runs, FLAGS.config) if wants_sd else None
    summary_rows, detail, records, skipped, speed_rows = [], [], [], [], []
    for name in FLAGS.models:
        try:
            r = (
                zoo.restored(name, reader, FLAGS.runs, FLAGS.config)
                if name in zoo.PREDICTORS
                else None
            )
            entry = (
                r.entry(FLAGS.ranking) if r else zoo.entry(name, reader, FLAGS.runs, FLAGS.config)
            )
        except FileNotFoundError as error:
            skipped.append(f"{name}: {error}")
            continue
        steps = {}
        if r is not None and r.frame == "sd":
            steps["model"] = _model_view(r)
        if r is not None and entry.ranking is not None:
            # A Cartesian row's own modes, in its own order, are its output before the ranking.
            own = OWN_RANKING if r.frame == "sd" else "model"
            steps[own] = _output_view(r.entry("model"), prior)
        steps["output"] = _output_view(entry, prior)
        views = _collect(steps, entry, reader, scenes, FLAGS.skip_scenes)
        if r is not None and "model" not in views:
            # A Cartesian row kept in its own order: its model view is its output, run once.
            views = {"model": views["output"], **views}
        for view, values in views.items():
            s = summarise_modes(values)
            records.append({"model": entry.name, "view": view, **jax.tree.map(
                lambda x: np.asarray(x).tolist(), s)})  # fmt: skip
            ranked = entry.ranked
            summary_rows.append([
                entry.name, view, str(s["scenes"]), _fmt(100 * s["win_share"], 1),
                f"{100 * np.min(s['win_share']):.1f}",
                _fmt(100 * s["top1_share"], 1) if ranked else "-",
                f"{s['top1_rank']:.2f}" if ranked else "-",
                f"{100 * s['mr1']:.1f}" if ranked else "-",
                f"{s['top1_rank_beyond_tie']:.2f}" if ranked else "-",
                f"{s['top1_rank_hittable']:.2f} ({100 * s['hittable']:.0f}%)" if ranked else "-",
                f"{s['cv_rank']:.2f}",
                f"{s['prob_travel_corr']:.2f}" if ranked else "-",
                _fmt(s["sorted_probability"][:3]) if ranked else "-",
            ])  # fmt: skip
            if view == "output" and ranked:
                by_speed = misses_by_speed(values)
                records[-1]["by_speed"] = by_speed
                for b in by_speed:
                    high = "" if math.isinf(b["high_mps"]) else f"{b['high_mps']:.0f}"
                    speed_rows.append([
                        entry.name, f"{b['low_mps']:.0f}-{high}", str(b["scenes"]),
                        f"{100 * b['share']:.1f}", f"{100 * b['mr1']:.1f}",
                        f"{100 * b['best_mode_miss']:.1f}", f"{b['top1_rank']:.2f}",
                    ])  # fmt: skip
            for k in range(len(s["win_share"])):
                detail.append([entry.name, view, str(k), f"{100 * s['win_share'][k]:.1f}",
                               _fmt(s["endpoint_mean"][k], 1), _fmt(s["endpoint_std"][k], 1),
                               f"{s['mean_probability'][k]:.3f}"])  # fmt: skip
    sideways = None
    if wants_sd:  # data alone: what the SD rows' heads are trained on
        ca = zoo.entry("ca", reader)
        sideways = _sideways_rows(
            _collect({"s": _sideways_view()}, ca, reader, scenes, FLAGS.skip_scenes)["s"]
        )
    where = f"{FLAGS.data} {FLAGS.split}" if FLAGS.data.startswith("sumo") else FLAGS.data
    parts = [
        f"# Modes on {scenes} scenes of {where}"
        + (f", after its first {FLAGS.skip_scenes}" if FLAGS.skip_scenes else ""),
        "win share: % of scenes in which each mode (0..K-1) is the min-FDE mode; most probable: "
        "% in which it has the highest probability; top-1 rank: "
        "the most probable mode's endpoint-error rank (0 = best; random 2.5); ties within: "
        "the same, counting only modes that end more than that much closer; best mode within: "
        "the same over the scenes some mode hits (where the ranking decides MR1); CV-nearest "
        "rank: that of the mode ending nearest the TV's constant-velocity endpoint (a ranking "
        "by the TV's own kinematics, no probabilities); corr: mean "
        "per-scene correlation of probability and path length; '-': no ranking probabilities.",
        benchmark.markdown(
            [
                "Model",
                "view",
                "scenes",
                "win share per mode [%]",
                "least [%]",
                "most probable per mode [%]",
                "top-1 rank",
                "MR1 [%]",
                f"top-1 rank, ties within {NEAR_TIE_M} m",
                f"top-1 rank, best mode within {MISS_M:g} m (share)",
                "CV-nearest rank",
                "corr(p, length)",
                "top-3 mean sorted p",
            ],  # fmt: skip
            summary_rows,
        ),
        "## Per mode: endpoint mean and spread (x ahead, y left) [m]",
        benchmark.markdown(
            ["Model", "view", "mode", "win [%]", "endpoint mean", "endpoint std", "mean p"],
            detail,
        ),
    ]
    if speed_rows:
        parts += [
            "## Misses by the TV's speed (what the benchmark scores; MR1 and the best mode's "
            "miss rate at 2 m, the floor a perfect ranking would leave MR1 at)",
            benchmark.markdown(
                [
                    "Model",
                    "speed [m/s]",
                    "scenes",
                    "share [%]",
                    "MR1 [%]",
                    "best mode misses [%]",
                    "top-1 rank",
                ],
                speed_rows,
            ),  # fmt: skip
        ]
    if sideways is not None:
        parts += [
            "## Sideways and backward moves in the frame of the TV's training centreline C* "
            "(what an SD row's heads are trained on: the TV and the other actors LaneGCN "
            f"supervises; the SD config leaves out those more than {SD_SIDEWAYS_MAX_M:g} m "
            f"sideways or {SD_BACKWARD_MAX_M:g} m behind)",
            benchmark.markdown(
                [
                    "agents",
                    "futures",
                    *(f"sideways > {m:g} m [%]" for m in SIDEWAYS_M),
                    "sideways mean [m]",
                    f"ending > {SD_BACKWARD_MAX_M:g} m behind [%]",
                ],
                sideways,
            ),  # fmt: skip
        ]
    if skipped:
        parts.append("Skipped (no checkpoint):\n" + "\n".join(f"- {s}" for s in skipped))
    text = "\n\n".join(parts)
    print(text)
    out = Path(FLAGS.output_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / "modes.md").write_text(text + "\n")
    (out / "modes.json").write_text(json.dumps(records, indent=2))


if __name__ == "__main__":
    huge_pages.reexec()
    xla_cpu.configure()
    console.quiet_libraries()
    compile_cache.enable()
    app.run(main)
