"""The entry points run end to end on the real sample (tiny, CPU)."""

import json
import os
import subprocess
import sys
from pathlib import Path

from roads import AV2_SAMPLE

ROOT = Path(__file__).resolve().parents[1]


def run(*args, env=None):
    return subprocess.run(
        [sys.executable, *args], cwd=ROOT, capture_output=True, text=True, timeout=300, env=env
    )


def test_train_entry_point_evaluates_ca_sd_and_writes_a_report(tmp_path):
    report = tmp_path / "report.json"
    done = run(
        "experiments/train.py",
        "--model=ca_sd",
        f"--data=av2:{AV2_SAMPLE}",
        "--split=all",  # one scenario: the whole source
        "--batch_size=2",
        f"--report={report}",
        env={**os.environ, "SDWRAP_CACHE": str(tmp_path / "cache")},
    )
    assert done.returncode == 0, done.stderr[-2000:]
    values = json.loads(report.read_text())
    assert values["model"] == "ca_sd" and values["num_scenes"] == 1
    assert values["orp_pct"] == 0.0 and values["min_ade_m"] < 1.0
    assert "| orp_pct |" in done.stdout
    # Its scenes are the split's cached shards, as a learned row's are; the default split of
    # one scenario is empty, which the user is told in one line.
    assert list((tmp_path / "cache" / "shards").glob("av2-all-*"))
    done = run(
        "experiments/train.py", "--model=ca", f"--data=av2:{AV2_SAMPLE}",
        env={**os.environ, "SDWRAP_CACHE": str(tmp_path / "cache")},
    )  # fmt: skip
    assert done.returncode != 0 and "split 'val' is empty" in done.stderr
    assert "Traceback" not in done.stderr


def test_train_entry_point_offers_every_model_and_names_them_on_a_typo():
    done = run("experiments/train.py", "--model=lanegcn_xx")
    assert done.returncode != 0
    for name in ("ca_sd", "lane_scorer", "lanegcn", "lanegcn_sd", "lanegcn_do", "lanegcn_nh",
                 "mpp", "mpp_sd", "mpp_do", "mpp_nh"):  # fmt: skip
        assert name in done.stderr


def test_every_learned_row_has_a_training_time_estimate_for_the_plan():
    from sdwrap import zoo

    minutes = {name: zoo.estimated_train_minutes(name) for name in zoo.LEARNED}
    assert all(isinstance(m, int) and m > 0 for m in minutes.values()), minutes
    assert minutes["mpp_do"] == minutes["mpp_nh"] == minutes["mpp"]
    assert minutes["lanegcn_sd"] == zoo.TRAIN_MINUTES_2_CORES["lanegcn_sd"]


def test_a_row_trained_in_its_own_process_reports_its_failure(tmp_path):
    """The benchmark trains each missing row in a spawned process (its memory freed after);
    a failure there is a RuntimeError in the parent that names the row and its run. (An
    unknown name fails before any data is prepared, so this needs no dataset.)"""
    import pytest

    from sdwrap import zoo

    with pytest.raises(RuntimeError, match=r"training lanegcn_xx failed \(exit code 1"):
        zoo.train_named_in_subprocess("lanegcn_xx", tmp_path, progress=False)


