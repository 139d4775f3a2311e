"""Tests of the multi-task VICE loss (avail_torchrl.objectives.vice)."""

import pytest
import torch
from tensordict import TensorDict

from avail_torchrl.modules.classifiers import SuccessClassifiers
from avail_torchrl.objectives.vice import (
    LEARNING_RATE,
    VICELoss,
    label_smoothing,
    mixup,
)

from toy_envs import ToyPixelEnv

K = 3


def state_classifiers(k=K, **kwargs):
    kwargs.setdefault("num_cells", (32, 32))
    return SuccessClassifiers(k, cameras=(), state_key="state", state_dim=2, **kwargs)


def milestone_examples(n_per=20, k=K):
    """State examples whose first coordinate encodes the milestone: state[0] = 10 * z."""
    m = torch.arange(k).repeat_interleave(n_per)
    state = torch.stack([10.0 * m, torch.zeros(k * n_per)], -1)
    return TensorDict(state=state, milestone=m, batch_size=[k * n_per])


def negatives(m, state=None):
    m = torch.as_tensor(m)
    if state is None:
        state = torch.full((m.numel(), 2), -1.0)
    return TensorDict({"milestone": m, ("next", "state"): state}, batch_size=m.shape)


def test_balanced_batch_with_positives_of_each_rows_milestone():
    loss = VICELoss(state_classifiers(), milestone_examples(), state_noise_std=0.0)
    m = torch.tensor([2, 0, 0, 1, 2, 2])
    inputs, labels, milestone = loss.make_batch(negatives(m))
    assert labels.tolist() == [1.0] * 6 + [0.0] * 6
    assert milestone.tolist() == m.tolist() * 2
    # Positives come from the examples of the negatives' own milestones.
    torch.testing.assert_close(inputs["state"][:6, 0], 10.0 * m.float())
    torch.testing.assert_close(inputs["state"][6:], torch.full((6, 2), -1.0))


@pytest.mark.parametrize("augment_negatives", [True, False])
def test_augmentations(augment_negatives):
    """Positives are always shifted / noised; negatives too by default (no shortcut)."""
    loss = VICELoss(
        state_classifiers(),
        milestone_examples(200),
        state_noise_std=0.02,
        augment_negatives=augment_negatives,
    )
    m = torch.zeros(2000, dtype=torch.long)
    inputs, _, _ = loss.make_batch(negatives(m))
    noise = inputs["state"][:2000, 1]
    assert abs(noise.std().item() - 0.02) < 0.003
    neg_noise = inputs["state"][2000:] + 1.0
    if augment_negatives:
        assert abs(neg_noise.std().item() - 0.02) < 0.003
    else:
        torch.testing.assert_close(neg_noise, torch.zeros(2000, 2))

    # Images: random shift (replicate pad 4 + crop).
    env = ToyPixelEnv(image_size=16, state_dim=4, batch_size=(64,))
    obs = env.reset()
    examples = obs.select("cam0", "cam1").set("milestone", torch.zeros(64, dtype=torch.long))
    clf = SuccessClassifiers(1, image_size=16, state_key=None, feature_dim=8, num_cells=(8,))
    loss = VICELoss(clf, examples, shift_pad=4, augment_negatives=augment_negatives)
    neg = TensorDict({"next": obs.select("cam0", "cam1")}, batch_size=[64])
    inputs, _, _ = loss.make_batch(neg)
    pos = inputs["pixels"][:64]
    assert pos.dtype == torch.uint8 and pos.shape == (64, 6, 16, 16)
    originals = clf.inputs(examples)["pixels"]
    # A shifted example is not (in general) any original example.
    unchanged = [(pos[i] == originals).flatten(1).all(1).any().item() for i in range(64)]
    assert sum(unchanged) < 32
    neg_in, neg_orig = inputs["pixels"][64:], clf.inputs(neg["next"])["pixels"]
    same = (neg_in == neg_orig).flatten(1).all(1)
    if augment_negatives:
        assert same.sum() < 32
    else:
        assert same.all()


