"""Named models for the entry points: how each is trained by default, where its run lives, and
how the benchmark gets a predictor from its checkpoint.

Runs live in `<runs>/<name>/` (default `runs/` under the working directory): Orbax checkpoints,
metrics.csv and run.json, as written by `sdwrap.training.train`.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

from sdwrap import aggregate, baselines
from sdwrap.benchmark import Entry, Prior
from sdwrap.data.shards import ShardReader
from sdwrap.data.splits import SplitConfig
from sdwrap.models.base import Model
from sdwrap.training import Checkpoints, TrainConfig, restore_params, train
from sdwrap.training.data import canonical_data, prepared_shards
from sdwrap.training.loop import load_calibration, restore_run
from sdwrap.training.tasks import calibrated_prediction, lane_scorer_task, predictor_task

DEFAULT_RUNS = Path("runs")
TRAINING_DATA_KEY = "training_data"  # in run.json
BASELINES = ("ca", "ca_sd")
# A predictor name is <family>[_sd|_do|_nh]: the frame it trains in, or its history option.
FAMILIES = ("lanegcn", "mpp")
VARIANTS = {
    "": ("cartesian", "full"),
    "_sd": ("sd", "full"),
    "_do": ("cartesian", "dropout"),
    "_nh": ("cartesian", "none"),
}
PREDICTORS = tuple(f + v for f in FAMILIES for v in VARIANTS)
LEARNED = ("lane_scorer", *PREDICTORS)

TRAIN_CONFIGS = {
    # The paper's appendix: ten epochs at lr 1e-4, batch 128.
    "lane_scorer": TrainConfig(epochs=10, batch_size=128, learning_rate=1e-4, checkpoint_every=200),
    # The CPU budget of the `small` config (<= 30 min on 2 cores for the 20k SUMO scenes); the
    # paper's schedule is `PAPER_TRAIN_CONFIGS`, for accelerators.
    # LaneGCN's official shape (Adam, lr 1e-3 then 1e-4, batch 32) over 3 epochs instead of 36.
    "lanegcn": TrainConfig(
        epochs=3, batch_size=32, learning_rate=1e-3, lr_boundaries=(2,), lr_factors=(0.1,),
        checkpoint_every=200, max_eval_scenes=500,
    ),
    # MultiPath++: 12 epochs (was 4: 4 took 6 minutes on 2 cores with the cached records, and
    # the val curve still fell steeply, ORP 43.6 -> 22.5 -> 17.4 -> 13.9% after epochs 1-4; 12
    # took 15 minutes and ended at 4.0%, generator version 4, 2026-12-20).
    "mpp": TrainConfig(
        epochs=12, batch_size=32, learning_rate=1e-3, lr_boundaries=(9,), lr_factors=(0.3,),
        grad_clip=0.4, checkpoint_every=200, max_eval_scenes=500,
    ),
}  # fmt: skip
# Wall minutes of each default budget, measured on 2 CPU cores with nothing else running
# (generator version 4 on the free-flow data, 2026-12-20/21; LaneGCN-SD 2026-12-23, since it
# supervises only the actors along C*; MultiPath++-SD, the main job, on the city data in a
# fresh clone on 2026-12-25: 16.0 min of training and validation, 25 on the free-flow data):
# the estimate a benchmark prints before it trains. The DO and NH rows train like their
# Cartesian row.
TRAIN_MINUTES_2_CORES = {
    "lane_scorer": 4, "lanegcn": 14, "lanegcn_sd": 22, "mpp": 21, "mpp_sd": 16,
}  # fmt: skip


def estimated_train_minutes(name: str, config: str = "small") -> int:
    """About how long `train_named(name, config=config)` takes on 2 CPU cores."""
    table = REPRODUCE_MINUTES_2_CORES if config == "reproduce" else TRAIN_MINUTES_2_CORES
    if name in table:
        return table[name]
    family, frame, _ = parse_model_name(name)
    return table[family + ("_sd" if frame == "sd" else "")]


_MPP_REPRODUCE = dataclasses.replace(
    TRAIN_CONFIGS["mpp"], epochs=48, lr_boundaries=(36, 42), lr_factors=(0.3, 0.03)
)


# The `reproduce` budget: the `small` models trained for up to an hour each on 2 CPU cores, for
# the benchmark's learned rows (`--config=reproduce`); the lr drops as in the small budget, at
# about three quarters of the run.
REPRODUCE_TRAIN_CONFIGS = {
    "lane_scorer": TRAIN_CONFIGS["lane_scorer"],
    # A second drop, x0.01 from epoch 9 (as MultiPath++'s below; 2026-12-23, 500 val scenes,
    # against the one-drop run of 2026-12-22): minADE 0.696 -> 0.693 m, ORP 3.0 -> 3.2%, MR1
    # 60.8 -> 62.4%, in 58.3 min. LaneGCN is short of samples at this budget, not of a settled
    # lr (its val minADE fell 0.769 -> 0.704 m with the first drop), so it keeps one. With huge
    # pages (`sdwrap.huge_pages`) its loop is faster, and 13 epochs (drop after 10) took 46.4
    # min against 10 (drop after 8) in 60 (2026-12-24, 500 val scenes): minADE 0.696 -> 0.662
    # m (0.49x CA's), ORP 3.0 -> 2.6%, MR1 60.8 -> 59.4%, least-winning mode 2.6 -> 4.0%, top-1
    # rank 1.48 -> 1.57. With its step run as one flat graph (`sdwrap.models.lanegcn_flat`,
    # sized by `SizeLevels`) the loop ran 3.6-4.8 steps/s inside its epochs against 2.9-3.4,
    # and 18 epochs (drop after 14) took 53.7 min (2026-12-24, 500 val scenes): minADE 0.662
    # -> 0.601 m (0.45x CA's), ORP 2.6 -> 2.6%, MR1 59.4 -> 56.6%. LaneGCN-DO and -NH take
    # this schedule too (LaneGCN-DO, 2026-12-24: 0.601 m, 1.00x LaneGCN's; -NH's row: 10).
    "lanegcn": dataclasses.replace(TRAIN_CONFIGS["lanegcn"], epochs=18, lr_boundaries=(14,)),
    # LaneGCN-SD scene by scene (1.5 against LaneGCN's 1.8-1.9 steps/s) got the 8 epochs that
    # fit its hour (2026-12-22). On the flat batch, sized in the frame of C*, it takes
    # LaneGCN's 18 (drop after 14): 46.3 min (2026-12-24, 500 val scenes): minADE 0.606 ->
    # 0.543 m, MR1 57.0 -> 51.4%, ORP 0.0% on the original and every attack as before, every
    # own head winning at least 10.8% (one never did), top-1 rank 1.54 -> 1.68.
    "lanegcn_sd": dataclasses.replace(TRAIN_CONFIGS["lanegcn"], epochs=18, lr_boundaries=(14,)),
    # MultiPath++ (winner-takes-all, `MODEL_OVERRIDES`): 32 epochs against 24 (2026-12-22, 500
    # val scenes): minADE 0.684 -> 0.691 m (within the epoch-to-epoch spread), MR1 60.0 ->
    # 56.4%, top-1 rank 1.52 -> 1.44, in 49.5 min. A second drop, x0.03 from epoch 28 (the
    # same run to there): minADE 0.691 -> 0.654 m (0.49x CA's; the last four epochs
    # 0.651-0.661, against 0.677-0.704), ORP 4.3 -> 4.2%, MR1 56.4 -> 57.8%, top-1 rank 1.44
    # -> 1.46, in 53 min. On the city data (`sumo.CITY`, 2026-12-25, 500 val scenes) 32
    # epochs (drops after 24 and 28) gave minADE 0.474 m, 0.52x CA's, in 34 min; 48 (drops
    # after 36 and 42, the same fractions) gave 0.445 m (0.49x), its val curve after the
    # second drop 0.441-0.452 against 0.474-0.479, in 61 min (stopped and resumed once after
    # its 40th, evaluations sharing the machine for most of the first 40; the 32 took 34 alone).
    "mpp": _MPP_REPRODUCE,
    # MultiPath++-SD's loop is slower than MultiPath++'s (the small budget: 25 against 21 min
    # for the same 12 epochs), and 24 epochs were estimated at 64 min, over the hour: it gets 20.
    "mpp_sd": dataclasses.replace(TRAIN_CONFIGS["mpp"], epochs=20, lr_boundaries=(15,)),
    # MultiPath++-DO sees the TV's history in half its samples; at MultiPath++'s 32 epochs it
    # was at 1.31x its minADE, and its curve matched MultiPath++'s at equal samples with the
    # history. With twice the epochs, the drops at the same fractions (2026-12-24, 500 val
    # scenes, 53.8 min): minADE 0.857 -> 0.645 m (0.99x MultiPath++'s), ORP 6.8 -> 3.7%, MR1
    # 67.6 -> 56.8%, still 67-77% off the road under the attacks. On the city data twice
    # MultiPath++'s 48 epochs would take about 100 min. 54 (drops after 40 and 47, about the
    # same fractions) took 61.1 min alone, a minute over the hour (2026-12-25, 500 val
    # scenes): minADE 0.426 m, 0.96x MultiPath++'s 0.445, its val curve below MultiPath++'s
    # after each drop. So it gets 50, the drops at about the same fractions again: 56.8 min,
    # minADE 0.440 m (0.99x MultiPath++'s), ORP 1.6%, 52-61% under the attacks.
    "mpp_do": dataclasses.replace(_MPP_REPRODUCE, epochs=50, lr_boundaries=(37, 44)),
}
# Wall minutes of the reproduce budget on 2 CPU cores, on the city data (the default since
# 2026-12-25; README, "The contrast on the embedded data"):
# - MultiPath++-DO: its 50 epochs took 56.8 min alone (47.9 for the first 43, 8.9 for the rest
#   after a resume); its 54 had taken 61.1 (33,750 steps), over the hour.
# - MultiPath++: its 48 at those 54 epochs' step rate (the same model, batch and step). Its own
#   run took 61 min, stopped and resumed once, evaluations sharing the machine for most of its
#   first 40 epochs.
# - MultiPath++-NH: 48 in 51.7, evaluations sharing the machine for its first 6 minutes.
# - MultiPath++-SD: 20 in 23.6, evaluations sharing the machine for 7.
# - LaneGCN: a probe's first epoch, 3.4 min (compile and every scene's graph), and 17 at 2.63,
#   the mean of the last 12 of its run, alone (the probe's second epoch: 2.22). LaneGCN-DO
#   trains the same network with the same step and epochs: the same minutes (its own run shared
#   the machine with LaneGCN-SD's throughout, 67 min).
# - LaneGCN-SD: a probe's first two epochs, 5.3 and 3.6 min, and 16 at 2.8, the mean of the last
#   8 of its first city run alone (2.56-2.95) and a resumed probe's second epoch (2.56).
# - LaneGCN-NH: 18 epochs in 44 min (19 + 25, evaluations and probes sharing the machine).
# - The lane scorer: 4 min (generator version 4, 2026-12-20); on the city data its run took 13,
#   most of it building the train shards that every row shares.
_MPP_MINUTES_PER_EPOCH_CITY = 61.1 / 54  # MultiPath++-DO's 54 epochs alone, 2026-12-25
_LANEGCN_MINUTES_CITY = 3.4 + 17 * 2.63
MEASURED_REPRODUCE_MINUTES = {
    "lane_scorer": 4, "lanegcn_sd": 54, "lanegcn_nh": 44,
    "mpp_sd": 24, "mpp_nh": 52, "mpp_do": 57,
    "lanegcn": round(_LANEGCN_MINUTES_CITY), "lanegcn_do": round(_LANEGCN_MINUTES_CITY),
    "mpp": round(_MPP_MINUTES_PER_EPOCH_CITY * REPRODUCE_TRAIN_CONFIGS["mpp"].epochs),
}  # fmt: skip
REPRODUCE_MINUTES_2_CORES = MEASURED_REPRODUCE_MINUTES  # every row measured on the city data

# The paper: LaneGCN 36 epochs, batch 32, lr 1e-3 then 1e-4 from epoch 32; MultiPath++ 100
# epochs, batch 128, lr 1e-4 halved every 20 epochs.
PAPER_TRAIN_CONFIGS = {
    "lanegcn": TrainConfig(
        epochs=36, batch_size=32, learning_rate=1e-3, lr_boundaries=(32,), lr_factors=(0.1,),
        checkpoint_every=1000,
    ),
    "mpp": TrainConfig(
        epochs=100, batch_size=128, learning_rate=1e-4, lr_boundaries=(20, 40, 60, 80),
        lr_factors=(0.5, 0.25, 0.125, 0.0625), grad_clip=0.4, checkpoint_every=1000,
    ),
}  # fmt: skip
# --config: the model size and the training budget it names.
CONFIGS = ("small", "reproduce", "paper")
MODEL_SIZES = {"small": "small", "reproduce": "small", "paper": "paper"}
# Training-only settings a budget changes on its model size, by (family, frame): the parameters
# are the same, so the model predicts alike. At the reproduce budget the Cartesian MultiPath++
# rows (mpp, mpp_do, mpp_nh) train with the winner-takes-all loss and MultiPath++-SD keeps the
# mixture NLL, each the better of the two measured (generator version 4, the first 500 val
# scenes, 2026-12-22; the README's MultiPath++ section), and without the ranking head
# (`MultiPathConfig.ranking_head`, measured there too).
MODEL_OVERRIDES = {"reproduce": {("mpp", "cartesian"): {"loss": "winner_takes_all"}}}
TRAIN_TABLES = {
    "small": TRAIN_CONFIGS, "reproduce": REPRODUCE_TRAIN_CONFIGS, "paper": PAPER_TRAIN_CONFIGS,
}  # fmt: skip
DISPLAY = {
    "ca": "CA",
    "ca_sd": "CA-SD",
    "lane_scorer": "lane scorer",
    "lanegcn": "LaneGCN",
    "mpp": "MultiPath++",
}


def parse_model_name(name: str) -> tuple[str, str, str]:
    """'mpp_sd' -> ('mpp', 'sd', 'full'): family, training frame, history option."""
    for family in FAMILIES:
        for suffix, (frame, history) in VARIANTS.items():
            if name == family + suffix:
                return family, frame, history
    raise ValueError(f"unknown predictor {name!r}; available: {', '.join(PREDICTORS)}")


def display_name(name: str) -> str:
    if name in DISPLAY:
        return DISPLAY[name]
    family, _, _ = parse_model_name(name)
    return DISPLAY[family] + name[len(family) :].replace("_", "-").upper()


def _check_config(config: str) -> None:
    if config not in CONFIGS:
        raise ValueError(f"unknown config {config!r}; available: {', '.join(CONFIGS)}")


def model(family: str, config: str = "small", frame: str = "cartesian") -> Model:
    """The named family's model at the size of `config` (`MODEL_SIZES`, with the budget's
    training-only `MODEL_OVERRIDES`), as trained in `frame`
    (LaneGCN-SD supervises fewer actors, `lanegcn.sd_config`; its parameters are the same)."""
    _check_config(config)
    overrides = MODEL_OVERRIDES.get(config, {}).get((family, frame), {})
    size = MODEL_SIZES[config]
    if family == "lanegcn":
        from sdwrap.models.lanegcn import CONFIGS, lanegcn_model, sd_config

        built = dataclasses.replace(CONFIGS[size], **overrides)
        return lanegcn_model(sd_config(built) if frame == "sd" else built)
    if family == "mpp":
        from sdwrap.models.multipath import CONFIGS, multipath_model

        return multipath_model(dataclasses.replace(CONFIGS[size], **overrides))
    raise ValueError(f"unknown model family {family!r}")


def run_dir(name: str, runs: str | Path = DEFAULT_RUNS, config: str = "small") -> Path:
    """`<runs>/<name>` for the small budget, `<runs>/<config>/<name>` for the others, so that
    the budgets' runs never resume into each other."""
    _check_config(config)
    if config == "small" or (name == "lane_scorer" and config == "reproduce"):
        return Path(runs) / name  # the lane scorer's budget is the same in both: one run
    return Path(runs) / config / name


