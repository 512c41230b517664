"""Checkpoints of a training run: Orbax, written atomically, restored from the newest good one.

Layout: `<workdir>/checkpoints/<step>/{state,meta}`. Orbax writes a step into a temporary
directory and renames it when complete, so a run killed mid-save leaves no step directory that
looks finished; leftovers are cleaned when the manager opens. A step that is nevertheless
unreadable (a truncated or corrupted file) is reported by name and skipped in favour of the
newest older step that restores; only when none does is it an error.

Integrity. Orbax's array files carry no checksum of their own: one flipped bit in an array-data
file restores without complaint as a value off by orders of magnitude (or NaN). So `meta` holds
the SHA-256 of the saved state (every leaf's path, dtype, shape and bytes), and a restore whose
state does not hash to it is damage like any other: named by step, and the older step is used.

Disk full. A save that runs out of space raises `NoSpaceError`, one line naming the directory,
the bytes the checkpoint needs and the bytes free, and leaves no partial step behind.
"""

from __future__ import annotations

import hashlib
import logging
import shutil
from pathlib import Path
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp

from sdwrap.disk import NoSpaceError, free_space, is_no_space, megabytes

log = logging.getLogger(__name__)


class CheckpointError(RuntimeError):
    """No checkpoint of a run could be restored."""


DIGEST_KEY = "state_sha256"


def state_digest(state: Any) -> str:
    """SHA-256 over every leaf of `state`: its tree path, dtype, shape and bytes."""
    digest = hashlib.sha256()
    for path, leaf in jax.tree_util.tree_leaves_with_path(state):
        array = np.ascontiguousarray(np.asarray(leaf))
        digest.update(f"{jax.tree_util.keystr(path)}|{array.dtype.str}|{array.shape}|".encode())
        digest.update(array.tobytes())
    return digest.hexdigest()


def _nbytes(state: Any) -> int:
    return sum(np.asarray(leaf).nbytes for leaf in jax.tree.leaves(state))


class Checkpoints:
    """Save / restore (state pytree, JSON metadata) pairs by step."""

    def __init__(self, directory: str | Path, *, keep: int = 3):
        self.directory = Path(directory).resolve()
        options = ocp.CheckpointManagerOptions(
            max_to_keep=keep,
            enable_async_checkpointing=False,
            cleanup_tmp_directories=True,
            create=True,
            # Multi-process runs: every process calls save and restore (Orbax puts barriers
            # between them); process 0 alone writes (the state is replicated, host numpy)
            # and all of them read.
            multiprocessing_options=ocp.options.MultiprocessingOptions(primary_host=0),
        )
        self.manager = ocp.CheckpointManager(
            self.directory, options=options, item_names=("state", "meta")
        )

    def steps(self) -> list[int]:
        self.manager.reload()
        return sorted(self.manager.all_steps())

    def save(self, step: int, state: Any, meta: dict[str, Any]) -> None:
        """Write `state` (host arrays) and `meta` as `step`; `meta` gains the state's digest."""
        if step in self.steps():
            return
        meta = {**meta, DIGEST_KEY: state_digest(state)}
        try:
            self.manager.save(
                step,
                args=ocp.args.Composite(
                    state=ocp.args.StandardSave(state), meta=ocp.args.JsonSave(meta)
                ),
                force=True,
            )
            self.manager.wait_until_finished()
        except Exception as error:
            if not is_no_space(error):
                raise
            self._remove_partial(step)
            raise NoSpaceError(
                f"no space left on device for checkpoint {step} in {self.directory}: it needs "
                f"about {megabytes(_nbytes(state))}, {free_space(self.directory)} free"
            ) from None

    def _remove_partial(self, step: int) -> None:
        if jax.process_index():  # process 0 alone writes, and cleans up
            return
        for leftover in self.directory.glob(f"{step}.orbax-checkpoint-tmp*"):
            shutil.rmtree(leftover, ignore_errors=True)
        if step not in self.steps():
            shutil.rmtree(self.directory / str(step), ignore_errors=True)

    def restore(self, abstract_state: Any) -> tuple[int, Any, dict[str, Any]] | None:
        """(step, state, meta) of the newest step that restores; None if there is none.

        abstract_state: the state's structure (`jax.ShapeDtypeStruct` leaves or arrays).
        Raises `CheckpointError` if steps exist but none of them restores.
        """
        target = jax.tree.map(ocp.utils.to_shape_dtype_struct, abstract_state)
        failures = []
        for step in reversed(self.steps()):
            try:
                restored = self.manager.restore(
                    step,
                    args=ocp.args.Composite(
                        state=ocp.args.StandardRestore(target), meta=ocp.args.JsonRestore()
                    ),
                )
                state, meta = restored.state, dict(restored.meta)
                expected = meta.get(DIGEST_KEY)
                if expected is not None and state_digest(state) != expected:
                    raise CheckpointError(
                        f"its state does not match the {DIGEST_KEY} saved with it (a damaged "
                        "array file)"
                    )
                return step, state, meta
            except Exception as error:  # noqa: BLE001 - any damage means: try the older one
                message = f"checkpoint {self.directory / str(step)} is unreadable: {error!r:.300}"
                log.warning("%s; trying an older one", message)
                print(f"warning: {message}; trying an older one", flush=True)
                failures.append(message)
        if failures:
            raise CheckpointError(
                f"no checkpoint in {self.directory} could be restored:\n" + "\n".join(failures)
            )
        return None

    def close(self) -> None:
        self.manager.close()