def test_label_smoothing_values_and_targets():
    torch.testing.assert_close(
        label_smoothing(torch.tensor([1.0, 0.0]), 0.1), torch.tensor([0.95, 0.05])
    )

    seen = {}

    class Spy(VICELoss):
        def classifier_loss(self, logits, targets):
            seen["targets"] = targets
            return super().classifier_loss(logits, targets)

    loss = Spy(state_classifiers(), milestone_examples(), mixup_alpha=0.0, label_smoothing=0.1)
    loss(negatives(torch.tensor([0, 1, 2])))
    torch.testing.assert_close(seen["targets"], torch.tensor([0.95] * 3 + [0.05] * 3))


def test_label_smoothing_caps_the_logit():
    """With smoothing a, the optimal logit of a separable example is log((1-a/2)/(a/2))."""
    torch.manual_seed(0)
    clf = state_classifiers(1, dropout=0.0)
    examples = TensorDict(state=torch.ones(32, 2), batch_size=[32])
    loss = VICELoss(clf, examples, mixup_alpha=0.0, label_smoothing=0.1, state_noise_std=0.0)
    opt = torch.optim.Adam(clf.parameters(), lr=1e-2)
    neg = TensorDict({("next", "state"): -torch.ones(32, 2)}, batch_size=[32])
    for _ in range(300):
        out = loss(neg)
        opt.zero_grad()
        out["loss_classifier"].backward()
        opt.step()
    cap = torch.log(torch.tensor(0.95 / 0.05)).item()  # 2.944
    assert out["logit_positive"].item() == pytest.approx(cap, abs=0.1)
    assert out["logit_negative"].item() == pytest.approx(-cap, abs=0.1)
    # Without smoothing the logits keep growing past the cap.
    loss.label_smoothing = 0.0
    for _ in range(100):
        out = loss(neg)
        opt.zero_grad()
        out["loss_classifier"].backward()
        opt.step()
    assert out["logit_positive"].item() > cap + 1


def test_mixup_blends_inputs_and_labels_within_groups():
    g = torch.Generator().manual_seed(0)
    n = 4000
    groups = torch.randint(0, 3, (n,), generator=g)
    labels = torch.randint(0, 2, (n,), generator=g).float()
    # state = (label, group): the mixed state's first column must equal the mixed label and
    # the second column must stay the group (partners share the group).
    inputs = TensorDict(state=torch.stack([labels, groups.float()], -1), batch_size=[n])
    mixed, y, lam = mixup(inputs, labels, alpha=10.0, groups=groups, generator=g)
    torch.testing.assert_close(mixed["state"][:, 0], y)
    torch.testing.assert_close(mixed["state"][:, 1], groups.float())
    # Beta(10, 10): mean 0.5, std sqrt(1 / 84) = 0.109.
    assert lam.mean().item() == pytest.approx(0.5, abs=0.01)
    assert lam.std().item() == pytest.approx((1 / 84) ** 0.5, abs=0.01)
    # Labels really are blended (targets strictly between 0 and 1 for mixed pairs).
    assert ((y > 0.05) & (y < 0.95)).float().mean() > 0.4
    # uint8 images are scaled to [0, 1] before blending.
    pix = TensorDict(pixels=torch.full((4, 3, 2, 2), 255, dtype=torch.uint8), batch_size=[4])
    out, _, _ = mixup(pix, torch.ones(4), 10.0, generator=g)
    torch.testing.assert_close(out["pixels"], torch.ones(4, 3, 2, 2))