def train_config(name: str, config: str = "small", **overrides) -> TrainConfig:
    _check_config(config)
    table = TRAIN_TABLES[config]
    if name == "lane_scorer":
        key = name
    else:
        family, frame, _ = parse_model_name(name)
        # The row's own budget where it has one (the SD twin's, a DO row's), else its family's.
        own = f"{family}_sd" if frame == "sd" else name
        key = own if own in table else family
    if key not in table:
        raise ValueError(f"no {config} training config for {name!r}")
    return dataclasses.replace(table[key], **overrides)


def task(name: str, config: str = "small", prior: Prior | None = None):
    """The training `Task` of a named model (SD predictors validate with `prior` for GS)."""
    if name == "lane_scorer":
        return lane_scorer_task()[0]
    family, frame, history = parse_model_name(name)
    return predictor_task(model(family, config, frame), frame=frame, history=history, prior=prior,
                          name=name)  # fmt: skip


def calibrates(name: str) -> bool:
    """Whether the named model's probabilities get a fitted temperature (LaneGCN's do)."""
    return name in PREDICTORS and model(parse_model_name(name)[0]).calibrate_probabilities


def trained(name: str, runs: str | Path = DEFAULT_RUNS, config: str = "small") -> bool:
    """A checkpoint exists (and, for a calibrated model, the newest one has its temperature;
    `train_named(..., resume=True)` fits a missing one)."""
    directory = run_dir(name, runs, config) / "checkpoints"
    if not directory.exists():
        return False
    if not calibrates(name):
        return True
    checkpoints = Checkpoints(directory)
    try:
        steps = checkpoints.steps()
    finally:
        checkpoints.close()
    return bool(steps) and load_calibration(run_dir(name, runs, config), max(steps)) is not None


