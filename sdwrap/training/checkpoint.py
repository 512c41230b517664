"""Checkpoints of a training run: Orbax, written atomically, restored from the newest good one.

Layout: `<workdir>/checkpoints/<step>/{state,meta}`. Orbax writes a step into a temporary
directory and renames it when complete, so a run killed mid-save leaves no step directory that
looks finished; leftovers are cleaned when the manager opens. A step that is nevertheless
unreadable (a truncated or corrupted file) is reported by name and skipped in favour of the
newest older step that restores; only when none does is it an error.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import jax
import orbax.checkpoint as ocp

log = logging.getLogger(__name__)


class CheckpointError(RuntimeError):
    """No checkpoint of a run could be restored."""


class Checkpoints:
    """Save / restore (state pytree, JSON metadata) pairs by step."""

    def __init__(self, directory: str | Path, *, keep: int = 3):
        self.directory = Path(directory).resolve()
        options = ocp.CheckpointManagerOptions(
            max_to_keep=keep,
            enable_async_checkpointing=False,
            cleanup_tmp_directories=True,
            create=True,
        )
        self.manager = ocp.CheckpointManager(
            self.directory, options=options, item_names=("state", "meta")
        )

    def steps(self) -> list[int]:
        self.manager.reload()
        return sorted(self.manager.all_steps())

    def save(self, step: int, state: Any, meta: dict[str, Any]) -> None:
        if step in self.steps():
            return
        self.manager.save(
            step,
            args=ocp.args.Composite(
                state=ocp.args.StandardSave(state), meta=ocp.args.JsonSave(meta)
            ),
            force=True,
        )
        self.manager.wait_until_finished()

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
                return step, restored.state, dict(restored.meta)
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