def test_mixup_in_the_loss_pairs_rows_of_one_milestone():
    seen = {}

    class Spy(VICELoss):
        def classifier_loss(self, logits, targets):
            seen["targets"] = targets
            return super().classifier_loss(logits, targets)

    clf = state_classifiers()
    loss = Spy(clf, milestone_examples(), mixup_alpha=10.0, label_smoothing=0.0)
    # Each row's input is checked through the classifier's forward: spy on it.
    calls = []
    original = clf.forward_inputs

    def spy_forward(inputs, milestone, **kw):
        calls.append((inputs, milestone))
        return original(inputs, milestone, **kw)

    clf.forward_inputs = spy_forward
    m = torch.tensor([0, 1, 2] * 20)
    loss(negatives(m, state=torch.stack([10.0 * m, torch.zeros(60)], -1) + 0.5))
    mixed_inputs, milestone = calls[0]
    # Positives are at 10 z, negatives at 10 z + 0.5: a mixed row stays within
    # [10 z, 10 z + 0.5] of its own milestone z.
    x = mixed_inputs["state"][:, 0]
    z = milestone.float()
    assert ((x >= 10 * z - 0.1) & (x <= 10 * z + 0.6)).all()
    t = seen["targets"]
    assert ((t > 0) & (t < 1)).float().mean() > 0.3  # blended labels


def test_loss_falls_and_accuracy_rises_on_separable_pixels():
    torch.manual_seed(0)
    env = ToyPixelEnv(image_size=16, state_dim=4, batch_size=(256,), seed=1)
    obs = env.reset()
    # Milestone z succeeds when the point is in quadrant z (of 2): x > 0.3 or y > 0.3.
    x, y = obs["state"][:, 0], obs["state"][:, 1]
    pos = [(x > 0.3), (y > 0.3)]
    examples = torch.cat(
        [
            obs[p].select("cam0", "cam1", "state").set("milestone", torch.full((int(p.sum()),), z))
            for z, p in enumerate(pos)
        ]
    )
    clf = SuccessClassifiers(2, image_size=16, state_dim=4, feature_dim=32, num_cells=(64, 64))
    loss = VICELoss(clf, examples, shift_pad=1)
    opt = loss.make_optimizer(lr=1e-3)
    neg_pool = [obs[~p] for p in pos]
    history = []
    for _ in range(60):
        idx = [torch.randint(0, len(pool), (32,)) for pool in neg_pool]
        batch = torch.cat(
            [
                TensorDict(
                    {
                        "next": pool[i].select("cam0", "cam1", "state"),
                        "milestone": torch.full((32,), z),
                    },
                    batch_size=[32],
                )
                for z, (pool, i) in enumerate(zip(neg_pool, idx))
            ]
        )
        out = loss(batch)
        opt.zero_grad()
        out["loss_classifier"].backward()
        opt.step()
        history.append(out.detach())
    first, last = torch.stack(history[:5]), torch.stack(history[-5:])
    assert last["loss_classifier"].mean() < first["loss_classifier"].mean() - 0.02
    assert first["accuracy"].mean() < 0.75
    assert last["accuracy"].mean() > 0.9
    assert last["logit_positive"].mean() > last["logit_negative"].mean()


def test_single_task_without_milestone_keys():
    clf = state_classifiers(1)
    examples = TensorDict(state=torch.ones(8, 2), batch_size=[8])
    loss = VICELoss(clf, examples)
    out = loss(TensorDict({("next", "state"): torch.zeros(5, 2)}, batch_size=[5]))
    out["loss_classifier"].backward()
    assert set(loss.out_keys) == set(out.keys())
    assert all(not v.requires_grad for k, v in out.items() if k != "loss_classifier")


def test_keys_errors_and_optimizer():
    loss = VICELoss(state_classifiers(), milestone_examples(k=2))  # no examples for z=2
    with pytest.raises(ValueError, match="milestone"):
        loss(negatives(torch.tensor([2])))
    with pytest.raises(KeyError):
        loss(TensorDict({("next", "state"): torch.zeros(2, 2)}, batch_size=[2]))
    loss.set_keys(milestone="task", next="nxt")
    td = TensorDict({"task": torch.tensor([0, 1]), ("nxt", "state"): torch.zeros(2, 2)}, [2])
    assert torch.isfinite(loss(td)["loss_classifier"])
    assert "task" in loss.in_keys and ("nxt", "state") in loss.in_keys
    opt = loss.make_optimizer()
    assert isinstance(opt, torch.optim.Adam) and opt.param_groups[0]["lr"] == LEARNING_RATE
