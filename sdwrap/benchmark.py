"""The scene-attack benchmark: models on original and perturbed scenes, the paper's tables.

Shape legend: B scenes per batch, G = 18 signed powers, N centrelines, K modes.

For every batch of preprocessed scenes (`sdwrap.data.shards` records: a scene and its
centrelines) and every model ("entry"):
  original   the scene as recorded; metrics against its ground truth and drivable area;
  attacks    each of `sdwrap.attack.ATTACKS` under each of the G signed powers: the whole scene
             perturbed in JAX (`perturb_all_powers`), the centreline search run again on the
             perturbed map (host side, worker processes), the model run on the perturbed scene,
             displacement metrics against the re-timed pseudo ground truth, and off-road checks
             of the predictions mapped back by the inverse shear onto the ORIGINAL drivable area
             (scene-attack's protocol, spec section 1.7).
A wrapped (SD) entry gives its N * K candidates to every requested aggregation variant
(`sdwrap.aggregate`): GS and LS use the lane scorer's prior when one is given.

Per-scene results are kept per power, so a summary can take scene-attack's worst case per scene
(the max over the G powers, taken separately for every metric, as scene-attack does for SOR and
HOR) and also the mean over powers; which the paper used is not stated (spec 2.5).
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import hashlib
import multiprocessing
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any

import jax
import numpy as np
from tqdm import tqdm

from sdwrap import aggregate, attack, metrics
from sdwrap.centrelines import (
    CentrelineConfig,
    Centrelines,
    find_centrelines,
    search_inputs,
    training_centreline,
)
from sdwrap.models.base import no_graph
from sdwrap.scene import Prediction, Scene
from sdwrap.training.data import stack_graphs
from sdwrap.wrapper import wrap_predict

ORIGINAL = "original"
# The variant key of an unwrapped (Cartesian) entry: its own prediction, no aggregation.
UNWRAPPED = "-"
# Metrics whose worst case is their maximum over powers; the others are averaged.
WORST_IS_MAX = ("min_ade", "ade_at_min_fde", "min_fde", "mr1", "orp", "sor", "hor")
# How a summary reduces an attack's G powers per scene (`Results.summary`).
REDUCTIONS = ("worst", "worst_by_orp", "mean")
ORP_TIE_DECIMALS = 5
# Metrics of the most probable mode alone: undefined for an entry whose modes are not ranked.
TOP1_METRICS = ("mr1_pct", "sor_pct", "hor_pct")


@dataclasses.dataclass(frozen=True)
class Entry:
    """One model row group. predict(scene, graph) -> `Prediction` for one scene in any frame;
    wrapped: run through the Frenet wrapper (an SD model) or directly (Cartesian);
    graph_fn: the model's host-side graph of a numpy scene (frame independent, so the original
    scene's graph serves its perturbed versions: a shear keeps the lane topology);
    ranked: whether its mode probabilities rank its modes. CA's six modes weigh the same, so its
    "most probable mode" is a tie-break, and the top-1 metrics (MR1, SOR, HOR) are not reported
    for it (the paper prints no MR1 for CA);
    view: the part of a scene the model reads (None: all of it), cut before the Frenet
    transform so that the wrapper transforms only that (CA's `baselines.tv_view`); the metrics
    always see the whole scene;
    ranking: applied to every prediction the entry outputs (a wrapped entry's after each
    aggregation), e.g. `aggregate.rank_by_expected_error`; None keeps the model's own."""

    name: str
    predict: Callable[[Scene, Any], Prediction]
    wrapped: bool
    graph_fn: Callable = no_graph
    ranked: bool = True
    view: Callable[[Scene], Scene] | None = None
    ranking: Callable[[Prediction], Prediction] | None = None


Prior = Callable[[Scene, Centrelines], jax.Array]


def predictions(entry: Entry, variants, prior: Prior | None, scene, lines, graph):
    """{variant: Prediction} of one entry on one scene, ranked by `entry.ranking`."""
    out = _unranked_predictions(entry, variants, prior, scene, lines, graph)
    if entry.ranking is None:
        return out
    return {v: entry.ranking(p) for v, p in out.items()}


def _unranked_predictions(entry: Entry, variants, prior: Prior | None, scene, lines, graph):
    seen = scene if entry.view is None else entry.view(scene)
    if not entry.wrapped:
        return {UNWRAPPED: entry.predict(seen, graph)}
    c = wrap_predict(
        lambda s: entry.predict(s, graph), seen, lines.xy, lines.point_mask, lines.mask
    )
    p_c = None if prior is None else prior(scene, lines)
    star = training_centreline(lines, scene.future_xy[0], scene.future_valid[0])
    out = {}
    for v in variants:
        if v in ("gs", "ls") and p_c is None:
            # A uniform prior, named as such in the tables (`variant_label`).
            out[v] = aggregate.greedy_sampling(c, None) if v == "gs" else aggregate.uniform_prior(c)
        else:
            out[v] = aggregate.aggregate(v, c, prior=p_c, centreline_index=star)
    return out


def make_original_step(entry: Entry, variants, prior: Prior | None):
    """Jitted (scenes (B), lines (B), graphs (B), edge limit ()) -> {variant: {metric: (B,)}};
    the edge limit (`metrics.edge_limit_of` the batch's drivable edges) is one for the batch,
    so the off-road tests stop at its largest scene's edges, not at the padded budget."""

    def one(scene, lines, graph, edge_limit):
        preds = predictions(entry, variants, prior, scene, lines, graph)
        return {
            v: metrics.prediction_metrics(p, scene, edge_limit=edge_limit) for v, p in preds.items()
        }

    return jax.jit(jax.vmap(one, in_axes=(0, 0, 0, None)))


# The perturbed scenes of a batch (B x 18 powers) run ATTACK_CHUNK at a time: vmapped over all
# of them at once, a model's temporaries are 18 times a batch's and the allocator maps them
# fresh on every call (LaneGCN on 500 SUMO val scenes: 32 M page faults, 91 s of system time,
# 147 s of evaluation; in chunks of 16: 1.1 M, 5 s, 90 s; CA and CA-SD 81 -> 79 s).
ATTACK_CHUNK = 16


def make_attack_step(
    entry: Entry, variants, prior: Prior | None, config: attack.AttackConfig | None = None
):
    """Jitted (perturbed scenes (S), their lines (S), graphs (S), attack index (), powers (S),
    original drivable edges (S, E, 2, 2) and masks, their edge limit ()) -> {variant: {metric:
    (S,)}}; off-road metrics are those of the predictions mapped back by the inverse shear, on
    the original map. The attack is an argument, not a constant, so one compilation serves all
    three."""

    config = config or attack.convention_config(attack.DEFAULT_CONVENTION)

    def one(scene, lines, graph, kind, power, edges, edge_mask, edge_limit):
        preds = predictions(entry, variants, prior, scene, lines, graph)
        return {
            v: attack.perturbed_metrics(
                p, scene, kind, power, edges, edge_mask, config=config, edge_limit=edge_limit
            )
            for v, p in preds.items()
        }

    def chunked(scene, lines, graph, kind, power, edges, edge_mask, edge_limit):
        return jax.lax.map(
            lambda x: one(x[0], x[1], x[2], kind, x[3], x[4], x[5], edge_limit),
            (scene, lines, graph, power, edges, edge_mask),
            batch_size=ATTACK_CHUNK,
        )

    return jax.jit(chunked)


def _find_all(scenes: Sequence[Scene], config: CentrelineConfig) -> list[Centrelines]:
    return [find_centrelines(s, config) for s in scenes]


class CentrelineSearch:
    """`find_centrelines` over many scenes, in worker processes (spawned: no forked JAX).
    `submit` starts a search and returns at once, so the host searches the next perturbed
    batch while the jitted steps evaluate this one."""

    def __init__(self, workers: int, config: CentrelineConfig = CentrelineConfig()):
        self.config = config
        self.pool = None
        if workers > 1:
            context = multiprocessing.get_context("spawn")
            self.pool = concurrent.futures.ProcessPoolExecutor(workers, mp_context=context)

    def submit(self, scenes: Sequence[Scene]) -> Callable[[], Centrelines]:
        """Start the search; the returned function waits for it and stacks the results."""
        if self.pool is None:
            return lambda: _stack(_find_all(scenes, self.config))
        chunk = max(1, len(scenes) // 8)
        parts = [
            self.pool.submit(_find_all, scenes[i : i + chunk], self.config)
            for i in range(0, len(scenes), chunk)
        ]
        return lambda: _stack([c for part in parts for c in part.result()])

    def __call__(self, scenes: Sequence[Scene]) -> Centrelines:
        return self.submit(scenes)()

    def close(self) -> None:
        if self.pool is not None:
            self.pool.shutdown()


class SearchCache:
    """The centreline searches on perturbed maps, kept on disk by the content of the perturbed
    scenes, so that evaluating another row on the same scenes later (the benchmark's rows one
    by one as they finish training) skips the search, the host-side half of an attack's cost.
    An entry's key is a digest of the whole perturbed batch and the search config, so a changed
    scene is a miss, never a wrong answer."""

    def __init__(self, directory, config: CentrelineConfig = CentrelineConfig()):
        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)
        self.config = config
        self.hits = self.misses = 0

    def path(self, scenes: Scene) -> Path:
        """The entry of a perturbed batch (hashing it once: a batch holds tens of MB)."""
        h = hashlib.blake2b(repr(self.config).encode(), digest_size=16)
        for where, leaf in jax.tree_util.tree_leaves_with_path(scenes):
            a = np.ascontiguousarray(leaf)
            h.update(f"{jax.tree_util.keystr(where)}{a.shape}{a.dtype}".encode())
            h.update(a.tobytes())
        return self.directory / f"{h.hexdigest()}.npz"

    def get(self, path: Path) -> Centrelines | None:
        if not path.exists():
            self.misses += 1
            return None
        self.hits += 1
        with np.load(path) as stored:
            return Centrelines(**{f.name: stored[f.name] for f in dataclasses.fields(Centrelines)})

    def put(self, path: Path, found: Centrelines) -> None:
        partial = path.with_suffix(".partial.npz")
        arrays = {f.name: np.asarray(getattr(found, f.name)) for f in dataclasses.fields(found)}
        np.savez_compressed(partial, **arrays)
        partial.replace(path)  # a killed run leaves no half-written entry


def _stack(found: list[Centrelines]) -> Centrelines:
    return jax.tree.map(lambda *x: np.stack(x), *found)


def _unstack(tree, count: int) -> list:
    return [jax.tree.map(lambda x, i=i: x[i], tree) for i in range(count)]


@dataclasses.dataclass
class Results:
    """Per-scene metrics: values[(entry, variant, setting)][metric] is (S,) for the original
    setting and (S, G) for an attack; variants[entry] lists that entry's variants; categories
    (S,) the scene-mix category of each scene (an index into `sdwrap.data.shards.CATEGORIES`),
    or None when unknown."""

    values: dict[tuple[str, str, str], dict[str, np.ndarray]]
    variants: dict[str, tuple[str, ...]]
    num_scenes: int
    lane_prior: bool
    unranked: frozenset[str] = frozenset()
    convention: str = attack.DEFAULT_CONVENTION
    categories: np.ndarray | None = None

    def restrict(self, scenes: np.ndarray) -> Results:
        """The results of the scenes where the (S,) bool `scenes` is True."""
        scenes = np.asarray(scenes, bool)
        if scenes.shape != (self.num_scenes,):
            raise ValueError(
                f"restrict: scenes has shape {scenes.shape}; expected ({self.num_scenes},)"
            )
        values = {key: {k: v[scenes] for k, v in m.items()} for key, m in self.values.items()}
        categories = None if self.categories is None else self.categories[scenes]
        return dataclasses.replace(
            self, values=values, num_scenes=int(scenes.sum()), categories=categories
        )

    def summary(self, entry: str, variant: str, setting: str, reduce: str = "worst"):
        """Table numbers (`metrics.summarise` units) of one cell; `reduce` over the powers of an
        attack (`REDUCTIONS`): 'worst' (per metric, the max over powers for errors and off-road
        rates, the mean for MIED; one scene's row may so mix powers), 'worst_by_orp' (every
        metric at the power with the highest ORP of each scene, the first such on ties) or
        'mean'. The top-1 metrics of an unranked entry are None."""
        if reduce not in REDUCTIONS:
            raise ValueError(f"reduce {reduce!r}: expected one of {REDUCTIONS}")
        values = self.values[(entry, variant, setting)]
        if setting != ORIGINAL and reduce == "worst_by_orp":
            # Rounded, so that powers whose ORP differs by float noise alone (all six modes off
            # the road: a sum of probabilities 1 +- 1e-7) tie and the first of them is taken.
            orp = np.round(values["orp"], ORP_TIE_DECIMALS)
            has = np.any(np.isfinite(orp), -1)
            at = np.argmax(np.where(np.isfinite(orp), orp, -np.inf), -1)
            values = {
                k: np.where(has, np.take_along_axis(v, at[:, None], -1)[:, 0], np.nan)
                for k, v in values.items()
            }
        elif setting != ORIGINAL:
            values = {
                k: (
                    np.nanmax(v, -1)
                    if reduce == "worst" and k in WORST_IS_MAX
                    else np.nanmean(v, -1)
                )
                for k, v in values.items()
            }
        summary: dict[str, float | None] = metrics.summarise(values)
        if entry in self.unranked:
            summary.update(dict.fromkeys(TOP1_METRICS))
        return summary


def run(
    entries: Sequence[Entry],
    records: Iterable,
    *,
    variants: Sequence[str] = ("gs", "up_all"),
    prior: Prior | None = None,
    attacks: Sequence[str] = attack.ATTACKS,
    workers: int = 2,
    progress: bool = True,
    total: int | None = None,
    convention: str = attack.DEFAULT_CONVENTION,
    search_cache: SearchCache | None = None,
) -> Results:
    """Evaluate `entries` on batches of records (`sdwrap.training.data.ModelBatch`es of
    preprocessed scenes; padding copies, `example.mask` False, are dropped), the attacks with
    the pseudo ground truth of `convention` (`attack.CONVENTIONS`); the centreline searches on
    perturbed maps are read from and written to `search_cache` when one is given."""
    config = attack.convention_config(convention)
    kinds = {a: np.int32(attack.attack_index(a)) for a in attacks}
    steps = {
        e.name: (
            make_original_step(e, variants, prior), make_attack_step(e, variants, prior, config)
        )
        for e in entries
    }  # fmt: skip
    perturb = jax.jit(
        jax.vmap(lambda s, k: attack.perturb_all_powers(s, k, config=config)[0], (0, None))
    )
    powers = np.asarray(attack.SIGNED_POWERS, np.float32)
    g = len(powers)
    search = CentrelineSearch(workers)
    rows: dict[tuple[str, str, str], list[dict[str, np.ndarray]]] = {}
    categories = []
    count = 0
    bar = tqdm(total=total, desc="scene attack", unit="scene", disable=not progress)

    def evaluate_attack(a, scenes, keep, limit, graphs, flat, found, searched, cached_at) -> None:
        if found is None:
            found = searched()
            if search_cache is not None:
                search_cache.put(cached_at, found)
        found = fewest_centrelines(found)
        unread = _first_slots(found, 1)
        b = keep.size
        edges = np.repeat(np.asarray(scenes.drivable_edges), g, axis=0)
        edge_mask = np.repeat(np.asarray(scenes.drivable_edge_mask), g, axis=0)
        power = np.tile(powers, b)
        for e in entries:
            graph = jax.tree.map(lambda x: np.repeat(x, g, axis=0), graphs[e.name])
            read = found if e.wrapped else unread
            out = steps[e.name][1](flat, read, graph, kinds[a], power, edges, edge_mask, limit)
            for v, m in out.items():
                rows.setdefault((e.name, v, a), []).append(
                    {k: np.asarray(x).reshape(b, g)[keep] for k, x in m.items()}
                )

    searches = any(e.wrapped for e in entries)
    pending = None
    try:
        for batch in records:
            keep = np.asarray(batch.example.mask)
            b = keep.size
            scenes, lines = batch.example.scene, fewest_centrelines(batch.example.centrelines)
            graphs = {e.name: batch_graphs(e, scenes, b) for e in entries}
            unread = _first_slots(lines, 1)
            limit = np.int32(metrics.edge_limit_of(scenes.drivable_edge_mask))
            for e in entries:
                original, _ = steps[e.name]
                out = original(scenes, lines if e.wrapped else unread, graphs[e.name], limit)
                for v, m in out.items():
                    rows.setdefault((e.name, v, ORIGINAL), []).append(
                        {k: np.asarray(x)[keep] for k, x in m.items()}
                    )
            for a in attacks:
                perturbed = perturb(scenes, kinds[a])  # leaves (B, G, ...)
                flat = jax.tree.map(_flatten_powers, perturbed)
                if not searches:
                    # Only SD rows read the perturbed maps' centrelines: stand-ins, unread.
                    found = jax.tree.map(lambda x: np.repeat(x, g, axis=0), unread)
                    searched = cached_at = None
                else:
                    cached_at = search_cache.path(flat) if search_cache is not None else None
                    found = search_cache.get(cached_at) if search_cache is not None else None
                    searched = (
                        None
                        if found is not None
                        else search.submit(_unstack(search_inputs(flat), b * g))
                    )
                if pending is not None:  # evaluated while the workers search this attack
                    evaluate_attack(*pending)
                pending = (a, scenes, keep, limit, graphs, flat, found, searched, cached_at)
            categories.append(np.asarray(batch.example.category, np.int32)[keep])
            count += int(keep.sum())
            bar.update(int(keep.sum()))
        if pending is not None:
            evaluate_attack(*pending)
    finally:
        bar.close()
        search.close()
    if not count:
        raise ValueError("no scene to evaluate")
    values = {
        key: {k: np.concatenate([r[k] for r in parts]) for k in parts[0]}
        for key, parts in rows.items()
    }
    used = {e.name: (UNWRAPPED,) if not e.wrapped else tuple(variants) for e in entries}
    unranked = frozenset(e.name for e in entries if not e.ranked)
    return Results(
        values, used, count, prior is not None, unranked, convention, np.concatenate(categories)
    )


def merge(first: Results, second: Results) -> Results:
    """The results of two runs over the same scenes with the same settings, as one (the rows
    of `second` after those of `first`; a row in both is taken from `second`)."""
    for field in ("num_scenes", "lane_prior", "convention"):
        if getattr(first, field) != getattr(second, field):
            raise ValueError(
                f"merge: {field} differs ({getattr(first, field)!r} vs {getattr(second, field)!r})"
            )
    same = (first.categories is None) == (second.categories is None) and (
        first.categories is None or np.array_equal(first.categories, second.categories)
    )
    if not same:
        raise ValueError("merge: the two results are not over the same scenes (categories differ)")
    values = {k: v for k, v in first.values.items() if k[0] not in second.variants}
    variants = {k: v for k, v in first.variants.items() if k not in second.variants}
    return dataclasses.replace(
        first,
        values={**values, **second.values},
        variants={**variants, **second.variants},
        unranked=(first.unranked - set(second.variants)) | second.unranked,
    )


def fewest_centrelines(lines: Centrelines) -> Centrelines:
    """A batch's centrelines (B, N, ...) cut to the fewest slots, a power of two, that hold
    every scene's valid ones, and at least two. A padded slot yields only masked candidates,
    which no metric and no aggregation counts, so the tables are the same, while an SD row runs
    its model and the off-road tests of its N * K candidates on fewer slots (the embedded val
    split has 1-5 valid centrelines of N = 8). Powers of two from 2 keep the compiled shapes to
    three (a batch of single centrelines is too rare to repay a compilation of its own)."""
    mask = np.asarray(lines.mask)
    slots = mask.shape[-1]
    need = max(2, int(mask.sum(-1).max(initial=0)))
    keep = min(slots, 1 << (need - 1).bit_length())
    return lines if keep == slots else _first_slots(lines, keep)


def _first_slots(lines: Centrelines, keep: int) -> Centrelines:
    """The first `keep` centreline slots of a batch (B, N, ...). With keep = 1 it is what a
    Cartesian row's step is handed (it reads no centreline), so that its compiled shape does
    not follow the batch's slot count."""
    return lines.replace(**{f: np.asarray(getattr(lines, f))[:, :keep]
                            for f in ("xy", "point_mask", "mask", "lane_pieces")})  # fmt: skip


def _flatten_powers(x) -> np.ndarray:
    """(B, G, ...) -> (B * G, ...)."""
    x = np.asarray(x)
    return x.reshape(x.shape[0] * x.shape[1], *x.shape[2:])


def batch_graphs(entry: Entry, scenes, b: int):
    """The stacked host-side graphs of a batch of `b` scenes (None for a graph-free model)."""
    if entry.graph_fn is no_graph:
        return None
    return stack_graphs([entry.graph_fn(s) for s in _unstack(jax.tree.map(np.asarray, scenes), b)])


# ----------------------------------------------------------------------------------------------
# Tables.

VARIANT_LABELS = {
    UNWRAPPED: ("-", "6"),
    "privileged": ("privileged", "6"),
    "up_all": ("uniform / all", "N·6"),
    "gs": ("greedy-sampling", "6"),
    "ls": ("lane-scoring", "6"),
    "km": ("clustering", "6"),
    "up": ("uniform", "6"),
}
TABLE1_METRICS = (
    ("min_ade_m", "minADE [m]"),
    ("min_fde_m", "minFDE [m]"),
    ("orp_pct", "ORP [%]"),
    ("mr1_pct", "MR1 [%]"),
    ("mied_m", "MIED [m]"),
)
TABLE2_METRICS = (("min_ade_m", "minADE"), ("orp_pct", "ORP"), ("mr1_pct", "MR1"))


def variant_label(variant: str, lane_prior: bool) -> tuple[str, str]:
    label, k_hat = VARIANT_LABELS[variant]
    if variant in ("gs", "ls") and not lane_prior:
        label += " (uniform prior: no lane scorer)"
    return label, k_hat


def format_cell(summary: dict[str, float | None], key: str) -> str:
    value = summary[key]
    if value is None:
        return "-"
    return f"{value:.3f}" if key.endswith("_m") else f"{value:.1f}"


def entry_variants(results: Results):
    for entry, variants in results.variants.items():
        for v in variants:
            yield entry, v


def table_original(results: Results) -> tuple[list[str], list[list[str]]]:
    """Table I: original scenes, every (entry, variant)."""
    header = ["Model", "prior / selection", "K̂", *(t for _, t in TABLE1_METRICS)]
    body = []
    for entry, v in entry_variants(results):
        s = results.summary(entry, v, ORIGINAL)
        label, k_hat = variant_label(v, results.lane_prior)
        body.append([entry, label, k_hat, *(format_cell(s, k) for k, _ in TABLE1_METRICS)])
    return header, body


def table_attacks(results: Results, reduce: str = "worst") -> tuple[list[str], list[list[str]]]:
    """Table II: per attack, minADE / ORP / MR1 of every (entry, variant)."""
    attacks = sorted({s for (_, _, s) in results.values if s != ORIGINAL}, key=attack.ATTACKS.index)
    header = ["Model", "K̂"]
    for a in attacks:
        header += [f"{a} {t}" for _, t in TABLE2_METRICS]
    body = []
    for entry, v in entry_variants(results):
        row = [entry if v == UNWRAPPED else f"{entry} ({variant_label(v, results.lane_prior)[0]})",
               variant_label(v, results.lane_prior)[1]]  # fmt: skip
        for a in attacks:
            s = results.summary(entry, v, a, reduce)
            row += [format_cell(s, k) for k, _ in TABLE2_METRICS]
        body.append(row)
    return header, body


def markdown(header: list[str], body: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(row) + " |" for row in body]
    return "\n".join(lines)


def records_of(results: Results) -> list[dict[str, Any]]:
    """Every cell's summary as flat rows (for CSV / JSON)."""
    out = []
    for entry, v, setting in sorted(results.values):
        reduces = ("original",) if setting == ORIGINAL else REDUCTIONS
        for reduce in reduces:
            s = results.summary(entry, v, setting, "worst" if reduce == "original" else reduce)
            out.append({
                "model": entry, "variant": v, "setting": setting, "reduce": reduce,
                "attack_convention": results.convention, **s,
            })  # fmt: skip
    return out
