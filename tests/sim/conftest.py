import pytest
import torch

from doughlab.sim import MPMSim, SimConfig, SimState, ToolSpec


def block(lo, hi, n, seed=0, dtype=torch.float32):
    """n particles uniform in the box [lo, hi] (one scene): (1,n,3)."""
    g = torch.Generator().manual_seed(seed)
    lo, hi = torch.tensor(lo, dtype=dtype), torch.tensor(hi, dtype=dtype)
    return (lo + (hi - lo) * torch.rand(1, n, 3, generator=g, dtype=dtype))


@pytest.fixture
def small_config():
    return SimConfig(grid=(16, 12, 16), dx=1 / 16, dt=4e-4, substeps=5, dtype="float64")


def make_sim(config, n, tools=(), **kw):
    return MPMSim(config, list(tools), n, **kw)


__all__ = ["block", "make_sim", "MPMSim", "SimConfig", "SimState", "ToolSpec"]
