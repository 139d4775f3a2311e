"""Tests of VICEReward: TorchRL's transform contract plus VICE-specific behaviour."""

import pytest
import torch
import torch.nn.functional as F
from tensordict import TensorDictBase
from torchrl.data import LazyTensorStorage, ReplayBuffer, Unbounded
from torchrl.envs import Transform, TransformedEnv

from avail_torchrl.modules.classifiers import SuccessClassifiers
from avail_torchrl.objectives.vice import VICELoss
from avail_torchrl.transforms.vice_reward import VICEReward, classifier_reward

from contract import TransformContract
from toy_envs import ToyPixelEnv, toy_transitions

K = 3


def make_classifiers(k=K, seed=0):
    # Seeded: every copy (e.g. one per ParallelEnv worker) has the same weights.
    torch.manual_seed(seed)
    return SuccessClassifiers(k, image_size=16, state_dim=4, feature_dim=16, num_cells=(32,))


class CyclingMilestone(Transform):
    """Test helper standing in for TaskSwitch: milestone 0 at reset, then z -> (z+1) % K.

    Stateless (the next milestone is computed from the root one), so it survives
    Serial/ParallelEnv.
    """

    def __init__(self, k: int):
        super().__init__(in_keys=[], out_keys=["milestone"])
        self.k = k

    def _reset(self, tensordict, tensordict_reset):
        tensordict_reset.set(
            "milestone", torch.zeros(tensordict_reset.batch_size, dtype=torch.long)
        )
        return tensordict_reset

    def _step(self, tensordict, next_tensordict):
        next_tensordict.set("milestone", (tensordict.get("milestone") + 1) % self.k)
        return next_tensordict

    def transform_observation_spec(self, observation_spec):
        observation_spec["milestone"] = Unbounded(observation_spec.shape, dtype=torch.long)
        return observation_spec

    def forward(self, tensordict):
        return tensordict


def expected_reward(clf, observation: TensorDictBase, milestone, reward_type="log_p"):
    """Reference: evaluate the reward with an independent code path (all K logits)."""
    with torch.no_grad():
        logits = clf.eval().logits(observation)
    if milestone is None:
        logit = logits[..., 0]
    else:
        logit = logits.gather(-1, milestone.unsqueeze(-1)).squeeze(-1)
    return classifier_reward(logit, reward_type).unsqueeze(-1)


class TestVICERewardContract(TransformContract):
    """K=3 classifiers; the base env cycles the acting milestone."""

    num_milestones = K
    inverse_skip_reason = "VICEReward writes a reward; it has no inverse (no in_keys_inv)"

    def make_env(self):
        return TransformedEnv(ToyPixelEnv(seed=0), CyclingMilestone(K))

    def make_transform(self):
        return VICEReward(make_classifiers())

    def check_rollout(self, td):
        reward = td["next", "reward"]
        assert reward.dtype == torch.float32 and reward.shape[-1] == 1
        assert (reward < 0).all(), "log p < 0"
        # The reward of a step is the acting (root) milestone's classifier on next obs.
        assert td["milestone"].unique().numel() > 1
        expected = expected_reward(make_classifiers(), td["next"], td["milestone"])
        torch.testing.assert_close(reward, expected)

    def check_transition(self, td):
        expected = expected_reward(make_classifiers(), td["next"], td["milestone"])
        torch.testing.assert_close(td["next", "reward"], expected)


class TestVICERewardSingleTaskContract(TransformContract):
    """K=1 and no milestone key anywhere: a plain VICE reward."""

    num_milestones = 1
    inverse_skip_reason = "VICEReward writes a reward; it has no inverse (no in_keys_inv)"

    def make_transform(self):
        return VICEReward(make_classifiers(1), reward_type="logit")

    def make_data(self):
        return toy_transitions(8, milestone_key=None)

    def check_rollout(self, td):
        assert "milestone" not in td
        expected = expected_reward(make_classifiers(1), td["next"], None, "logit")
        torch.testing.assert_close(td["next", "reward"], expected)

    check_transition = check_rollout

    # The serial / parallel plumbing is covered by the K=3 contract; keep this one short.
    def test_parallel_trans_env_check(self):
        pytest.skip("covered by TestVICERewardContract")

    def test_trans_parallel_env_check(self):
        pytest.skip("covered by TestVICERewardContract")


def test_reward_spec_is_replaced():
    env = TransformedEnv(ToyPixelEnv(batch_size=(2,)), VICEReward(make_classifiers(1)))
    spec = env.full_reward_spec["reward"]
    assert isinstance(spec, Unbounded) and spec.shape == (2, 1) and spec.dtype == torch.float32


def test_reward_of_milestone_z_uses_classifier_z_only():
    clf = make_classifiers()
    t = VICEReward(clf)
    data = toy_transitions(12, num_milestones=K, seed=1)
    data["milestone"] = torch.arange(12) % K
    before = t(data.clone())["next", "reward"].squeeze(-1)
    z = 1
    with torch.no_grad():
        for value in clf.params.values(True, True):
            value[z].add_(0.05 * torch.randn_like(value[z]))
    after = t(data.clone())["next", "reward"].squeeze(-1)
    rows_z = data["milestone"] == z
    assert not torch.allclose(before[rows_z], after[rows_z])
    torch.testing.assert_close(before[~rows_z], after[~rows_z])


