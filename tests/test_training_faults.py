"""Faults injected into training runs: a flipped bit in a checkpoint, a malformed or torn
metrics.csv, two runs on one workdir, a full disk during a checkpoint, a non-finite loss after a
restore; and what a user sees: TensorBoard events, no library INFO flood on the console."""

import os
import random
import shutil
import signal
import socket
import struct
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest
from roads import AV2_SAMPLE

from sdwrap.data.shards import ShardReader
from sdwrap.disk import NoSpaceError
from sdwrap.training import Checkpoints, TrainConfig, train
from sdwrap.training.lock import LOCK_NAME, WorkdirLock, WorkdirLocked
from sdwrap.training.tasks import lane_scorer_task

ROOT = Path(__file__).resolve().parents[1]
CONFIG = TrainConfig(epochs=2, batch_size=8, learning_rate=1e-3, checkpoint_every=3, progress=False)
STOP_AT_6 = TrainConfig(**{**CONFIG.__dict__, "max_steps": 6})


@pytest.fixture(scope="module")
def reader(tiny_shards):
    return ShardReader(tiny_shards["train"])


@pytest.fixture(scope="module")
def whole(reader, tmp_path_factory):
    """The uninterrupted run every resumed one must reproduce."""
    task, _ = lane_scorer_task()
    return train(task, reader, None, CONFIG, tmp_path_factory.mktemp("whole"))


def leaves_equal(a, b):
    pairs = zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True)
    return all(np.array_equal(x, y) for x, y in pairs)


def _array_file(step_dir: Path) -> Path:
    """The largest array-data file of a checkpoint step (Orbax OCDBT's `d/` chunks)."""
    files = [p for p in (step_dir / "state").rglob("*") if p.is_file() and p.parent.name == "d"]
    return max(files, key=lambda p: p.stat().st_size)