def describe_training_data(
    names: list[str], runs: str | Path = DEFAULT_RUNS, config: str = "small"
) -> str:
    """'sumo:city (LaneGCN, MultiPath++); not recorded (LaneGCN-NH)': what the named rows'
    runs were trained on, for a table's header."""
    by_data: dict[str, list[str]] = {}
    for name in names:
        data = training_data(name, runs, config) or "not recorded"
        by_data.setdefault(data, []).append(display_name(name))
    return "; ".join(f"{data} ({', '.join(rows)})" for data, rows in by_data.items())


def lane_scorer_prior(
    reader: ShardReader, runs: str | Path = DEFAULT_RUNS, config: str = "small"
) -> Prior | None:
    """p(C) from the lane scorer's newest good checkpoint; None if it has not been trained."""
    if not trained("lane_scorer", runs, config):
        return None
    task_, model = lane_scorer_task()
    params = restore_params(
        task_, reader, run_dir("lane_scorer", runs, config), train_config("lane_scorer", config)
    )
    if params is None:
        return None
    return lambda scene, lines: model.prior(params, scene, lines)


def train_named(
    name: str,
    *,
    data: str = "sumo:",
    runs: str | Path = DEFAULT_RUNS,
    config: str = "small",
    workdir: str | Path | None = None,
    resume: bool = False,
    max_scenarios: int = 0,
    progress: bool = True,
    split_config: SplitConfig = SplitConfig(),
    **overrides,
):
    """Train a named model on the train split of `data` with its default budget (`overrides`:
    TrainConfig fields), validating on the val split (`sdwrap.data.splits`, drawn by
    `split_config` for a source without split folders); SD predictors validate with the lane
    scorer's prior when it is trained. Returns (train's output, the val reader, the prior)."""
    # Settings first: an unknown name or field fails before any data is prepared.
    train_cfg = train_config(name, config, progress=progress, **overrides)
    splits = {"progress": progress, "max_scenarios": max_scenarios, "split_config": split_config}
    train_reader = ShardReader(prepared_shards(data, "train", **splits))
    val_reader = ShardReader(prepared_shards(data, "val", **splits))
    prior = None if name == "lane_scorer" else lane_scorer_prior(val_reader, runs, config)
    # Which scenes the run learned from, so that a benchmark can say what its rows were trained
    # on (a default dataset that changes would otherwise go unnoticed).
    learned_from = {"data": canonical_data(data), "train_shards": train_reader.directory.name}
    out = train(
        task(name, config, prior=prior),
        train_reader,
        val_reader,
        train_cfg,
        workdir or run_dir(name, runs, config),
        resume=resume,
        extra_meta={TRAINING_DATA_KEY: learned_from},
    )
    return out, val_reader, prior


