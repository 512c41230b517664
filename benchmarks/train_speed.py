"""Training and inference throughput of the learned models on this machine, and the loop's own.

    python benchmarks/train_speed.py [--models=lanegcn,mpp] [--configs=small,paper]
        [--batches=4,32] [--steps=10] [--loop_steps=120] [--schedulers=memory,concurrency]

For every model, config and batch size B, each measurement in a fresh process (so that its peak
memory is its own), on the first B scenes of `--data`'s `--split` (the embedded SUMO val split by
default), for named predictors (`lanegcn`, `mpp`; an SD one such as `mpp_sd`, the README's
main job, also moves each scene into the frame of C* inside its step):
  train     samples/s of the jitted train step the loop runs (`training.loop.make_train_step`:
            forward, loss, backward, Adam update), the median of `--steps` timed steps after two
            untimed ones; compile: the first call (trace and compile) in seconds;
  infer     samples/s of jit(vmap(model.apply)), measured the same way (Cartesian names only:
            wrapped inference is `benchmarks/wrapper_speed.py`'s);
  peak RSS  the process's maximum resident memory (ru_maxrss) after the measurement: its
            imports, its inputs (by default loaded from a file another process prepared,
            `--inputs`), the parameters, compilation (`--compile_cache=warm`: loading) and calls;
  loop      with `--loop_steps` (small configs, their training batch size): steps/s of
            `training.train` itself on the same split (data order, host-side graphs, logging,
            checkpoints; no validation), from its metrics.csv: over the first epoch from step 20
            (every scene's host-side graph built) and over the later epochs (graphs cached),
            between logged steps of one epoch (not the checkpoint and calibration at its end), and
            each as a share of the bare train step's rate: below 100% is time the loop spends
            outside the step (input pipeline, host work, stalls).
Each measurement runs with XLA:CPU's memory-minimising scheduler, as the entry points do
(`sdwrap.xla_cpu`); `--schedulers=memory,concurrency` measures XLA's own default beside it, the
two back to back, as its own rows. The scene sizes are printed: valid agents and agent slots,
valid lane nodes (LaneGCN: graph nodes; MultiPath++: lane points) and their slots, as means over
the batch.
"""

from __future__ import annotations

import csv
import itertools
import json
import os
import pickle
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import jax
import numpy as np
from absl import app, flags

from sdwrap import compile_cache, console, huge_pages, xla_cpu, zoo
from sdwrap.data.shards import ShardReader
from sdwrap.training import loop
from sdwrap.training.data import epoch_batches, prepared_shards

FLAGS = flags.FLAGS
flags.DEFINE_list(
    "models", ["lanegcn", "mpp", "mpp_sd"], "named predictors (sdwrap.zoo); infer: Cartesian only"
)
flags.DEFINE_list("configs", ["small", "paper"], "model configs")
flags.DEFINE_list("batches", ["4", "32"], "batch sizes")
flags.DEFINE_integer("steps", 10, "timed calls per measurement (median)")
flags.DEFINE_integer("loop_steps", 160, "steps of the training loop per small config (0: none)")
flags.DEFINE_integer("distinct", 8, "different batches the timed calls cycle through")
flags.DEFINE_integer("rounds", 2, "measurements of each configuration, alternating (median)")
flags.DEFINE_string("data", "sumo:", "SOURCE:PATH of the scenes")
flags.DEFINE_string("split", "val", "split of --data")
flags.DEFINE_list(
    "paths", ["batch"],
    "batch: the model's whole-batch functions where it has them (LaneGCN: the batch as one "
    "flat graph, sdwrap.models.lanegcn_flat), else vmap; scene: vmap of the per-scene ones",
)  # fmt: skip
flags.DEFINE_list(
    "schedulers", ["memory"],
    "XLA:CPU schedulers to measure (sdwrap.xla_cpu): memory, the entry points' default, and "
    "concurrency, XLA's own default",
)  # fmt: skip
flags.DEFINE_enum(
    "inputs", "prepared", ["prepared", "inline"],
    "prepared: a separate process builds each measurement's batches and initial parameters and "
    "the measured process loads them, as an inference process loads its data and checkpoint; "
    "inline: the measured process builds them (its peak RSS includes the input pipeline's)",
)  # fmt: skip
flags.DEFINE_enum(
    "compile_cache", "off", ["off", "warm"],
    "off: every measured process compiles; warm: JAX's persistent compilation cache "
    "(sdwrap.compile_cache, as the entry points run) is filled by an unmeasured process first, "
    "so the measured one loads its executables (compile [s] is then the load)",
)  # fmt: skip
flags.DEFINE_string("one", "", "internal: MODE:FAMILY:CONFIG:BATCH[:PATH], measured here")
flags.DEFINE_string("prepare", "", "internal: with --one, write its inputs to this file")
flags.DEFINE_string("inputs_file", "", "internal: with --one, the inputs --prepare wrote")

