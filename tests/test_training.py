"""The training loop: loss goes down, resume is exact, damaged checkpoints are named and
skipped, data parallelism over two host devices gives the single-device result."""

import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

from sdwrap.data.shards import ShardReader
from sdwrap.training import CheckpointError, Checkpoints, TrainConfig, restore_params, train
from sdwrap.training.loop import load_calibration
from sdwrap.training.tasks import drop_tv_history, lane_scorer_task

ROOT = Path(__file__).resolve().parents[1]
CONFIG = TrainConfig(epochs=2, batch_size=8, learning_rate=1e-3, checkpoint_every=3, progress=False)


@pytest.fixture(scope="module")
def readers(tiny_shards):
    return ShardReader(tiny_shards["train"]), ShardReader(tiny_shards["val"])


def leaves_equal(a, b):
    pairs = zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True)
    return all(np.array_equal(x, y) for x, y in pairs)


def test_lane_scorer_loss_decreases_and_val_is_scored(readers, tmp_path):
    task, _ = lane_scorer_task()
    config = TrainConfig(epochs=6, batch_size=8, learning_rate=1e-3, progress=False)
    out = train(task, readers[0], readers[1], config, tmp_path)
    rows = (tmp_path / "metrics.csv").read_text().splitlines()
    losses = [float(r.split(",")[-1]) for r in rows if ",train,loss," in r]
    assert len(losses) >= 3 and losses[-1] < losses[0]
    assert 0.0 <= out["val"]["top1_accuracy"] <= 1.0
    assert out["val"]["num_scenes"] == len(readers[1])
    assert json.loads((tmp_path / "run.json").read_text())["task"] == "lane_scorer"


def _with_lines(example, lines_xy):
    """`example` with a straight TV future along x and the centrelines `lines_xy` (n, M, 2)."""
    c, scene = example.centrelines, example.scene
    n_max, m = c.xy.shape[-3:-1]
    xy = np.zeros((n_max, m, 2), np.float32)
    xy[: len(lines_xy)] = lines_xy
    steps = scene.future_xy.shape[-2]
    future = np.asarray(scene.future_xy).copy()
    future[0] = np.stack([np.arange(1, steps + 1, dtype=np.float32), np.zeros(steps)], -1)
    valid = np.asarray(scene.future_valid).copy()
    valid[0] = True
    centrelines = c.replace(
        xy=xy,
        point_mask=np.ones((n_max, m), bool),
        mask=np.arange(n_max) < len(lines_xy),
    )
    return example.replace(
        scene=scene.replace(future_xy=future, future_valid=valid), centrelines=centrelines
    )


def test_the_lane_scorer_accuracy_on_distinct_choices_leaves_out_identical_lines(readers):
    """Two lines that coincide where the TV goes are no choice: only a scene whose second-best
    line is farther from the ground truth counts in `_distinct`."""
    task, model = lane_scorer_task()
    example = jax.tree.map(np.asarray, next(iter(readers[1])).example)
    m = example.centrelines.xy.shape[-2]
    x = np.linspace(-10.0, 110.0, m, dtype=np.float32)
    straight = np.stack([x, np.zeros_like(x)], -1)
    left = np.stack([x, np.where(x > 2.0, 0.02 * (x - 2.0) ** 2, 0.0)], -1)
    params = task.init(jax.random.key(0), example, None)
    evaluate = jax.jit(task.evaluate, static_argnums=2)
    twins = evaluate(params, _with_lines(example, [straight, straight]), None)
    assert twins["distinct_choice"] == 0.0 and twins["distinct_choice_multi"] == 0.0
    assert np.isnan(twins["top1_accuracy_distinct"])
    assert np.isnan(twins["heading_baseline_accuracy_distinct"])
    forked = _with_lines(example, [left, straight])
    fork = evaluate(params, forked, None)
    assert fork["distinct_choice"] == 1.0 and fork["distinct_choice_multi"] == 1.0
    assert fork["heading_baseline_accuracy_distinct"] == 1.0  # the straight line, index 1
    scorer_picks = np.argmax(model.logits(params, forked.scene, forked.centrelines))
    assert fork["top1_accuracy_distinct"] == float(scorer_picks == 1)
    alone = evaluate(params, _with_lines(example, [straight]), None)
    assert alone["distinct_choice"] == 0.0 and np.isnan(alone["distinct_choice_multi"])


