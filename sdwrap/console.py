"""What the entry points show on the console.

absl raises `--verbosity` to INFO when it is not given, which lets Orbax print about 15 lines
per checkpoint and JAX its backend probing between the progress bar and the validation lines.
The entry points call `quiet_libraries()` before `app.run`: unless the command line sets
`--verbosity` (0 for INFO, 1 for DEBUG), library logs show from WARNING up.
"""

from __future__ import annotations

from absl import app, flags, logging


def quiet_libraries() -> None:
    def lower_unless_asked() -> None:
        if not flags.FLAGS["verbosity"].present:
            flags.FLAGS.verbosity = logging.WARNING

    # Runs after absl has parsed the flags and raised the verbosity, before main.
    app.call_after_init(lower_unless_asked)
