"""The parameter-free rows of the paper's tables: CA, and CA-SD through the wrapper.

The constant-acceleration model (`sdwrap.models.constant_acceleration`) reads only the scene it
is handed, so it never learns its frame; this module is where the two rows are composed from
it: CA on the Cartesian TV-frame scene, CA-SD along every centreline (each Frenet frame's x axis
is the centreline, `ALONG_CENTRELINE`) with the N * K candidates kept under a uniform prior
("UP-all"). Everything that evaluates a baseline (`sdwrap.zoo`, `sdwrap.evaluate`, the
benchmarks) takes it from here.

Shape legend: N centrelines, M points per centreline, K = 6 modes.
"""

from __future__ import annotations

from sdwrap.models.constant_acceleration import ALONG_CENTRELINE, constant_acceleration
from sdwrap.scene import Prediction, Scene
from sdwrap.wrapper import predict_along_centrelines

NAMES = ("ca", "ca_sd")


def ca(scene: Scene) -> Prediction:
    """CA: six accelerations along the TV's velocity heading, in the frame `scene` is in."""
    return constant_acceleration(scene)


_AGENT_FIELDS = ("agent_xy", "agent_valid", "agent_heading", "agent_velocity", "agent_type",
                 "agent_mask", "future_xy", "future_valid")  # fmt: skip
_LANE_FIELDS = ("lane_xy", "lane_point_mask", "lane_mask", "lane_orientation", "lane_successors",
                "lane_predecessors", "lane_left", "lane_right")  # fmt: skip


def tv_view(scene: Scene) -> Scene:
    """The part of a scene that CA reads: the TV alone, one masked lane piece and one masked
    drivable edge (CA never reads the map). The wrapper transforms what it is handed into every
    centreline's frame, so CA-SD handed this view transforms 20 points, not the whole scene
    (about 4x less work on the benchmark's perturbed scenes, the same prediction)."""
    cut = {f: getattr(scene, f)[:1] for f in (*_AGENT_FIELDS, *_LANE_FIELDS, "drivable_edges")}
    cut["lane_mask"] = cut["lane_mask"] & False
    cut["drivable_edge_mask"] = scene.drivable_edge_mask[:1] & False
    return scene.replace(**cut)


def ca_in_frame(scene: Scene) -> Prediction:
    """CA-SD's model for one frame: the six accelerations along the frame's x axis, which in a
    centreline's Frenet frame is the centreline (the lateral offset d is kept)."""
    return constant_acceleration(scene, ALONG_CENTRELINE)


def constant_acceleration_sd(
    scene: Scene, centrelines_xy, centrelines_point_mask, centrelines_mask
) -> Prediction:
    """CA-SD: CA in the Frenet frame of every centreline, mapped back: (N * K) modes.

    centrelines_xy (N, M, 2), centrelines_point_mask (N, M), centrelines_mask (N,) as produced
    by `sdwrap.find_centrelines`. Modes of padded centrelines are masked out; the valid ones
    share the probability uniformly.
    """
    return predict_along_centrelines(
        ca_in_frame, tv_view(scene), centrelines_xy, centrelines_point_mask, centrelines_mask
    )
