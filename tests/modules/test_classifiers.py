"""Tests of the K batched success classifiers (avail_torchrl.modules.classifiers)."""

import pytest
import torch
from tensordict import TensorDict

from avail_torchrl.modules.classifiers import SuccessClassifierNet, SuccessClassifiers
from avail_torchrl.modules.encoders import stack_cameras

from toy_envs import toy_transitions

K = 3
SMALL = dict(image_size=16, state_dim=4, num_cells=(32, 32, 32))


def observations(n=7, seed=0, k=K):
    td = toy_transitions(n, num_milestones=k, seed=seed)
    obs = td["next"].select("cam0", "cam1", "state")
    obs["milestone"] = td["milestone"]
    return obs


def independent_nets(k=K, **kwargs):
    torch.manual_seed(1)
    return [SuccessClassifierNet(6, 16, 4, num_cells=(32, 32, 32), **kwargs) for _ in range(k)]


def load_nets(clf, nets):
    """Copy K separately built networks into the stacked classifier."""
    clf.params.data.copy_(TensorDict.from_modules(*nets).data)
    return clf


def test_batched_equals_k_separate_classifiers():
    nets = [net.eval() for net in independent_nets()]
    clf = load_nets(SuccessClassifiers(K, **SMALL), nets).eval()
    obs = observations(9)
    pixels = stack_cameras([obs["cam0"], obs["cam1"]])
    expected = torch.stack([net(pixels, obs["state"]).squeeze(-1) for net in nets], -1)
    torch.testing.assert_close(clf.logits(obs), expected)
    # Each row's own milestone, several milestones in the batch (grouped path).
    m = torch.tensor([0, 1, 2, 2, 0, 1, 1, 1, 0])
    own = clf.logit(obs, m)
    torch.testing.assert_close(own, expected.gather(-1, m.unsqueeze(-1)).squeeze(-1))
    # One milestone for all rows (single-classifier path) and an int milestone.
    torch.testing.assert_close(clf.logit(obs, torch.full((9,), 2)), expected[:, 2])
    torch.testing.assert_close(clf.logit(obs, 1), expected[:, 1])
    # Milestone read from the tensordict by default.
    torch.testing.assert_close(
        clf.logit(obs), expected.gather(-1, obs["milestone"].unsqueeze(-1)).squeeze(-1)
    )


def test_batch_dims_are_kept():
    clf = SuccessClassifiers(K, **SMALL).eval()
    obs = observations(6).reshape(2, 3)
    assert clf.logits(obs).shape == (2, 3, K)
    flat = clf.logit(obs.reshape(-1))
    torch.testing.assert_close(clf.logit(obs), flat.reshape(2, 3))


def test_gradient_of_a_row_reaches_only_its_classifier():
    clf = SuccessClassifiers(K, **SMALL)
    obs = observations(6)
    m = torch.tensor([0, 2, 2, 0, 2, 0])
    clf.logit(obs, m).sum().backward()
    for key, grad in clf.params.grad.items(True, True):
        norms = grad.flatten(1).norm(dim=1)
        assert norms[0] > 0 and norms[2] > 0, key
        assert norms[1] == 0, key


def test_single_milestone_without_key():
    clf = SuccessClassifiers(1, **SMALL).eval()
    obs = observations(5).exclude("milestone")
    out = clf.logit(obs)
    assert out.shape == (5,)
    torch.testing.assert_close(out, clf.logits(obs)[:, 0])
    with pytest.raises(KeyError):
        SuccessClassifiers(K, **SMALL).logit(obs)


def test_out_of_range_milestone_raises():
    clf = SuccessClassifiers(K, **SMALL)
    with pytest.raises(IndexError):
        clf.logit(observations(3), torch.tensor([0, 1, 3]))


def test_dropout_follows_mode_and_deterministic_flag():
    clf = SuccessClassifiers(K, **SMALL)
    obs = observations(8)
    assert clf.training
    a, b = clf.logit(obs), clf.logit(obs)
    assert not torch.allclose(a, b), "dropout (0.5) is on in train mode"
    c, d = clf.logit(obs, deterministic=True), clf.logit(obs, deterministic=True)
    torch.testing.assert_close(c, d)
    assert clf.training, "deterministic calls leave the module's mode alone"
    torch.testing.assert_close(clf.eval().logit(obs), c)


