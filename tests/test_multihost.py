"""Multi-host data parallelism, on one machine: two processes with one CPU device each, joined by
`sdwrap.training.distributed` (gloo collectives over localhost), train to the parameters of one
process with two devices; process 0 alone writes the checkpoint, and every process restores it."""

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
TIMEOUT_S = 300

# argv: train shards, val shards, workdir[, coordinator, processes, process id]
WORKER = """
import json, sys, numpy as np
from sdwrap.training import distributed
if len(sys.argv) > 4:
    distributed.initialize(sys.argv[4], int(sys.argv[5]), int(sys.argv[6]), timeout_s=120)
import jax
from sdwrap.data.shards import ShardReader
from sdwrap.training import TrainConfig, restore_params, train
from sdwrap.training.tasks import lane_scorer_task
task, _ = lane_scorer_task()
config = TrainConfig(epochs=1, batch_size=8, optimizer="sgd", learning_rate=0.1, progress=False)
reader, workdir = ShardReader(sys.argv[1]), sys.argv[3]
out = train(task, reader, ShardReader(sys.argv[2]), config, workdir)
process = jax.process_index()
np.savez(f"{workdir}/params{process}.npz", *jax.tree.leaves(out["params"]))
restored = restore_params(task, reader, workdir, config)
pairs = zip(jax.tree.leaves(restored), jax.tree.leaves(out["params"]), strict=True)
print("RESULT " + json.dumps({
    "process": process, "processes": jax.process_count(), "devices": jax.device_count(),
    "local_devices": jax.local_device_count(), "step": out["step"], "val": out["val"],
    "restores": all(np.array_equal(np.asarray(a), b) for a, b in pairs),
}), flush=True)
"""


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


def start(args, devices: int) -> subprocess.Popen:
    env = {**os.environ, "XLA_FLAGS": f"--xla_force_host_platform_device_count={devices}"}
    return subprocess.Popen(
        [sys.executable, "-c", WORKER, *map(str, args)], cwd=ROOT, env=env,
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip


def finish(processes: list[subprocess.Popen]) -> list[dict]:
    """The RESULT of every process; all are killed if any fails or outlasts TIMEOUT_S (the
    others would wait for it in a collective)."""
    results = []
    try:
        for proc in processes:
            stdout, stderr = proc.communicate(timeout=TIMEOUT_S)
            assert proc.returncode == 0, stderr[-3000:]
            lines = [line for line in stdout.splitlines() if line.startswith("RESULT ")]
            assert lines, stdout[-2000:] + stderr[-2000:]
            results.append(json.loads(lines[-1].removeprefix("RESULT ")))
    finally:
        for proc in processes:
            if proc.poll() is None:
                proc.kill()
                proc.communicate()
    return results


def test_two_processes_give_the_two_device_result_and_one_checkpoint(tiny_shards, tmp_path):
    """SGD, as in test_training's two-device test: the parameters are a smooth function of the
    gradients, so reduction-order rounding stays at rounding size."""
    data = [tiny_shards["train"], tiny_shards["val"]]
    single_dir, multi_dir = tmp_path / "one_process", tmp_path / "two_processes"
    [single] = finish([start([*data, single_dir], devices=2)])
    coordinator = f"localhost:{free_port()}"
    multi = finish([start([*data, multi_dir, coordinator, 2, i], devices=1) for i in (0, 1)])

    assert (single["processes"], single["devices"]) == (1, 2)
    for process, result in enumerate(multi):
        assert result["process"] == process
        assert (result["processes"], result["devices"], result["local_devices"]) == (2, 2, 1)
        assert result["step"] == single["step"] > 0
        assert result["restores"]
        assert result["val"].keys() == single["val"].keys()
        for name, value in single["val"].items():
            np.testing.assert_allclose(result["val"][name], value, rtol=1e-5)
    reference = np.load(single_dir / "params0.npz")
    mine, theirs = (np.load(multi_dir / f"params{i}.npz") for i in (0, 1))
    for key in reference:
        np.testing.assert_array_equal(mine[key], theirs[key])  # replicated: one value
        np.testing.assert_allclose(mine[key], reference[key], rtol=2e-4, atol=2e-6)

    # One writer: the same checkpoint steps as the one-process run, and array data only from
    # process 0 (Orbax's OCDBT store keeps each writing process's data in its own directory).
    steps = sorted(p.name for p in (single_dir / "checkpoints").iterdir() if p.name.isdigit())
    assert steps and steps == sorted(
        p.name for p in (multi_dir / "checkpoints").iterdir() if p.name.isdigit()
    )
    for step in steps:
        state = multi_dir / "checkpoints" / step / "state"
        assert [p.name for p in state.glob("ocdbt.process_*")] == ["ocdbt.process_0"]
    assert not list((multi_dir / "checkpoints").glob("*tmp*"))

    # One log: process 0 alone writes metrics.csv, so it holds the one-process run's rows.
    def rows(workdir, split):
        lines = (workdir / "metrics.csv").read_text().splitlines()
        return [line.split(",")[3] for line in lines if f",{split}," in line]

    assert rows(multi_dir, "val") == rows(single_dir, "val")
    assert rows(multi_dir, "train") == rows(single_dir, "train")