def _flip_bit(path: Path, seed: int) -> None:
    data = bytearray(path.read_bytes())
    bit = random.Random(seed).randrange(len(data) * 8)
    data[bit // 8] ^= 1 << (bit % 8)
    path.write_bytes(bytes(data))


def test_every_flipped_bit_in_the_array_data_is_caught_and_the_older_step_used(tmp_path):
    rng = np.random.default_rng(0)
    state = {"w": rng.normal(size=(64, 256)).astype(np.float32), "b": np.ones(7, np.float32)}
    clean = tmp_path / "clean"
    checkpoints = Checkpoints(clean)
    checkpoints.save(1, state, {"step": 1})
    checkpoints.save(2, state, {"step": 2})
    checkpoints.close()
    for seed in range(16):
        trial = tmp_path / f"trial{seed}"
        shutil.copytree(clean, trial)
        _flip_bit(_array_file(trial / "2"), seed)
        checkpoints = Checkpoints(trial)
        step, restored, _ = checkpoints.restore(state)
        checkpoints.close()
        assert step == 1, f"bit flip {seed} in step 2 went unnoticed"
        assert leaves_equal(restored, state)


def test_a_resumed_run_after_a_bit_flip_falls_back_and_ends_bit_identical(
    reader, whole, tmp_path, capsys
):
    task, _ = lane_scorer_task()
    train(task, reader, None, STOP_AT_6, tmp_path)
    _flip_bit(_array_file(tmp_path / "checkpoints" / "6"), seed=0)
    resumed = train(task, reader, None, CONFIG, tmp_path, resume=True)
    out = capsys.readouterr().out
    # Which of Orbax's files is largest, and so where the bit lands, varies between runs: a flip
    # in compressed data fails TensorStore's read, one in raw float data fails state_sha256.
    # Either way the warning names the step and the run falls back to step 3.
    assert f"checkpoint {tmp_path / 'checkpoints' / '6'} is unreadable" in out
    assert leaves_equal(resumed["params"], whole["params"])


def test_a_non_finite_loss_after_a_restore_names_the_checkpoint(reader, tmp_path):
    task, _ = lane_scorer_task()
    train(task, reader, None, TrainConfig(**{**CONFIG.__dict__, "max_steps": 3}), tmp_path)
    checkpoints = Checkpoints(tmp_path / "checkpoints")
    params = jax.eval_shape(lambda: task.init(jax.random.key(0), *_example(reader)))
    step, state, meta = checkpoints.restore(_abstract_state(params))
    state = {**state, "params": jax.tree.map(lambda x: np.full_like(x, np.nan), state["params"])}
    shutil.rmtree(tmp_path / "checkpoints" / str(step))
    checkpoints.save(step, jax.device_get(state), meta)  # a sound file holding a diverged state
    checkpoints.close()
    with pytest.raises(FloatingPointError, match=f"after restoring .*checkpoints/{step}"):
        train(task, reader, None, CONFIG, tmp_path, resume=True)


def _example(reader):
    example = reader[0].example
    return jax.tree.map(np.asarray, example), None


def _abstract_state(params):
    from sdwrap.training.loop import optimizer

    tx = optimizer(CONFIG, 1)
    return {"params": params, "opt_state": jax.eval_shape(tx.init, params)}


def test_a_torn_last_metrics_row_is_dropped_with_a_warning(reader, whole, tmp_path, capsys):
    task, _ = lane_scorer_task()
    train(task, reader, None, STOP_AT_6, tmp_path)
    path = tmp_path / "metrics.csv"
    path.write_text(path.read_text() + "6,0,train,lo")  # a kill in the middle of a write
    resumed = train(task, reader, None, CONFIG, tmp_path, resume=True)
    assert "dropped a torn last line" in capsys.readouterr().out
    assert leaves_equal(resumed["params"], whole["params"])
    assert ",train,lo\n" not in path.read_text()


def test_a_malformed_metrics_row_is_an_error_naming_the_line(reader, tmp_path):
    task, _ = lane_scorer_task()
    train(task, reader, None, STOP_AT_6, tmp_path)
    path = tmp_path / "metrics.csv"
    lines = path.read_text().splitlines(keepends=True)
    lines.insert(3, "garbage line\n")
    path.write_text("".join(lines))
    with pytest.raises(ValueError, match=r"metrics\.csv:4: malformed row 'garbage line'"):
        train(task, reader, None, CONFIG, tmp_path, resume=True)


HOLD_AT_STEP_3 = """
import sys, time
from sdwrap.data.shards import ShardReader
from sdwrap.training import TrainConfig, train, loop
from sdwrap.training.tasks import lane_scorer_task
save = loop.Checkpoints.save
def save_then_wait(self, step, state, meta):
    save(self, step, state, meta)
    if step == 3:
        print("holding", flush=True)
        time.sleep(600)
loop.Checkpoints.save = save_then_wait
task, _ = lane_scorer_task()
config = TrainConfig(epochs=2, batch_size=8, learning_rate=1e-3, checkpoint_every=3,
                     progress=False)
train(task, ShardReader(sys.argv[1]), None, config, sys.argv[2])
"""


def test_a_second_run_on_a_workdir_refuses_and_a_dead_holder_is_taken_over(
    tiny_shards, reader, whole, tmp_path, capsys
):
    first = subprocess.Popen(
        [sys.executable, "-c", HOLD_AT_STEP_3, str(tiny_shards["train"]), str(tmp_path)],
        cwd=ROOT, stdout=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        assert first.stdout.readline().strip() == "holding"
        task, _ = lane_scorer_task()
        with pytest.raises(WorkdirLocked, match=f"pid {first.pid}"):
            train(task, reader, None, CONFIG, tmp_path, resume=True)
    finally:
        first.send_signal(signal.SIGKILL)
        first.wait(timeout=60)
    assert (tmp_path / LOCK_NAME).exists()  # a killed run cannot remove its lock
    resumed = train(task, reader, None, CONFIG, tmp_path, resume=True)
    assert f"stale lock {tmp_path / LOCK_NAME} of pid {first.pid}" in capsys.readouterr().out
    assert leaves_equal(resumed["params"], whole["params"])
    assert not (tmp_path / LOCK_NAME).exists()


def test_a_lock_from_another_host_is_never_taken_over(tmp_path):
    (tmp_path / LOCK_NAME).write_text('{"pid": 1, "host": "elsewhere", "started": 0}')
    with pytest.raises(WorkdirLocked, match="pid 1 on host elsewhere"):
        WorkdirLock(tmp_path).acquire()


def _no_partial_checkpoint(directory: Path, step: int) -> bool:
    names = {p.name for p in directory.iterdir()} if directory.exists() else set()
    return not any(n == str(step) or n.startswith(f"{step}.orbax-checkpoint-tmp") for n in names)


def test_a_full_disk_during_a_checkpoint_is_one_line_and_leaves_nothing_partial(
    reader, whole, tmp_path, monkeypatch
):
    """tensorstore's own error, raised from inside Orbax's save once it has begun writing."""
    import orbax.checkpoint as ocp

    save = ocp.CheckpointManager.save

    def save_until_full(self, step, *args, **kwargs):
        if step == 6:
            (Path(self.directory) / f"{step}.orbax-checkpoint-tmp").mkdir()
            raise ValueError(
                'RESOURCE_EXHAUSTED: Error writing "params/w/0.0" in OCDBT database: Failed to '
                "write 527434 bytes to file 14: No space left on device [os_error_code='28']"
            )
        return save(self, step, *args, **kwargs)

    monkeypatch.setattr(ocp.CheckpointManager, "save", save_until_full)
    task, _ = lane_scorer_task()
    with pytest.raises(NoSpaceError) as caught:
        train(task, reader, None, CONFIG, tmp_path)
    message = str(caught.value)
    assert "\n" not in message
    assert f"checkpoint 6 in {tmp_path / 'checkpoints'}" in message
    assert " MB, " in message and "MB free" in message
    assert _no_partial_checkpoint(tmp_path / "checkpoints", 6)
    assert not (tmp_path / LOCK_NAME).exists()
    monkeypatch.setattr(ocp.CheckpointManager, "save", save)
    resumed = train(task, reader, None, CONFIG, tmp_path, resume=True)  # space freed
    assert leaves_equal(resumed["params"], whole["params"])


@pytest.fixture
def small_filesystem(tmp_path):
    """A real 1 MB tmpfs (needs root; skipped elsewhere)."""
    mount = tmp_path / "tmpfs"
    mount.mkdir()
    done = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(mount)], capture_output=True
    )
    if done.returncode:
        pytest.skip("cannot mount a tmpfs here")
    yield mount
    subprocess.run(["umount", str(mount)], check=False)


