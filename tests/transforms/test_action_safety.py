"""ActionSafety: bounds and rate limits hold on the actions the base env receives."""

from __future__ import annotations

import torch
from tensordict import TensorDict
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import check_env_specs

from avail_torchrl.transforms.action_safety import ActionSafety

from contract import TransformContract
from toy_envs import ToyPixelEnv


class RecordingEnv(ToyPixelEnv):
    """Remembers every action its ``_step`` received."""

    def __init__(self, **kwargs) -> None:
        super().__init__(**kwargs)
        self.received = []

    def _step(self, tensordict):
        self.received.append(tensordict["action"].clone())
        return super()._step(tensordict)


class TestActionSafetyContract(TransformContract):
    inverse_skip_reason = "covered by test_applied_actions_are_bounded_and_rate_limited"

    def make_transform(self):
        return ActionSafety(-0.5, 0.5, max_delta=0.1)


def test_applied_actions_are_bounded_and_rate_limited():
    base = RecordingEnv(seed=0)
    env = TransformedEnv(base, ActionSafety(-0.5, 0.5, max_delta=0.1))
    check_env_specs(env)
    base.received.clear()
    td = env.reset()
    start = td["safety_prev_action"].clone()
    for t in range(30):
        td["action"] = torch.full((2,), 5.0 if (t // 8) % 2 == 0 else -5.0)
        td = env.step(td)["next"].clone()
    applied = torch.stack(base.received)
    assert applied.abs().max() <= 0.5 + 1e-6
    steps = torch.cat([start[None], applied]).diff(dim=0).abs()
    assert steps.max() <= 0.1 + 1e-6
    assert applied.abs().max() > 0.45  # it does move, up to the bounds


def test_reset_keeps_the_previous_action():
    env = TransformedEnv(ToyPixelEnv(seed=0), ActionSafety(-1.0, 1.0, max_delta=0.2))
    td = env.reset()
    for _ in range(5):
        td["action"] = torch.ones(2)
        td = env.step(td)["next"].clone()
    assert torch.allclose(td["safety_prev_action"], torch.ones(2))
    assert torch.allclose(env.reset(td)["safety_prev_action"], torch.ones(2))
    # collectors reset with the "_reset" flags only: the transform remembers
    assert torch.allclose(env.reset()["safety_prev_action"], torch.ones(2))
    fresh = TransformedEnv(ToyPixelEnv(seed=0), ActionSafety(-1.0, 1.0, max_delta=0.2))
    assert torch.allclose(fresh.reset()["safety_prev_action"], torch.zeros(2))


def test_offline_call_leaves_data_unchanged():
    data = TensorDict({"action": torch.full((4, 2), 3.0)}, [4])
    out = ActionSafety(-1.0, 1.0)(data.clone())
    assert torch.equal(out["action"], data["action"])
