"""``doughlab/RollDough-v0`` vectorised over the batched simulator: B scenes in one ``MPMSim``.

``gym.make_vec("doughlab/RollDough-v0", num_envs=B, vectorization_mode="vector_entry_point", preset=...)``
builds a :class:`RollDoughVectorEnv`: gymnasium's ``VectorEnv`` API (batched ``Dict`` observations
``points`` (B,n_obs,3), ``goal`` (B,n_goal,3), ``tool`` (B,7); actions (B,3); rewards, terminations,
truncations (B,); infos as gymnasium's dict of arrays with ``_key`` masks). Every scene behaves exactly
like one :class:`~doughlab.tasks.env.RollDoughEnv` given the same configuration, seed and actions (same
reward, loss terms, observation RNG stream): scene i of ``reset(seed=s)`` is seeded ``s + i`` as
gymnasium's ``SyncVectorEnv`` does. All scenes advance in one simulator launch per substep phase; the
loss terms are computed for all scenes at once; the z-buffer clouds scene by scene (numpy).

Autoreset (gymnasium ≥ 1.0): ``NEXT_STEP`` (default) — the step after a scene's episode ends resets
that scene (its action ignored; reward 0, not done); ``SAME_STEP`` — the scene is reset within the
step that ends it, ``infos["final_obs"]``/``infos["final_info"]`` hold its last observation and info
(what SB3's adapter, :mod:`doughlab.rl.vec_env`, needs). A scene whose simulation fails terminates
(reward 0, ``info["sim_error"]``) without affecting the others.

``timings`` accumulates wall seconds per phase (``simulation``, ``observation``, ``loss``, ``emd``,
``reset``) for ``doughlab bench env``.
"""

from __future__ import annotations

import time
from contextlib import contextmanager
from typing import Any

import numpy as np
import torch
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from doughlab.tasks.camera import Camera, partial_point_cloud, particle_spacing
from doughlab.tasks.configs import ROLLER_BOUNDS, ROLLER_RADIUS, TaskConfig, configs_for_split, load_config
from doughlab.tasks.env import check_reward, env_spaces
from doughlab.tasks.losses import TorchTarget, roller_spec, state_loss
from doughlab.tasks.metric import emd, initial_emd, subsample_indices
from doughlab.tasks.presets import Preset, get_preset
from doughlab.tasks.rollout import check_actions, initial_tool_pose
from doughlab.tasks.scene import dough_particles

PHASES = ("simulation", "observation", "loss", "emd", "reset")


