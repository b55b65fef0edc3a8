"""A scripted rolling policy: press down onto the dough, then roll back and forth across the target.

It is the warm start of the trajectory optimiser and a baseline of its own. Plan (open loop, from the
configuration's geometry only):

1. Turn the roller so that its heading is parallel to the dough→target direction (choosing the nearer
   of the two headings, rolling backwards if needed) while descending until its centre is at
   ``DISC_THICKNESS + ROLLER_RADIUS − press`` (its bottom slightly below the disc top).
2. Roll along the dough→target line through the waypoints: the disc's far side (g + f·R), its near side
   (g − f·R), the far side again, ... ending when the horizon ends (f = ``reach``, R disc radius,
   g disc centre).
"""

from __future__ import annotations

import math

import numpy as np

from doughlab.tasks.configs import DISC_THICKNESS, ROLLER_RADIUS, TaskConfig, heading_of_yaw, load_config
from doughlab.tasks.presets import Preset, get_preset


def scripted_actions(config: TaskConfig | str | dict, preset: str | Preset = "quick", press: float = 0.005,
                     reach: float = 0.8) -> np.ndarray:
    """Actions (T,3) in [−1,1] of the scripted press-and-roll policy for a configuration at a preset."""
    cfg = load_config(config)
    p = get_preset(preset)
    T = p.horizon
    roll_s, yaw_s, vert_s = p.action_scale
    u = np.array([math.cos(cfg.target_angle), math.sin(cfg.target_angle)])
    # heading parallel to ±u, nearest to the current yaw
    yaw_goal = math.atan2(u[0], u[1])
    dyaw = math.remainder(yaw_goal - cfg.roller_yaw, math.pi)  # in [−π/2, π/2]
    final_yaw = cfg.roller_yaw + dyaw
    sign = float(np.sign(heading_of_yaw(final_yaw) @ u)) or 1.0
    y, y_goal = cfg.roller_pos[1], DISC_THICKNESS + ROLLER_RADIUS - press
    yaw_left = dyaw
    actions = np.zeros((T, 3))
    t = 0
    while t < T and (abs(yaw_left) > 1e-9 or abs(y_goal - y) > 1e-9):
        a_yaw = float(np.clip(yaw_left / yaw_s, -1, 1))
        a_vert = float(np.clip((y_goal - y) / vert_s, -1, 1))
        actions[t, 1:] = a_yaw, a_vert
        yaw_left -= a_yaw * yaw_s
        y += a_vert * vert_s
        t += 1
    # roll: s = position along u relative to the dough centre
    c0 = np.array([cfg.roller_pos[0], cfg.roller_pos[2]]) - np.asarray(cfg.dough_pos)
    s = float(c0 @ u)
    R = cfg.disc_radius
    far, near = cfg.target_distance + reach * R, cfg.target_distance - reach * R
    goal = far
    while t < T:
        a = float(np.clip((goal - s) / roll_s, -1, 1))
        actions[t, 0] = sign * a
        s += a * roll_s
        t += 1
        if abs(goal - s) < 1e-9:
            goal = near if goal == far else far
    return actions