def training_data(name: str, runs: str | Path = DEFAULT_RUNS, config: str = "small") -> str | None:
    """The `--data` a learned row's run was trained on (from its run.json), None for a run that
    predates the record or has no run.json."""
    path = run_dir(name, runs, config) / "run.json"
    try:
        recorded = json.loads(path.read_text()).get(TRAINING_DATA_KEY)
    except (OSError, ValueError):
        return None
    return recorded.get("data") if isinstance(recorded, dict) else None


def _train_named_quietly(name: str, runs: str, config: str, progress: bool) -> None:
    from sdwrap import compile_cache, console

    console.quiet_libraries()
    compile_cache.enable()  # the parent's directory, from the environment
    train_named(name, runs=runs, config=config, resume=True, progress=progress)


def train_named_in_subprocess(
    name: str, runs: str | Path = DEFAULT_RUNS, progress: bool = True, config: str = "small"
):
    """`train_named(name, runs=runs, config=config, resume=True)` in a spawned process, so
    that one row's training data, record cache and compiled steps are freed before the next row
    (a benchmark that trains several rows in turn would otherwise hold them all). RuntimeError
    if it fails; its run stays in `run_dir(name, runs, config)` and resumes next time."""
    import multiprocessing

    child = multiprocessing.get_context("spawn").Process(
        target=_train_named_quietly,
        args=(name, str(runs), config, progress),
        name=f"train-{name}",
    )
    child.start()
    child.join()
    if child.exitcode != 0:
        raise RuntimeError(
            f"training {name} failed (exit code {child.exitcode}; its error is above); its run "
            f"in {run_dir(name, runs, config)} resumes from its last checkpoint next time"
        )