WARMUP = 2


def _reader() -> ShardReader:
    return ShardReader(prepared_shards(FLAGS.data, FLAGS.split, progress=False))


def _batches(task, reader: ShardReader, size: int, count: int, sizes_fn=None) -> list:
    """`count` different ModelBatches of `size` scenes, the loop's first batches (epoch 0 of
    seed 0), so that a step whose cost depends on the scenes is timed on the loop's data."""
    if len(reader) < size * count:
        raise ValueError(
            f"{FLAGS.data} {FLAGS.split} has {len(reader)} scenes, fewer than {count} x {size}"
        )
    batches = epoch_batches(
        reader, size, seed=0, epoch=0, graph_fn=task.graph_fn, sizes_fn=sizes_fn
    )
    return list(itertools.islice(batches, count))


def _sizes(batch) -> dict[str, float]:
    scene = batch.example.scene
    out = {
        "agents": float(np.asarray(scene.agent_mask).sum(-1).mean()),
        "agent_slots": int(np.asarray(scene.agent_mask).shape[-1]),
    }
    graph = batch.graph
    if graph is not None and hasattr(graph, "senders"):
        node_mask = np.asarray(graph.mask).any(-1)
        out["lane_nodes"] = float(node_mask.sum(-1).mean())
        out["lane_slots"] = int(node_mask.shape[-1])
        out["extra_edges"] = float(np.asarray(graph.extra_mask).sum(-1).mean())
        out["extra_slots"] = int(np.asarray(graph.extra_mask).shape[-1])
    else:
        points = np.asarray(scene.lane_point_mask)
        out["lane_nodes"] = float(points.reshape(points.shape[0], -1).sum(-1).mean())
        out["lane_slots"] = int(points[0].size)
    return out


def _timed(fn, steps: int, warmup: int = WARMUP) -> tuple[float, list[float], dict]:
    """(seconds of the first call, the timed seconds of `steps` calls after `warmup` in all,
    the process's system seconds and minor page faults per timed call)."""
    began = time.perf_counter()
    jax.block_until_ready(fn())
    first = time.perf_counter() - began
    for _ in range(warmup - 1):
        jax.block_until_ready(fn())
    times = []
    before = resource.getrusage(resource.RUSAGE_SELF)
    for _ in range(steps):
        began = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - began)
    after = resource.getrusage(resource.RUSAGE_SELF)
    kernel = {
        "sys_s_per_call": (after.ru_stime - before.ru_stime) / steps,
        "faults_per_call": (after.ru_minflt - before.ru_minflt) / steps,
    }
    return first, times, kernel


def _inference_sizes(net):
    """The flat sizes of an inference batch, from its scenes as they are."""

    def sizes(examples, graphs):
        return net.batch_sizes(examples.scene, graphs)

    return sizes


def _task_and_model(name: str, config: str) -> tuple:
    family, _, _ = zoo.parse_model_name(name)
    return zoo.task(name, config), zoo.model(family, config)


