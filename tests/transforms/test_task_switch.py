"""TaskSwitch: segment timing, truncation flags, predictor inputs, collectors, batched envs."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDictBase
from torchrl.collectors import Collector
from torchrl.envs import SerialEnv, TransformedEnv
from torchrl.envs.utils import check_env_specs

from avail_torchrl.modules.task_predictors import NaiveTaskPredictor, TaskPredictor
from avail_torchrl.transforms.task_switch import TaskSwitch

from contract import TransformContract
from toy_envs import ToyPixelEnv, make_toy_env

K = 3


class RecordingPredictor(TaskPredictor):
    """Chooses from the observation (sign/size of state[0]) and records what it was shown."""

    def __init__(self, num_milestones: int = K) -> None:
        super().__init__(num_milestones)
        self.seen: list[TensorDictBase] = []

    def forward(self, td: TensorDictBase) -> torch.Tensor:
        self.seen.append(td.select("state", "milestone").clone())
        x = td["state"][..., 0]
        return torch.bucketize(x, torch.tensor([-0.3, 0.3])).long()


def segment_starts(td: TensorDictBase) -> torch.Tensor:
    return (td["segment_step"] == 0).nonzero().squeeze(-1)


def truncated_at(td: TensorDictBase) -> list[int]:
    return td["next", "truncated"].squeeze(-1).nonzero().squeeze(-1).tolist()


def test_switch_every_T_with_per_milestone_horizons():
    env = TransformedEnv(ToyPixelEnv(seed=0), TaskSwitch(NaiveTaskPredictor(K), horizons=[2, 3, 4]))
    td = env.rollout(20, break_when_any_done=False)
    expected = ([0] * 2 + [1] * 3 + [2] * 4) * 3
    assert td["milestone"].tolist() == expected[:20]
    # next milestone is the acting one (root and next agree inside every transition)
    assert td["next", "milestone"].tolist() == expected[:20]
    assert td["segment_step"].tolist() == ([0, 1] + [0, 1, 2] + [0, 1, 2, 3]) * 2 + [0, 1]
    assert td["next", "segment_step"].tolist() == (td["segment_step"] + 1).tolist()
    assert truncated_at(td) == [1, 4, 8, 10, 13, 17, 19]
    # truncated, never terminated; done is exactly the truncation here
    assert not td["next", "terminated"].any()
    assert torch.equal(td["next", "done"], td["next", "truncated"])


def test_switch_on_reset_and_counters():
    ts = TaskSwitch(NaiveTaskPredictor(K), horizons=5)
    env = TransformedEnv(ToyPixelEnv(seed=0), ts)
    td = env.reset()
    assert td["milestone"].item() == 0 and td["segment_step"].item() == 0
    td = env.rollout(3, break_when_any_done=False, auto_reset=False, tensordict=td)
    # an early reset (e.g. the base env ended an episode) starts a new segment at once
    td = env.reset()
    assert td["milestone"].item() == 1 and td["segment_step"].item() == 0
    roll = env.rollout(7, break_when_any_done=False, auto_reset=False, tensordict=td)
    assert roll["milestone"].tolist() == [1] * 5 + [2] * 2
    last = roll["next"][-1]
    assert last["milestone_steps"].tolist() == [3, 5, 2]
    assert last["milestone_segments"].tolist() == [1, 1, 1]
    assert last["switch_count"].item() == 2
    assert ts.stats()["milestone_steps"].tolist() == [3, 5, 2]


def test_predictor_sees_the_observation_at_the_switch():
    predictor = RecordingPredictor()
    env = TransformedEnv(ToyPixelEnv(seed=3, step_size=0.5), TaskSwitch(predictor, horizons=4))
    td = env.rollout(16, break_when_any_done=False)
    starts = segment_starts(td)
    assert starts.tolist() == [0, 4, 8, 12]
    assert len(predictor.seen) == 4
    for i, t in enumerate(starts.tolist()):
        seen = predictor.seen[i]
        # the observation the segment's first action is taken from
        torch.testing.assert_close(seen["state"], td["state"][t])
        # ... and the previous milestone (-1 before the first segment)
        prev = -1 if i == 0 else td["milestone"][t - 1].item()
        assert seen["milestone"].item() == prev
        expected = torch.bucketize(td["state"][t, 0], torch.tensor([-0.3, 0.3]))
        assert td["milestone"][t] == expected


def test_with_collector_reset_free_flow():
    """Collector: done at segment ends -> reset() -> TaskSwitch._reset queries the predictor."""
    predictor = RecordingPredictor()
    env = TransformedEnv(ToyPixelEnv(seed=1, step_size=0.5), TaskSwitch(predictor, horizons=3))
    collector = Collector(
        env,
        policy=None,  # random actions from the spec
        frames_per_batch=8,
        total_frames=24,
        auto_register_policy_transforms=False,
    )
    data = torch.cat([b.clone() for b in collector])
    collector.shutdown()
    assert data["segment_step"].tolist() == [0, 1, 2] * 8
    assert truncated_at(data) == list(range(2, 24, 3))
    assert not data["next", "terminated"].any()
    assert torch.equal(data["next", "milestone"], data["milestone"])
    # each segment's milestone was predicted from its first observation
    starts = segment_starts(data)
    assert len(starts) == 8
    # 8 segments, plus the reset after the last step (the start of the next batch's segment)
    assert len(predictor.seen) == 9
    for i, t in enumerate(starts.tolist()):
        torch.testing.assert_close(predictor.seen[i]["state"], data["state"][t])
        expected = torch.bucketize(data["state"][t, 0], torch.tensor([-0.3, 0.3]))
        assert data["milestone"][t] == expected
    # the milestone is constant within a segment
    seg = torch.cumsum((data["segment_step"] == 0).long(), 0)
    for s in seg.unique():
        assert data["milestone"][seg == s].unique().numel() == 1


def check_batched(data: TensorDictBase, horizons: list[int]) -> None:
    """Per batch element: segments of length T[z], truncated exactly at their ends."""
    for b in range(data.shape[0]):
        row = data[b]
        ms, steps = row["milestone"].tolist(), row["segment_step"].tolist()
        trunc = row["next", "truncated"].squeeze(-1).tolist()
        for t in range(len(ms)):
            end = steps[t] + 1 >= horizons[ms[t]]
            assert trunc[t] == end, (b, t)
            if t + 1 < len(ms):
                assert steps[t + 1] == (0 if end else steps[t] + 1)
                if not end:
                    assert ms[t + 1] == ms[t]


@pytest.mark.parametrize("kind", ["batched", "serial", "trans_serial"])
def test_batched_envs_with_partial_resets(kind):
    """Different milestones have different T, so sub-envs reset at different steps."""
    horizons = [2, 3, 5]

    def transform():
        return TaskSwitch(RecordingPredictor(), horizons=horizons)

    if kind == "batched":
        env = TransformedEnv(ToyPixelEnv(batch_size=(3,), seed=2, step_size=0.5), transform())
    elif kind == "serial":
        env = SerialEnv(
            3,
            [
                lambda s=s: TransformedEnv(ToyPixelEnv(seed=s, step_size=0.5), transform())
                for s in range(3)
            ],
        )
    else:
        env = TransformedEnv(
            SerialEnv(3, [lambda s=s: make_toy_env(seed=s, step_size=0.5) for s in range(3)]),
            transform(),
        )
    check_env_specs(env)
    collector = Collector(
        env,
        policy=None,
        frames_per_batch=30,
        total_frames=60,
        auto_register_policy_transforms=False,
    )
    data = torch.cat([b.clone() for b in collector], dim=1)
    collector.shutdown()
    env.close(raise_if_closed=False)
    assert data.shape == (3, 20)
    check_batched(data, horizons)
    assert not data["next", "terminated"].any()
    # partial resets happened: segment ends are not simultaneous everywhere
    trunc = data["next", "truncated"].squeeze(-1)
    assert (trunc.any(0) & ~trunc.all(0)).any()
    # steps per milestone add up to the steps taken
    counted = data["next", "milestone_steps"][:, -1] - data["milestone_steps"][:, 0]
    assert counted.sum(-1).tolist() == [20, 20, 20]


def test_offline_forward_is_identity_and_keys_configurable():
    from toy_envs import toy_transitions

    ts = TaskSwitch(NaiveTaskPredictor(K), horizons=2)
    data = toy_transitions(4, num_milestones=K)
    out = ts(data.clone())
    for key in data.keys(True, True):
        torch.testing.assert_close(out[key], data[key])
    ts = TaskSwitch(NaiveTaskPredictor(K, milestone_key="task"), horizons=2).set_keys(
        milestone="task"
    )
    env = TransformedEnv(ToyPixelEnv(), ts)
    td = env.rollout(4, break_when_any_done=False)
    assert td["task"].tolist() == [0, 0, 1, 1]
    with pytest.raises(ValueError):
        ts.set_keys(nonsense="x")


def test_bad_arguments():
    with pytest.raises(ValueError):
        TaskSwitch(NaiveTaskPredictor(K), horizons=[1, 2])
    with pytest.raises(ValueError):
        TaskSwitch(NaiveTaskPredictor(K), horizons=0)

    class Bad(TaskPredictor):
        def forward(self, td):
            return torch.full(td.batch_size, 7)

    env = TransformedEnv(ToyPixelEnv(), TaskSwitch(Bad(K)))
    with pytest.raises(ValueError, match="outside"):
        env.reset()


def test_from_graph_horizons():
    from avail_torchrl.milestones.format import Milestone, MilestoneGraph

    graph = MilestoneGraph((Milestone("a", "b", 2), Milestone("b", "a", 3)))
    ts = TaskSwitch.from_graph(NaiveTaskPredictor(2), graph)
    assert ts.horizons.tolist() == [2, 3]


# ---------------------------------------------------------------------- TorchRL contract


def make_contract_transform() -> TaskSwitch:
    return TaskSwitch(NaiveTaskPredictor(K), horizons=2)


class TestTaskSwitchContract(TransformContract):
    num_milestones = K
    inverse_skip_reason = "TaskSwitch has no inverse (it writes state, reads no action)"

    def make_transform(self):
        return make_contract_transform()

    def check_rollout(self, td):
        # ROLLOUT_STEPS = 4, T = 2: segments end at steps 1 and 3
        trunc = td["next", "truncated"].squeeze(-1)
        assert trunc[..., 1].all() and trunc[..., 3].all()
        assert not trunc[..., 0].any() and not trunc[..., 2].any()
        assert torch.equal(td["next", "milestone"], td["milestone"])
        assert not td["next", "terminated"].any()

    def check_transition(self, td):
        assert "milestone" in td


def test_base_env_without_truncated_entry():
    """TorchRL's PendulumEnv has done/terminated only: TaskSwitch adds truncated to the specs."""
    from torchrl.envs import PendulumEnv

    env = TransformedEnv(PendulumEnv(), TaskSwitch(NaiveTaskPredictor(K), horizons=3))
    assert "truncated" in env.full_done_spec.keys()
    check_env_specs(env)
    td = env.rollout(7, break_when_any_done=False)
    assert truncated_at(td) == [2, 5]
    assert not td["next", "terminated"].any()


