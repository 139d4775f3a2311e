"""DroQLoss: keys, gradient routing, target updates, equivalence with SACLoss, dropout, K heads."""

from __future__ import annotations

import contextlib

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded
from torchrl.objectives import SACLoss, SoftUpdate

from avail_torchrl.modules.actor_critic import make_droq_networks
from avail_torchrl.objectives.droq import DroQLoss, FusedSoftUpdate, make_update_step

from toy_envs import toy_transitions

B = 16
SPEC = Bounded(-1.0, 1.0, (2,))


def make_nets(pixels=True, num_milestones=None, dropout=0.01, layer_norm=True):
    return make_droq_networks(
        SPEC,
        pixel_keys=("cam0", "cam1") if pixels else (),
        image_size=16,
        state_dim=4,
        feature_dim=8,
        num_cells=(32, 32),
        dropout=dropout,
        layer_norm=layer_norm,
        num_milestones=num_milestones,
    )


def make_loss(pixels=True, num_milestones=None, dropout=0.01, layer_norm=True, **kwargs):
    torch.manual_seed(0)
    nets = make_nets(pixels, num_milestones, dropout, layer_norm)
    loss = DroQLoss(
        nets.actor,
        nets.qvalue,
        nets.encoder,
        num_milestones=num_milestones,
        **kwargs,
    )
    loss.make_value_estimator(gamma=0.99)
    return loss, nets


def batch(num_milestones=1, seed=0):
    td = toy_transitions(B, num_milestones=num_milestones, image_size=16, state_dim=4, seed=seed)
    td["next", "reward"] = torch.randn(B, 1, generator=torch.Generator().manual_seed(seed))
    return td


def grads(params):
    """Gradient norm per parameter (None where no gradient reached it)."""
    return [None if p.grad is None else p.grad.norm().item() for p in params]


def reached(params) -> bool:
    return any(g is not None and g > 0 for g in grads(params))


def head_params(params, z: int) -> list:
    """Parameters of MilestoneMLP head ``z`` inside a loss's functional parameters."""
    out = []
    for key, value in params.items(True, True):
        if "heads" in key and key[key.index("heads") + 1] == str(z):
            out.append(value)
    return out


def untouched(params) -> bool:
    return all(g is None or g == 0 for g in grads(params))


def assert_same_losses_and_grads(a, b, td, seed: int) -> None:
    """Two losses on the same batch and random draws: equal outputs and parameter gradients."""
    outs = []
    for loss in (a, b):
        torch.manual_seed(seed)
        out = loss(td.clone())
        (out["loss_qvalue"] + out["loss_actor"] + out["loss_alpha"]).backward()
        outs.append(out)
    for key in a.out_keys:
        torch.testing.assert_close(outs[0][key], outs[1][key])
    for (name, p), q in zip(a.named_parameters(), b.parameters(), strict=True):
        assert (p.grad is None) == (q.grad is None), name
        if p.grad is not None:
            torch.testing.assert_close(p.grad, q.grad, msg=name)


@pytest.mark.parametrize("pixels", [True, False])
@pytest.mark.parametrize("num_milestones", [None, 3])
def test_loss_keys_and_shapes(pixels, num_milestones):
    loss, _ = make_loss(pixels, num_milestones)
    td = batch(num_milestones or 1)
    out = loss(td)
    assert set(out.keys()) == set(loss.out_keys)
    for key in loss.out_keys:
        assert out[key].shape == () and torch.isfinite(out[key])
    assert td["td_error"].shape == (B,)  # priority for prioritised replay
    expected = {"action", ("next", "reward"), ("next", "done"), ("next", "terminated")}
    expected |= {"state", ("next", "state")}
    if pixels:
        expected |= {"cam0", "cam1", ("next", "cam0"), ("next", "cam1")}
    if num_milestones:
        expected.add("milestone")
    assert set(loss.in_keys) == expected
    if not pixels:  # no images: nothing to shift, so one copy
        assert loss.num_augmentations == loss.num_target_augmentations == 1


def test_gradients_reach_only_where_they_should():
    loss, nets = make_loss(pixels=True)
    actor = list(loss.actor_network_params.values(True, True))
    critic = list(loss.qvalue_network_params.values(True, True))
    encoder = list(nets.encoder.parameters())
    td = batch()

    out = loss(td)
    out["loss_qvalue"].backward()
    assert reached(critic) and reached(encoder)
    assert untouched(actor) and loss.log_alpha.grad is None
    loss.zero_grad(set_to_none=True)
    nets.encoder.zero_grad(set_to_none=True)

    out = loss(td)
    out["loss_actor"].backward()
    assert reached(actor)
    # the actor reads detached features and detached critic parameters
    assert untouched(encoder) and untouched(critic) and loss.log_alpha.grad is None
    loss.zero_grad(set_to_none=True)

    out = loss(td)
    out["loss_alpha"].backward()
    assert loss.log_alpha.grad is not None and loss.log_alpha.grad.abs() > 0
    assert untouched(actor) and untouched(critic) and untouched(encoder)