def build_inputs(mode: str, task, net, size: int, path="batch") -> tuple:
    """(the `--distinct` batches a measurement cycles through, the initial parameters)."""
    reader = _reader()
    sizes_fn = None
    if path == "batch" and mode == "train":
        sizes_fn = task.batch_sizes
    elif path == "batch" and net.batch_sizes is not None:  # MultiPath++ has no flat batch
        sizes_fn = _inference_sizes(net)
    batches = _batches(task, reader, size, FLAGS.distinct, sizes_fn)
    batch = batches[0]
    one = jax.tree.map(lambda x: x[0], batch.example)
    graph = jax.tree.map(lambda x: x[0], batch.graph)
    if mode == "train":
        params = task.init(jax.random.key(0), one, graph)
    elif mode == "infer":
        params = net.init(jax.random.key(0), one.scene, graph)
    else:
        raise ValueError(f"mode {mode!r}: expected train or infer")
    return batches, params


def save_inputs(file: str, batches: list, params) -> None:
    """The inputs as numpy arrays in one pickle, written whole or not at all."""
    host = jax.tree.map(np.asarray, (batches, params))
    with tempfile.NamedTemporaryFile("wb", dir=Path(file).parent, delete=False) as f:
        try:
            pickle.dump(host, f, protocol=pickle.HIGHEST_PROTOCOL)
        except BaseException:
            os.unlink(f.name)
            raise
    os.replace(f.name, file)


def load_inputs(file: str) -> tuple:
    with open(file, "rb") as f:
        batches, params = pickle.load(f)
    return batches, jax.device_put(params)


def measure_one(mode: str, name: str, config: str, size: int, steps: int, path="batch",
                inputs_file: str = "") -> dict:  # fmt: skip
    """One measurement in this process (see the module docstring), on the inputs that
    `save_inputs` wrote to `inputs_file`, or built here."""
    task, net = _task_and_model(name, config)
    if inputs_file:
        batches, params = load_inputs(inputs_file)
    else:
        batches, params = build_inputs(mode, task, net, size, path)
    family, _, _ = zoo.parse_model_name(name)
    row = {"mode": mode, "model": name, "config": config, "batch": size, **_sizes(batches[0])}
    turn = itertools.count()
    if mode == "train":
        tx = loop.optimizer(zoo.train_config(family, config), 1000)
        state = {"params": params, "opt_state": tx.init(params)}
        step = loop.make_train_step(task, tx)
        key = jax.random.key(1)
        # The step's own output feeds the next call, as in the loop.
        holder = {"state": state}

        def call():
            holder["state"], stats = step(holder["state"], batches[next(turn) % len(batches)], key)
            return stats["loss"]

    elif mode == "infer":
        if net.batch_apply is not None:
            apply = jax.jit(net.batch_apply, static_argnums=3)
        else:
            apply = jax.jit(lambda p, s, g, _: jax.vmap(net.apply, in_axes=(None, 0, 0))(p, s, g))

        def call():
            b = batches[next(turn) % len(batches)]
            return apply(params, b.example.scene, b.graph, b.sizes).trajectories

    else:
        raise ValueError(f"mode {mode!r}: expected train or infer")
    row["path"] = "batch" if any(b.sizes is not None for b in batches) else "scene"
    # Every batch's sizes compile before the timed calls (a step compiles once per value).
    warmup = len(batches) if row["path"] == "batch" else WARMUP
    first, times, kernel = _timed(call, steps, warmup)
    median = statistics.median(times)
    row.update(
        **kernel,
        compile_s=first - median,
        samples_per_s=size / median,
        step_s_min=min(times),
        step_s_max=max(times),
        peak_rss_gb=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20,
    )
    return row


