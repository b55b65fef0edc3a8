"""stable-baselines3 ``VecEnv`` whose scenes are split over worker processes, each a batched simulator.

Warp runs its CPU kernels on one thread, so one :class:`~doughlab.rl.vec_env.BatchedRollDoughVecEnv` uses one
core however many scenes it holds. :class:`ShardedBatchedVecEnv` splits ``n_envs`` scenes into ``processes``
near-equal shards (``numpy.array_split`` sizes, the first shards one larger), each a batched simulator in a
process of its own, stepped in parallel: scene i behaves as scene i of one ``BatchedRollDoughVecEnv(n_envs)``
(the same per-scene seed ``s + i``, configuration draws and observation RNG; the tests compare them).
"""

from __future__ import annotations

import multiprocessing as mp
from multiprocessing.connection import Connection
from typing import Any

import numpy as np
from stable_baselines3.common.vec_env.base_vec_env import VecEnv, VecEnvIndices


def _shard(conn: Connection, n_envs: int, preset: str, obs_points: int, obs_goal: int, torch_threads: int,
           env_kwargs: dict[str, Any]) -> None:
    """Worker loop: one batched simulator of ``n_envs`` scenes answering ``(command, data)`` messages."""
    import torch

    from doughlab.rl.vec_env import BatchedRollDoughVecEnv

    torch.set_num_threads(torch_threads)
    try:
        env = BatchedRollDoughVecEnv(n_envs, preset, obs_points, obs_goal, **env_kwargs)
    except Exception as e:  # the parent names it: one line, not a worker traceback
        conn.send(("error", f"{type(e).__name__}: {e}"))
        return
    conn.send(("ok", (env.observation_space, env.action_space)))
    while True:
        try:
            cmd, data = conn.recv()
        except EOFError:  # the parent went away
            break
        try:
            if cmd == "reset":
                env._seeds, env._options = list(data[0]), list(data[1])
                reply: Any = (env.reset(), env.reset_infos)
            elif cmd == "step":
                env.step_async(data)
                reply = (*env.step_wait(), env.reset_infos)
            elif cmd == "get_attr":
                reply = env.get_attr(data, [0])[0]
            elif cmd == "set_attr":
                env.set_attr(*data)
                reply = None
            elif cmd == "close":
                env.close()
                conn.send(("ok", None))
                break
            else:
                raise ValueError(f"unknown command {cmd!r}")
        except Exception as e:
            conn.send(("error", f"{type(e).__name__}: {e}"))
            continue
        conn.send(("ok", reply))
    conn.close()


class ShardedBatchedVecEnv(VecEnv):
    """SB3 view of ``n_envs`` scenes of ``doughlab/RollDough-v0`` at ``preset``, split over ``processes``
    worker processes (each a batched simulator on its own core); ``env_kwargs`` as for
    :class:`~doughlab.rl.vec_env.BatchedRollDoughVecEnv` (``split``, ``device``, ``reward``, ...).

    ``get_attr`` answers with shard 0's value for every index (the attributes are the vector env's, as for the
    batched env); ``set_attr`` sets it in every shard.
    """

    def __init__(self, n_envs: int, processes: int, preset: str = "quick", obs_points: int = 0, obs_goal: int = 0,
                 torch_threads: int = 1, **env_kwargs: Any):
        if not 1 <= processes <= n_envs:
            raise ValueError(f"processes must be in [1, n_envs = {n_envs}], got {processes}")
        self.sizes = [len(a) for a in np.array_split(np.arange(n_envs), processes)]
        self.bounds = np.cumsum([0, *self.sizes])
        ctx = mp.get_context("spawn")  # safe with threads, Warp and torch, as doughlab.parallel
        self.conns: list[Connection] = []
        self.procs = []
        for size in self.sizes:
            parent, child = ctx.Pipe()
            proc = ctx.Process(target=_shard, args=(child, size, preset, obs_points, obs_goal, torch_threads,
                                                    env_kwargs), daemon=True)
            proc.start()
            child.close()
            self.conns.append(parent)
            self.procs.append(proc)
        self.closed = False
        try:
            obs_space, act_space = [self._answer(c) for c in self.conns][0]
        except Exception:
            self.close()
            raise
        super().__init__(n_envs, obs_space, act_space)

    def _answer(self, conn: Connection) -> Any:
        try:
            status, reply = conn.recv()
        except EOFError:
            raise RuntimeError("a simulator worker process died") from None
        if status == "error":
            raise RuntimeError(f"simulator worker: {reply}")
        return reply

    def _ask_all(self, cmd: str, data: list[Any] | Any) -> list[Any]:
        per_shard = data if isinstance(data, list) else [data] * len(self.conns)
        for conn, d in zip(self.conns, per_shard, strict=True):
            conn.send((cmd, d))
        return [self._answer(c) for c in self.conns]

    def _slices(self, values: list[Any]) -> list[list[Any]]:
        return [list(values[a:b]) for a, b in zip(self.bounds[:-1], self.bounds[1:], strict=True)]

    @staticmethod
    def _concat(obs: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
        return {k: np.concatenate([o[k] for o in obs]) for k in obs[0]}

    # ------------------------------------------------------------------ VecEnv API
    def reset(self):
        replies = self._ask_all("reset", [list(z) for z in zip(self._slices(self._seeds),
                                                                self._slices(self._options), strict=True)])
        self.reset_infos = [info for _, infos in replies for info in infos]
        self._reset_seeds()
        self._reset_options()
        return self._concat([obs for obs, _ in replies])

    def step_async(self, actions: np.ndarray) -> None:
        actions = np.asarray(actions).reshape(self.num_envs, -1)
        for conn, a, b in zip(self.conns, self.bounds[:-1], self.bounds[1:], strict=True):
            conn.send(("step", actions[a:b]))

    def step_wait(self):
        replies = [self._answer(c) for c in self.conns]
        dones = np.concatenate([r[2] for r in replies])
        reset_infos = [info for r in replies for info in r[4]]
        for i in np.flatnonzero(dones):  # a same-step reset's info, kept as the batched env keeps it
            self.reset_infos[i] = reset_infos[i]
        return (self._concat([r[0] for r in replies]), np.concatenate([r[1] for r in replies]), dones,
                [info for r in replies for info in r[3]])

    def close(self) -> None:
        if self.closed:
            return
        for conn, proc in zip(self.conns, self.procs, strict=True):
            try:
                if proc.is_alive():
                    conn.send(("close", None))
                    conn.recv()
            except (EOFError, BrokenPipeError, OSError):
                pass
            proc.join(timeout=10)
            if proc.is_alive():
                proc.terminate()
        self.closed = True

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        self.conns[0].send(("get_attr", attr_name))
        value = self._answer(self.conns[0])
        return [value for _ in self._get_indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        self._ask_all("set_attr", (attr_name, value))

    def env_method(self, method_name: str, *method_args, indices: VecEnvIndices = None, **method_kwargs) -> list[Any]:
        raise NotImplementedError("the scenes live in worker processes' batched simulators")

    def env_is_wrapped(self, wrapper_class: type, indices: VecEnvIndices = None) -> list[bool]:
        return [False for _ in self._get_indices(indices)]