def test_paper_architecture_defaults():
    clf = SuccessClassifiers(2, image_size=84, state_dim=29)
    p = clf.params
    # Conv(3, 3, 32, 2) + 3 x Conv(3, 3, 32, 1) on 6 stacked channels.
    convs = [p["encoder", "convnet", str(i), "weight"] for i in (0, 2, 4, 6)]
    assert [tuple(w.shape) for w in convs] == [(2, 32, 6, 3, 3)] + [(2, 32, 32, 3, 3)] * 3
    # Flat 35 x 35 x 32 maps + state -> 3 x FC(512) -> FC(1), Dropout(0.5).
    fcs = [p["head", str(i), "weight"] for i in (0, 3, 6, 9)]
    shapes = [(2, 512, 35 * 35 * 32 + 29), (2, 512, 512), (2, 512, 512), (2, 1, 512)]
    assert [tuple(w.shape) for w in fcs] == shapes
    drops = [m for m in clf._skeleton_train.modules() if isinstance(m, torch.nn.Dropout)]
    assert [m.p for m in drops] == [0.5] * 3
    # Independent initialisations.
    assert not torch.equal(convs[0][0], convs[0][1])
    # Only the stacked parameters are registered.
    names = [n for n, _ in clf.named_parameters()]
    assert names and all(n.startswith("params.") for n in names)


def test_state_only_and_pixels_only_configurations():
    obs = observations(5)
    state_only = SuccessClassifiers(K, cameras=(), state_dim=4, num_cells=(16,))
    assert state_only.in_keys == ["state"]
    assert state_only.logit(obs.select("state", "milestone")).shape == (5,)
    pixels_only = SuccessClassifiers(K, image_size=16, state_key=None, feature_dim=50)
    assert pixels_only.in_keys == ["cam0", "cam1"]
    assert pixels_only.logits(obs.exclude("state")).shape == (5, K)
    with pytest.raises(ValueError):
        SuccessClassifiers(K, cameras=(), state_key=None)


def test_state_dict_roundtrip_and_deepcopy():
    import copy

    a = SuccessClassifiers(K, **SMALL).eval()
    b = SuccessClassifiers(K, **SMALL).eval()
    obs = observations(4)
    assert not torch.allclose(a.logits(obs), b.logits(obs))
    b.load_state_dict(a.state_dict())
    torch.testing.assert_close(a.logits(obs), b.logits(obs))
    torch.testing.assert_close(copy.deepcopy(a).logits(obs), a.logits(obs))


def test_from_milestone_set(tmp_path):
    from avail_torchrl.milestones.format import (
        Milestone,
        MilestoneGraph,
        load_milestone_set,
        write_milestone_set,
    )

    graph = MilestoneGraph((Milestone("a", "b"), Milestone("b", "a")))
    td = toy_transitions(4)["next"]
    examples = {
        name: {"cam0": td["cam0"].numpy(), "cam1": td["cam1"].numpy(), "state": td["state"]}
        for name in graph.names
    }
    ms = load_milestone_set(write_milestone_set(tmp_path / "set", graph, examples))
    clf = SuccessClassifiers.from_milestone_set(ms, feature_dim=50, num_cells=(16,))
    assert clf.num_milestones == 2 and clf.cameras == ("cam0", "cam1") and clf.state_dim == 4
    assert clf.logit(ms.examples).shape == (8,)
    state_only = SuccessClassifiers.from_milestone_set(ms, use_pixels=False, num_cells=(16,))
    assert state_only.in_keys == ["state"]


def test_state_indices_hide_the_other_entries():
    """With ``state_indices`` the classifiers read those entries only (e.g. not velocities)."""
    obs = observations(6).select("state", "milestone")
    clf = SuccessClassifiers(K, cameras=(), state_dim=4, state_indices=[0, 2], num_cells=(16,))
    assert clf.state_dim == 2
    clf.eval()
    moved = obs.clone()
    moved["state"][:, [1, 3]] += 5.0  # change the entries left out
    torch.testing.assert_close(clf.logits(obs), clf.logits(moved))
    moved["state"][:, 0] += 5.0
    assert not torch.allclose(clf.logits(obs), clf.logits(moved))
    for bad in ([4], [0, 0], []):
        with pytest.raises(ValueError, match="state_indices"):
            SuccessClassifiers(K, cameras=(), state_dim=4, state_indices=bad)
