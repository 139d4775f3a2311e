"""MilestoneReplayBuffers: routing by milestone, per-milestone sampling, checkpointing."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.collectors import Collector
from torchrl.envs import Transform, TransformedEnv

from avail_torchrl.data.milestone_buffers import MilestoneReplayBuffers, make_storage
from avail_torchrl.modules.task_predictors import NaiveTaskPredictor
from avail_torchrl.transforms.task_switch import TaskSwitch

from toy_envs import ToyPixelEnv, toy_transitions

K = 3


def tagged(milestone: list[int]) -> TensorDict:
    n = len(milestone)
    return TensorDict(
        {
            "row": torch.arange(n),
            "milestone": torch.tensor(milestone),
            ("next", "obs"): torch.randn(n, 2),
        },
        [n],
    )


def test_routing_and_lengths():
    rbs = MilestoneReplayBuffers(K, capacity=50, batch_size=8)
    data = tagged([0, 2, 2, 1, 0, 2])
    info = rbs.extend(data)
    assert info["buffer_ids"].tolist() == [0, 2, 2, 1, 0, 2]
    assert rbs.lengths() == [2, 1, 3] and len(rbs) == 6
    # each buffer holds exactly its rows, in arrival order
    assert rbs.buffers[0][:]["row"].tolist() == [0, 4]
    assert rbs.buffers[1][:]["row"].tolist() == [3]
    assert rbs.buffers[2][:]["row"].tolist() == [1, 2, 5]
    for z in range(K):
        sample = rbs.sample_milestone(z)
        assert sample.shape == (8,)
        assert (sample["milestone"] == z).all()
    assert rbs.ready(2, 3) and not rbs.ready(1, 2)


def test_capacity_per_milestone_and_errors():
    rbs = MilestoneReplayBuffers(K, capacity=[2, 5, 5], batch_size=4)
    rbs.extend(tagged([0, 0, 0, 0, 1]))
    assert rbs.lengths() == [2, 1, 0]  # round-robin overwrite inside B_0 only
    with pytest.raises(ValueError):
        rbs.extend(tagged([0, 3]))
    with pytest.raises(ValueError):
        MilestoneReplayBuffers(K, capacity=[2, 5])


def test_collector_batches_route_by_acting_milestone():
    env = TransformedEnv(ToyPixelEnv(seed=0), TaskSwitch(NaiveTaskPredictor(K), horizons=[2, 3, 4]))
    collector = Collector(
        env, None, frames_per_batch=9, total_frames=18, auto_register_policy_transforms=False
    )
    rbs = MilestoneReplayBuffers(K, capacity=100, batch_size=4)
    for batch in collector:
        rbs.extend(batch)
    collector.shutdown()
    assert rbs.lengths() == [4, 6, 8]
    for z in range(K):
        stored = rbs.buffers[z][:]
        assert (stored["milestone"] == z).all()
        assert (stored["next", "milestone"] == z).all()
        # B_z's segment ends are truncations every T_z steps
        assert stored["next", "truncated"].sum().item() == 2


@pytest.mark.parametrize("kind", ["tensor", "memmap"])
def test_dumps_loads_roundtrip(tmp_path, kind):
    def factory(sub):
        return make_storage(kind, scratch_dir=tmp_path / sub) if kind == "memmap" else None

    rbs = MilestoneReplayBuffers(K, capacity=20, batch_size=4, storage_factory=factory("a"),
                                 names=("reach", "reposition", "pickup"))  # fmt: skip
    data = toy_transitions(12, num_milestones=K, seed=3)
    rbs.extend(data)
    rbs.dumps(tmp_path / "ckpt")
    assert sorted(p.name for p in (tmp_path / "ckpt").iterdir()) == [
        "0_reach", "1_reposition", "2_pickup",
    ]  # fmt: skip
    fresh = MilestoneReplayBuffers(K, capacity=20, batch_size=4, storage_factory=factory("b"),
                                   names=("reach", "reposition", "pickup"))  # fmt: skip
    fresh.loads(tmp_path / "ckpt")
    assert fresh.lengths() == rbs.lengths()
    for z in range(K):
        a, b = rbs.buffers[z][:], fresh.buffers[z][:]
        for key in ("cam0", ("next", "state"), "milestone"):
            torch.testing.assert_close(a[key], b[key])
    with pytest.raises(FileNotFoundError):
        fresh.loads(tmp_path / "nowhere")


def test_sample_without_transform_returns_stored_rows():
    """``transform=False`` skips B_z's transform (a classifier's negatives need no reward)."""
    calls = []

    class Tag(Transform):
        def forward(self, td):
            calls.append(td.shape)
            td = td.copy()
            td["tagged"] = torch.ones(td.shape)
            return td

    rbs = MilestoneReplayBuffers(K, capacity=50, batch_size=8, transform_factory=lambda z: Tag())
    rbs.extend(tagged([0, 2, 2, 1, 0, 2]))
    assert "tagged" in rbs.sample_milestone(2).keys() and len(calls) == 1
    raw = rbs.sample_milestone(2, 5, transform=False)
    assert len(calls) == 1 and "tagged" not in raw.keys()
    assert raw.shape == (5,) and set(raw["row"].tolist()) <= {1, 2, 5}
    assert rbs.sample_milestone(0, transform=False).shape == (8,)
