"""The gymnasium environment ``doughlab/RollDough-v0``.

Observation ``Dict``: ``points`` (n_obs,3) float32 — the dough's partial point cloud as the fixed
oblique camera sees it (z-buffer visible surface, resampled to n_obs with the env's seeded RNG);
``goal`` (n_goal,3) float32 — target disc particles (a fixed subsample per configuration); ``tool``
(7,) float32 — roller centre (3) + quaternion xyzw (4). Action ``Box(-1, 1, (3,))`` = (roll along the
heading, yaw, vertical), scaled by the preset's ``action_scale``; NaN or out-of-range actions raise
ValueError.

Reward (``reward="step"``, the default) r_t = loss(s_{t−1}) − loss(s_t), the decrease of the task loss
(:mod:`doughlab.tasks.losses`, hard roller contact: softness 0); its episode return is L(0) − L(T).
``reward="pl"`` is PlasticineLab's, r_t = loss(s_0) − loss(s_t), whose return rewards every step's
progress (T·L(0) − Σₜ L(t)). Only SAC uses the reward. The episode truncates after the preset's
horizon T. ``info`` holds the loss terms (``loss``, ``density_loss``, ``sdf_loss``, ``contact_loss``),
``step`` and, at the last step (or every step with ``info_emd_every_step=True``; exact EMD costs
~0.1 s), ``emd`` = D(P_t, P_g) and ``normalized_emd``. If the simulation fails (SimulationError) the episode terminates
with reward 0 and ``info["sim_error"]`` holding the message.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces

from doughlab.tasks.camera import Camera, partial_point_cloud, particle_spacing
from doughlab.tasks.configs import ROLLER_BOUNDS, ROLLER_RADIUS, TaskConfig, configs_for_split, load_config
from doughlab.tasks.losses import TorchTarget, roller_spec, state_loss
from doughlab.tasks.metric import emd, initial_emd, subsample_indices
from doughlab.tasks.presets import Preset, get_preset
from doughlab.tasks.render import render_frame
from doughlab.tasks.rollout import check_actions, initial_tool_pose
from doughlab.tasks.scene import dough_particles

ENV_ID = "doughlab/RollDough-v0"


@dataclass
class EnvState:
    """Everything needed to restore an env exactly: simulator state, roller kinematics, step count,
    last loss, configuration, EMD reference, the observation RNG state and the episode's first loss."""

    sim_state: Any
    center: torch.Tensor
    yaw: torch.Tensor
    roll: torch.Tensor
    t: int
    last_loss: float
    config: TaskConfig
    d0: float | None
    rng_state: dict
    start_loss: float = 0.0


REWARDS = ("step", "pl")
"""Reward definitions: ``step`` L(t−1) − L(t) (this project's), ``pl`` L(0) − L(t) (PlasticineLab's)."""


def check_reward(reward: str) -> str:
    if reward not in REWARDS:
        raise ValueError(f"reward must be one of {', '.join(REWARDS)}, got {reward!r}")
    return reward


def env_spaces(preset: str | Preset) -> tuple[spaces.Dict, spaces.Box]:
    """The env's observation space (``points`` (n_obs,3), ``goal`` (n_goal,3), ``tool`` (7,)) and action space."""
    p = get_preset(preset)
    lo, hi = np.asarray(p.origin, np.float32), np.asarray(p.sim_config().domain_high, np.float32)
    obs = spaces.Dict({
        "points": spaces.Box(np.broadcast_to(lo, (p.n_obs, 3)), np.broadcast_to(hi, (p.n_obs, 3)), dtype=np.float32),
        "goal": spaces.Box(np.broadcast_to(lo, (p.n_goal, 3)), np.broadcast_to(hi, (p.n_goal, 3)), dtype=np.float32),
        "tool": spaces.Box(np.array([-2, -2, -2, -1, -1, -1, -1], np.float32),
                           np.array([3, 3, 3, 1, 1, 1, 1], np.float32), dtype=np.float32),
    })
    return obs, spaces.Box(-1.0, 1.0, (3,), dtype=np.float32)