def test_the_reproduce_budget_trains_the_small_models_longer_in_runs_of_its_own(tmp_path):
    """--config=reproduce: the same small models (so a small checkpoint's settings match), a
    longer schedule with its lr drop, a time estimate for every row, in <runs>/reproduce/."""
    import pytest

    from sdwrap import zoo

    for family in zoo.FAMILIES:
        small, longer = zoo.train_config(family), zoo.train_config(family, "reproduce")
        assert longer.epochs > small.epochs and longer.batch_size == small.batch_size
        assert 0 < longer.lr_boundaries[0] < longer.epochs
        # The same model; the budget may change only how it trains (`zoo.MODEL_OVERRIDES`).
        for frame in ("cartesian", "sd"):
            reproduce = zoo.model(family, "reproduce", frame).config
            small = zoo.model(family, "small", frame).config
            changed = {k for k, v in vars(reproduce).items() if vars(small)[k] != v}
            assert changed == set(zoo.MODEL_OVERRIDES["reproduce"].get((family, frame), {}))
            assert changed <= {"loss"}
        assert zoo.run_dir(family, tmp_path, "reproduce") == tmp_path / "reproduce" / family
    assert zoo.run_dir("mpp", tmp_path) == tmp_path / "mpp"
    # What each MultiPath++ row trains with, as its checkpoints record it: winner-takes-all for
    # the Cartesian rows of the reproduce budget, the mixture NLL along C* and at the small one.
    rows = [(n, c) for n in ("mpp", "mpp_do", "mpp_nh", "mpp_sd") for c in ("small", "reproduce")]
    losses = {(n, c): zoo.task(n, c).model_config["loss"] for n, c in rows}
    assert {k for k, loss in losses.items() if loss == "winner_takes_all"} == {
        ("mpp", "reproduce"), ("mpp_do", "reproduce"), ("mpp_nh", "reproduce"),
    }  # fmt: skip
    # The lane scorer's budget is the same in both, so they share its run.
    assert zoo.run_dir("lane_scorer", tmp_path, "reproduce") == tmp_path / "lane_scorer"
    minutes = {n: zoo.estimated_train_minutes(n, "reproduce") for n in zoo.LEARNED}
    assert all(isinstance(m, int) and m > 0 for m in minutes.values()), minutes
    for name in zoo.PREDICTORS:
        assert minutes[name] > zoo.estimated_train_minutes(name), name
    with pytest.raises(ValueError, match="unknown config 'huge'; available: small, reproduce"):
        zoo.train_config("mpp", "huge")
    # Every row's reproduce budget is at most the hour the issue allows.
    assert all(m <= 60 for m in minutes.values()), minutes
    # The SD twins' loops are slower: at most their family's epochs in the hour (LaneGCN-SD,
    # on the flat batch, the same); the NH twins are Cartesian and train like their family.
    for family in zoo.FAMILIES:
        sd, cartesian = (
            zoo.train_config(f"{family}_sd", "reproduce"),
            zoo.train_config(f"{family}_nh", "reproduce"),
        )
        assert sd.epochs <= cartesian.epochs == zoo.train_config(family, "reproduce").epochs
        assert sd.lr_boundaries[0] < sd.epochs
        assert zoo.train_config(f"{family}_sd") == zoo.train_config(family)
    # MultiPath++-DO sees the TV's history in half its samples: more epochs than MultiPath++
    # (as many as fit the hour), its drops at about the same fractions of the run.
    do, cartesian = zoo.train_config("mpp_do", "reproduce"), zoo.train_config("mpp", "reproduce")
    assert do.epochs > cartesian.epochs
    fractions = [[b / c.epochs for b in c.lr_boundaries] for c in (do, cartesian)]
    assert fractions[0] == pytest.approx(fractions[1], abs=0.02), fractions
    assert do.lr_factors == cartesian.lr_factors
    assert zoo.train_config("lanegcn_do", "reproduce") == zoo.train_config("lanegcn", "reproduce")
    assert zoo.train_config("mpp_do") == zoo.train_config("mpp")


def test_lanegcn_sd_trains_with_fewer_actors_supervised_and_the_same_parameters():
    from sdwrap import zoo

    cartesian, sd = zoo.model("lanegcn"), zoo.model("lanegcn", frame="sd")
    assert sd.config.supervise_sideways_max_m is not None
    assert cartesian.config.supervise_sideways_max_m is None
    assert zoo.task("lanegcn_sd").model_config["supervise_sideways_max_m"] > 0
    assert zoo.model("mpp", frame="sd").config == zoo.model("mpp").config
