"""Mode diagnostics: the min-FDE mode, the rank of the most probable mode, and their summary."""

import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import jax
import numpy as np
import pytest
from roads import AV2_SAMPLE

from sdwrap.diagnostics import misses_by_speed, mode_diagnostics, summarise_modes
from sdwrap.scene import Prediction

ROOT = Path(__file__).resolve().parents[1]
TF = 30


def _scene(end_x: float, valid_steps: int = TF, speed: float = 10.0):
    t = np.linspace(0.1, 1.0, TF, dtype=np.float32)
    future = np.zeros((2, TF, 2), np.float32)
    future[0, :, 0] = end_x * t
    valid = np.zeros((2, TF), bool)
    valid[0, :valid_steps] = True
    velocity = np.zeros((2, 20, 2), np.float32)
    velocity[0, -1] = (0.6 * speed, 0.8 * speed)
    xy = np.zeros((2, 20, 2), np.float32)
    return SimpleNamespace(
        future_xy=future, future_valid=valid, agent_velocity=velocity, agent_xy=xy
    )


def _prediction(ends_x, probabilities, mask=None):
    t = np.linspace(0.1, 1.0, TF, dtype=np.float32)
    traj = np.zeros((len(ends_x), TF, 2), np.float32)
    traj[:, :, 0] = np.asarray(ends_x, np.float32)[:, None] * t
    mask = np.ones(len(ends_x), bool) if mask is None else np.asarray(mask)
    return Prediction(traj, np.asarray(probabilities, np.float32), mask)


def test_winner_rank_and_travel():
    """Endpoints 10, 20, 30, 40 m ahead, ground truth at 31 m: mode 2 wins; the most probable
    mode (0, at 10 m) has three modes closer than it: rank 3."""
    out = mode_diagnostics(_prediction([10, 20, 30, 40], [0.4, 0.3, 0.2, 0.1]), _scene(31.0))
    assert int(out["winner"]) == 2 and int(out["top1"]) == 0
    assert float(out["top1_rank"]) == 3.0
    np.testing.assert_allclose(out["travel"], [10, 20, 30, 40], rtol=1e-5)
    np.testing.assert_allclose(out["fde"], [21, 11, 1, 9], atol=1e-4)


def test_the_constant_velocity_pick_is_ranked_by_its_own_error():
    """Endpoints 10, 20, 30, 40 m ahead; the TV at 8 m/s straight ahead (CV endpoint 24 m over
    3 s) picks mode 1 (20 m); the ground truth at 31 m ranks it behind modes 2 and 3: 2. A
    masked mode on the CV endpoint is never the pick."""
    scene = _scene(31.0)
    scene.agent_velocity[0, -1] = (8.0, 0.0)
    d = jax.tree.map(np.asarray, mode_diagnostics(_prediction([10, 20, 30, 40], [1] * 4), scene))
    assert d["cv_rank"] == 2
    assert summarise_modes({k: v[None] for k, v in d.items()})["cv_rank"] == 2
    masked = _prediction([10, 24, 30, 40], [1] * 4, mask=[True, False, True, True])
    d = jax.tree.map(np.asarray, mode_diagnostics(masked, scene))
    assert d["cv_rank"] == 0  # the nearest valid mode is the 30 m one, also the best


def test_masked_modes_never_win_and_missing_ground_truth_is_undefined():
    pred = _prediction([31, 20, 30, 40], [0.1, 0.2, 0.6, 0.1], mask=[False, True, True, True])
    out = mode_diagnostics(pred, _scene(31.0))
    assert int(out["winner"]) == 2 and float(out["top1_rank"]) == 0.0
    assert float(out["probability"][0]) == 0.0
    none = mode_diagnostics(pred, _scene(31.0, valid_steps=0))
    assert int(none["winner"]) == -1 and np.isnan(float(none["top1_rank"]))


def test_fde_is_taken_at_the_last_valid_step():
    """Ground truth valid for 15 steps only: compared at step 14, not at the end."""
    scene = _scene(30.0, valid_steps=15)
    out = mode_diagnostics(_prediction([15, 30], [0.5, 0.5]), scene)
    assert int(out["winner"]) == 1