def test_resume_after_a_stop_gives_the_uninterrupted_parameters(readers, tmp_path):
    task, _ = lane_scorer_task()
    whole = train(task, readers[0], None, CONFIG, tmp_path / "whole")
    stopped = train(
        task, readers[0], None, TrainConfig(**{**CONFIG.__dict__, "max_steps": 5}),
        tmp_path / "split",
    )  # fmt: skip
    assert stopped["step"] == 5
    with pytest.raises(FileExistsError, match="--resume"):
        train(task, readers[0], None, CONFIG, tmp_path / "split")
    resumed = train(task, readers[0], None, CONFIG, tmp_path / "split", resume=True)
    assert resumed["step"] == whole["step"]
    assert leaves_equal(resumed["params"], whole["params"])
    assert not leaves_equal(stopped["params"], whole["params"])


def test_a_killed_run_resumes_from_its_last_checkpoint(tiny_shards, tmp_path):
    """SIGKILL in the middle of training, then --resume: same parameters as one whole run."""
    script = f"""
import os, signal, sys
from sdwrap.data.shards import ShardReader
from sdwrap.training import TrainConfig, train
from sdwrap.training import loop
from sdwrap.training.tasks import lane_scorer_task
task, _ = lane_scorer_task()
reader = ShardReader({str(tiny_shards["train"])!r})
config = TrainConfig(epochs=2, batch_size=8, learning_rate=1e-3, checkpoint_every=3,
                     progress=False)
if sys.argv[1] == "kill":
    save = loop.Checkpoints.save
    def save_then_die(self, step, state, meta):
        save(self, step, state, meta)
        if step == 6:
            os.kill(os.getpid(), signal.SIGKILL)
    loop.Checkpoints.save = save_then_die
train(task, reader, None, config, sys.argv[2], resume=sys.argv[1] == "resume")
"""

    def run(mode, workdir):
        return subprocess.run(
            [sys.executable, "-c", script, mode, str(workdir)], cwd=ROOT, capture_output=True,
            text=True, timeout=300,
        )  # fmt: skip

    killed = run("kill", tmp_path / "run")
    assert killed.returncode == -9, killed.stderr[-2000:]
    assert Checkpoints(tmp_path / "run" / "checkpoints").steps()[-1] == 6
    assert run("resume", tmp_path / "run").returncode == 0
    task, _ = lane_scorer_task()
    reader = ShardReader(tiny_shards["train"])
    whole = train(task, reader, None, CONFIG, tmp_path / "whole")
    assert leaves_equal(restore_params(task, reader, tmp_path / "run", CONFIG), whole["params"])


