"""MilestoneMLP routing, vmap, gradient isolation, GeometricDropout; K-head actor and critic
(``actor_critic.make_actor_head`` / ``make_qvalue_head``) with SACLoss and a Collector."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.collectors import Collector
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.objectives import SACLoss

from avail_torchrl.modules.actor_critic import make_actor_head, make_qvalue_head
from avail_torchrl.modules.multihead import (
    GeometricDropout,
    MilestoneMLP,
    make_mlp,
    single_milestone,
    sparse_dropout_mask,
)
from avail_torchrl.modules.task_predictors import NaiveTaskPredictor
from avail_torchrl.transforms.task_switch import TaskSwitch

from toy_envs import ToyPixelEnv

K = 3


def per_head_reference(net: MilestoneMLP, x: torch.Tensor, milestone: torch.Tensor):
    return torch.stack([net.heads[int(m)](xi) for xi, m in zip(x, milestone)])


@pytest.mark.parametrize("layer_norm", [False, True])
def test_routing_matches_per_head(layer_norm):
    torch.manual_seed(0)
    net = MilestoneMLP(5, 3, K, num_cells=(16, 16), layer_norm=layer_norm).eval()
    x = torch.randn(12, 5)
    milestone = torch.tensor([0, 2, 1, 1, 0, 2, 2, 0, 1, 0, 2, 1])
    out = net(x, milestone)
    torch.testing.assert_close(out, per_head_reference(net, x, milestone))
    # one-milestone batch, trailing singleton milestone dim, python int
    torch.testing.assert_close(net(x, torch.full((12, 1), 2)), net.heads[2](x))
    torch.testing.assert_close(net(x, 1), net.heads[1](x))
    # several feature tensors are concatenated
    torch.testing.assert_close(net(x[:, :2], x[:, 2:], milestone), out)
    # heads differ (independent initialisation)
    assert not torch.allclose(net.heads[0](x), net.heads[1](x))


def test_batch_dims_and_errors():
    net = MilestoneMLP(4, 2, K, num_cells=(8,))
    x = torch.randn(2, 3, 4)
    m = torch.randint(0, K, (2, 3))
    out = net(x, m)
    assert out.shape == (2, 3, 2)
    torch.testing.assert_close(
        out.reshape(6, 2), per_head_reference(net, x.reshape(6, 4), m.flatten())
    )
    with pytest.raises(IndexError):
        net(x, torch.full((2, 3), K))
    with pytest.raises(IndexError):
        net(x, torch.full((2, 3), -1))


def test_hidden_block_order_is_droq():
    net = MilestoneMLP(4, 1, 2, num_cells=(8, 8), dropout=0.01, layer_norm=True)
    kinds = [type(m).__name__ for m in net.heads[0]]
    assert kinds == [
        "Linear", "GeometricDropout", "LayerNorm", "ReLU",
        "Linear", "GeometricDropout", "LayerNorm", "ReLU",
        "Linear",
    ]  # fmt: skip
    # still an nn.Dropout: TorchRL's losses detect it and vmap with randomness="different"
    assert all(isinstance(m, nn.Dropout) and m.p == 0.01 for m in list(net.heads[0])[1::4])


def test_vmap_over_stacked_params_equals_per_head():
    """As SACLoss does: vmap over 2 stacked copies of the parameters, mixed milestones."""
    torch.manual_seed(0)
    net = MilestoneMLP(4, 1, K, num_cells=(8, 8), layer_norm=True)
    params = TensorDict.from_module(net)
    stacked = torch.stack([params, params.apply(lambda p: p + 0.1 * torch.randn_like(p))])
    x = torch.randn(10, 4)
    milestone = torch.tensor([0, 1, 2, 2, 1, 0, 0, 2, 1, 1])

    def call(p):
        with p.to_module(net):
            return net(x, milestone)

    out = torch.vmap(call, (0,))(stacked)
    for i in range(2):
        with stacked[i].to_module(net):
            torch.testing.assert_close(out[i], per_head_reference(net, x, milestone))


def test_vmap_with_batched_milestone_uses_gather():
    torch.manual_seed(0)
    net = MilestoneMLP(4, 2, K, num_cells=(8,))
    x = torch.randn(6, 4)
    milestones = torch.randint(0, K, (5, 6))
    out = torch.vmap(lambda m: net(x, m))(milestones)
    for i in range(5):
        torch.testing.assert_close(out[i], per_head_reference(net, x, milestones[i]))


def test_dropout_under_vmap_randomness_different():
    net = MilestoneMLP(4, 1, K, num_cells=(32,), dropout=0.5)
    stacked = torch.stack([TensorDict.from_module(net)] * 2)
    x = torch.randn(64, 4)

    def call(p):
        with p.to_module(net):
            return net(x, torch.zeros(64, dtype=torch.long))

    out = torch.vmap(call, randomness="different")(stacked)
    assert not torch.allclose(out[0], out[1])  # identical params, different dropout masks


def _head_grads(named_parameters):
    """{head index: total |grad| or None} from names like '...heads.<z>.<layer>...'."""
    grads: dict[int, float | None] = {}
    for name, p in named_parameters:
        parts = name.split(".")
        if "heads" not in parts:
            continue
        z = int(parts[parts.index("heads") + 1])
        g = None if p.grad is None else float(p.grad.abs().sum())
        if g is not None:
            grads[z] = grads.get(z, 0.0) + g
        else:
            grads.setdefault(z, None)
    return grads


def test_gradient_reaches_only_own_head():
    torch.manual_seed(0)
    net = MilestoneMLP(4, 1, K, num_cells=(8,))
    x = torch.randn(9, 4)
    # one-milestone batch: the other heads are not even in the graph (Adam skips them)
    net(x, torch.full((9,), 1)).sum().backward()
    grads = _head_grads(net.named_parameters())
    assert grads[1] > 0 and grads[0] is None and grads[2] is None
    net.zero_grad(set_to_none=True)
    # mixed batch, loss of milestone 2's rows only
    milestone = torch.tensor([0, 2, 1, 2, 0, 1, 2, 0, 1])
    out = net(x, milestone)
    out[milestone == 2].sum().backward()
    grads = _head_grads(net.named_parameters())
    assert grads[2] > 0
    assert not grads.get(0) and not grads.get(1)


def _sac_batch(milestone: torch.Tensor, obs_dim=4, act_dim=2):
    b = milestone.shape[0]
    return TensorDict(
        {
            "state": torch.randn(b, obs_dim),
            "action": torch.rand(b, act_dim) * 2 - 1,
            "milestone": milestone,
            "next": {
                "state": torch.randn(b, obs_dim),
                "milestone": milestone,
                "reward": torch.randn(b, 1),
                "done": torch.zeros(b, 1, dtype=torch.bool),
                "terminated": torch.zeros(b, 1, dtype=torch.bool),
            },
        },
        [b],
    )


def test_sac_loss_two_critics_gradient_isolation():
    """TorchRL SACLoss (2 vmapped DroQ critics, dropout) on a batch of milestone 2 only."""
    torch.manual_seed(0)
    env = ToyPixelEnv()
    actor = make_actor_head(env.action_spec, 4, ["state"], (16, 16), num_milestones=K)
    qvalue = make_qvalue_head(6, ["state", "action"], (16, 16), 0.01, True, num_milestones=K)
    loss = SACLoss(actor, qvalue, num_qvalue_nets=2)
    out = loss(_sac_batch(torch.full((16,), 2)))
    (out["loss_actor"] + out["loss_qvalue"] + out["loss_alpha"]).backward()
    grads = _head_grads(loss.named_parameters())
    assert grads[2] > 0
    assert grads[0] is None and grads[1] is None
    # a mixed batch trains every present head
    loss.zero_grad(set_to_none=True)
    out = loss(_sac_batch(torch.tensor([0, 1, 2, 0] * 4)))
    (out["loss_actor"] + out["loss_qvalue"]).backward()
    grads = _head_grads(loss.named_parameters())
    assert all(grads[z] for z in range(K))


def test_actor_exploration_modes_route_by_milestone():
    torch.manual_seed(0)
    env = ToyPixelEnv()
    actor = make_actor_head(env.action_spec, 4, ["state"], (16,), num_milestones=K)
    state = torch.randn(6, 4)
    milestone = torch.tensor([0, 1, 2, 0, 1, 2])
    td = TensorDict({"state": state, "milestone": milestone}, [6])
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        a1 = actor(td.clone())["action"]
        a2 = actor(td.clone())["action"]
    torch.testing.assert_close(a1, a2)
    # deterministic action = tanh(loc) of the row's own head
    heads = actor.module[0].module.net
    loc = torch.stack([heads.heads[int(m)](s)[:2] for s, m in zip(state, milestone)])
    torch.testing.assert_close(a1, torch.tanh(loc), atol=1e-4, rtol=1e-4)
    with set_exploration_type(ExplorationType.RANDOM):
        r1 = actor(td.clone())["action"]
        r2 = actor(td.clone())["action"]
    assert not torch.allclose(r1, r2)
    assert env.action_spec.is_in(r1)


@pytest.mark.parametrize("mode", ["random", "deterministic"])
def test_actor_in_collector_with_task_switch(mode):
    torch.manual_seed(0)
    env = TransformedEnv(ToyPixelEnv(seed=0), TaskSwitch(NaiveTaskPredictor(K), horizons=3))
    actor = make_actor_head(env.action_spec, 4, ["state"], (16,), num_milestones=K)
    exploration = ExplorationType.RANDOM if mode == "random" else ExplorationType.DETERMINISTIC
    collector = Collector(
        env,
        actor,
        frames_per_batch=9,
        total_frames=18,
        exploration_type=exploration,
        auto_register_policy_transforms=False,
    )
    data = torch.cat([b.clone() for b in collector])
    collector.shutdown()
    assert data["milestone"].tolist() == [0, 0, 0, 1, 1, 1, 2, 2, 2] * 2
    assert env.action_spec.is_in(data["action"])
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        replay = actor(data.select("state", "milestone").clone())["action"]
        wrong = actor(data.select("state").set("milestone", (data["milestone"] + 1) % K))
    if mode == "deterministic":
        # the collector ran the acting milestone's head
        torch.testing.assert_close(data["action"], replay)
        assert not torch.allclose(data["action"], wrong["action"])
    else:
        assert not torch.allclose(data["action"], replay)  # sampled, not the mean


def test_value_operator_reads_keys():
    q = make_qvalue_head(6, ["state", "action"], (8,), num_milestones=K)
    assert isinstance(q, TensorDictModule)
    assert q.in_keys == ["state", "action", "milestone"]
    assert isinstance(q.module, MilestoneMLP) and q.module.dropout == 0.01  # DroQ default


def test_one_milestone_batch_runs_one_head_under_vmap():
    """SACLoss vmaps critics over stacked params with unbatched data: the single-milestone
    fast path must be taken inside vmap (one head runs, not all K: K=3 costs what K=1 does)."""
    torch.manual_seed(0)
    net = MilestoneMLP(4, 1, K, num_cells=(8, 8), dropout=0.1, layer_norm=True)
    calls = []
    for z, head in enumerate(net.heads):
        head.register_forward_hook(lambda m, i, o, z=z: calls.append(z))
    stacked = torch.stack([TensorDict.from_module(net)] * 2)
    x = torch.randn(10, 4)

    def call(p):
        with p.to_module(net):
            return net(x, torch.full((10,), 2))

    out = torch.vmap(call, (0,), randomness="different")(stacked)
    assert out.shape == (2, 10, 1)
    assert calls == [2]  # vmap traces the function once: head 2 only


# -- GeometricDropout ---------------------------------------------------------------------------


def test_sparse_mask_has_the_bernoulli_distribution():
    p, n = 0.01, 400_000
    torch.manual_seed(0)
    masks = torch.stack([sparse_dropout_mask(n, p) for _ in range(5)])
    dropped = masks == 0
    # values: 0 or the inverted-dropout scale
    assert torch.all(dropped | torch.isclose(masks, torch.tensor(1 / (1 - p))))
    total = dropped.numel()
    sd = (total * p * (1 - p)) ** 0.5
    assert abs(dropped.sum().item() - total * p) < 5 * sd
    # uniform over positions (first vs last quarter) and independent (adjacent pairs ~ p^2)
    quarter = n // 4
    first, last = dropped[:, :quarter].sum().item(), dropped[:, -quarter:].sum().item()
    assert abs(first - last) < 5 * (2 * 5 * quarter * p) ** 0.5
    pairs = (dropped[:, 1:] & dropped[:, :-1]).sum().item()
    assert abs(pairs - total * p * p) < 5 * (total * p * p) ** 0.5
    # different draws differ; the element just before the end can be dropped (no edge bias)
    assert not torch.equal(masks[0], masks[1])
    small = torch.stack([sparse_dropout_mask(4, 0.25) for _ in range(4000)]) == 0
    torch.testing.assert_close(small.float().mean(0), torch.full((4,), 0.25), atol=0.03, rtol=0)


def test_geometric_dropout_forward_backward_and_modes():
    torch.manual_seed(0)
    drop = GeometricDropout(0.1)
    x = torch.randn(64, 256, requires_grad=True)
    y = drop(x)
    kept = y != 0
    assert 0.05 < 1 - kept.float().mean().item() < 0.15
    torch.testing.assert_close(y[kept], x[kept] / 0.9)
    y.sum().backward()
    # gradient of inverted dropout: the mask itself
    torch.testing.assert_close(x.grad, kept.float() / 0.9)
    drop.eval()
    assert torch.equal(drop(x), x)
    drop.train()
    # large p and small tensors take nn.Dropout's path, same semantics
    assert ((GeometricDropout(0.5)(torch.ones(1000)) == 0).float().mean() - 0.5).abs() < 0.1
    assert GeometricDropout(0.01)(torch.ones(10)).shape == (10,)


def test_geometric_dropout_under_vmap_gives_each_copy_its_own_mask():
    mlp = make_mlp(8, 1, num_cells=(512,), dropout=0.2)
    stacked = torch.stack([TensorDict.from_module(mlp)] * 2)
    x = torch.randn(64, 8)

    def call(p):
        with p.to_module(mlp):
            return mlp(x)

    out = torch.vmap(call, randomness="different")(stacked)
    assert not torch.allclose(out[0], out[1])


def test_single_milestone_pins_every_call_and_restores():
    net = MilestoneMLP(in_features=4, out_features=2, num_milestones=3, num_cells=(8,))
    x = torch.randn(6, 4)
    z = torch.full((6,), 1)
    with single_milestone([net], 1):
        assert net.milestone_hint == 1
        pinned = net(x, z)
        # the caller's promise is what counts: no per-call check of the rows
        other = net(x, torch.zeros(6, dtype=torch.long))
    assert net.milestone_hint is None
    torch.testing.assert_close(pinned, net(x, z), rtol=0, atol=0)
    torch.testing.assert_close(other, net.heads[1](x), rtol=0, atol=0)
    with single_milestone([net], None):  # None: routing as usual
        torch.testing.assert_close(net(x, torch.zeros(6, dtype=torch.long)), net.heads[0](x))
    with pytest.raises(IndexError), single_milestone([net], 3):
        pass
    assert net.milestone_hint is None