class RollDoughEnv(gym.Env):
    """Roll a sphere of dough into the target disc with a rolling pin (see module docstring).

    preset: ``tiny``/``quick``/``paper`` or a Preset; config: a fixed configuration (TaskConfig, dict,
    JSON, file or canonical name) — otherwise each reset draws one uniformly from ``split`` with the
    env's RNG; ``reset(options={"config": ...})`` overrides both. device: simulator device (default
    CPU: one scene per env; vectorise with ``gym.make_vec``).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, preset: str | Preset = "quick", config: TaskConfig | str | dict | None = None,
                 split: str = "train", render_mode: str | None = None, device: str | None = "cpu",
                 info_emd_every_step: bool = False, softness: float | None = None, render_size: int = 256,
                 reward: str = "step"):
        from doughlab.sim import MPMSim, default_device

        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.preset = get_preset(preset)
        self.reward = check_reward(reward)
        self.render_mode = render_mode
        self.render_size = int(render_size)
        self.info_emd_every_step = bool(info_emd_every_step)
        self.fixed_config = load_config(config) if config is not None else None
        self.split = split
        self.configs = configs_for_split(split)  # type: ignore[arg-type]
        p = self.preset
        auto = default_device()
        self.sim = MPMSim(p.sim_config(device=device or auto), [roller_spec(p.env_softness if softness is None
                                                                            else softness)],
                          n_particles=p.n_particles)
        self.camera = Camera.oblique()
        self.observation_space, self.action_space = env_spaces(p)
        self._scale = torch.tensor(p.action_scale, dtype=self.sim.torch_dtype, device=self.sim.torch_device)
        self.config: TaskConfig | None = None

    # ------------------------------------------------------------------ helpers
    def _t(self, a) -> torch.Tensor:
        return torch.as_tensor(np.asarray(a), dtype=self.sim.torch_dtype, device=self.sim.torch_device)

    def _tool_pose(self) -> tuple[torch.Tensor, torch.Tensor]:
        from doughlab.sim import axis_angle_quat, quat_mul

        q = quat_mul(axis_angle_quat(1, self.yaw), axis_angle_quat(0, self.roll))
        return self.center, q

    def _positions(self) -> torch.Tensor:
        return self.sim.positions()[0]

    def _terms(self, x: torch.Tensor) -> dict[str, float]:
        pos, quat = self._tool_pose()
        with torch.no_grad():
            terms = state_loss(x[None], pos, quat, self.target, self.preset)
        return {k: float(v[0]) for k, v in terms.items()}

    def _obs(self, x: torch.Tensor) -> dict[str, np.ndarray]:
        pos, quat = self._tool_pose()
        pts = x.detach().cpu().numpy().astype(np.float64)
        cloud = partial_point_cloud(pts, self.camera, self.preset.n_obs, self.np_random, self._spacing)
        lo, hi = self.observation_space["points"].low[0], self.observation_space["points"].high[0]
        tool = np.concatenate([pos[0].detach().cpu().numpy(), quat[0].detach().cpu().numpy()])
        return {"points": np.clip(cloud, lo, hi), "goal": self._goal.copy(),
                "tool": np.clip(tool, self.observation_space["tool"].low,
                                self.observation_space["tool"].high).astype(np.float32)}

    def _emd_info(self, x: torch.Tensor) -> dict[str, float]:
        p, seed = self.preset, self.config.seed
        if self._d0 is None:
            self._d0 = initial_emd(self._x0, self.target_np, p.emd_samples, seed)
        d = emd(x.detach().cpu().numpy(), self.target_np, p.emd_samples, seed)
        return {"emd": d, "emd_initial": self._d0, "normalized_emd": (self._d0 - d) / self._d0}

    # ------------------------------------------------------------------ gym API
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        from doughlab.sim import SimState

        super().reset(seed=seed)
        options = options or {}
        if options.get("config") is not None:
            cfg = load_config(options["config"])
        elif self.fixed_config is not None:
            cfg = self.fixed_config
        else:
            cfg = self.configs[int(self.np_random.integers(len(self.configs)))]
        p = self.preset
        self.config = cfg
        self._x0 = dough_particles(cfg, p.n_particles)
        self.sim.set_state(SimState.at_rest(self._t(self._x0)[None]))
        self.sim.steps_taken = 0
        self.target = TorchTarget.build(cfg, p, self.sim.torch_dtype, self.sim.torch_device)
        self.target_np = self.target.particles.cpu().numpy().astype(np.float64)
        gi = subsample_indices(p.n_particles, p.n_goal, cfg.seed)
        self._goal = self.target_np[gi].astype(np.float32)
        self._spacing = particle_spacing(self._x0, cfg.volume)
        c0, _ = initial_tool_pose(cfg)
        self.center = self._t(c0)[None]
        self.yaw = self._t([cfg.roller_yaw])
        self.roll = self._t([0.0])
        self.t = 0
        self._d0 = None
        x = self._positions()
        terms = self._terms(x)
        self._last_loss = self._start_loss = terms["loss"]
        info = {**terms, "step": 0, "config": cfg.name}
        if self.info_emd_every_step:
            info.update(self._emd_info(x))
        return self._obs(x), info

    def step(self, action):
        from doughlab.sim import SimulationError, rolling_pin_poses

        if self.config is None:
            raise RuntimeError("call reset() before step()")
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (3,):
            raise ValueError(f"action must have shape (3,), got {a.shape}")
        check_actions(a)
        if self.t >= self.preset.horizon:
            raise RuntimeError(f"episode is over (horizon {self.preset.horizon}); call reset()")
        at = self._t(np.clip(a, -1.0, 1.0))[None, None]
        pos, quat, centers, yaws, rolls = rolling_pin_poses(
            self.center, self.yaw, at, self._scale, self.preset.substeps, ROLLER_RADIUS, roll0=self.roll,
            bounds=ROLLER_BOUNDS)
        info: dict[str, Any] = {}
        try:
            self.sim.step(pos[:, :, None], quat[:, :, None])
        except SimulationError as e:
            x = self._positions()
            info.update(self._terms(x), step=self.t, sim_error=str(e))
            return self._obs(x), 0.0, True, False, info
        self.center, self.yaw, self.roll = centers[-1], yaws[-1], rolls[-1]
        self.t += 1
        x = self._positions()
        terms = self._terms(x)
        reward = (self._last_loss if self.reward == "step" else self._start_loss) - terms["loss"]
        self._last_loss = terms["loss"]
        truncated = self.t >= self.preset.horizon
        info.update(terms, step=self.t)
        if truncated or self.info_emd_every_step:
            info.update(self._emd_info(x))
        return self._obs(x), float(reward), False, truncated, info

    def render(self):
        if self.render_mode != "rgb_array" or self.config is None:
            return None
        pos, quat = self._tool_pose()
        return render_frame(self._positions().cpu().numpy(), self.config, pos[0].cpu().numpy(),
                            quat[0].cpu().numpy(), self.camera, self.render_size,
                            text=f"{self.config.name} t={self.t}")

    # ------------------------------------------------------------------ state
    def get_state(self) -> EnvState:
        """A copy of the env's full state (see :class:`EnvState`)."""
        if self.config is None:
            raise RuntimeError("call reset() before get_state()")
        return EnvState(self.sim.get_state(), self.center.clone(), self.yaw.clone(), self.roll.clone(),
                        self.t, self._last_loss, self.config, self._d0,
                        copy.deepcopy(self.np_random.bit_generator.state), self._start_loss)

    def set_state(self, state: EnvState) -> None:
        """Restore a state from :meth:`get_state` (same preset); later steps reproduce exactly."""
        if self.config != state.config:
            self.reset(options={"config": state.config})
        self.sim.set_state(state.sim_state)
        self.sim.steps_taken = state.t
        self.center, self.yaw, self.roll = state.center.clone(), state.yaw.clone(), state.roll.clone()
        self.t, self._last_loss, self._d0, self._start_loss = state.t, state.last_loss, state.d0, state.start_loss
        self.np_random.bit_generator.state = copy.deepcopy(state.rng_state)

    # ------------------------------------------------------------------ extras
    def loss_terms(self) -> dict[str, float]:
        """Loss terms of the current state."""
        return self._terms(self._positions())

    def particles(self) -> np.ndarray:
        """All dough particle positions (N,3) (ground truth, not an observation)."""
        return self._positions().cpu().numpy()

