"""Benchmark results by scene category, and reweighted to another dataset's scene mix.

A benchmark's mean depends on its scene mix as much as on its models: a constant-velocity
prediction leaves the road on most turning futures and on few straight ones, so two datasets
with the same per-category behaviour can differ several-fold in ORP. Every preprocessed scene
carries the category of its TV's ground-truth future (`sdwrap.data.shards.classify_tv_future`,
one taxonomy for every source: straight, left_turn, right_turn, curve, lane_change, stationary,
unknown), and `benchmark.Results.categories` keeps it per scene.

`table_by_category` splits every row by category. `reweighted_summary` gives each category the
share it has in a reference mix (for example the real Argoverse 2 sensor windows, `mix_of`), as
importance weights over the scenes of that category: a metric's mean becomes sum_c w_c mean_c
over the categories the evaluated scenes have, w renormalised over them; `coverage` is the share
of the reference mix those categories hold (a category the evaluated data lacks cannot be
reweighted into it).
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from sdwrap import attack
from sdwrap.benchmark import (
    ORIGINAL,
    TABLE1_METRICS,
    TABLE2_METRICS,
    UNWRAPPED,
    Results,
    entry_variants,
    format_cell,
    variant_label,
)
from sdwrap.data.shards import CATEGORIES

__all__ = [
    "by_category",
    "mix_of",
    "reweighted_summary",
    "shares",
    "table_by_category",
    "table_reweighted",
]


def _categories(results: Results) -> np.ndarray:
    if results.categories is None:
        raise ValueError("these results have no scene categories (Results.categories is None)")
    return np.asarray(results.categories)


def shares(results: Results) -> dict[str, float]:
    """category -> share of the evaluated scenes (every category of `CATEGORIES`)."""
    counts = np.bincount(_categories(results), minlength=len(CATEGORIES)) / max(
        results.num_scenes, 1
    )
    return {c: float(counts[k]) for k, c in enumerate(CATEGORIES)}


def mix_of(manifest: Mapping) -> dict[str, float]:
    """category -> share of the scenes of a shard directory, from its manifest's scene mix."""
    counts = manifest["summary"]["mix"]
    total = sum(counts.values())
    if not total:
        raise ValueError("the manifest's scene mix is empty (no scene written)")
    return {c: counts.get(c, 0) / total for c in CATEGORIES}


def by_category(results: Results) -> dict[str, Results]:
    """category -> the results of its scenes, for the categories with at least one scene."""
    categories = _categories(results)
    return {
        c: results.restrict(categories == k)
        for k, c in enumerate(CATEGORIES)
        if np.any(categories == k)
    }


def reweighted_summary(
    results: Results,
    entry: str,
    variant: str,
    setting: str,
    mix: Mapping[str, float],
    reduce: str = "worst",
    parts_by_category: Mapping[str, Results] | None = None,
) -> tuple[dict[str, float | None], float]:
    """(summary as if the scenes had `mix`'s category shares, coverage of `mix`).

    Each metric is sum_c w_c m_c over the categories c that the scenes have and `mix` gives a
    positive share, w renormalised over those with a defined (non-NaN) m_c; None where the
    metric is None (top-1 metrics of an unranked entry) or no category defines it; the scene
    counts (`num_*`) are the sums over those categories. `parts_by_category`: `by_category` of
    `results`, when the caller already has it (a table asks for every row and setting).
    """
    unknown = sorted(set(mix) - set(CATEGORIES))
    if unknown:
        raise ValueError(f"mix: unknown categories {unknown}; expected some of {CATEGORIES}")
    parts = {
        c: (float(mix[c]), r.summary(entry, variant, setting, reduce))
        for c, r in (parts_by_category or by_category(results)).items()
        if mix.get(c, 0.0) > 0
    }
    total = sum(max(float(w), 0.0) for w in mix.values())
    coverage = sum(w for w, _ in parts.values()) / total if total > 0 else 0.0
    keys = next(iter(parts.values()))[1].keys() if parts else ()
    summary: dict[str, float | None] = {}
    for key in keys:
        pairs = [(w, s[key]) for w, s in parts.values()]
        if key.startswith("num_"):  # counts of scenes: the scenes that carry the reweighting
            summary[key] = sum(v for _, v in pairs)
            continue
        if any(v is None for _, v in pairs):
            summary[key] = None
            continue
        defined = [(w, v) for w, v in pairs if not np.isnan(v)]
        weight = sum(w for w, _ in defined)
        summary[key] = sum(w * v for w, v in defined) / weight if weight > 0 else float("nan")
    return summary, coverage


def _attacks(results: Results) -> list[str]:
    return sorted({s for (_, _, s) in results.values if s != ORIGINAL}, key=attack.ATTACKS.index)


def _row_label(results: Results, entry: str, variant: str) -> list[str]:
    label, k_hat = variant_label(variant, results.lane_prior)
    return [entry if variant == UNWRAPPED else f"{entry} ({label})", k_hat]


def table_by_category(results: Results, reduce: str = "worst") -> tuple[list[str], list[list[str]]]:
    """Per row and category: scenes, share, Table I's metrics on original scenes and each
    attack's ORP (`reduce` over the powers)."""
    attacks = _attacks(results)
    header = ["Model", "K̂", "category", "scenes", "share [%]"]
    header += [t for _, t in TABLE1_METRICS] + [f"{a} ORP" for a in attacks]
    share = shares(results)
    parts = by_category(results)
    body = []
    for entry, v in entry_variants(results):
        for c, r in parts.items():
            s = r.summary(entry, v, ORIGINAL)
            row = [*_row_label(results, entry, v), c, str(r.num_scenes), f"{100 * share[c]:.1f}"]
            row += [format_cell(s, k) for k, _ in TABLE1_METRICS]
            row += [format_cell(r.summary(entry, v, a, reduce), "orp_pct") for a in attacks]
            body.append(row)
    return header, body


def table_reweighted(
    results: Results, mix: Mapping[str, float], reduce: str = "worst"
) -> tuple[list[str], list[list[str]], float]:
    """(header, body, coverage): every row's original minADE, ORP and MR1 and each attack's
    Table II metrics, reweighted to `mix` (`reweighted_summary`)."""
    attacks = _attacks(results)
    header = ["Model", "K̂", *(f"original {t}" for _, t in TABLE2_METRICS)]
    for a in attacks:
        header += [f"{a} {t}" for _, t in TABLE2_METRICS]
    body, coverage = [], 0.0
    parts = by_category(results)
    for entry, v in entry_variants(results):
        row = _row_label(results, entry, v)
        for setting in (ORIGINAL, *attacks):
            s, coverage = reweighted_summary(results, entry, v, setting, mix, reduce, parts)
            row += [format_cell(s, k) for k, _ in TABLE2_METRICS]
        body.append(row)
    return header, body, coverage
