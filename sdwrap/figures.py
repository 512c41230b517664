"""The benchmark's figures: the paper's Fig. 3 (a scene and its three perturbations) and the
qualitative figure (every model's predictions on the original and perturbed scene)."""

from __future__ import annotations

from pathlib import Path

import jax
import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from sdwrap import attack  # noqa: E402
from sdwrap.benchmark import predictions  # noqa: E402
from sdwrap.centrelines import find_centrelines  # noqa: E402
from sdwrap.data.show import draw_scene  # noqa: E402

VIEW_M = (-30.0, 90.0, -40.0, 40.0)
_MODE_COLOUR = "#9467bd"


def _versions(example, power: int):
    """[(title, scene, centrelines)]: the original and each attack at `power`."""
    scene = jax.tree.map(np.asarray, example.scene)
    out = [("original", scene, example.centrelines)]
    for name in attack.ATTACKS:
        perturbed, _ = attack.perturb_scene(scene, name, power)
        perturbed = jax.tree.map(np.asarray, perturbed)
        out.append((f"{name.replace('_', ' ')}, P = {power}", perturbed,
                    find_centrelines(perturbed)))  # fmt: skip
    return out


def perturbation_figure(example, path: str | Path, power: int = 5) -> Path:
    """One scene, original and under the three attacks, with the centrelines found on each."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig, axes = plt.subplots(2, 2, figsize=(12, 9), dpi=100)
    try:
        for ax, (title, scene, lines) in zip(axes.ravel(), _versions(example, power), strict=True):
            draw_scene(ax, scene, lines, view_m=VIEW_M)
            ax.set_title(title, fontsize=10)
        axes[0, 0].legend(loc="upper left", fontsize=6, framealpha=0.85)
        fig.tight_layout()
        fig.savefig(path)
    finally:
        plt.close(fig)
    return path


def qualitative_figure(example, entries, prior, path: str | Path, power: int = 5) -> Path:
    """Rows: models (SD models with GS); columns: original and the three attacks. Mode
    trajectories are drawn with a width that grows with their probability."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    versions = _versions(example, power)
    fig, axes = plt.subplots(
        len(entries), len(versions), figsize=(4.5 * len(versions), 3.6 * len(entries)), dpi=100,
        squeeze=False,
    )  # fmt: skip
    try:
        for row, entry in zip(axes, entries, strict=True):
            predict = jax.jit(
                lambda scene, lines, graph, entry=entry: next(
                    iter(predictions(entry, ("gs",), prior, scene, lines, graph).values())
                )
            )
            for ax, (title, scene, lines) in zip(row, versions, strict=True):
                graph = entry.graph_fn(scene)
                pred = jax.tree.map(np.asarray, predict(scene, lines, graph))
                draw_scene(ax, scene, None, view_m=VIEW_M)
                for traj, p, ok in zip(pred.trajectories, pred.probabilities, pred.mode_mask,
                                       strict=True):  # fmt: skip
                    if ok:
                        ax.plot(traj[:, 0], traj[:, 1], color=_MODE_COLOUR,
                                linewidth=0.8 + 4 * float(p), alpha=0.8, zorder=6)  # fmt: skip
                ax.set_title(f"{entry.name}: {title}", fontsize=9)
        fig.tight_layout()
        fig.savefig(path)
    finally:
        plt.close(fig)
    return path