def loop_rate(name: str, steps: int) -> dict:
    """steps/s of `training.train` between step 20 and `steps`, from its metrics.csv."""
    reader = _reader()
    config = zoo.train_config(name, "small", max_steps=steps, progress=False,
                              checkpoint_every=10**9, calibration_scenes=32)  # fmt: skip
    with tempfile.TemporaryDirectory() as workdir:
        loop.train(zoo.task(name, "small"), reader, None, config, workdir)
        rates = {}
        with open(Path(workdir) / "metrics.csv") as f:
            for r in csv.DictReader(f):
                if r["split"] == "train" and r["metric"] == "samples_per_s":
                    rates[int(r["step"])] = float(r["value"])
    b = config.batch_size
    per_epoch = len(reader) // b

    def seconds_at(step: int) -> float:
        # The logged rate is cumulative since the loop began: t(step) = step * B / rate(step).
        return step * b / rates[step]

    def rate(first: int, last: int) -> float:
        # Only the stretches between two logged steps of one epoch: the checkpoint and the
        # calibration at an epoch's end are not the input pipeline's.
        logged = sorted(s for s in rates if first <= s <= last)
        pairs = [
            (s, t)
            for s, t in itertools.pairwise(logged)
            if (s - 1) // per_epoch == (t - 1) // per_epoch
        ]
        steps = sum(t - s for s, t in pairs)
        return steps / sum(seconds_at(t) - seconds_at(s) for s, t in pairs)

    last = max(rates)
    out = {"model": name, "batch": b, "steps_per_epoch": per_epoch}
    # The first epoch builds every scene's host-side graph; later ones read GraphCache.
    out["loop_steps_per_s"] = rate(20, min(last, per_epoch))
    if last >= per_epoch + 20:
        out["later_epochs_steps_per_s"] = rate(per_epoch + 1, last)
    return out


