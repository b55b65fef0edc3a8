"""Differentiable MLS-MPM for elastoplastic materials with rigid SDF tools, on NVIDIA Warp.

Knows nothing of dough rolling. Typical use::

    sim = MPMSim(SimConfig(grid=(32, 12, 32), dx=1/32, dt=2e-4, substeps=10), [ToolSpec("capsule")],
                 n_particles=N)
    sim.set_state(SimState.at_rest(x0))               # x0 (B,N,3)
    pos, quat, *_ = rolling_pin_poses(c0, yaw0, actions, scale, sim.S, radius=0.03)
    xs = simulate(sim, state0, pos[:, :, None], quat[:, :, None])   # (T+1,B,N,3), differentiable
"""

from doughlab.sim.autograd import simulate
from doughlab.sim.config import Material, SimConfig, SimConfigError, ToolSpec
from doughlab.sim.engine import MPMSim, default_device
from doughlab.sim.grid import grid_mass
from doughlab.sim.state import SimState, SimulationError
from doughlab.sim.tools import axis_angle_quat, quat_mul, quat_rotate, rolling_pin_poses, tool_sdf

__all__ = [
    "Material", "SimConfig", "SimConfigError", "ToolSpec", "MPMSim", "SimState", "SimulationError",
    "default_device", "simulate", "grid_mass", "tool_sdf", "rolling_pin_poses", "quat_mul", "quat_rotate",
    "axis_angle_quat",
]