class RollDoughVectorEnv(VectorEnv):
    """B rolling-task scenes in one batched simulator (see module docstring).

    num_envs: B; preset, config, split, device, info_emd_every_step, softness, reward: as for
    :class:`~doughlab.tasks.env.RollDoughEnv` (``config`` fixes every scene's configuration; otherwise each
    scene's reset draws one from ``split`` with the scene's RNG); autoreset_mode: an ``AutoresetMode`` or
    its value (``"NextStep"``, ``"SameStep"``). ``reset(options={"configs": [...]})`` gives one
    configuration per scene, ``{"config": c}`` one for all.
    """

    def __init__(self, num_envs: int = 1, preset: str | Preset = "quick", config: TaskConfig | str | dict | None = None,
                 split: str = "train", device: str | None = "cpu", info_emd_every_step: bool = False,
                 softness: float | None = None, autoreset_mode: AutoresetMode | str = AutoresetMode.NEXT_STEP,
                 render_mode: str | None = None, reward: str = "step"):
        from doughlab.sim import MPMSim, default_device

        if int(num_envs) != num_envs or num_envs < 1:
            raise ValueError(f"num_envs must be a positive integer, got {num_envs!r}")
        if render_mode is not None:
            raise ValueError("the vector env does not render; use RollDoughEnv(render_mode='rgb_array')")
        mode = AutoresetMode(autoreset_mode)
        if mode == AutoresetMode.DISABLED:
            raise ValueError("autoreset_mode must be NextStep or SameStep")
        self.metadata = {"render_modes": [], "autoreset_mode": mode}
        self.autoreset_mode = mode
        self.render_mode = None
        self.num_envs = B = int(num_envs)
        self.preset = p = get_preset(preset)
        self.reward = check_reward(reward)
        self.info_emd_every_step = bool(info_emd_every_step)
        self.fixed_config = load_config(config) if config is not None else None
        self.split = split
        self.configs = configs_for_split(split)  # type: ignore[arg-type]
        self._softness = p.env_softness if softness is None else float(softness)
        auto = default_device()
        self._device = device or auto
        self.sim = MPMSim(p.sim_config(device=self._device), [roller_spec(self._softness)], n_particles=p.n_particles,
                          batch=B)
        self._solo = None  # a one-scene simulator, built on the first failed step to find the failing scenes
        self.camera = Camera.oblique()
        self.single_observation_space, self.single_action_space = env_spaces(p)
        self.observation_space = batch_space(self.single_observation_space, B)
        self.action_space = batch_space(self.single_action_space, B)
        dt, dev = self.sim.torch_dtype, self.sim.torch_device
        self._scale = torch.tensor(p.action_scale, dtype=dt, device=dev)
        self.center = torch.zeros(B, 3, dtype=dt, device=dev)
        self.yaw = torch.zeros(B, dtype=dt, device=dev)
        self.roll = torch.zeros(B, dtype=dt, device=dev)
        self.t = np.zeros(B, dtype=np.int64)
        self._last_loss = np.zeros(B)
        self._start_loss = np.zeros(B)
        self.scene_configs: list[TaskConfig | None] = [None] * B
        self._rngs: list[np.random.Generator | None] = [None] * B
        self._x0: list[np.ndarray] = [np.zeros(0)] * B
        self._target_np: list[np.ndarray] = [np.zeros(0)] * B
        self._goal: list[np.ndarray] = [np.zeros(0)] * B
        self._spacing = np.zeros(B)
        self._d0: list[float | None] = [None] * B
        self._targets: dict[str, TorchTarget] = {}
        self._mass = self._sdf = None  # stacked per-scene target grids (B, nx, ny, nz)
        self._autoreset = np.zeros(B, dtype=bool)
        self._last_obs: dict[int, dict[str, np.ndarray]] = {}
        self.timings = dict.fromkeys(PHASES, 0.0)
        self.steps = 0

    # ------------------------------------------------------------------ helpers
    @contextmanager
    def _timed(self, phase: str):
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.timings[phase] += time.perf_counter() - t0

    def _t(self, a) -> torch.Tensor:
        return torch.as_tensor(np.asarray(a), dtype=self.sim.torch_dtype, device=self.sim.torch_device)

    def _target(self, cfg: TaskConfig) -> TorchTarget:
        if cfg.name not in self._targets or self._targets[cfg.name].particles.shape[0] != self.preset.n_particles:
            self._targets[cfg.name] = TorchTarget.build(cfg, self.preset, self.sim.torch_dtype, self.sim.torch_device)
        return self._targets[cfg.name]

    def _tool_pose(self) -> tuple[torch.Tensor, torch.Tensor]:
        from doughlab.sim import axis_angle_quat, quat_mul

        return self.center, quat_mul(axis_angle_quat(1, self.yaw), axis_angle_quat(0, self.roll))

    def _terms(self, x: torch.Tensor) -> dict[str, np.ndarray]:
        """Loss terms of all scenes, each (B,) float64 (the float32 values the single env reports)."""
        pos, quat = self._tool_pose()
        target = TorchTarget(x, self._mass, self._sdf)
        with self._timed("loss"), torch.no_grad():
            terms = state_loss(x, pos, quat, target, self.preset)
        return {k: v.detach().cpu().numpy().astype(np.float64) for k, v in terms.items()}

    def _obs(self, x: torch.Tensor, scenes=None) -> dict[int, dict[str, np.ndarray]]:
        """Observations of ``scenes`` (default all) — each draws its z-buffer cloud with its own RNG."""
        with self._timed("observation"):
            scenes = range(self.num_envs) if scenes is None else scenes
            pos, quat = self._tool_pose()
            pts = x.detach().cpu().numpy().astype(np.float64)
            tool = np.concatenate([pos.detach().cpu().numpy(), quat.detach().cpu().numpy()], axis=1)
            box, tbox = self.single_observation_space["points"], self.single_observation_space["tool"]
            out = {}
            for i in scenes:
                cloud = partial_point_cloud(pts[i], self.camera, self.preset.n_obs, self._rngs[i], self._spacing[i])
                out[int(i)] = {"points": np.clip(cloud, box.low[0], box.high[0]), "goal": self._goal[i].copy(),
                               "tool": np.clip(tool[i], tbox.low, tbox.high).astype(np.float32)}
        return out

    def _emd_info(self, i: int, x: np.ndarray) -> dict[str, float]:
        p, seed = self.preset, self.scene_configs[i].seed
        with self._timed("emd"):
            if self._d0[i] is None:  # D(P_0, P_g) depends on the configuration only: once per configuration
                self._d0[i] = initial_emd(self._x0[i], self._target_np[i], p.emd_samples, seed)
            d = emd(x, self._target_np[i], p.emd_samples, seed)
        return {"emd": d, "emd_initial": self._d0[i], "normalized_emd": (self._d0[i] - d) / self._d0[i]}

    def _stack(self, obs: dict[int, dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
        return {k: np.stack([obs[i][k] for i in range(self.num_envs)]) for k in ("points", "goal", "tool")}

    def _rest_rows(self, scenes: np.ndarray) -> None:
        """Put the given scenes' simulator rows at rest at their initial particles."""
        state = self.sim.get_state()
        for i in scenes:
            state.x[i] = self._t(self._x0[i])
            state.v[i].zero_()
            state.C[i].zero_()
            state.F[i] = torch.eye(3, dtype=state.F.dtype, device=state.F.device)
        self.sim.set_state(state)

    def _reset_scenes(self, scenes: np.ndarray, configs: list[TaskConfig | None]) -> None:
        """Per-scene part of a reset (configuration, target, roller); the sim rows via :meth:`_rest_rows`."""
        p = self.preset
        for i, given in zip(scenes, configs, strict=True):
            if given is not None:
                cfg = given
            elif self.fixed_config is not None:
                cfg = self.fixed_config
            else:
                cfg = self.configs[int(self._rngs[i].integers(len(self.configs)))]
            self.scene_configs[i] = cfg
            self._x0[i] = dough_particles(cfg, p.n_particles)
            target = self._target(cfg)
            self._target_np[i] = target.particles.cpu().numpy().astype(np.float64)
            self._goal[i] = self._target_np[i][subsample_indices(p.n_particles, p.n_goal, cfg.seed)].astype(np.float32)
            self._spacing[i] = particle_spacing(self._x0[i], cfg.volume)
            c0, _ = initial_tool_pose(cfg)
            self.center[i] = self._t(c0)
            self.yaw[i] = float(cfg.roller_yaw)
            self.roll[i] = 0.0
            self.t[i] = 0
            self._d0[i] = None
        self._mass = torch.stack([self._target(c).mass for c in self.scene_configs if c is not None])
        self._sdf = torch.stack([self._target(c).sdf for c in self.scene_configs if c is not None])
        self._rest_rows(scenes)

    def _reset_infos(self, scenes: np.ndarray, x: torch.Tensor, terms: dict[str, np.ndarray]) -> list[dict]:
        infos = []
        for i in scenes:
            self._last_loss[i] = self._start_loss[i] = terms["loss"][i]
            info = {**{k: float(v[i]) for k, v in terms.items()}, "step": 0, "config": self.scene_configs[i].name}
            if self.info_emd_every_step:
                info.update(self._emd_info(i, x[i].cpu().numpy()))
            infos.append(info)
        return infos

    # ------------------------------------------------------------------ gym API
    def reset(self, *, seed: int | list[int | None] | None = None, options: dict | None = None):
        """Reset every scene (or those in ``options["reset_mask"]`` (B,) bool); see the class docstring."""
        B = self.num_envs
        options = dict(options or {})
        mask = np.asarray(options.pop("reset_mask", np.ones(B, dtype=bool)), dtype=bool)
        if mask.shape != (B,):
            raise ValueError(f"reset_mask must have shape ({B},), got {mask.shape}")
        seeds = [seed + i for i in range(B)] if isinstance(seed, int) else (seed if seed is not None else [None] * B)
        if len(seeds) != B:
            raise ValueError(f"reset needs one seed per scene ({B}), got {len(seeds)}")
        configs = options.get("configs")
        if configs is None:
            configs = [options.get("config")] * B
        if len(configs) != B:
            raise ValueError(f"options['configs'] needs one configuration per scene ({B}), got {len(configs)}")
        scenes = np.flatnonzero(mask)
        if not mask.all() and any(c is None for c in self.scene_configs):
            raise ValueError("the first reset must reset every scene (no reset_mask)")
        with self._timed("reset"):
            for i in scenes:
                if seeds[i] is not None or self._rngs[i] is None:
                    self._rngs[i] = seeding.np_random(seeds[i])[0]
            self._reset_scenes(scenes, [None if configs[i] is None else load_config(configs[i]) for i in scenes])
        x = self.sim.positions()
        terms = self._terms(x)
        scene_infos = self._reset_infos(scenes, x, terms)
        self._autoreset[scenes] = False
        obs = dict(self._last_obs)
        obs.update(self._obs(x, scenes))
        self._last_obs = obs
        infos: dict[str, Any] = {}
        for i, info in zip(scenes, scene_infos, strict=True):
            infos = self._add_info(infos, info, int(i))
        return self._stack(obs), infos

    def step(self, actions):
        from doughlab.sim import rolling_pin_poses

        B, p = self.num_envs, self.preset
        if any(c is None for c in self.scene_configs):
            raise RuntimeError("call reset() before step()")
        a = np.asarray(actions, dtype=np.float64)
        if a.shape != (B, 3):
            raise ValueError(f"actions must have shape ({B}, 3), got {a.shape}")
        check_actions(a)
        resetting = self._autoreset.copy() if self.autoreset_mode == AutoresetMode.NEXT_STEP else np.zeros(B, bool)
        if ((self.t >= p.horizon) & ~resetting).any():
            raise RuntimeError(f"episode is over (horizon {p.horizon}) in scenes "
                               f"{np.flatnonzero((self.t >= p.horizon) & ~resetting).tolist()}; call reset()")
        if resetting.any():
            with self._timed("reset"):
                self._reset_scenes(np.flatnonzero(resetting), [None] * int(resetting.sum()))
        at = self._t(np.where(resetting[:, None], 0.0, np.clip(a, -1.0, 1.0)))[None]
        pos, quat, centers, yaws, rolls = rolling_pin_poses(self.center, self.yaw, at, self._scale, p.substeps,
                                                            ROLLER_RADIUS, roll0=self.roll, bounds=ROLLER_BOUNDS)
        with self._timed("simulation"):
            errors = self._simulate(pos[:, :, None], quat[:, :, None])
        failed = np.array([e is not None for e in errors]) & ~resetting
        stepped = ~resetting & ~failed
        if resetting.any():
            self._rest_rows(np.flatnonzero(resetting))
        keep = torch.as_tensor(stepped, device=self.center.device)
        self.center = torch.where(keep[:, None], centers[-1], self.center)
        self.yaw, self.roll = torch.where(keep, yaws[-1], self.yaw), torch.where(keep, rolls[-1], self.roll)
        self.t[stepped] += 1
        self.steps += 1
        x = self.sim.positions()
        terms = self._terms(x)
        base = self._last_loss if self.reward == "step" else self._start_loss
        rewards = np.where(stepped, base - terms["loss"], 0.0)
        self._last_loss = np.where(stepped, terms["loss"], self._last_loss)
        terminated = failed.copy()
        truncated = stepped & (self.t >= p.horizon)
        scene_infos: list[dict[str, Any]] = []
        x_np = x.cpu().numpy()
        for i in range(B):
            if resetting[i]:
                self._last_loss[i] = self._start_loss[i] = terms["loss"][i]
                info = {**{k: float(v[i]) for k, v in terms.items()}, "step": 0, "config": self.scene_configs[i].name}
                if self.info_emd_every_step:
                    info.update(self._emd_info(i, x_np[i]))
            else:
                info = {**{k: float(v[i]) for k, v in terms.items()}, "step": int(self.t[i])}
                if failed[i]:
                    info["sim_error"] = errors[i]
                elif truncated[i] or self.info_emd_every_step:
                    info.update(self._emd_info(i, x_np[i]))
            scene_infos.append(info)
        obs = self._obs(x)
        done = terminated | truncated
        infos: dict[str, Any] = {}
        if self.autoreset_mode == AutoresetMode.SAME_STEP and done.any():
            scenes = np.flatnonzero(done)
            for i in scenes:
                infos = self._add_info(infos, {"final_obs": obs[i], "final_info": scene_infos[i]}, int(i))
            with self._timed("reset"):
                self._reset_scenes(scenes, [None] * len(scenes))
            x = self.sim.positions()
            obs.update(self._obs(x, scenes))
            for i, info in zip(scenes, self._reset_infos(scenes, x, self._terms(x)), strict=True):
                scene_infos[i] = info
        else:
            self._autoreset = done
        for i, info in enumerate(scene_infos):
            infos = self._add_info(infos, info, i)
        self._last_obs = obs
        return self._stack(obs), rewards, terminated, truncated, infos

    def _simulate(self, pos: torch.Tensor, quat: torch.Tensor) -> list[str | None]:
        """One env step of every scene; returns each scene's SimulationError message (None: stepped).

        A failed batched step is redone scene by scene in a one-scene simulator so that only the scenes
        that fail keep their pre-step state (as the single env does)."""
        from doughlab.sim import MPMSim, SimulationError

        try:
            self.sim.step(pos, quat)
            return [None] * self.num_envs
        except SimulationError:
            pass
        before = self.sim.get_state()  # the failed step did not roll over: still the pre-step state
        if self._solo is None:
            self._solo = MPMSim(self.preset.sim_config(device=self._device), [roller_spec(self._softness)],
                                n_particles=self.preset.n_particles)
        after, errors = before.clone(), []
        for i in range(self.num_envs):
            self._solo.set_state(type(before)(*(getattr(before, n)[i:i + 1] for n in ("x", "v", "C", "F"))))
            self._solo.steps_taken = int(self.t[i])
            try:
                self._solo.step(pos[:, i:i + 1], quat[:, i:i + 1])
            except SimulationError as e:
                errors.append(str(e))
                continue
            errors.append(None)
            solo = self._solo.get_state()
            for n in ("x", "v", "C", "F"):
                getattr(after, n)[i] = getattr(solo, n)[0]
        self.sim.set_state(after)
        return errors

    # ------------------------------------------------------------------ extras
    def particles(self) -> np.ndarray:
        """All scenes' dough particle positions (B,N,3) (ground truth, not an observation)."""
        return self.sim.positions().cpu().numpy()

    def reset_timings(self) -> None:
        """Zero :attr:`timings` and the step counter."""
        self.timings = dict.fromkeys(PHASES, 0.0)
        self.steps = 0
