"""DemoDataset: (obs, action) pairs equal to the stored steps, episode selection, bounds, action noise."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
import zarr
from demo_helpers import N_REF

from doughlab.data import PAPER_ACTION_NOISE_STD, DatasetError, DemoDataset, DemoStore


def test_samples_are_the_stored_steps(reference_store: Path) -> None:
    ds = DemoDataset(reference_store)
    store = DemoStore(reference_store)
    assert len(ds) == store.n_steps and ds.n_episodes == N_REF
    assert ds.obs_shapes == {"points": (32, 3), "goal": (16, 3), "tool": (7,)}
    assert ds.action_dim == 3
    for i in (0, 7, len(ds) - 1):
        obs, action = ds[i]
        e, t = int(ds.episode_index[i]), int(ds.step_index[i])
        ep = store.episode(e)
        assert set(obs) == {"points", "goal", "tool"}
        for k in obs:
            assert obs[k].dtype == torch.float32
            assert np.array_equal(obs[k].numpy(), ep[k][t])
        assert action.dtype == torch.float32 and np.array_equal(action.numpy(), ep["action"][t])
    all_actions = store.read_steps("action")
    assert np.array_equal(ds.action_low, all_actions.min(0))
    assert np.array_equal(ds.action_high, all_actions.max(0))
    lengths = np.diff(store.episode_ends, prepend=0)
    assert ds.episode_index.tolist() == np.repeat(np.arange(N_REF), lengths).tolist()


def test_episode_selection_by_index_and_key(reference_store: Path) -> None:
    store = DemoStore(reference_store)
    ds = DemoDataset(reference_store, episodes=[3, "ep_00001", -1])
    assert ds.episode_keys == ["ep_00003", "ep_00001", f"ep_{N_REF - 1:05d}"]
    lengths = [store.episode(i).n_steps for i in (3, 1, N_REF - 1)]
    assert len(ds) == sum(lengths)
    assert ds.episode_index.tolist() == [3] * lengths[0] + [1] * lengths[1] + [N_REF - 1] * lengths[2]
    obs, action = ds[lengths[0]]  # first step of ep_00001
    assert np.array_equal(action.numpy(), store.episode(1)["action"][0])
    chosen = np.concatenate([store.episode(i)["action"] for i in (3, 1, N_REF - 1)])
    assert np.array_equal(ds.action_high, chosen.max(0))
    with pytest.raises(DatasetError, match="no episode with key 'nope'"):
        DemoDataset(reference_store, episodes=["nope"])
    with pytest.raises(DatasetError, match="out of range"):
        DemoDataset(reference_store, episodes=[N_REF])
    with pytest.raises(DatasetError, match="duplicates"):
        DemoDataset(reference_store, episodes=[1, "ep_00001"])


def test_action_noise(reference_store: Path) -> None:
    clean = DemoDataset(reference_store)
    noisy = DemoDataset(reference_store, noise_std=PAPER_ACTION_NOISE_STD, seed=3)
    again = DemoDataset(reference_store, noise_std=PAPER_ACTION_NOISE_STD, seed=3)
    other = DemoDataset(reference_store, noise_std=PAPER_ACTION_NOISE_STD, seed=4)
    assert PAPER_ACTION_NOISE_STD == 0.01
    first = noisy[2][1]
    assert torch.equal(first, again[2][1]) and not torch.equal(first, other[2][1])  # seeded
    assert not torch.equal(first, noisy[2][1])  # fresh noise on every access
    draws = torch.stack([noisy[5][1] - clean[5][1] for _ in range(4000)])
    assert draws.mean().abs() < 0.001  # 3σ of the mean of 12,000 N(0, 0.01) draws is 0.00027
    assert draws.std().item() == pytest.approx(0.01, rel=0.05)
    assert torch.equal(noisy[5][0]["points"], clean[5][0]["points"])  # observations are not perturbed
    assert torch.equal(clean[5][1], clean[5][1])
    with pytest.raises(ValueError, match="noise_std"):
        DemoDataset(reference_store, noise_std=-1)


def test_dataloader_batches(reference_store: Path) -> None:
    ds = DemoDataset(reference_store)
    obs, action = next(iter(torch.utils.data.DataLoader(ds, batch_size=10, shuffle=False)))
    assert obs["points"].shape == (10, 32, 3) and obs["goal"].shape == (10, 16, 3)
    assert obs["tool"].shape == (10, 7) and action.shape == (10, 3)
    assert torch.equal(action, ds.actions[:10])


def test_missing_empty_or_corrupt_store(tmp_path: Path, reference_store: Path) -> None:
    with pytest.raises(DatasetError, match="does not exist"):
        DemoDataset(tmp_path / "nothing")
    DemoStore(tmp_path / "empty", "a").close()
    with pytest.raises(DatasetError, match="has no episodes"):
        DemoDataset(tmp_path / "empty")
    import shutil

    shutil.copytree(reference_store, tmp_path / "copy")
    a = zarr.open_array(tmp_path / "copy" / "data" / "points", mode="r+")
    a[0, 0, 0] = 42.0
    with pytest.raises(DatasetError, match=r"episode 0 \(ep_00000\) does not match its recorded digest"):
        DemoDataset(tmp_path / "copy")
    assert DemoDataset(tmp_path / "copy", verify=False).obs["points"][0, 0, 0] == 42.0
