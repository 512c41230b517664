"""Motion statistics of a stack of scenes' TVs: speed, its shares by bin, distance to the last
ground-truth waypoint, agents and lanes per scene (`benchmarks/tv_motion.py` prints them per
source). The speed is the distance between the TV's positions 1 s apart, so that tracking noise
does not read as speed."""

from __future__ import annotations

import numpy as np

SPEED_BINS_MPS = (0.0, 0.5, 2.0, 5.0, 10.0, 15.0, np.inf)
DT_S = 0.1
SECOND_STEPS = 10  # the speed is timed over 1 s


def tv_motion(agent_xy, agent_valid, future_xy, future_valid, agent_mask, lane_mask) -> dict:
    """Statistics of a stack of scenes (leading axis S, TV = agent 0, TV frame, 10 Hz).

    agent_xy (S, A, Th, 2), agent_valid (S, A, Th), future_xy (S, A, Tf, 2), future_valid
    (S, A, Tf), agent_mask (S, A), lane_mask (S, L). A TV without both positions of its last
    second, or without a valid future step, is left out of the speed or the travel."""
    tv_xy, tv_valid = np.asarray(agent_xy)[:, 0], np.asarray(agent_valid)[:, 0]
    timed = tv_valid[:, -1] & tv_valid[:, -1 - SECOND_STEPS]
    step = tv_xy[:, -1] - tv_xy[:, -1 - SECOND_STEPS]
    speed = np.linalg.norm(step, axis=-1)[timed] / (SECOND_STEPS * DT_S)
    fut_xy, fut_valid = np.asarray(future_xy)[:, 0], np.asarray(future_valid)[:, 0]
    has_future = fut_valid.any(axis=1)
    last = fut_valid.shape[1] - 1 - np.argmax(fut_valid[:, ::-1], axis=1)
    end = fut_xy[np.arange(len(fut_xy)), last]
    travel = np.linalg.norm(end - tv_xy[:, -1], axis=-1)[has_future]
    shares = np.histogram(speed, SPEED_BINS_MPS)[0] / max(len(speed), 1) * 100
    return {
        "scenes": len(tv_xy),
        "speed_mean": float(np.mean(speed)) if len(speed) else float("nan"),
        "speed_median": float(np.median(speed)) if len(speed) else float("nan"),
        "shares": shares,
        "travel_mean": float(np.mean(travel)) if len(travel) else float("nan"),
        "agents_mean": float(np.mean(np.sum(agent_mask, axis=1))),
        "lanes_mean": float(np.mean(np.sum(lane_mask, axis=1))),
    }
