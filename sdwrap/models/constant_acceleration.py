"""The constant-acceleration model behind CA and CA-SD (composed in `sdwrap.baselines`).

Shape legend: A agents, Th history steps, Tf future steps, K = 6 modes, N centrelines.

The paper's heuristic: six trajectories with fixed accelerations a in {a_t, -4, -2, 0, 2, 4}
m/s^2 along the TV's current heading (the paper prints "{-4, 2, 0, 2, 4, a_t}", read as a typo
for -2), a_t the current acceleration. The model only reads the scene it is given, so the same
function is CA on a Cartesian scene and CA-SD on a Frenet scene, where "straight ahead" means
along the centreline.

Estimates from the TV history: speed and heading from the mean velocity over the last
`velocity_steps` valid steps (robust to tracking noise), a_t from the change of speed between
the last and the previous `velocity_steps` window. A mode whose speed would turn negative stops
(it does not drive backwards). All modes get equal probability; the a_t mode is first, so that
top-1 metrics (MR1) use the current acceleration.

Direction (`ConstantAccelerationConfig.direction`): "velocity" drives along the heading of the
mean velocity (CA, the best Cartesian estimate); "frame_x" along the x axis of the frame the
scene is in, from the TV's current position. In the TV frame that is the TV's recorded heading;
in a Frenet frame it is along the centreline with the lateral offset d kept, which is what
CA-SD means ("the same accelerations along each centreline"). Measured on 500 SUMO val scenes
(generator version 2, lanes without a shoulder): CA with "velocity" has minADE 2.95 m, ORP 40.2%
(with "frame_x" 3.28 m, 51.4%: the recorded heading is noisier); CA-SD with "frame_x" 0.90 m,
0.1% (with "velocity" 1.13 m, 7.5%: the noise of the relative heading becomes a lateral drift
off the lane). `benchmarks/drivable_area.py` measures ORP on the current road surface.
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp

from sdwrap.scene import Prediction, Scene


@dataclasses.dataclass(frozen=True)
class ConstantAccelerationConfig:
    accelerations_mps2: tuple[float, ...] = (-4.0, -2.0, 0.0, 2.0, 4.0)
    num_future: int = 30
    dt_s: float = 0.1
    velocity_steps: int = 5
    max_abs_current_acceleration_mps2: float = 6.0
    direction: str = "velocity"

    def __post_init__(self):
        if self.direction not in ("velocity", "frame_x"):
            raise ValueError(f"direction {self.direction!r}: expected 'velocity' or 'frame_x'")


# CA-SD: the six accelerations along each centreline.
ALONG_CENTRELINE = ConstantAccelerationConfig(direction="frame_x")


def _window_mean(x, valid, stop, length):
    """Mean of x[stop - length : stop] over valid steps, and whether any was valid."""
    t = jnp.arange(x.shape[0])
    w = (valid & (t >= stop - length) & (t < stop)).astype(x.dtype)
    count = jnp.sum(w)
    mean = jnp.sum(x * w[:, None], 0) / jnp.maximum(count, 1.0)
    return mean, count > 0


def current_motion(scene: Scene, config: ConstantAccelerationConfig = ConstantAccelerationConfig()):
    """TV speed [m/s], heading [rad] and acceleration [m/s^2] in the scene's frame.

    Returns (speed (), heading (), acceleration ()). Falls back to the recorded heading of the
    current step where the TV did not move.
    """
    vel = scene.agent_velocity[0]
    valid = scene.agent_valid[0]
    th = vel.shape[0]
    n = config.velocity_steps
    recent, ok = _window_mean(vel, valid, th, n)
    before, ok_before = _window_mean(vel, valid, th - n, n)
    speed = jnp.linalg.norm(recent)
    heading = jnp.where(speed > 0.5, jnp.arctan2(recent[1], recent[0]), scene.agent_heading[0, -1])
    speed = jnp.where(ok, speed, 0.0)
    accel = (speed - jnp.linalg.norm(before)) / (n * config.dt_s)
    limit = config.max_abs_current_acceleration_mps2
    accel = jnp.where(ok & ok_before, jnp.clip(accel, -limit, limit), 0.0)
    return speed, heading, accel


def constant_acceleration(
    scene: Scene, config: ConstantAccelerationConfig = ConstantAccelerationConfig()
) -> Prediction:
    """CA: (K, Tf, 2) trajectories from the TV's current position along its heading.

    scene: one scene (no batch axis) in any frame; vmap for batches.
    """
    speed, heading, a_t = current_motion(scene, config)
    if config.direction == "frame_x":
        heading = jnp.zeros_like(heading)
    accel = jnp.concatenate([a_t[None], jnp.asarray(config.accelerations_mps2, speed.dtype)])
    t = (jnp.arange(config.num_future) + 1) * config.dt_s
    # Shape: (K, Tf). Braking modes stop at zero speed instead of reversing.
    t_stop = jnp.where(accel < 0, speed / jnp.maximum(-accel, 1e-6), jnp.inf)
    tc = jnp.minimum(t[None, :], t_stop[:, None])
    dist = speed * tc + 0.5 * accel[:, None] * tc**2
    direction = jnp.stack([jnp.cos(heading), jnp.sin(heading)])
    xy = scene.agent_xy[0, -1] + dist[..., None] * direction
    k = accel.shape[0]
    return Prediction(
        trajectories=xy,
        probabilities=jnp.full((k,), 1.0 / k, xy.dtype),
        mode_mask=jnp.ones((k,), bool),
    )


__all__ = [
    "ConstantAccelerationConfig",
    "constant_acceleration",
    "current_motion",
]
