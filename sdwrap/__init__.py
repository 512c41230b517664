"""sdwrap: a Frenet wrapper that keeps learned motion predictors on the road.

The public surface is `__all__` below: everything a user needs to wrap their own predictor
(`examples/wrap_your_model.py` does it from this module alone). The submodules stay importable
for what is not listed (the data readers, the training loop, the model zoo).

Shape legend: A agents, Th / Tf history / future steps, L lane pieces, N centrelines, M points
per centreline, K modes, P query points, B scenes in a batch (a `jax.vmap` outside).
"""

from sdwrap.aggregate import K_HAT as K_HAT
from sdwrap.aggregate import NMS_RADIUS_M as NMS_RADIUS_M
from sdwrap.aggregate import clustering as clustering
from sdwrap.aggregate import greedy_nms as greedy_nms
from sdwrap.aggregate import greedy_sampling as greedy_sampling
from sdwrap.aggregate import lane_scoring as lane_scoring
from sdwrap.aggregate import marginal_probabilities as marginal_probabilities
from sdwrap.aggregate import privileged as privileged
from sdwrap.aggregate import rank_by_expected_error as rank_by_expected_error
from sdwrap.aggregate import rank_by_hit_probability as rank_by_hit_probability
from sdwrap.aggregate import uniform_prior as uniform_prior
from sdwrap.aggregate import uniform_prior_all as uniform_prior_all
from sdwrap.attack import ATTACKS as ATTACKS
from sdwrap.attack import SIGNED_POWERS as SIGNED_POWERS
from sdwrap.attack import AttackConfig as AttackConfig
from sdwrap.attack import AttackInfo as AttackInfo
from sdwrap.attack import attack_index as attack_index
from sdwrap.attack import perturb_all_powers as perturb_all_powers
from sdwrap.attack import perturb_scene as perturb_scene
from sdwrap.attack import perturbed_metrics as perturbed_metrics
from sdwrap.attack import shear as shear
from sdwrap.attack import unshear as unshear
from sdwrap.baselines import constant_acceleration_sd as constant_acceleration_sd
from sdwrap.centrelines import CentrelineConfig as CentrelineConfig
from sdwrap.centrelines import Centrelines as Centrelines
from sdwrap.centrelines import find_centrelines as find_centrelines
from sdwrap.centrelines import training_centreline as training_centreline
from sdwrap.checks import InputError as InputError
from sdwrap.checks import validate as validate
from sdwrap.frenet import FrenetFrame as FrenetFrame
from sdwrap.frenet import FrenetPrecisionWarning as FrenetPrecisionWarning
from sdwrap.frenet import from_frenet as from_frenet
from sdwrap.frenet import make_frame as make_frame
from sdwrap.frenet import project as project
from sdwrap.frenet import scene_to_frenet as scene_to_frenet
from sdwrap.frenet import to_frenet as to_frenet
from sdwrap.frenet import unproject as unproject
from sdwrap.metrics import ade_at_min_fde as ade_at_min_fde
from sdwrap.metrics import mied as mied
from sdwrap.metrics import min_ade as min_ade
from sdwrap.metrics import min_fde as min_fde
from sdwrap.metrics import miss_rate_top1 as miss_rate_top1
from sdwrap.metrics import off_road_metrics as off_road_metrics
from sdwrap.metrics import off_road_probability as off_road_probability
from sdwrap.metrics import prediction_metrics as prediction_metrics
from sdwrap.metrics import summarise as summarise
from sdwrap.models.base import Model as Model
from sdwrap.models.base import no_graph as no_graph
from sdwrap.models.constant_acceleration import constant_acceleration as constant_acceleration
from sdwrap.scene import AgentType as AgentType
from sdwrap.scene import Lane as Lane
from sdwrap.scene import Prediction as Prediction
from sdwrap.scene import Scenario as Scenario
from sdwrap.scene import Scene as Scene
from sdwrap.scene import SceneConfig as SceneConfig
from sdwrap.scene import build_scene as build_scene
from sdwrap.scene import stack_scenes as stack_scenes
from sdwrap.wrapper import Candidates as Candidates
from sdwrap.wrapper import frame_of_training_centreline as frame_of_training_centreline
from sdwrap.wrapper import predict_along_centrelines as predict_along_centrelines
from sdwrap.wrapper import wrap_predict as wrap_predict

__all__ = (
    # The Frenet transform (pure, jittable, vmappable, differentiable).
    "FrenetFrame",
    "FrenetPrecisionWarning",
    "from_frenet",
    "make_frame",
    "project",
    "scene_to_frenet",
    "to_frenet",
    "unproject",
    # Scene types, host-side construction and input checks.
    "AgentType",
    "InputError",
    "Lane",
    "Prediction",
    "Scenario",
    "Scene",
    "SceneConfig",
    "build_scene",
    "stack_scenes",
    "validate",
    # The centrelines a TV could follow, and the one its ground truth follows (C*).
    "CentrelineConfig",
    "Centrelines",
    "find_centrelines",
    "training_centreline",
    # The wrapper: a model run once per centreline, and the training frame of C*.
    "Candidates",
    "frame_of_training_centreline",
    "predict_along_centrelines",
    "wrap_predict",
    # Aggregation of the N * K candidates to K-hat modes.
    "K_HAT",
    "NMS_RADIUS_M",
    "clustering",
    "greedy_nms",
    "greedy_sampling",
    "lane_scoring",
    "marginal_probabilities",
    "privileged",
    "rank_by_expected_error",
    "rank_by_hit_probability",
    "uniform_prior",
    "uniform_prior_all",
    # Metrics.
    "ade_at_min_fde",
    "mied",
    "min_ade",
    "min_fde",
    "miss_rate_top1",
    "off_road_metrics",
    "off_road_probability",
    "prediction_metrics",
    "summarise",
    # The scene attack (smooth turn, double turn, ripple road).
    "ATTACKS",
    "AttackConfig",
    "AttackInfo",
    "SIGNED_POWERS",
    "attack_index",
    "perturb_all_powers",
    "perturb_scene",
    "perturbed_metrics",
    "shear",
    "unshear",
    # The model protocol a predictor implements, and the parameter-free baselines.
    "Model",
    "constant_acceleration",
    "constant_acceleration_sd",
    "no_graph",
)