def test_reset_free_valve_env_with_oracle_and_collector():
    """The real flow: ValvePickupLite (reset-free) + oracle predictor + Collector.

    At each segment end the collector calls reset(); the env returns the current state
    (the world does not move), and the predictor reads the env's oracle at that state.
    """
    envs = pytest.importorskip("avail_torchrl.envs.torchrl_env")
    from avail_torchrl.modules.task_predictors import OracleTaskPredictor

    env = TransformedEnv(
        envs.make_valve_env("avail_torchrl/ValvePickupLite-v0", pixels=False),
        TaskSwitch(OracleTaskPredictor(K), horizons=4),
    )
    collector = Collector(
        env, None, frames_per_batch=12, total_frames=12, auto_register_policy_transforms=False
    )
    data = next(iter(collector)).clone()
    collector.shutdown()
    env.close()
    ends = truncated_at(data)
    assert ends == [3, 7, 11]
    for t in ends[:-1]:
        # reset-free: the next segment starts from the state the last one ended in
        torch.testing.assert_close(data["state"][t + 1], data["next", "state"][t])
        # the oracle's choice at the switch state became the milestone
        assert data["milestone"][t + 1] == data["next", "oracle_milestone"][t]
    assert data["milestone"][0] == data["oracle_milestone"][0]
    assert data["next", "resets"].max() <= 1  # only the first reset placed the world
