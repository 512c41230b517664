"""Training: data shards and batches, checkpoints, the loop and the tasks it trains."""

from sdwrap.training.checkpoint import CheckpointError as CheckpointError
from sdwrap.training.checkpoint import Checkpoints as Checkpoints
from sdwrap.training.loop import Task as Task
from sdwrap.training.loop import TrainConfig as TrainConfig
from sdwrap.training.loop import evaluate_task as evaluate_task
from sdwrap.training.loop import restore_params as restore_params
from sdwrap.training.loop import train as train