def test_summary_counts_wins_and_a_constant_weighting():
    """Three scenes: mode 1 wins twice, mode 0 once; the probabilities grow with the path length
    in proportion in every scene (correlation 1) and are the same in every scene; the most
    probable mode (2, at 30 m) has ranks 2, 1 and 2."""
    scenes = [_scene(19.0), _scene(21.0), _scene(9.0)]
    pred = _prediction([10, 20, 30], [1 / 6, 2 / 6, 3 / 6])
    values = jax.tree.map(
        lambda *x: np.stack(x), *[jax.tree.map(np.asarray, mode_diagnostics(pred, s))
                                  for s in scenes]
    )  # fmt: skip
    s = summarise_modes(values)
    assert s["scenes"] == 3
    np.testing.assert_allclose(s["win_share"], [1 / 3, 2 / 3, 0.0])
    np.testing.assert_allclose(s["top1_share"], [0.0, 0.0, 1.0])
    assert s["prob_travel_corr"] == pytest.approx(1.0)
    np.testing.assert_allclose(s["sorted_probability"], [3 / 6, 2 / 6, 1 / 6], atol=1e-6)
    assert s["top1_rank"] == pytest.approx((2 + 1 + 2) / 3)
    # Every mode the top one loses to ends more than 0.5 m closer: the same rank.
    assert s["top1_rank_beyond_tie"] == pytest.approx((2 + 1 + 2) / 3)
    # With a 5 m tolerance the mode 2 m closer (10 m, against 30 m, for 19 m) is a tie.
    wide = summarise_modes(values, near_tie_m=5.0)
    assert wide["top1_rank_beyond_tie"] == pytest.approx((1 + 1 + 2) / 3)
    np.testing.assert_allclose(s["endpoint_std"][:, 0], 0.0, atol=1e-5)


def test_hittable_rank_leaves_out_the_scenes_no_mode_reaches():
    """Modes end 10 / 20 / 30 m ahead, mode 2 most probable. Ground truth at 19 m: the best
    mode (20 m) hits, the top one ranks 2. At 45 m every mode misses (the best ends 15 m off)
    and the top one ranks 0: in the plain rank, not in the rank of the hittable scenes."""
    pred = _prediction([10, 20, 30], [1 / 6, 2 / 6, 3 / 6])
    values = jax.tree.map(
        lambda *x: np.stack(x),
        *[jax.tree.map(np.asarray, mode_diagnostics(pred, _scene(x))) for x in (19.0, 45.0)],
    )
    s = summarise_modes(values)
    assert s["top1_rank"] == pytest.approx(1.0)
    assert s["top1_rank_hittable"] == pytest.approx(2.0)
    assert s["hittable"] == pytest.approx(0.5)


def test_misses_by_speed_split_mr1_from_the_best_modes_floor():
    """Modes end 10 / 20 / 30 m ahead, mode 0 most probable. Slow TV (3 m/s) ending at 10.5 m:
    top-1 hits. TVs at 12 m/s ending at 19 and 31 m: top-1 misses, the best mode hits in both.
    A TV at 20 m/s ending at 45 m: every mode misses."""
    pred = _prediction([10, 20, 30], [0.5, 0.3, 0.2])
    scenes = [_scene(10.5, speed=3.0), _scene(19.0, speed=12.0), _scene(31.0, speed=12.0),
              _scene(45.0, speed=20.0)]  # fmt: skip
    values = jax.tree.map(
        lambda *x: np.stack(x), *[jax.tree.map(np.asarray, mode_diagnostics(pred, s))
                                  for s in scenes]
    )  # fmt: skip
    np.testing.assert_allclose(values["tv_speed"], [3, 12, 12, 20], rtol=1e-6)
    rows = misses_by_speed(values)
    assert summarise_modes(values)["mr1"] == pytest.approx(0.75)
    assert [r["scenes"] for r in rows] == [1, 0, 2, 1]
    assert [r["share"] for r in rows] == [0.25, 0.0, 0.5, 0.25]
    assert rows[0]["mr1"] == 0.0 and rows[2]["mr1"] == 1.0 and rows[3]["mr1"] == 1.0
    assert rows[2]["best_mode_miss"] == 0.0 and rows[3]["best_mode_miss"] == 1.0
    assert np.isnan(rows[1]["mr1"]) and rows[2]["top1_rank"] == pytest.approx(1.5)


@pytest.mark.skipif(not AV2_SAMPLE.exists(), reason="AV2 sample not available")
def test_the_script_on_the_argoverse_2_sample(tmp_path):
    """End to end for the parameter-free rows; an untrained learned row is skipped, named."""
    done = subprocess.run(
        [sys.executable, "benchmarks/modes.py", f"--data=av2:{AV2_SAMPLE}", "--split=all",
         "--max_scenes=2",
         "--models=ca,ca_sd,mpp", f"--runs={tmp_path / 'runs'}", f"--output_dir={tmp_path}"],
        cwd=ROOT, capture_output=True, text=True, timeout=600,
        env={**__import__("os").environ, "SDWRAP_CACHE": str(tmp_path / "cache")},
    )  # fmt: skip
    assert done.returncode == 0, done.stderr[-3000:]
    text = (tmp_path / "modes.md").read_text()
    assert "| CA | output | 1 |" in text and "| CA-SD | output | 1 |" in text  # one scene
    table = [line for line in text.splitlines() if line.startswith("| ")][:3]
    assert len({line.count("|") for line in table}) == 1, table  # header and rows agree
    assert "mpp: " in text and "no checkpoint" in text
    # With an SD row: the sideways moves in the frame of C*, the TV's and the other actors'.
    assert "| TV | 1 |" in text and "| other actors heading along it |" in text