def _subprocess(args: list[str], scheduler: str = "memory", cache_dir: str = "") -> dict:
    if scheduler not in ("memory", "concurrency"):
        raise ValueError(f"--schedulers: {scheduler!r}; expected memory or concurrency")
    command = [sys.executable, __file__, *args]
    env = {**os.environ, xla_cpu.ENV_SWITCH: "1" if scheduler == "memory" else "0"}
    if cache_dir:
        env[compile_cache.ENV_DIR] = cache_dir
    out = subprocess.run(command, capture_output=True, text=True, env=env)
    if out.returncode:
        raise RuntimeError(f"{' '.join(args)} failed:\n{out.stderr[-3000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def _load() -> str:
    one, five, _ = os.getloadavg()
    return f"load average {one:.2f} (1 min), {five:.2f} (5 min) on {os.cpu_count()} CPUs"


def main(argv):
    del argv
    if FLAGS.one:
        mode, name, config, size, *path = FLAGS.one.split(":")
        if mode == "loop":
            print(json.dumps(loop_rate(name, int(size))))
        elif FLAGS.prepare:
            task, net = _task_and_model(name, config)
            save_inputs(FLAGS.prepare, *build_inputs(mode, task, net, int(size), *path))
            print(json.dumps({"prepared": FLAGS.prepare}))
        else:
            if FLAGS.compile_cache == "warm" and compile_cache.enable() is None:
                raise SystemExit(f"--compile_cache=warm, but {compile_cache.ENV_SWITCH} is off")
            row = measure_one(mode, name, config, int(size), FLAGS.steps, *path,
                              inputs_file=FLAGS.inputs_file)  # fmt: skip
            print(json.dumps(row))
        return
    _reader()  # prepare the shards once, before the timed processes
    print(
        f"# Training and inference throughput: {jax.default_backend()}, {_load()}; inputs "
        f"{FLAGS.inputs}, compilation cache {FLAGS.compile_cache}"
    )
    common = [
        f"--data={FLAGS.data}", f"--split={FLAGS.split}", f"--steps={FLAGS.steps}",
        f"--distinct={FLAGS.distinct}",
    ]  # fmt: skip
    jobs = [
        f"{mode}:{name}:{config}:{size}:{path}"
        for name in FLAGS.models
        for config in FLAGS.configs
        for size in FLAGS.batches
        for mode in (("train", "infer") if name in zoo.FAMILIES else ("train",))
        for path in FLAGS.paths
    ]
    if FLAGS.loop_steps and "small" in FLAGS.configs:
        jobs += [f"loop:{name}:small:{FLAGS.loop_steps}" for name in FLAGS.models]
        # The bare step at each loop's own batch size, for the loop / bare ratio.
        sizes = {n: zoo.train_config(n, "small").batch_size for n in FLAGS.models}
        path = FLAGS.paths[0]
        jobs += [
            f"train:{n}:small:{b}:{path}"
            for n, b in sizes.items()
            if f"train:{n}:small:{b}:{path}" not in jobs
        ]
    # Rounds alternate over the configurations, so that a slow spell of the machine does not
    # fall on one configuration only; each cell is the median over the rounds.
    # With two schedulers, a job is JOB@SCHEDULER and the two run back to back.
    jobs = [f"{job}@{s}" for job in jobs for s in FLAGS.schedulers]
    results: dict[str, list[dict]] = {job: [] for job in jobs}
    scratch = tempfile.TemporaryDirectory(prefix="train_speed_")
    extra: dict[str, list[str]] = {}
    cache_dirs: dict[str, str] = {}
    for i, job in enumerate(jobs):
        one, scheduler = job.split("@")
        extra[job] = [f"--compile_cache={FLAGS.compile_cache}"]
        if one.startswith("loop:"):
            continue
        if FLAGS.inputs == "prepared":
            file = os.path.join(scratch.name, one.replace(":", "_") + ".pkl")
            if not os.path.exists(file):
                _subprocess([f"--one={one}", f"--prepare={file}", *common])
            extra[job].append(f"--inputs_file={file}")
        if FLAGS.compile_cache == "warm":
            cache_dirs[job] = os.path.join(scratch.name, f"jax_cache_{i}")
            _subprocess([f"--one={one}", *common, *extra[job]], scheduler, cache_dirs[job])
    for round_ in range(FLAGS.rounds):
        for job in jobs:
            one, scheduler = job.split("@")
            row = _subprocess(
                [f"--one={one}", *common, *extra[job]], scheduler, cache_dirs.get(job, "")
            )
            results[job].append(row)
            rate = row.get("samples_per_s", row.get("loop_steps_per_s"))
            print(f"round {round_ + 1}: {job}: {rate:.3f}", flush=True)

    def cell(job: str, key: str) -> tuple[float, float, float]:
        values = [r[key] for r in results[job]]
        return statistics.median(values), min(values), max(values)

    print(
        f"\n| mode | model | config | batch | path | XLA scheduler | samples/s (median of "
        f"{FLAGS.rounds}, min-max) | compile [s] | peak RSS [GB] | agents / slots | "
        "lane nodes / slots |\n|---|---|---|---|---|---|---|---|---|---|---|"
    )
    for job in jobs:
        if job.startswith("loop:"):
            continue
        r = results[job][0]
        rate, low, high = cell(job, "samples_per_s")
        print(
            f"| {r['mode']} | {r['model']} | {r['config']} | {r['batch']} | {r['path']} "
            f"| {job.split('@')[1]} | {rate:.2f} "
            f"({low:.2f}-{high:.2f}) | {cell(job, 'compile_s')[0]:.1f} | "
            f"{max(x['peak_rss_gb'] for x in results[job]):.2f} | {r['agents']:.1f} / "
            f"{r['agent_slots']} | {r['lane_nodes']:.0f} / {r['lane_slots']} |"
        )
    if FLAGS.loop_steps and "small" in FLAGS.configs:
        print(
            "\n| loop | XLA scheduler | batch | bare step steps/s | loop, first epoch | "
            "loop / bare | loop, later epochs | loop / bare |\n|---|---|---|---|---|---|---|---|"
        )
        for name, scheduler in itertools.product(FLAGS.models, FLAGS.schedulers):
            loop_job = f"loop:{name}:small:{FLAGS.loop_steps}@{scheduler}"
            b = results[loop_job][0]["batch"]
            bare_job = f"train:{name}:small:{b}:{FLAGS.paths[0]}@{scheduler}"
            bare_rate = cell(bare_job, "samples_per_s")[0] / b
            cells = []
            for key in ("loop_steps_per_s", "later_epochs_steps_per_s"):
                if key not in results[loop_job][0]:
                    cells += ["-", "-"]
                    continue
                value = cell(loop_job, key)[0]
                cells += [f"{value:.3f}", f"{100 * value / bare_rate:.0f}%"]
            print(
                f"| {name} small | {scheduler} | {b} | {bare_rate:.3f} | "
                + " | ".join(cells)
                + " |"
            )
    scratch.cleanup()
    print(f"\n{_load()} at the end")


if __name__ == "__main__":
    huge_pages.reexec()
    xla_cpu.configure()
    console.quiet_libraries()
    app.run(main)