def test_encoder_is_shared_with_the_policy_and_not_copied():
    loss, nets = make_loss(pixels=True)
    loss_params = {id(p) for p in loss.parameters()}
    assert all(id(p) in loss_params for p in nets.encoder.parameters())
    assert all(id(p) in loss_params for p in nets.policy.parameters())
    assert not hasattr(loss, "target_encoder_network_params")


def test_target_params_move_only_through_soft_update():
    loss, nets = make_loss(pixels=True)
    tau = 0.005
    updater = SoftUpdate(loss, tau=tau)
    opt = torch.optim.Adam(loss.parameters(), lr=1e-2)
    target0 = loss.target_qvalue_network_params.clone()
    online0 = loss.qvalue_network_params.clone()
    out = loss(batch())
    (out["loss_qvalue"] + out["loss_actor"] + out["loss_alpha"]).backward()
    opt.step()
    # the optimiser moved the critics but not their targets
    assert not (loss.qvalue_network_params == online0).all()
    assert (loss.target_qvalue_network_params == target0).all()
    updater.step()
    expected = target0.apply(
        lambda t, o: (1 - tau) * t + tau * o, loss.qvalue_network_params.detach()
    )
    for key, value in expected.items(True, True):
        torch.testing.assert_close(loss.target_qvalue_network_params.get(key), value)


def _sac_twin(loss: DroQLoss, nets) -> SACLoss:
    """TorchRL's SACLoss on the same actor and the same critic parameters."""
    sac = SACLoss(nets.actor, nets.qvalue, loss_function="l2")
    sac.make_value_estimator(gamma=0.99)
    sac.qvalue_network_params.data.copy_(loss.qvalue_network_params.data)
    sac.target_qvalue_network_params.data.copy_(loss.target_qvalue_network_params.data)
    return sac


def test_state_only_without_dropout_equals_sacloss():
    loss, nets = make_loss(pixels=False, dropout=0.0, layer_norm=False)
    sac = _sac_twin(loss, nets)
    td = batch()
    torch.manual_seed(1)
    target = loss.compute_target(td)
    torch.manual_seed(1)
    target_sac = sac._compute_target_v2(td.clone())
    torch.testing.assert_close(target, target_sac)
    # the whole loss too (same sampling order: next action, then the actor's action)
    torch.manual_seed(2)
    out = loss(td.clone())
    torch.manual_seed(2)
    out_sac = sac(td.clone())
    for key in ("loss_qvalue", "loss_actor", "loss_alpha", "alpha", "entropy"):
        torch.testing.assert_close(out[key], out_sac[key])


def test_pixels_m_l_one_without_dropout_target_equals_sacloss_on_features():
    loss, nets = make_loss(
        pixels=True, dropout=0.0, layer_norm=False, num_augmentations=1,
        num_target_augmentations=1, pad=0,
    )  # fmt: skip
    sac = _sac_twin(loss, nets)
    td = batch()
    with torch.no_grad():  # SACLoss on precomputed features of s and s'
        feats = td.clone()
        nets.encoder(feats)
        nets.encoder(feats["next"])
    torch.manual_seed(3)
    target = loss.compute_target(td)
    torch.manual_seed(3)
    torch.testing.assert_close(target, sac._compute_target_v2(feats))
    # with shifts on (pad 4) the target changes: the augmentation is really applied
    loss.pad = 4
    torch.manual_seed(3)
    assert not torch.allclose(loss.compute_target(td), target)


@pytest.mark.parametrize("deactivate_vmap", [True, False])
def test_dropout_differs_across_the_two_critics(deactivate_vmap):
    loss, _ = make_loss(pixels=False, dropout=0.5, deactivate_vmap=deactivate_vmap)
    params = loss.qvalue_network_params
    with torch.no_grad():  # make critic 1 an exact copy of critic 0
        params.data[1].copy_(params.data[0])
    td = batch()
    td_in = td.select("state", "action")

    def q_values():
        out = loss._vmap_qnetworkN0(td_in.clone(), params)
        return out["state_action_value"]

    q = q_values()
    assert q.shape == (2, B, 1)
    # same weights, same input: only independent dropout masks can make them differ
    assert not torch.allclose(q[0], q[1])
    loss.eval()  # no dropout (DroQLoss forwards eval() to its critics): identical critics agree
    q = q_values()
    torch.testing.assert_close(q[0], q[1])
    loss.train()
    assert not torch.allclose(*q_values().unbind(0))


