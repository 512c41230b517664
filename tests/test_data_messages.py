"""What `python -m sdwrap.data` and the --data flags say when the input is not what they expect.

Each message names the fix in command-line terms (flags, not Python arguments), is one line
without a traceback or the usage text, and a failed run leaves no empty output folder.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from sdwrap.data import shards, sources

REPO = Path(__file__).resolve().parents[1]
AV1_FIXTURE = REPO / "tests" / "fixtures" / "av1"


def run_data(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "sdwrap.data", "--noprogress", *args],
        cwd=REPO, capture_output=True, text=True, timeout=300,
    )  # fmt: skip


def test_a_folder_of_another_source_says_what_a_unit_looks_like(tmp_path):
    """--source=av2_sensor on a folder of CommonRoad XML files (once a traceback ending in
    `0 unit(s), skipped 0; first errors: {}`, and an empty output folder)."""
    data = tmp_path / "commonroad"
    data.mkdir()
    (data / "USA_US101-1.xml").write_text("<commonRoad/>")
    out = tmp_path / "out"
    result = run_data("--source=av2_sensor", f"--path={data}", f"--output={out}")
    assert result.returncode == 1
    assert "Traceback" not in result.stderr
    (line,) = [line for line in result.stderr.splitlines() if line.startswith("error:")]
    assert f"no av2_sensor input found in {data}" in line
    assert "city_SE3_egovehicle.feather" in line  # what a log folder holds
    assert "commonroad" in line  # the sources to choose from
    assert not out.exists()


def test_an_existing_output_names_the_flag_not_the_python_argument(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / shards.MANIFEST_NAME).write_text(json.dumps({}))
    path = AV1_FIXTURE / "forecasting"
    result = run_data("--source=av1", f"--path={path}", f"--output={out}")
    assert result.returncode == 1
    assert result.stderr.strip().splitlines()[-1] == (
        f"error: {out / shards.MANIFEST_NAME} exists; pass --overwrite (overwrite=True) to "
        "replace it"
    )
    assert "USAGE" not in result.stderr and "flags:" not in result.stderr


def _failing_source(monkeypatch) -> None:
    def load(path, unit, options):
        raise ValueError(f"{unit}: not a scenario")

    fake = sources.Source("allbad", "every unit fails", lambda path, options: ["u1", "u2"], load)
    monkeypatch.setitem(sources.SOURCES, "allbad", fake)


def test_a_run_that_reads_nothing_leaves_no_output_folder_it_created(tmp_path, monkeypatch):
    _failing_source(monkeypatch)
    out = tmp_path / "new" / "out"
    with pytest.raises(ValueError, match="no usable scenario"):
        shards.preprocess("allbad", "x", out, workers=1, progress=False)
    assert not out.exists()


def test_a_failed_run_keeps_an_output_folder_that_was_there(tmp_path, monkeypatch):
    _failing_source(monkeypatch)
    out = tmp_path / "out"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    with pytest.raises(ValueError, match="no usable scenario"):
        shards.preprocess("allbad", "x", out, workers=1, progress=False)
    assert (out / "notes.txt").read_text() == "mine"


def test_an_empty_folder_is_an_error_naming_the_source_and_its_unit(tmp_path):
    for name, source in sources.SOURCES.items():
        if name == "sumo":  # its unit is a split, never a file
            continue
        with pytest.raises(ValueError) as error:
            sources.list_units(name, str(tmp_path), map_dir=str(tmp_path))
        assert f"no {name} input found in {tmp_path}: one {name} unit is " in str(error.value)
        assert source.unit_hint in str(error.value) and source.unit_hint


def test_the_data_flag_help_lists_every_source():
    result = subprocess.run(
        [sys.executable, "benchmarks/scene_attack.py", "--helpfull"],
        cwd=REPO, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    text = "".join(result.stdout.split())  # absl wraps lines, also at hyphens
    start = text.index("--data:")
    help_of_data = text[start : text.index("(default:", start)]
    for source in sources.SOURCES.values():
        assert "".join(f"{source.name} ({source.description})".split()) in help_of_data


def test_a_reader_that_breaks_the_contract_is_a_skip_naming_it(monkeypatch):
    """A reader returns one shape, a `ReadResult`; anything else (a bare list of scenarios, a
    single Scenario) is a counted unexpected error that says so, for every unit."""

    def load(path, unit, options):
        return []

    fake = sources.Source("shapeless", "returns a list", lambda path, options: ["u1"], load)
    monkeypatch.setitem(sources.SOURCES, "shapeless", fake)
    skips = sources.SkipCounter()
    assert list(sources.load_unit("shapeless", "", "u1", skips)) == []
    assert skips.counts == {sources.UNEXPECTED_ERROR: 1}
    (example,) = skips.examples[sources.UNEXPECTED_ERROR]
    assert "the shapeless reader returned a list, not a ReadResult" in example
