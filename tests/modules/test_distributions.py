"""FastTanhNormal: TorchRL's TanhNormal, with the same reparameterised sample and score."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import TanhNormal

from avail_torchrl.modules.actor_critic import make_actor_head
from avail_torchrl.modules.distributions import FastTanhNormal

BOUNDS = {
    "unit": (-1.0, 1.0),
    "tensor": (torch.tensor([-1.0, -2.0, 0.0, -0.5]), torch.tensor([1.0, 2.0, 3.0, 0.5])),
}


def sample_and_grads(cls, loc, scale, sample_shape, **kwargs):
    loc, scale = loc.clone().requires_grad_(), scale.clone().requires_grad_()
    torch.manual_seed(0)
    action, log_prob = cls(loc, scale, **kwargs).rsample_and_log_prob(sample_shape)
    # a loss that weighs both outputs, as SAC's actor loss does
    grads = torch.autograd.grad((action * 0.3).sum() - log_prob.sum(), (loc, scale))
    return action, log_prob, grads


@pytest.mark.parametrize("bounds", sorted(BOUNDS))
@pytest.mark.parametrize("sample_shape", [(), (3,)])
@pytest.mark.parametrize("tanh_loc", [False, True])
def test_matches_torchrl_tanh_normal(bounds, sample_shape, tanh_loc):
    low, high = BOUNDS[bounds]
    gen = torch.Generator().manual_seed(1)
    loc = torch.randn(64, 4, generator=gen) * 2
    scale = torch.rand(64, 4, generator=gen) + 0.05
    kwargs = {"low": low, "high": high, "tanh_loc": tanh_loc}
    want = sample_and_grads(TanhNormal, loc, scale, sample_shape, **kwargs)
    got = sample_and_grads(FastTanhNormal, loc, scale, sample_shape, **kwargs)
    assert got[0].shape == (*sample_shape, 64, 4) and got[1].shape == (*sample_shape, 64)
    torch.testing.assert_close(got[0], want[0])  # the same draw: the same actions
    torch.testing.assert_close(got[1], want[1], rtol=1e-5, atol=1e-4)
    for g, w in zip(got[2], want[2]):
        torch.testing.assert_close(g, w, rtol=1e-4, atol=1e-4)


def test_event_dims_zero_scores_each_dimension():
    loc, scale = torch.zeros(5, 4), torch.ones(5, 4)
    torch.manual_seed(0)
    _, want = TanhNormal(loc, scale, event_dims=0).rsample_and_log_prob()
    torch.manual_seed(0)
    _, got = FastTanhNormal(loc, scale, event_dims=0).rsample_and_log_prob()
    assert got.shape == (5, 4)
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)


def test_saturated_actions_stay_inside_the_bounds_with_finite_score():
    loc = torch.tensor([[40.0, -40.0, 0.0]], requires_grad=True)
    scale = torch.full((1, 3), 1e-3, requires_grad=True)
    action, log_prob = FastTanhNormal(loc, scale).rsample_and_log_prob()
    assert (action.abs() < 1).all()  # safe_tanh: never exactly +-1
    assert torch.isfinite(log_prob).all()
    action.sum().backward()
    assert torch.isfinite(loc.grad).all() and torch.isfinite(scale.grad).all()


def test_actor_head_samples_through_it():
    spec = Bounded(-1.0, 1.0, (2,))
    actor = make_actor_head(spec, in_features=3, in_keys=["state"])
    td = TensorDict(state=torch.randn(7, 3), batch_size=[7])
    with set_exploration_type(ExplorationType.RANDOM):
        dist = actor.get_dist(td)
    assert isinstance(dist, FastTanhNormal)
    action, log_prob = dist.rsample_and_log_prob()
    assert spec.is_in(action) and log_prob.shape == (7,)