def _damage_newest(workdir: Path) -> Path:
    newest = max((workdir / "checkpoints").iterdir(), key=lambda p: int(p.name))
    files = sorted(p for p in (newest / "state").rglob("*") if p.is_file() and p.stat().st_size)
    for f in files:
        f.write_bytes(f.read_bytes()[: f.stat().st_size // 3])
    return newest


def test_a_damaged_checkpoint_is_named_and_the_previous_one_is_used(readers, tmp_path, capsys):
    task, _ = lane_scorer_task()
    config = TrainConfig(**{**CONFIG.__dict__, "max_steps": 6})
    train(task, readers[0], None, config, tmp_path)
    steps = Checkpoints(tmp_path / "checkpoints").steps()
    assert steps[-2:] == [3, 6]
    newest = _damage_newest(tmp_path)
    out = train(task, readers[0], None, CONFIG, tmp_path, resume=True)
    assert str(newest) in capsys.readouterr().out
    assert out["step"] == CONFIG.epochs * (len(readers[0]) // CONFIG.batch_size)
    for path in (tmp_path / "checkpoints").iterdir():
        for f in (path / "state").rglob("*"):
            if f.is_file() and f.stat().st_size:
                f.write_bytes(b"garbage")
    with pytest.raises(CheckpointError, match="could be restored"):
        restore_params(task, readers[0], tmp_path, CONFIG)


def test_two_host_devices_give_the_single_device_result(tiny_shards, tmp_path):
    """SGD, because Adam's normalisation turns reduction-order rounding of near-zero gradients
    into full-size steps; with SGD the parameters are a smooth function of the gradients."""
    script = f"""
import sys, numpy as np, jax
from sdwrap.data.shards import ShardReader
from sdwrap.training import TrainConfig, train
from sdwrap.training.tasks import lane_scorer_task
task, _ = lane_scorer_task()
out = train(task, ShardReader({str(tiny_shards["train"])!r}), None,
            TrainConfig(epochs=1, batch_size=8, optimizer="sgd", learning_rate=0.1,
                        progress=False), sys.argv[1])
np.savez(sys.argv[1] + "/params.npz", *jax.tree.leaves(out["params"]))
print("devices", jax.device_count())
"""
    results = []
    for count in (1, 2):
        env = {**os.environ, "XLA_FLAGS": f"--xla_force_host_platform_device_count={count}"}
        workdir = tmp_path / f"d{count}"
        done = subprocess.run(
            [sys.executable, "-c", script, str(workdir)], cwd=ROOT, env=env,
            capture_output=True, text=True, timeout=300,
        )  # fmt: skip
        assert done.returncode == 0, done.stderr[-2000:]
        assert f"devices {count}" in done.stdout
        results.append(np.load(workdir / "params.npz"))
    for key in results[0]:
        np.testing.assert_allclose(results[0][key], results[1][key], rtol=2e-4, atol=2e-6)


def test_history_dropping_keeps_only_the_current_position(readers):
    scene = readers[1][0].example.scene
    dropped = drop_tv_history(jax.tree.map(np.asarray, scene))
    assert np.asarray(dropped.agent_valid[0]).tolist() == [False] * 19 + [True]
    np.testing.assert_array_equal(dropped.agent_xy[0, -1], scene.agent_xy[0, -1])
    assert not np.any(dropped.agent_velocity[0])
    np.testing.assert_array_equal(dropped.agent_xy[1:], scene.agent_xy[1:])


def assert_trains_and_validates(task, readers, config, workdir):
    """The training loss falls from the first logged step to the last, and val is scored."""
    out = train(task, readers[0], readers[1], config, workdir)
    rows = (workdir / "metrics.csv").read_text().splitlines()
    losses = [float(r.split(",")[-1]) for r in rows if ",train,loss," in r]
    assert losses[-1] < losses[0]
    assert np.isfinite(out["val"]["min_ade_m"]) and 0 <= out["val"]["orp_pct"] <= 100
    return out


@pytest.mark.slow
def test_an_sd_predictor_with_history_dropout_trains_and_validates_through_the_wrapper(
    readers, tmp_path
):
    """MultiPath++ (tiny) trained in the frame of C* with its loss in Frenet coordinates and
    the TV history dropped in half the samples; validation runs it through the wrapper (GS)."""
    from sdwrap.models.multipath import multipath_model
    from sdwrap.training.tasks import predictor_task

    task = predictor_task(multipath_model("tiny"), frame="sd", history="dropout")
    config = TrainConfig(epochs=3, batch_size=8, learning_rate=3e-3, progress=False)
    assert_trains_and_validates(task, readers, config, tmp_path)


@pytest.mark.slow
def test_lanegcn_over_its_nearest_lanes_trains_with_the_batch_pooled_loss(readers, tmp_path):
    """LaneGCN (tiny) reading the 16 nearest lane pieces and 8 nearest agents of the default
    scenes, its loss normalised over all supervised actors of the batch (`Model.pool_loss`),
    without the TV history (the NH variant)."""
    import dataclasses

    from sdwrap.models import lanegcn as lg
    from sdwrap.training.tasks import predictor_task

    cfg = dataclasses.replace(lg.get_config("tiny"), max_lanes=16, max_agents=8)
    model = lg.lanegcn_model(cfg)
    task = predictor_task(model, history="none")
    assert task.pool_loss is model.pool_loss is not None
    config = TrainConfig(epochs=6, batch_size=8, learning_rate=1e-2, progress=False)
    out = assert_trains_and_validates(task, readers, config, tmp_path)

    # LaneGCN's scores are calibrated: a temperature fitted after every epoch, the last one
    # saved for the final checkpoint.
    fits = [r for r in (tmp_path / "metrics.csv").read_text().splitlines()
            if ",calibration,temperature," in r]  # fmt: skip
    assert len(fits) == config.epochs
    saved = json.loads((tmp_path / "calibration.json").read_text())
    assert saved["step"] == out["step"] and saved["temperature"] == out["temperature"] > 0
    assert saved["nll"] <= saved["nll_at_1"]
    # A finished run whose calibration is lost refits it on resume, without training further.
    (tmp_path / "calibration.json").unlink()
    again = train(task, readers[0], readers[1], config, tmp_path, resume=True)
    assert again["step"] == out["step"]
    assert again["temperature"] == pytest.approx(out["temperature"], rel=1e-6)
    assert load_calibration(tmp_path, out["step"]) == pytest.approx(out["temperature"], rel=1e-6)


def test_a_checkpoint_is_not_restored_into_a_model_built_differently(readers, tmp_path):
    """LaneGCN's output frame changes no parameter shape: a checkpoint of scene-frame heads
    would restore into actor-frame heads without complaint. The model config recorded with
    every checkpoint (and in run.json) makes resuming and restoring refuse it, naming the
    setting; the same config restores."""
    import dataclasses

    from sdwrap.models import lanegcn as lg
    from sdwrap.training.tasks import predictor_task

    cfg = dataclasses.replace(lg.get_config("tiny"), max_lanes=16, max_agents=8)
    task = predictor_task(lg.lanegcn_model(cfg))
    config = TrainConfig(epochs=1, batch_size=8, max_steps=2, progress=False)
    train(task, readers[0], None, config, tmp_path)
    assert (
        json.loads((tmp_path / "run.json").read_text())["model_config"]["output_frame"] == "scene"
    )
    assert restore_params(task, readers[0], tmp_path, config) is not None
    other = predictor_task(lg.lanegcn_model(dataclasses.replace(cfg, output_frame="actor")))
    message = "output_frame='scene' there, 'actor' here"
    with pytest.raises(ValueError, match=message):
        restore_params(other, readers[0], tmp_path, config)
    with pytest.raises(ValueError, match=message):
        train(other, readers[0], None, TrainConfig(epochs=2, batch_size=8, progress=False),
              tmp_path, resume=True)  # fmt: skip


def test_the_graph_cache_returns_each_scene_its_own_graph(readers):
    """Keyed by content: a cached graph equals a fresh one, and a scene that differs only in
    one lane link gets its own graph (a cache keyed by scenario id would hand it the first's)."""
    from sdwrap.models.lanegcn import lanegcn_model
    from sdwrap.training.data import GraphCache

    graph_fn = lanegcn_model("tiny").graph_fn
    cache = GraphCache(graph_fn, max_entries=2)
    scenes = [readers[1][i].example.scene for i in range(3)]
    moved = jax.tree.map(np.copy, scenes[0])
    moved.lane_successors[np.argmax(moved.lane_successors[:, 0] >= 0), 0] = -1
    assert not np.array_equal(graph_fn(moved).senders, graph_fn(scenes[0]).senders)
    for scene in scenes + [moved, scenes[0]]:
        got, want = cache(scene), graph_fn(scene)
        for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(want), strict=True):
            np.testing.assert_array_equal(a, b)
    assert len(cache) == 2  # full: later graphs are built, not stored


def test_sumo_shards_are_keyed_by_the_generator(monkeypatch, tmp_path):
    """A new SUMO generator (GENERATOR_VERSION) must not be served the shards of the old one."""
    from sdwrap.data import sumo
    from sdwrap.training.data import shard_directory

    monkeypatch.setenv("SDWRAP_CACHE", str(tmp_path))
    before = shard_directory("sumo:", "val")
    assert before == shard_directory("sumo:", "val") and before.parent == tmp_path / "shards"
    monkeypatch.setattr(sumo, "GENERATOR_VERSION", sumo.GENERATOR_VERSION + 1)
    assert shard_directory("sumo:", "val") != before
    assert shard_directory("sumo:", "train") != shard_directory("sumo:", "val")


def test_eval_every_adds_validations_inside_epochs_for_the_learning_curve(readers, tmp_path):
    """Validation every 2 steps into each epoch as well as at the epoch ends; the curve
    script reads them back in step order with the samples seen."""
    import dataclasses
    import importlib.util

    spec = importlib.util.spec_from_file_location(
        "learning_curves", ROOT / "benchmarks" / "learning_curves.py"
    )
    learning_curves = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(learning_curves)
    task, _ = lane_scorer_task()
    steps_per_epoch = len(readers[0]) // CONFIG.batch_size
    config = dataclasses.replace(CONFIG, epochs=2, eval_every=2)
    train(task, readers[0], readers[1], config, tmp_path)
    rows = learning_curves.validation_rows(tmp_path / "metrics.csv")
    steps = [step for step, _, _ in rows]
    ends = {steps_per_epoch, 2 * steps_per_epoch}
    inside = {e * steps_per_epoch + i for e in (0, 1) for i in range(2, steps_per_epoch, 2)}
    assert set(steps) == ends | inside and steps == sorted(steps)
    assert all("top1_accuracy" in metrics for _, _, metrics in rows)
    # A dropout run beside its twin at equal samples with the TV history (half of them).
    dropout = [(10, 0, {"min_ade_m": 2.0}), (20, 1, {"min_ade_m": 1.5})]
    full = [(5, 0, {"min_ade_m": 1.9}), (10, 1, {"min_ade_m": 1.2})]
    table = learning_curves.against_full_history("mpp_do", dropout, "mpp", full, 4, ["min_ade_m"])
    assert "| 1 | 20 | 1 | 2.000 / 1.900 |" in table and "| 2 | 40 | 2 | 1.500 / 1.200 |" in table
    (tmp_path / "metrics.csv").write_text("step,epoch,split,metric,value\nx,0,val,a,1\n")
    with pytest.raises(ValueError, match="metrics.csv:2"):
        learning_curves.validation_rows(tmp_path / "metrics.csv")
