"""The training loop behind `experiments/train.py`: one for every learned model.

A `Task` says what is learned (init, per-example loss, per-example evaluation metrics); the loop
owns everything else: the optimiser and learning-rate schedule (Optax), data order, data
parallelism over `jax.devices()` (the batch axis sharded over a 1-D mesh, parameters
replicated; XLA inserts the gradient all-reduce), checkpoints every N steps and at the end of
every epoch (`sdwrap.training.checkpoint`), exact resumption, validation after every epoch, a
progress bar with loss and samples per second, and a long-format `metrics.csv`
(step, epoch, split, metric, value) that any CSV reader or a TensorBoard importer opens.

Exact resumption: the data order of an epoch is a permutation fixed by (seed, epoch), the
randomness of step t is `fold_in(key(seed), t)`, and the checkpoint holds parameters and
optimiser state; a resumed run therefore continues with the batch and key the uninterrupted run
would have used at that step, and ends with the same parameters.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.sharding import NamedSharding
from jax.sharding import PartitionSpec as P
from tqdm import tqdm

from sdwrap import calibration, metrics
from sdwrap.data.shards import ShardReader
from sdwrap.models.base import no_graph
from sdwrap.training import distributed
from sdwrap.training.checkpoint import Checkpoints
from sdwrap.training.data import GraphCache, ModelBatch, batches_per_epoch, epoch_batches
from sdwrap.training.lock import WorkdirLock
from sdwrap.training.run_log import MetricsLog


@dataclasses.dataclass(frozen=True)
class Task:
    """What a run learns, as pure functions of ONE example (the loop vmaps them).

    init(rng, example, graph) -> params;
    loss(params, example, graph, rng) -> (scalar, dict of scalar diagnostics);
    evaluate(params, example, graph) -> dict of scalar metrics (names as in
      `sdwrap.metrics.prediction_metrics`, so `metrics.summarise` turns them into table units);
    graph_fn(scene) -> host-side graph of one scene (`sdwrap.models.base.Model.graph_fn`);
    pool_loss(batched diagnostics) -> batch loss, in place of the mean of per-example losses
      (`sdwrap.models.base.Model.pool_loss`);
    batch_sizes(examples, graphs) -> static sizes of a batch (host side), batch_loss(params,
      examples, graphs, rngs, sizes) -> what `jax.vmap(loss)` gives, faster (a model's
      `Model.batch_sizes` / `batch_loss` on the scenes in the task's training frame); None: the
      step vmaps `loss`.
    fit(params, example, graph) -> `sdwrap.calibration.fit_data` of one example, for tasks
      whose probabilities are calibrated: the loop then fits a temperature on training scenes
      after every epoch (`calibration.json`) and calls `evaluate(..., temperature)` with it.
    model_config: the model's settings as JSON (`config_record`), recorded in every checkpoint
      and checked when one is restored (`check_model_config`); None: not checked.
    """

    name: str
    init: Callable
    loss: Callable
    evaluate: Callable
    graph_fn: Callable = no_graph
    pool_loss: Callable | None = None
    fit: Callable | None = None
    model_config: dict[str, Any] | None = None
    batch_sizes: Callable | None = None
    batch_loss: Callable | None = None


def config_record(config: Any) -> dict[str, Any] | None:
    """A model config dataclass as plain JSON (its class name and fields); None for None."""
    if config is None:
        return None
    fields = json.loads(json.dumps(dataclasses.asdict(config), default=str))
    return {"class": type(config).__name__, **fields}


def check_model_config(task: Task, meta: dict[str, Any], where: Path) -> None:
    """Refuse a checkpoint made by a model built differently from `task`'s (the same parameter
    shapes would restore without complaint and predict something else)."""
    recorded = meta.get(MODEL_CONFIG_KEY)
    if recorded is None or task.model_config is None:
        return  # made before configs were recorded, or a task without one
    # A field added to a config since (its default keeping the old behaviour) is no conflict.
    diff = sorted(
        k for k in set(recorded) & set(task.model_config)
        if recorded[k] != task.model_config[k]
    )  # fmt: skip
    if diff:
        parts = ", ".join(f"{k}={recorded[k]!r} there, {task.model_config[k]!r} here" for k in diff)
        raise ValueError(
            f"checkpoint {where} was made by a model with other settings ({parts}); train a "
            "new run in another workdir, or build the model with the settings it was trained with"
        )


MODEL_CONFIG_KEY = "model_config"


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """epochs, batch_size; learning_rate, multiplied by lr_factors[i] from epoch
    lr_boundaries[i] on (a piecewise-constant schedule, as LaneGCN's and MultiPath++'s);
    grad_clip: global-norm clipping (0: none); checkpoint_every: steps between checkpoints
    (and one at the end of every epoch); keep_checkpoints; max_steps: stop after this many steps
    in total (0: run all epochs), the way a time limit or a kill would; max_eval_scenes: score
    at most this many val scenes per epoch (0: all); eval_batch_size (0: batch_size);
    eval_every: also validate every this many steps into each epoch (0: at epoch ends only),
    for learning curves with more points than epochs;
    optimizer: "adam" (the papers') or "sgd"; calibration_scenes: training scenes (the first
    ones, in file order) of the temperature fit of tasks with `fit`; record_cache_gb: decoded
    training records kept in memory after their first read (`ShardReader.cache_records`), so
    that later epochs skip the host-side decoding (0: none; the embedded SUMO train split takes
    about 2.9 GB)."""

    epochs: int = 10
    batch_size: int = 32
    learning_rate: float = 1e-3
    lr_boundaries: tuple[float, ...] = ()
    lr_factors: tuple[float, ...] = ()
    grad_clip: float = 0.0
    optimizer: str = "adam"
    seed: int = 0
    checkpoint_every: int = 500
    keep_checkpoints: int = 3
    max_steps: int = 0
    max_eval_scenes: int = 0
    eval_batch_size: int = 0
    eval_every: int = 0
    progress: bool = True
    calibration_scenes: int = 1024
    record_cache_gb: float = 4.0


def learning_rate_schedule(config: TrainConfig, steps_per_epoch: int) -> optax.Schedule:
    if len(config.lr_boundaries) != len(config.lr_factors):
        raise ValueError(
            f"lr_boundaries {config.lr_boundaries} and lr_factors {config.lr_factors} "
            "must have the same length"
        )
    if not config.lr_boundaries:
        return optax.constant_schedule(config.learning_rate)
    values = [config.learning_rate, *(config.learning_rate * f for f in config.lr_factors)]
    boundaries = [int(round(b * steps_per_epoch)) for b in config.lr_boundaries]
    return optax.join_schedules([optax.constant_schedule(v) for v in values], boundaries=boundaries)


def optimizer(config: TrainConfig, steps_per_epoch: int) -> optax.GradientTransformation:
    makers = {"adam": optax.adam, "sgd": optax.sgd}
    if config.optimizer not in makers:
        raise ValueError(f"optimizer {config.optimizer!r}: expected one of {sorted(makers)}")
    tx = makers[config.optimizer](learning_rate_schedule(config, steps_per_epoch))
    if config.grad_clip > 0:
        return optax.chain(optax.clip_by_global_norm(config.grad_clip), tx)
    return tx


def _first_example(reader: ShardReader, graph_fn: Callable):
    example = reader[0].example
    graph = None if graph_fn is no_graph else graph_fn(example.scene)
    return jax.tree.map(jnp.asarray, example), graph


def _mesh():
    # Auto axes: XLA propagates the batch sharding through vmap and inserts the all-reduce.
    # jax.device_count() and make_mesh's default devices (jax.devices()) are those of all
    # processes of a multi-process run (`sdwrap.training.distributed`), not only this one's.
    return jax.make_mesh((jax.device_count(),), ("data",), axis_types=(jax.sharding.AxisType.Auto,))


def make_evaluator(task: Task):
    """A jitted (params, ModelBatch[, temperature]) -> dict of (B,) per-example metrics."""

    @jax.jit
    def evaluate(params, batch: ModelBatch, temperature=1.0):
        if task.fit is None:
            fn = task.evaluate
        else:
            fn = lambda p, ex, g: task.evaluate(p, ex, g, temperature)  # noqa: E731
        return jax.vmap(fn, in_axes=(None, 0, 0))(params, batch.example, batch.graph)

    return evaluate


def make_train_step(task: Task, tx: optax.GradientTransformation):
    """The jitted step of `train`: (state {'params', 'opt_state'}, ModelBatch, key) -> (new
    state, {'loss', diagnostics}): forward, loss, backward and the Optax update in one call.
    Padding examples (`example.mask` False) carry no weight."""

    def batch_loss(params, batch: ModelBatch, key):
        keys = jax.random.split(key, batch.example.mask.shape[0])
        if task.batch_loss is not None and batch.sizes is not None:
            losses, aux = task.batch_loss(params, batch.example, batch.graph, keys, batch.sizes)
        else:
            losses, aux = jax.vmap(task.loss, in_axes=(None, 0, 0, 0))(
                params, batch.example, batch.graph, keys
            )
        weight = batch.example.mask.astype(jnp.float32)
        count = jnp.maximum(jnp.sum(weight), 1.0)
        mean = lambda x: jnp.sum(jnp.where(weight > 0, x, 0.0)) / count  # noqa: E731
        if task.pool_loss is None:
            return mean(losses), jax.tree.map(mean, aux)
        kept = jax.tree.map(lambda x: jnp.where(weight > 0, x, 0.0), aux)
        return task.pool_loss(kept), jax.tree.map(mean, aux)

    @jax.jit
    def train_step(state, batch, key):
        (loss, aux), grads = jax.value_and_grad(batch_loss, has_aux=True)(
            state["params"], batch, key
        )
        updates, opt_state = tx.update(grads, state["opt_state"], state["params"])
        params = optax.apply_updates(state["params"], updates)
        return {"params": params, "opt_state": opt_state}, {"loss": loss, **aux}

    return train_step


def _first_scenes(task: Task, reader: ShardReader, batch_size: int, max_scenes: int):
    """(ModelBatch, keep (B,) bool) over the records of `reader` in file order, up to
    `max_scenes` of them (0: all); `keep` is False for padding and for scenes past the limit."""
    seen = 0
    stream = epoch_batches(
        reader, batch_size, shuffle=False, pad_remainder=True, graph_fn=task.graph_fn
    )
    for batch in stream:
        keep = np.asarray(batch.example.mask)
        if max_scenes:
            keep &= np.arange(keep.size) < max_scenes - seen
        yield batch, keep
        seen += int(keep.sum())
        if max_scenes and seen >= max_scenes:
            return


def evaluate_task(
    task: Task,
    params,
    reader: ShardReader,
    *,
    batch_size: int = 32,
    max_scenes: int = 0,
    progress: bool = False,
    evaluator=None,
    temperature: float = 1.0,
) -> dict[str, float]:
    """Mean metrics (`metrics.summarise`) of `task.evaluate` over the records of `reader`
    (with `temperature` applied to the probabilities of a task with `fit`)."""
    evaluator = evaluator or make_evaluator(task)
    rows = []
    bar = tqdm(desc=f"evaluate {task.name}", unit="scene", disable=not progress, leave=False)
    for batch, keep in _first_scenes(task, reader, batch_size, max_scenes):
        values = evaluator(params, batch, temperature)
        rows.append({k: np.asarray(v)[keep] for k, v in values.items()})
        bar.update(int(keep.sum()))
    bar.close()
    merged = {k: np.concatenate([r[k] for r in rows]) for k in rows[0]}
    return metrics.summarise(merged)


CALIBRATION_FILE = "calibration.json"


def make_fitter(task: Task):
    """A jitted (params, examples, graphs) -> batched `task.fit`."""
    return jax.jit(jax.vmap(task.fit, in_axes=(None, 0, 0)))


def fit_task_temperature(
    task: Task,
    params,
    reader: ShardReader,
    *,
    max_scenes: int = 1024,
    batch_size: int = 32,
    fitter=None,
) -> dict[str, float]:
    """`calibration.fit_temperature` of `task.fit` over the first `max_scenes` of `reader`."""
    if task.fit is None:
        raise ValueError(f"task {task.name!r} has no fit: its probabilities are not calibrated")
    fitter = fitter or make_fitter(task)
    parts = []
    for batch, keep in _first_scenes(task, reader, batch_size, max_scenes):
        data = jax.device_get(fitter(params, batch.example, batch.graph))
        data["ok"] = np.asarray(data["ok"]) & keep
        parts.append(data)
    stacked = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    return calibration.fit_temperature(stacked)


def save_calibration(workdir: str | Path, step: int, fitted: dict[str, float]) -> None:
    """Write `calibration.json` for the checkpoint at `step` (atomically: no half file)."""
    path = Path(workdir) / CALIBRATION_FILE
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps({"step": step, **fitted}, indent=2))
    tmp.replace(path)


def load_calibration(workdir: str | Path, step: int) -> float | None:
    """The temperature fitted for the checkpoint at `step`; None if there is none for it."""
    path = Path(workdir) / CALIBRATION_FILE
    if not path.exists():
        return None
    try:
        data = json.loads(path.read_text())
        return float(data["temperature"]) if data["step"] == step else None
    except (ValueError, KeyError, TypeError) as err:
        raise ValueError(f"{path}: not a calibration file ({err}); delete it to refit") from err


def train(
    task: Task,
    train_reader: ShardReader,
    val_reader: ShardReader | None,
    config: TrainConfig,
    workdir: str | Path,
    *,
    resume: bool = False,
    extra_meta: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Train `task`; returns {'params', 'step', 'epoch', 'val': last val summary, 'workdir'}.

    workdir: checkpoints, metrics.csv and run.json go here. With `resume`, the newest good
    checkpoint is restored and the run continues from its step; without it, a workdir that
    already holds checkpoints is refused rather than overwritten.
    """
    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    # Processes of a multi-host run share the workdir; process 0 holds it for them.
    lock = WorkdirLock(workdir) if distributed.is_primary() else contextlib.nullcontext()
    with lock, contextlib.ExitStack() as closing:
        return _train(task, train_reader, val_reader, config, workdir, resume, extra_meta, closing)