def test_a_real_full_disk_during_a_checkpoint(small_filesystem):
    state = {"w": np.random.default_rng(0).normal(size=(512, 1024)).astype(np.float32)}
    checkpoints = Checkpoints(small_filesystem / "checkpoints")
    with pytest.raises(NoSpaceError, match=r"checkpoint 1 .* needs about 2\.1 MB"):
        checkpoints.save(1, state, {"step": 1})
    checkpoints.close()
    assert _no_partial_checkpoint(small_filesystem / "checkpoints", 1)


def _scalars(directory: Path) -> dict[str, list[tuple[int, float]]]:
    """Scalars of the TensorBoard event files in `directory` (TFRecord-framed `Event`s)."""
    from tensorboardX.proto import event_pb2

    found: dict[str, list[tuple[int, float]]] = {}
    for path in sorted(directory.glob("events.out.tfevents.*")):
        data = path.read_bytes()
        at = 0
        while at < len(data):
            (length,) = struct.unpack("<Q", data[at : at + 8])
            event = event_pb2.Event.FromString(data[at + 12 : at + 12 + length])
            at += 12 + length + 4
            for value in event.summary.value:
                found.setdefault(value.tag, []).append((event.step, value.simple_value))
    return found


@pytest.fixture(scope="module")
def readers_val(tiny_shards):
    return ShardReader(tiny_shards["train"]), ShardReader(tiny_shards["val"])