def test_dropout_is_active_in_targets():
    loss, _ = make_loss(pixels=False, dropout=0.5)
    td = batch()
    torch.manual_seed(4)
    a = loss.compute_target(td)
    torch.manual_seed(5)
    b = loss.compute_target(td)
    assert not torch.allclose(a, b)


def test_m_and_l_shifted_copies_reach_the_encoder():
    loss, nets = make_loss(pixels=True, num_augmentations=3, num_target_augmentations=2)
    seen = []
    hook = nets.encoder.module.register_forward_hook(lambda m, inp, out: seen.append(inp[0]))
    try:
        loss(batch())
    finally:
        hook.remove()
    # target first (L copies of s'), then M copies of s, each [copies, B, H, W, 3]
    assert [tuple(x.shape[:2]) for x in seen] == [(2, B), (3, B)]
    for cams in seen:
        assert not torch.equal(cams[0], cams[1])  # independently shifted copies


@pytest.mark.parametrize("pixels", [True, False])
def test_k_head_routing_updates_only_the_batch_milestone(pixels):
    k = 3
    loss, nets = make_loss(pixels=pixels, num_milestones=k)
    td = batch(k)
    td["milestone"] = torch.full((B,), 1)
    td["next", "milestone"] = torch.full((B,), 2)  # ignored: the root milestone acted
    out = loss(td)
    (out["loss_qvalue"] + out["loss_actor"] + out["loss_alpha"]).backward()
    g = loss.log_alpha.grad.clone()
    for params in (loss.actor_network_params, loss.qvalue_network_params):
        for z in range(k):
            head = head_params(params, z)
            assert head, "no head parameters found"
            if z == 1:
                assert reached(head), f"head {z} got no gradient"
            else:
                assert untouched(head), f"head {z} got a gradient"
    # the target bootstraps with the heads of the milestone that acted, not next's
    torch.manual_seed(6)
    target = loss.compute_target(td)
    td["next", "milestone"] = torch.full((B,), 0)
    torch.manual_seed(6)
    torch.testing.assert_close(loss.compute_target(td), target)
    td["milestone"] = torch.full((B,), 0)
    torch.manual_seed(6)
    assert not torch.allclose(loss.compute_target(td), target)
    assert g.shape == (k,) and g[1] != 0 and g[0] == 0 and g[2] == 0
    if pixels:  # the shared encoder learns from every milestone's critic
        assert reached(nets.encoder.parameters())


