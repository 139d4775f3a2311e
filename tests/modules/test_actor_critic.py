"""Actor/critic factories: the paper's architecture, sharing, state-only and K-head modes."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torch import nn
from torchrl.data import Bounded
from torchrl.envs.utils import ExplorationType, set_exploration_type

from avail_torchrl.modules.actor_critic import make_droq_networks
from avail_torchrl.modules.multihead import GeometricDropout, MilestoneMLP

from toy_envs import ToyPixelEnv

SPEC = Bounded(-1.0, 1.0, (3,))


def obs(n=5, size=84, milestone=None):
    cam = lambda: torch.randint(0, 255, (n, size, size, 3), dtype=torch.uint8)  # noqa: E731
    td = TensorDict(cam0=cam(), cam1=cam(), state=torch.randn(n, 29), batch_size=[n])
    if milestone is not None:
        td["milestone"] = torch.as_tensor(milestone)
    return td


def layer_types(module: nn.Module) -> list[type]:
    return [type(m) for m in module.modules() if not list(m.children())]


def test_paper_architecture_at_84():
    nets = make_droq_networks(SPEC, image_size=84, state_dim=29)
    convs = [m for m in nets.encoder.modules() if isinstance(m, nn.Conv2d)]
    # Conv(3, 3, 32, 2) + 3 x Conv(3, 3, 32, 1) on the 6 stacked camera channels
    assert [(c.in_channels, c.out_channels, c.kernel_size, c.stride) for c in convs] == [
        (6, 32, (3, 3), (2, 2)),
        (32, 32, (3, 3), (1, 1)),
        (32, 32, (3, 3), (1, 1)),
        (32, 32, (3, 3), (1, 1)),
    ]
    out = nets.encoder(obs())
    assert out["features"].shape == (5, 50 + 29)  # DrQ projection + proprioception
    actor_lin = [m for m in nets.actor.modules() if isinstance(m, nn.Linear)]
    assert [(m.in_features, m.out_features) for m in actor_lin] == [
        (79, 256),
        (256, 256),
        (256, 6),  # FC(2 |A|): loc and scale
    ]
    assert not any(isinstance(m, (nn.Dropout, nn.LayerNorm)) for m in nets.actor.modules())
    # critic: FC(256, 256) -> FC(1), blocks Linear -> Dropout(0.01) -> LayerNorm -> ReLU
    assert layer_types(nets.qvalue) == [
        nn.Linear, GeometricDropout, nn.LayerNorm, nn.ReLU,
        nn.Linear, GeometricDropout, nn.LayerNorm, nn.ReLU,
        nn.Linear,
    ]  # fmt: skip
    assert all(m.p == 0.01 for m in nets.qvalue.modules() if isinstance(m, nn.Dropout))
    lin = [m for m in nets.qvalue.modules() if isinstance(m, nn.Linear)]
    assert (lin[0].in_features, lin[-1].out_features) == (79 + 3, 1)


def test_policy_shares_encoder_and_actor_and_runs_in_an_env():
    env = ToyPixelEnv(image_size=16, state_dim=4, action_dim=2, batch_size=(2,))
    spec = env.action_spec
    nets = make_droq_networks(spec, image_size=16, state_dim=4)
    policy_params = {id(p) for p in nets.policy.parameters()}
    shared = {id(p) for p in [*nets.encoder.parameters(), *nets.actor.parameters()]}
    assert policy_params == shared
    assert not policy_params & {id(p) for p in nets.qvalue.parameters()}
    td = env.rollout(3, nets.policy)
    assert td["action"].shape == (2, 3, 2)
    assert (td["action"].abs() <= 1).all()
    # deterministic mode: the tanh of the mean, reproducible
    o = env.reset()
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        a = nets.policy(o.clone())["action"]
        b = nets.policy(o.clone())["action"]
    torch.testing.assert_close(a, b)
    with set_exploration_type(ExplorationType.RANDOM):
        assert not torch.allclose(nets.policy(o.clone())["action"], a)


def test_state_only_mode():
    nets = make_droq_networks(SPEC, pixel_keys=(), state_dim=29)
    assert nets.encoder is None and nets.policy is nets.actor
    assert nets.actor.in_keys == ["state"]
    td = nets.qvalue(nets.actor(TensorDict(state=torch.randn(4, 29), batch_size=[4])))
    assert td["state_action_value"].shape == (4, 1)


def test_k_heads_share_the_encoder():
    k = 3
    nets = make_droq_networks(SPEC, image_size=16, state_dim=29, num_milestones=k)
    heads = [m for m in nets.qvalue.modules() if isinstance(m, MilestoneMLP)]
    assert len(heads) == 1 and heads[0].num_milestones == k and heads[0].dropout == 0.01
    assert len([m for m in nets.policy.modules() if isinstance(m, MilestoneMLP)]) == 1
    assert nets.actor.in_keys == ["features", "milestone"]
    # one encoder for every milestone
    assert sum(isinstance(m, nn.Conv2d) for m in nets.policy.modules()) == 4
    td = obs(6, 16, milestone=[0, 1, 2, 0, 1, 2])
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        out = nets.policy(td)
    assert out["action"].shape == (6, 3)
    # a row's action depends on its milestone's head
    td2 = td.clone()
    td2["milestone"] = torch.tensor([1, 1, 2, 0, 1, 2])
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        out2 = nets.policy(td2)
    assert not torch.allclose(out2["action"][0], out["action"][0])
    torch.testing.assert_close(out2["action"][1:], out["action"][1:])


def test_images_only_and_errors():
    nets = make_droq_networks(SPEC, image_size=16, state_key=None)
    assert nets.encoder.in_keys == ["cam0", "cam1"]
    assert nets.encoder(obs(2, 16))["features"].shape == (2, 50)
    with pytest.raises(ValueError):
        make_droq_networks(SPEC, image_size=16)  # state_key set, no state_dim
    with pytest.raises(ValueError):
        make_droq_networks(SPEC, pixel_keys=(), state_key=None)


def test_actor_get_dist_uses_the_last_probabilistic_module_of_every_head():
    """The cached distribution module gives tensordict's distribution (K heads)."""
    from tensordict.nn import ProbabilisticTensorDictSequential

    nets = make_droq_networks(
        Bounded(-1.0, 1.0, (2,)), pixel_keys=(), state_dim=3, num_milestones=3, num_cells=(8,)
    )
    td = TensorDict({"state": torch.randn(4, 3), "milestone": torch.full((4,), 2)}, [4])
    for _ in range(2):  # first call finds the module, the second reuses it
        dist = nets.actor.get_dist(td.clone())
        expected = ProbabilisticTensorDictSequential.build_dist_from_params(
            nets.actor, nets.actor.get_dist_params(td.clone())
        )
        torch.testing.assert_close(dist.loc, expected.loc)
        torch.testing.assert_close(dist.scale, expected.scale)
    assert nets.actor.__dict__["_dist_module"] is nets.actor.module[-1]