# How a learned row's output modes are ranked (`Entry.ranking`): by the endpoint error each mode
# would have under the row's own mixture (`aggregate.rank_by_expected_error`, the default); by
# its own probability of a hit within MR1's 2 m (`aggregate.rank_by_hit_probability`) where its
# scores are trained winner-takes-all (`Model.scores_nearest_mode`: LaneGCN, and MultiPath++ but
# for the mixture NLL, whose weights are a density's and keep their order under this one); or
# by its own mode probabilities throughout, as the paper's rows are. Measured on 500 and on
# 1,000 held-out val scenes in the README's ranking section.
RANKINGS = {
    "expected_error": aggregate.rank_by_expected_error,
    "hit_probability": aggregate.rank_by_hit_probability,
    "model": None,
}
DEFAULT_RANKING = "expected_error"
_WINNER_TAKES_ALL_ONLY = frozenset({"hit_probability"})


@dataclasses.dataclass(frozen=True)
class Restored:
    """A named predictor from its newest good checkpoint: the model, its parameters and the
    fitted temperature (1.0 for a model that does not calibrate), with its frame and history."""

    name: str
    net: Model
    params: Any
    temperature: float
    frame: str
    history: str

    def entry(self, ranking: str = DEFAULT_RANKING) -> Entry:
        """Its benchmark `Entry`, its output modes ranked by `RANKINGS[ranking]`, or by its own
        where that ranking needs winner-takes-all scores (`Model.scores_nearest_mode`) and its
        are not."""
        applies = ranking not in _WINNER_TAKES_ALL_ONLY or self.net.scores_nearest_mode
        return Entry(
            display_name(self.name), self.predict, self.frame == "sd", self.net.graph_fn,
            ranking=RANKINGS[ranking] if applies else None,
        )  # fmt: skip

    def predict(self, scene, graph):
        """The prediction the benchmark scores, in whatever frame `scene` is in."""
        return calibrated_prediction(
            self.net, self.params, scene, graph, self.history, self.temperature
        )


