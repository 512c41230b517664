"""benchmarks/train_speed.py's prepared inputs: what one process writes, the measured one loads.

The script is loaded in a process of its own: its absl flags would collide with another
benchmark's loaded by a test in the same pytest worker."""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "train_speed.py"

LOAD = f"""
import importlib.util, pickle
import jax, numpy as np
spec = importlib.util.spec_from_file_location("train_speed", {str(SCRIPT)!r})
train_speed = importlib.util.module_from_spec(spec)
spec.loader.exec_module(train_speed)
"""


def _run(code: str) -> None:
    out = subprocess.run([sys.executable, "-c", LOAD + textwrap.dedent(code)],
                         capture_output=True, text=True)  # fmt: skip
    assert out.returncode == 0, out.stderr[-3000:]


def test_inputs_round_trip_as_host_batches_and_device_parameters(tmp_path):
    _run(f"""
        batches = [{{"xy": np.arange(6.0).reshape(3, 2), "mask": np.array([True, False, True])}}]
        params = {{"dense": {{"kernel": jax.numpy.ones((2, 3)), "bias": jax.numpy.zeros(3)}}}}
        train_speed.save_inputs({str(tmp_path / "inputs.pkl")!r}, batches, params)
        loaded_batches, loaded_params = train_speed.load_inputs({str(tmp_path / "inputs.pkl")!r})
        assert isinstance(loaded_batches[0]["xy"], np.ndarray)
        np.testing.assert_array_equal(loaded_batches[0]["xy"], batches[0]["xy"])
        np.testing.assert_array_equal(loaded_batches[0]["mask"], batches[0]["mask"])
        assert isinstance(loaded_params["dense"]["kernel"], jax.Array)
        np.testing.assert_array_equal(loaded_params["dense"]["kernel"], np.ones((2, 3)))
    """)


def test_a_failed_write_leaves_nothing_behind(tmp_path):
    _run(f"""
        try:
            train_speed.save_inputs({str(tmp_path / "inputs.pkl")!r}, [{{"f": lambda: 0}}], {{}})
        except (pickle.PicklingError, TypeError, AttributeError):
            pass
        else:
            raise AssertionError("an unpicklable input was written")
    """)
    assert list(tmp_path.iterdir()) == []  # neither the file nor its temporary