@pytest.mark.parametrize("reward_type", ["log_p", "logit", "p"])
def test_reward_types(reward_type):
    clf = make_classifiers()
    data = toy_transitions(6, num_milestones=K)
    out = VICEReward(clf, reward_type=reward_type)(data.clone())["next", "reward"]
    logit = expected_reward(clf, data["next"], data["milestone"], "logit")
    ref = {"log_p": F.logsigmoid(logit), "logit": logit, "p": torch.sigmoid(logit)}
    torch.testing.assert_close(out, ref[reward_type])
    with pytest.raises(ValueError):
        VICEReward(clf, reward_type="log")


def test_rewards_are_deterministic_without_grad_and_leave_the_mode_alone():
    clf = make_classifiers()
    clf.train()
    t = VICEReward(clf)
    data = toy_transitions(6, num_milestones=K)
    a = t(data.clone())["next", "reward"]
    b = t(data.clone())["next", "reward"]
    torch.testing.assert_close(a, b)  # no dropout
    assert not a.requires_grad
    t.eval()  # what ReplayBuffer.append_transform does
    assert clf.training, "the classifiers' mode belongs to the loss"


def test_missing_milestone_with_k_classifiers_raises():
    t = VICEReward(make_classifiers())
    with pytest.raises(KeyError, match="milestone"):
        t(toy_transitions(3, milestone_key=None))


def test_keys_can_be_renamed():
    clf = make_classifiers()
    t = VICEReward(clf).set_keys(milestone="task", reward="vice_reward")
    data = toy_transitions(5, num_milestones=K)
    data["task"] = data.pop("milestone")
    out = t(data)
    expected = expected_reward(clf, data["next"], data["task"])
    torch.testing.assert_close(out["next", "vice_reward"], expected)
    assert "task" in t.in_keys and t.out_keys == ["vice_reward"]


def test_root_observation_without_next():
    clf = make_classifiers()
    obs = toy_transitions(4, num_milestones=K)["next"].select("cam0", "cam1", "state")
    obs["milestone"] = torch.tensor([0, 2, 1, 2])
    out = VICEReward(clf)(obs.clone())
    torch.testing.assert_close(out["reward"], expected_reward(clf, obs, obs["milestone"]))


def test_buffer_reward_follows_classifier_updates():
    """A reward sampled from the buffer is recomputed with the current classifier."""
    clf = make_classifiers()
    clf.train()
    env = TransformedEnv(ToyPixelEnv(seed=0), CyclingMilestone(K))
    t_env = VICEReward(clf)
    env.append_transform(t_env)
    rollout = env.rollout(6)
    rb = ReplayBuffer(storage=LazyTensorStorage(16), batch_size=6)
    with pytest.raises(AttributeError, match="parent"):
        rb.append_transform(t_env)  # a transform has one parent
    rb.append_transform(t_env.clone())  # shares the classifiers
    rb.extend(rollout)
    stored = rb.storage[:]["next", "reward"].clone()
    first = rb[:]["next", "reward"]
    torch.testing.assert_close(first, stored)  # same classifier as at collection time

    # One VICE step on the shared classifiers: rewards sampled afterwards move.
    assert clf.training, "append_transform's eval() did not reach the classifiers"
    examples = toy_transitions(30, num_milestones=K, seed=5)["next"].select("cam0", "cam1", "state")
    examples["milestone"] = torch.arange(30) % K
    loss = VICELoss(clf, examples)
    opt = loss.make_optimizer(lr=1e-2)
    out = loss(rb.sample())
    opt.zero_grad()
    out["loss_classifier"].backward()
    opt.step()
    second = rb[:]["next", "reward"]
    assert not torch.allclose(second, first)
    torch.testing.assert_close(second, expected_reward(clf, rollout["next"], rollout["milestone"]))
    torch.testing.assert_close(rb.storage[:]["next", "reward"], stored)  # storage untouched


def test_after_task_switch_in_a_compose():
    """With TaskSwitch before it, the reward of each step is the acting milestone's."""
    task_switch = pytest.importorskip("avail_torchrl.transforms.task_switch")
    predictors = pytest.importorskip("avail_torchrl.modules.task_predictors")
    from torchrl.envs import Compose

    clf = make_classifiers()
    env = TransformedEnv(
        ToyPixelEnv(seed=0),
        Compose(
            task_switch.TaskSwitch(predictors.NaiveTaskPredictor(K), horizons=2),
            VICEReward(clf),
        ),
    )
    td = env.rollout(8, break_when_any_done=False)
    assert td["milestone"].unique().numel() == K
    expected = expected_reward(make_classifiers(), td["next"], td["milestone"])
    torch.testing.assert_close(td["next", "reward"], expected)