def restored(
    name: str,
    reader: ShardReader,
    runs: str | Path = DEFAULT_RUNS,
    config: str = "small",
    workdir: str | Path | None = None,
) -> Restored:
    """A learned predictor from the newest good checkpoint in `workdir` (default
    `<runs>/<name>`); FileNotFoundError without a checkpoint or its calibration."""
    family, frame, history = parse_model_name(name)
    net = model(family, config, frame)
    workdir = Path(workdir) if workdir else run_dir(name, runs, config)
    found = restore_run(task(name, config), reader, workdir, train_config(name, config))
    if found is None:
        raise FileNotFoundError(f"{name} has no checkpoint in {workdir}; train it")
    step, params = found
    temperature = 1.0
    if net.calibrate_probabilities:
        temperature = load_calibration(workdir, step)
        if temperature is None:
            raise FileNotFoundError(
                f"{workdir}: no calibration for checkpoint {step}; fit it with "
                f"`python experiments/train.py --model={name} --resume`"
            )
    return Restored(name, net, params, temperature, frame, history)


def entry(
    name: str,
    reader: ShardReader,
    runs: str | Path = DEFAULT_RUNS,
    config: str = "small",
    workdir: str | Path | None = None,
    ranking: str = DEFAULT_RANKING,
) -> Entry:
    """The benchmark `Entry` of a named model (learned ones from the newest checkpoint in
    `workdir`, by default `<runs>/<name>`, their modes ranked by `RANKINGS[ranking]`; CA's
    are unranked)."""
    if name == "ca":
        return Entry(
            DISPLAY[name], lambda scene, graph: baselines.ca(scene), False, ranked=False,
            view=baselines.tv_view,
        )  # fmt: skip
    if name == "ca_sd":
        return Entry(
            DISPLAY[name], lambda scene, graph: baselines.ca_in_frame(scene),
            True, ranked=False, view=baselines.tv_view,
        )  # fmt: skip
    if ranking not in RANKINGS:
        raise ValueError(f"unknown ranking {ranking!r}; expected one of {sorted(RANKINGS)}")
    return restored(name, reader, runs, config, workdir).entry(ranking)
