"""examples/wrap_your_model.py, the user's recipe, runs end to end at tiny size (CPU)."""

import ast
import importlib.util
import math
from pathlib import Path

import jax
import numpy as np
import pytest

import sdwrap
from sdwrap.data.shards import ShardReader

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "wrap_your_model.py"
# The only imports from sdwrap's submodules the example may make (in its `data` function).
DATA_IMPORTS = {("sdwrap.data.shards", "ShardReader"), ("sdwrap.training.data", "prepared_shards")}


@pytest.fixture(scope="module")
def example():
    # examples/ is not a package; load the file as a module (once: it defines absl flags).
    spec = importlib.util.spec_from_file_location("wrap_your_model", EXAMPLE)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def trained(example, tiny_shards):
    train, val = ShardReader(tiny_shards["train"]), ShardReader(tiny_shards["val"])
    out = example.run(
        train, val, steps=30, batch_size=8, max_scenes=3, hidden=32, seed=0, powers=(5,)
    )
    return out, val


def test_example_trains_and_scores_both_rows_on_every_setting(example, trained):
    out, _ = trained
    losses = out["losses"]
    assert len(losses) == 30 and all(math.isfinite(x) for x in losses)
    assert np.mean(losses[-5:]) < losses[0]  # training moved the loss
    assert set(out["results"]) == {"CA", example.MODEL_ROW}
    for row, by_setting in out["results"].items():
        assert list(by_setting) == ["original", *sdwrap.ATTACKS], row
        for setting, summary in by_setting.items():
            assert summary["num_scenes"] == 3  # one power per attack
            for key in ("min_ade_m", "min_fde_m", "orp_pct"):
                assert math.isfinite(summary[key]), (row, setting, key)
            assert 0.0 <= summary["orp_pct"] <= 100.0
    table = example.table(out["results"])
    assert example.MODEL_ROW in table and "ripple_road" in table


def test_wrapped_model_gives_k_trajectories_per_centreline(example, trained):
    out, val = trained
    record = val[0].example
    lines, scene = record.centrelines, record.scene
    n, tf = lines.xy.shape[0], scene.future_xy.shape[-2]
    # Shapes only: tracing the wrapper is enough (compiling it again would take seconds).
    candidates = jax.eval_shape(
        lambda s, c: sdwrap.wrap_predict(out["predict"], s, c.xy, c.point_mask, c.mask),
        scene,
        lines,
    )
    assert candidates.trajectories.shape == (n, example.K, tf, 2)
    assert candidates.probabilities.shape == candidates.mode_mask.shape == (n, example.K)
    # Values: the jitted function the scores came from (already compiled for these shapes).
    for row, pred in out["predict_all"](scene, lines).items():
        assert pred.trajectories.shape == (sdwrap.K_HAT, tf, 2), row
        assert np.all(np.isfinite(np.asarray(pred.trajectories))), row
        mask = np.asarray(pred.mode_mask)
        assert mask.all(), row  # at least six candidates: every GS slot is filled
        assert np.isclose(float(np.sum(pred.probabilities)), 1.0, atol=1e-5), row


def test_example_uses_only_the_public_surface_outside_its_data_function():
    tree = ast.parse(EXAMPLE.read_text())
    data_fn = next(n for n in tree.body if isinstance(n, ast.FunctionDef) and n.name == "data")
    inside = {id(n) for n in ast.walk(data_fn)}
    found_in_data = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                assert alias.name == "sdwrap" or not alias.name.startswith("sdwrap"), alias.name
        elif isinstance(node, ast.ImportFrom) and node.module == "sdwrap":
            assert {alias.name for alias in node.names} <= set(sdwrap.__all__)
        elif isinstance(node, ast.ImportFrom) and (node.module or "").startswith("sdwrap"):
            names = {(node.module, alias.name) for alias in node.names}
            assert id(node) in inside and names <= DATA_IMPORTS, ast.unparse(node)
            found_in_data |= names
        elif isinstance(node, ast.Attribute) and getattr(node.value, "id", None) == "sdwrap":
            assert node.attr in sdwrap.__all__, f"sdwrap.{node.attr} is not public"
    assert found_in_data == DATA_IMPORTS
