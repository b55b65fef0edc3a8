"""``load_policy`` knows every kind without its module imported first (``sac`` lives in :mod:`doughlab.rl`), and
the preset names come from one registry."""

from __future__ import annotations

import json
import subprocess
import sys

import torch

from doughlab.policies import PRESETS as POLICY_PRESETS
from doughlab.policies.base import LAZY_KINDS, POLICY_REGISTRY, Normalizer, ObsSpec
from doughlab.policies.presets import encoder_config
from doughlab.tasks.presets import PRESET_NAMES, PRESETS


def test_one_preset_registry():
    from doughlab.cli.options import Preset
    from doughlab.evaluation import REPRODUCE_PRESETS

    assert PRESET_NAMES == tuple(PRESETS) == POLICY_PRESETS == tuple(REPRODUCE_PRESETS)
    assert [p.value for p in Preset] == list(PRESET_NAMES)


def test_one_policy_kind_list():
    """A learner added to ``KINDS`` (README "Adding a learner") is a registered class with a default config at
    every preset, a ``doughlab train`` command and a row of the study in both settings."""
    from doughlab.cli.policies import Kind
    from doughlab.evaluation.methods import IMITATION, PAPER_SETTING, REGISTRY
    from doughlab.policies.presets import KINDS, default_config

    assert [k.value for k in Kind] == list(KINDS)
    assert [m.name for m in IMITATION] == list(KINDS)
    for kind in KINDS:
        cls = POLICY_REGISTRY[kind]
        assert cls.kind == kind and REGISTRY[kind].train == "imitation"
        assert REGISTRY[f"{kind}@{PAPER_SETTING}"].policy == kind
        for preset in PRESET_NAMES:
            assert isinstance(default_config(kind, preset), cls.config_cls)


def test_sac_checkpoint_loads_without_importing_rl_first(tmp_path):
    from doughlab.rl import SACPolicy, SACPolicyConfig

    g = torch.Generator().manual_seed(0)
    obs = {"points": torch.rand(8, 32, 3, generator=g), "goal": torch.rand(8, 16, 3, generator=g),
           "tool": torch.rand(8, 7, generator=g)}
    norm = Normalizer.compute(torch.rand(8, 3, generator=g) * 2 - 1, obs)
    policy = SACPolicy(ObsSpec("pointcloud", n_points=32, n_goal=16, tool_dim=7), 3, norm,
                       SACPolicyConfig(encoder=encoder_config("tiny", "pointnet"), net_arch=(16,)))
    policy.save(tmp_path / "sac")
    expected = policy.eval().predict({k: v[:2] for k, v in obs.items()})
    torch.save(obs, tmp_path / "obs.pt")
    code = (
        "import sys, torch\n"
        "from doughlab.policies import load_policy\n"
        "assert 'doughlab.rl' not in sys.modules\n"
        f"p = load_policy({str(tmp_path / 'sac')!r})\n"
        f"obs = torch.load({str(tmp_path / 'obs.pt')!r})\n"
        "print(p.kind, p.eval().predict({k: v[:2] for k, v in obs.items()}).tolist())\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr
    kind, values = out.stdout.strip().split(" ", 1)
    assert kind == "sac" and LAZY_KINDS["sac"] == "doughlab.rl.policy" and "sac" in POLICY_REGISTRY
    assert torch.allclose(torch.tensor(json.loads(values)), torch.as_tensor(expected), atol=1e-6)