def _train(task, train_reader, val_reader, config, workdir: Path, resume, extra_meta, closing):
    devices = jax.device_count()
    if config.batch_size % devices:
        raise ValueError(
            f"batch_size {config.batch_size} is not divisible by the {devices} devices"
        )
    steps_per_epoch = batches_per_epoch(train_reader, config.batch_size)
    if steps_per_epoch < 1:
        raise ValueError(
            f"the training data has {len(train_reader)} scenes, fewer than one batch of "
            f"{config.batch_size}"
        )
    total_steps = config.epochs * steps_per_epoch
    if config.max_steps:
        total_steps = min(total_steps, config.max_steps)
    train_reader.cache_records(int(config.record_cache_gb * 2**30))

    mesh = _mesh()
    replicated = NamedSharding(mesh, P())
    sharded = NamedSharding(mesh, P("data"))
    tx = optimizer(config, steps_per_epoch)
    schedule = learning_rate_schedule(config, steps_per_epoch)
    init_key, base_key = jax.random.split(jax.random.key(config.seed))
    if task.graph_fn is not no_graph:  # every epoch reads the same scenes' graphs
        task = dataclasses.replace(task, graph_fn=GraphCache(task.graph_fn))
    example, graph = _first_example(train_reader, task.graph_fn)
    params = task.init(init_key, example, graph)
    state = {"params": params, "opt_state": tx.init(params)}

    checkpoints = Checkpoints(workdir / "checkpoints", keep=config.keep_checkpoints)
    step, restored_from = 0, None
    if checkpoints.steps():
        if not resume:
            raise FileExistsError(
                f"{workdir} already holds checkpoints (steps {checkpoints.steps()}); pass "
                "resume=True (--resume) to continue that run, or choose another workdir"
            )
        restored = checkpoints.restore(state)
        if restored is not None:
            step, state, meta = restored
            restored_from = checkpoints.directory / str(step)
            check_model_config(task, meta, restored_from)
            if meta.get("steps_per_epoch") != steps_per_epoch:
                raise ValueError(
                    f"checkpoint {step} in {workdir} was made with "
                    f"{meta.get('steps_per_epoch')} steps per epoch, this data gives "
                    f"{steps_per_epoch}: the training data or batch size changed"
                )
    # Process 0 writes the run's files; the others of a multi-process run only compute.
    primary = distributed.is_primary()
    log = closing.enter_context(
        MetricsLog(workdir / "metrics.csv", step if step else None, writer=primary)
    )
    run = {
        "task": task.name,
        "config": dataclasses.asdict(config),
        "steps_per_epoch": steps_per_epoch,
        "devices": devices,
        MODEL_CONFIG_KEY: task.model_config,
        **(extra_meta or {}),
    }
    if primary:
        (workdir / "run.json").write_text(json.dumps(run, indent=2, default=str))
    state = distributed.replicate(state, replicated)

    train_step = make_train_step(task, tx)

    evaluator = make_evaluator(task)
    fitter = None if task.fit is None else make_fitter(task)
    temperature = (load_calibration(workdir, step) if task.fit else None) or 1.0

    def calibrate(epoch: int) -> float:
        fitted = fit_task_temperature(
            task, state["params"], train_reader, max_scenes=config.calibration_scenes,
            batch_size=config.eval_batch_size or config.batch_size, fitter=fitter,
        )  # fmt: skip
        if primary:
            save_calibration(workdir, step, fitted)
        distributed.barrier("calibration")  # every process then reads the same file
        log.write(step, epoch, "calibration", fitted)
        return fitted["temperature"]

    def validate(epoch: int) -> dict[str, float]:
        summary = evaluate_task(
            task, state["params"], val_reader,
            batch_size=config.eval_batch_size or config.batch_size,
            max_scenes=config.max_eval_scenes, evaluator=evaluator, temperature=temperature,
        )  # fmt: skip
        log.write(step, epoch, "val", summary)
        return summary

    def save(at_step: int) -> None:
        meta = {
            "step": at_step, "steps_per_epoch": steps_per_epoch, "task": task.name,
            MODEL_CONFIG_KEY: task.model_config,
        }  # fmt: skip
        # Every process calls it (Orbax synchronises them); process 0 writes.
        checkpoints.save(at_step, distributed.host_copy(state), meta)

    val_summary: dict[str, float] = {}
    bar = tqdm(
        total=total_steps,
        initial=step,
        desc=f"train {task.name}",
        unit="step",
        disable=not config.progress or not primary,
    )
    started, samples = time.perf_counter(), 0
    while step < total_steps:
        epoch, start = divmod(step, steps_per_epoch)
        stream = epoch_batches(
            train_reader,
            config.batch_size,
            seed=config.seed,
            epoch=epoch,
            start_batch=start,
            graph_fn=task.graph_fn,
            sizes_fn=task.batch_sizes if task.batch_loss is not None else None,
        )
        for batch in stream:
            batch = distributed.global_batch(batch, sharded)
            state, stats = train_step(state, batch, jax.random.fold_in(base_key, step))
            step += 1
            samples += config.batch_size
            if step % 10 == 0 or step == total_steps:
                stats = {k: float(v) for k, v in jax.device_get(stats).items()}
                if not all(math.isfinite(v) for v in stats.values()):
                    source = ""
                    if restored_from is not None:
                        source = f" ({step - int(restored_from.name)} steps after restoring "
                        source += f"{restored_from}; an older checkpoint may be sound)"
                    raise FloatingPointError(
                        f"step {step}: non-finite training values {stats}{source}"
                    )
                rate = samples / max(time.perf_counter() - started, 1e-9)
                bar.set_postfix(loss=f"{stats['loss']:.4f}", samples_per_s=f"{rate:.1f}")
                learning_rate = float(schedule(step - 1))
                log.write(
                    step, epoch, "train",
                    {**stats, "learning_rate": learning_rate, "samples_per_s": rate},
                )  # fmt: skip
            bar.update(1)
            if step % config.checkpoint_every == 0:
                save(step)
            # Counted from the epoch's start, so that no mid-epoch validation falls a step
            # beside the one at the epoch's end.
            into_epoch = step % steps_per_epoch
            if val_reader is not None and config.eval_every and into_epoch:
                if into_epoch % config.eval_every == 0 and step < total_steps:
                    validate(epoch)
            if step >= total_steps:
                break
        if step % steps_per_epoch == 0 or step >= total_steps:
            save(step)
            if task.fit is not None:
                temperature = calibrate(epoch)
            if val_reader is not None and step % steps_per_epoch == 0:
                val_summary = validate(epoch)
                if primary:
                    tqdm.write(
                        f"epoch {epoch + 1}: "
                        + ", ".join(f"{k} {v:.3f}" for k, v in val_summary.items() if k[0] != "n")
                    )
    bar.close()
    checkpoints.close()
    if task.fit is not None and load_calibration(workdir, step) is None:
        # A run that ended before this calibration existed, resumed at its end.
        temperature = calibrate(step // steps_per_epoch)
    if val_reader is not None and not val_summary:
        # Stopped inside an epoch (max_steps) or resumed at the end: still report val.
        val_summary = validate(step // steps_per_epoch)
    return {
        "params": distributed.host_copy(state["params"]),
        "step": step,
        "epoch": step // steps_per_epoch,
        "val": val_summary,
        "workdir": str(workdir),
        "temperature": temperature,
    }


def restore_run(task: Task, reader: ShardReader, workdir: str | Path, config: TrainConfig):
    """(step, params) of the newest good checkpoint of the run in `workdir` (None if none)."""
    steps_per_epoch = max(batches_per_epoch(reader, config.batch_size), 1)
    tx = optimizer(config, steps_per_epoch)
    example, graph = _first_example(reader, task.graph_fn)
    params = jax.eval_shape(lambda: task.init(jax.random.key(0), example, graph))
    state = {"params": params, "opt_state": jax.eval_shape(tx.init, params)}
    checkpoints = Checkpoints(Path(workdir) / "checkpoints")
    try:
        restored = checkpoints.restore(state)
    finally:
        checkpoints.close()
    if restored is None:
        return None
    check_model_config(task, restored[2], checkpoints.directory / str(restored[0]))
    return restored[0], restored[1]["params"]


def restore_params(task: Task, reader: ShardReader, workdir: str | Path, config: TrainConfig):
    """The parameters of the newest good checkpoint of the run in `workdir` (None if none)."""
    restored = restore_run(task, reader, workdir, config)
    return None if restored is None else restored[1]


__all__ = [
    "Task",
    "TrainConfig",
    "evaluate_task",
    "fit_task_temperature",
    "load_calibration",
    "make_evaluator",
    "make_train_step",
    "optimizer",
    "restore_params",
    "restore_run",
    "save_calibration",
    "train",
]