def test_tensorboard_gets_loss_learning_rate_throughput_and_val_metrics(readers_val, tmp_path):
    task, _ = lane_scorer_task()
    train(task, readers_val[0], readers_val[1], CONFIG, tmp_path)
    scalars = _scalars(tmp_path)
    for tag in ("train/loss", "train/learning_rate", "train/samples_per_s", "val/top1_accuracy"):
        assert scalars.get(tag), f"no {tag} in {sorted(scalars)}"
    assert scalars["train/learning_rate"][0][1] == pytest.approx(CONFIG.learning_rate)


def _av2_two_logs(tmp: Path) -> Path:
    """Two links to the Argoverse 2 sample: one unit trains, one validates."""
    data = tmp / "av2"
    for name in ("a", "b"):
        data.mkdir(exist_ok=True)
        if not (data / name).exists():
            (data / name).symlink_to(AV2_SAMPLE, target_is_directory=True)
    return data


def _train_command(tmp: Path, *flags: str) -> subprocess.CompletedProcess:
    """A one-epoch lane-scorer run on `_av2_two_logs`, its shard cache under `tmp`."""
    env = {**os.environ, "SDWRAP_CACHE": str(tmp / "cache")}
    return subprocess.run(
        [sys.executable, "experiments/train.py", "--model=lane_scorer",
         f"--data=av2:{_av2_two_logs(tmp)}", "--batch_size=1", "--epochs=1",
         "--report_scenes=0", "--noprogress", *flags],
        cwd=ROOT, env=env, capture_output=True, text=True, timeout=600,
    )  # fmt: skip


def test_a_run_lands_under_runs_and_records_what_it_was_trained_on(tmp_path):
    """`--runs` roots the default workdir; run.json names the data (the benchmark's header
    quotes it), so rows trained on another dataset than the default are never mistaken."""
    from sdwrap import zoo

    runs = tmp_path / "runs"
    done = _train_command(tmp_path, f"--runs={runs}")
    assert done.returncode == 0, done.stderr[-3000:]
    assert zoo.trained("lane_scorer", runs)
    data = f"av2:{_av2_two_logs(tmp_path)}"
    assert zoo.training_data("lane_scorer", runs) == data
    assert zoo.describe_training_data(["lane_scorer", "mpp"], runs) == (
        f"{data} (lane scorer); not recorded (MultiPath++)"
    )


VERBOSE_CHECKPOINT = """
import sys
import numpy as np
from absl import app
from sdwrap import console
from sdwrap.training import Checkpoints
def main(argv):
    Checkpoints(argv[1]).save(1, {"w": np.ones(3)}, {})
console.quiet_libraries()
app.run(main)
"""


@pytest.mark.parametrize("flags", [[], ["--verbosity=0"]])
def test_library_info_logs_show_when_asked_for(tmp_path, flags):
    done = subprocess.run(
        [sys.executable, "-c", VERBOSE_CHECKPOINT, *flags, str(tmp_path / "c")], cwd=ROOT,
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr[-2000:]
    assert ("checkpoint_manager.py" in done.stderr) == bool(flags)


def test_the_command_line_says_the_workdir_is_in_use_in_one_line(tmp_path):
    workdir = tmp_path / "run"
    workdir.mkdir()
    holder = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(600)"])
    try:
        WorkdirLock(workdir).path.write_text(
            f'{{"pid": {holder.pid}, "host": "{socket.gethostname()}", "started": 0}}'
        )
        done = _train_command(tmp_path, f"--workdir={workdir}")
    finally:
        holder.kill()
        holder.wait()
    assert done.returncode != 0
    assert "Traceback" not in done.stderr
    # No library INFO lines either (JAX announces its backends at INFO on first use).
    assert "Unable to initialize backend" not in done.stderr
    assert done.stderr.strip().splitlines()[-1] == (
        f"error: {workdir} is in use by a running training (pid {holder.pid} on "
        f"{socket.gethostname()}); wait for it to end or choose another --workdir"
    )