def test_k_head_mixed_batch_and_per_milestone_temperature():
    k = 3
    loss, _ = make_loss(pixels=False, num_milestones=k)
    opt = torch.optim.Adam([loss.log_alpha], lr=0.1)
    td = batch(k)
    td["milestone"] = torch.tensor([0, 2] * (B // 2))
    out = loss(td)
    out["loss_alpha"].backward()
    opt.step()
    alpha = loss.log_alpha.detach()
    assert alpha[1] == 0.0 and alpha[0] != 0.0 and alpha[2] != 0.0
    # the reported alpha is the mean temperature of the rows' milestones
    out = loss(td)
    torch.testing.assert_close(out["alpha"], alpha[[0, 2]].exp().mean())


def test_unsupported_reduction_raises():
    nets = make_nets(pixels=False)
    with pytest.raises(ValueError):
        DroQLoss(nets.actor, nets.qvalue, reduction="none")


def test_training_reduces_the_critic_loss_on_a_fixed_batch():
    loss, _ = make_loss(pixels=True)
    opt = torch.optim.Adam(loss.parameters(), lr=3e-4)
    updater = SoftUpdate(loss, tau=0.005)
    td = batch()
    first = None
    for _ in range(30):
        out = loss(td.clone())
        (out["loss_qvalue"] + out["loss_actor"] + out["loss_alpha"]).backward()
        opt.step()
        opt.zero_grad()
        updater.step()
        first = first if first is not None else out["loss_qvalue"].item()
    assert out["loss_qvalue"].item() < first


@pytest.mark.parametrize("num_milestones", [None, 3])
def test_critic_loop_equals_torchrl_vmap(num_milestones):
    """The default critic loop computes what SACLoss's vmap computes (dropout off), losses
    and gradients included, for one task and for a mixed K-head batch."""
    kw = dict(pixels=False, num_milestones=num_milestones, dropout=0.0, layer_norm=True)
    loop, _ = make_loss(**kw)
    vmapped, _ = make_loss(**kw, deactivate_vmap=False)
    assert loop._vmap_qnetworkN0 == loop._qvalue_loop  # the default
    assert vmapped._vmap_qnetworkN0 != vmapped._qvalue_loop
    vmapped.load_state_dict(loop.state_dict())
    td = batch(num_milestones or 1)
    if num_milestones:
        td["milestone"] = torch.tensor([0, 2, 1, 2] * (B // 4))
    td_in = td.select(*loop.qvalue_network.in_keys)
    for name in ("qvalue_network_params", "target_qvalue_network_params"):
        a = loop._vmap_qnetworkN0(td_in.clone(), getattr(loop, name))["state_action_value"]
        b = vmapped._vmap_qnetworkN0(td_in.clone(), getattr(vmapped, name))
        torch.testing.assert_close(a, b["state_action_value"])
        assert a.shape == (2, B, 1)
    assert_same_losses_and_grads(loop, vmapped, td, seed=7)


def test_critic_loop_sees_in_place_updates_of_cached_parameters():
    loss, _ = make_loss(pixels=False, dropout=0.0)
    reference, _ = make_loss(pixels=False, dropout=0.0, deactivate_vmap=False)
    td_in = batch().select("state", "action")
    target = loss.target_qvalue_network_params
    before = loss._vmap_qnetworkN0(td_in, target)["state_action_value"]
    with torch.no_grad():  # what SoftUpdate and the optimiser do: in place
        target.apply(lambda t: t.mul_(0.5))
    after = loss._vmap_qnetworkN0(td_in, target)["state_action_value"]
    assert not torch.allclose(before, after)
    expected = reference._vmap_qnetworkN0(td_in, target)["state_action_value"]
    torch.testing.assert_close(after, expected)
    assert loss.__dict__.get("_cache_critic_leaves")
    loss.to(torch.float64)  # replaces the leaves: the cache must go
    assert not loss.__dict__.get("_cache_critic_leaves")
    out = loss._vmap_qnetworkN0(td_in.double(), loss.target_qvalue_network_params)
    assert out["state_action_value"].dtype == torch.float64


def test_make_update_step_takes_one_step_of_everything():
    loss, _ = make_loss(pixels=True)
    updater = SoftUpdate(loss, tau=0.005)
    critic = torch.optim.Adam(loss.qvalue_network_params.values(True, True), lr=1e-3)
    actor = torch.optim.Adam(loss.actor_network_params.values(True, True), lr=1e-3)
    alpha = torch.optim.Adam([loss.log_alpha], lr=1e-3)
    step = make_update_step(loss, [critic, actor, alpha], updater)
    online0 = loss.qvalue_network_params.clone()
    target0 = loss.target_qvalue_network_params.clone()
    actor0 = loss.actor_network_params.clone()
    log_alpha0 = loss.log_alpha.detach().clone()
    out = step(batch())
    assert set(out.keys()) == set(loss.out_keys)
    assert all(not v.requires_grad for v in out.values())
    assert not (loss.qvalue_network_params == online0).all()
    assert not (loss.actor_network_params == actor0).all()
    assert loss.log_alpha.detach() != log_alpha0
    # the soft update ran after the optimisers: target = (1 - tau) target + tau online
    expected = target0.apply(
        lambda t, o: 0.995 * t + 0.005 * o, loss.qvalue_network_params.detach()
    )
    for key, value in expected.items(True, True):
        torch.testing.assert_close(loss.target_qvalue_network_params.get(key), value)
    # gradients are cleared at the start of the next step, not accumulated
    critic_grads = [p.grad.clone() for p in loss.qvalue_network_params.values(True, True)]
    step(batch(seed=1))
    fresh = [p.grad for p in loss.qvalue_network_params.values(True, True)]
    assert all(not torch.equal(a, b) for a, b in zip(critic_grads, fresh))


@pytest.mark.parametrize("direct", [True, False])
def test_fused_soft_update_equals_torchrl_soft_update_for_every_head(direct):
    """After N steps, every head's targets (idle heads included) are TorchRL's SoftUpdate's."""
    loss, _ = make_loss(pixels=False, num_milestones=3)
    twin, _ = make_loss(pixels=False, num_milestones=3)
    twin.load_state_dict(loss.state_dict())
    reference = SoftUpdate(twin, tau=0.005)
    if direct:
        fused = FusedSoftUpdate(loss, tau=0.005)
        fused_step = fused.step
    else:  # make_update_step replaces a plain SoftUpdate's step (no optimiser, no batch)
        fused = SoftUpdate(loss, tau=0.005)
        update = make_update_step(loss, [], fused)
        loss.forward = lambda td: twin_out  # only the soft update is under test here
        twin_out = TensorDict(
            {k: torch.zeros((), requires_grad=True) for k in ("loss_actor", "loss_qvalue")}
            | {"loss_alpha": torch.zeros((), requires_grad=True)},
            [],
        )

        def fused_step():
            update(batch())

    gen = torch.Generator().manual_seed(0)
    for _ in range(5):
        with torch.no_grad():  # move the online critics of all heads (as K updates would)
            for a, b in zip(
                loss.qvalue_network_params.values(True, True),
                twin.qvalue_network_params.values(True, True),
            ):
                noise = torch.randn(a.shape, generator=gen)
                a.add_(noise)
                b.add_(noise)
        fused_step()
        reference.step()
    target = loss.target_qvalue_network_params
    expected = twin.target_qvalue_network_params
    online = loss.qvalue_network_params
    for z in range(3):  # each head's targets moved, and moved as TorchRL's did
        for t, e, o in zip(
            head_params(target, z), head_params(expected, z), head_params(online, z)
        ):
            torch.testing.assert_close(t, e, rtol=0, atol=1e-6)
            assert not torch.allclose(t, o)


def test_fused_soft_update_cache_follows_to():
    loss, _ = make_loss(pixels=False)
    updater = FusedSoftUpdate(loss, tau=0.5)
    updater.step()
    assert loss.__dict__.get("_cache_soft_update_pairs")
    loss.to(torch.float64)  # replaces the leaves: the cached lists must go
    assert not loss.__dict__.get("_cache_soft_update_pairs")
    with torch.no_grad():
        loss.qvalue_network_params.apply(lambda t: t.fill_(1.0))
        loss.target_qvalue_network_params.apply(lambda t: t.zero_())
    updater.step()
    for t in loss.target_qvalue_network_params.values(True, True):
        assert t.dtype == torch.float64
        torch.testing.assert_close(t, torch.full_like(t, 0.5))


@pytest.mark.parametrize("pixels", [True, False])
def test_single_milestone_fast_paths_equal_routing_and_to_module(pixels):
    """The one-milestone shortcuts (heads pinned once per batch, scalar temperature index,
    critic leaves of one head, no actor to_module) give SACLoss's routed results exactly."""
    fast, _ = make_loss(pixels, num_milestones=3)
    slow, _ = make_loss(pixels, num_milestones=3)
    slow.load_state_dict(fast.state_dict())
    slow._single_batch_milestone = lambda td: None  # route every call, per-row alpha
    slow._actor_params_context = lambda: slow.actor_network_params.to_module(
        slow.actor_network, preserve_module_state=False
    )
    with torch.no_grad():
        fast.log_alpha.copy_(torch.tensor([0.1, -0.3, 0.2]))
        slow.log_alpha.copy_(fast.log_alpha)
    td = batch(3)
    td["milestone"] = torch.full((B,), 2)
    assert fast._single_batch_milestone(td) == 2
    # (the temperature's loss sums in another order: equal up to rounding)
    assert_same_losses_and_grads(fast, slow, td, seed=3)
    assert fast.log_alpha.grad[[0, 1]].eq(0).all() and fast.log_alpha.grad[2] != 0
    # the pins are released after the call
    assert all(m.milestone_hint is None for m in fast._milestone_mlps())


def test_single_batch_milestone_only_for_one_valid_milestone():
    loss, _ = make_loss(pixels=False, num_milestones=3)
    td = batch(3)
    td["milestone"] = torch.tensor([0, 1] * (B // 2))
    assert loss._single_batch_milestone(td) is None
    td["milestone"] = torch.full((B,), 3)  # out of range: routing raises its own error
    assert loss._single_batch_milestone(td) is None
    with pytest.raises(IndexError):
        loss(td)
    one, _ = make_loss(pixels=False)
    assert one._single_batch_milestone(batch()) is None  # no heads, one temperature


def test_actor_to_module_used_when_the_module_does_not_hold_the_leaves():
    loss, _ = make_loss(pixels=False)
    assert isinstance(loss._actor_params_context(), contextlib.nullcontext)
    # a module whose slot holds another tensor than actor_network_params' leaf
    store, name, leaf = loss.__dict__["_cache_actor_slots"][0]
    store[name] = torch.nn.Parameter(leaf.detach().clone())
    assert not isinstance(loss._actor_params_context(), contextlib.nullcontext)
    store[name] = leaf
