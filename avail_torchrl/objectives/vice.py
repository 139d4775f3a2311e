"""Multi-task VICE: the success-classifier loss of AVAIL.

VICE (Fu et al. 2018, "Variational Inverse Control with Events") learns a reward as a
binary classifier of "success": user-provided goal examples are the positives, the
agent's own experience the negatives. AVAIL (paper, section "Visual Multi-Task Policy and
Reward Learning from User Milestones", Algorithm 1) trains one such classifier per
milestone z, with z's milestone examples D_z as positives and samples of z's own replay
buffer B_z as negatives.

:class:`VICELoss` takes a batch of *negative* transitions (as sampled from the milestone
buffers: root ``milestone`` = the buffer / the acting policy, observation at
``("next", <obs>)``, whose reward the classifier will give) and draws, row by row, a
positive example of the same milestone, so every classifier sees a 1:1 balanced batch
whatever mix of milestones the negatives hold. Then, following the appendix:

* random-shift augmentation of the positive images (DrQ: replicate-pad 4, random crop;
  appendix, insertion and hook tasks: "a random crop on the provided milestone images"),
  with :func:`avail_torchrl.transforms.random_shift.random_shift`;
* Gaussian noise N(0, 0.02) on the positive states (0.02 read as the standard deviation);
* **deviation** (``augment_negatives=True``, the default): the negatives get the same
  random shift and state noise. Augmenting one class only hands the classifier a
  shortcut: on ValvePickup-v0 at 32 x 32, classifiers trained with shifted positives only
  gave the reach examples a mean logit of +2.4 when shifted and -1.1 unshifted (2% above
  0) -- they had learnt to detect the replicate-padded borders, not the milestone.
  ``augment_negatives=False`` is the literal reading of the appendix;
* label smoothing 0.1 ("Label Smoothing alpha 0.1"): targets ``y (1 - a) + a / 2``, i.e.
  0.95 and 0.05 -- the standard two-class smoothing of Szegedy et al. 2016 (what
  ``torch.nn.CrossEntropyLoss(label_smoothing=a)`` does for two classes);
* mixup of inputs and targets ("Mixup Augmentation alpha 10"). Our reading: alpha is
  the Beta parameter of mixup (Zhang et al. 2018), ``lambda ~ Beta(alpha, alpha)`` drawn
  per example as in the reference VICE code (softlearning / reward-learning-rl), mixing
  each row with a random partner *of the same milestone* (a classifier never sees another
  classifier's data). With alpha = 10, lambda has mean 0.5 and standard deviation 0.11:
  nearly every training input is a near-even blend of two rows and its target the same
  blend of their targets. This is a strong regulariser: the classifier is trained to be
  linear between examples and its logits on un-mixed inputs stay moderate, which keeps
  ``log p`` rewards smooth. ``mixup_alpha=0`` turns mixup off;
* binary cross-entropy on logits, averaged over all rows.

The loss returns ``loss_classifier`` and detached metrics computed on the un-mixed
(augmented) positives and negatives without dropout: ``accuracy_positive``,
``accuracy_negative``, ``accuracy`` (their mean, the balanced accuracy),
``logit_positive``, ``logit_negative`` (mean logits) and ``mean_logit``.

Training schedule (appendix table "Shared Classifier Hyperparameters"): Adam, learning
rate 3e-4 (:meth:`VICELoss.make_optimizer`), one classifier step per iteration. The
classifier batch size 256 (appendix "Shared RL Hyperparameters") is read as the number of
negatives per classifier step, with as many positives, as in the reference VICE code,
which samples ``classifier_batch_size`` of each (:data:`BATCH_SIZE`). Because the K
classifiers share stacked parameters, train every milestone that has data at every step
(pass negatives from all non-empty buffers B_z): a classifier left out of a step after
being trained is still moved by Adam's momentum.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import dispatch
from tensordict.utils import NestedKey
from torchrl.objectives.common import LossModule

from avail_torchrl.modules.classifiers import PIXELS, STATE, SuccessClassifiers
from avail_torchrl.transforms.random_shift import random_shift

__all__ = [
    "BATCH_SIZE",
    "LEARNING_RATE",
    "STEPS_PER_ITERATION",
    "VICELoss",
    "label_smoothing",
    "mixup",
]

#: Appendix "Shared Classifier Hyperparameters".
LEARNING_RATE = 3e-4
STEPS_PER_ITERATION = 1
MIXUP_ALPHA = 10.0
LABEL_SMOOTHING = 0.1
#: Appendix "Shared RL Hyperparameters": classifier batch size (negatives per step; as many
#: positives are drawn).
BATCH_SIZE = 256
#: DrQ replicate-padding for 84 x 84 images; appendix "a random crop" on milestone images.
SHIFT_PAD = 4
#: Appendix (insertion / hook tasks): N(0, 0.02) noise on the milestone states.
STATE_NOISE_STD = 0.02


def label_smoothing(labels: torch.Tensor, alpha: float) -> torch.Tensor:
    """Two-class label smoothing: ``labels * (1 - alpha) + alpha / 2``.

    Example:
        >>> label_smoothing(torch.tensor([0.0, 1.0]), 0.1)
        tensor([0.0500, 0.9500])
    """
    return labels * (1.0 - alpha) + 0.5 * alpha


def _same_group_partner(groups: torch.Tensor, generator: torch.Generator | None = None):
    """A random partner index for every row, drawn among the rows of the same group."""
    n = groups.numel()
    # Sorting by (group + uniform noise) lists each group's rows contiguously in random
    # order; two independent sorts put group blocks at the same positions, so pairing
    # position-wise pairs rows of one group.
    g = groups.to(torch.float64)
    u1 = torch.rand(n, generator=generator, dtype=torch.float64, device=groups.device)
    u2 = torch.rand(n, generator=generator, dtype=torch.float64, device=groups.device)
    first, second = torch.argsort(g + u1 * 0.5), torch.argsort(g + u2 * 0.5)
    partner = torch.empty_like(first)
    partner[first] = second
    return partner


def mixup(
    inputs: TensorDictBase,
    labels: torch.Tensor,
    alpha: float,
    groups: torch.Tensor | None = None,
    *,
    generator: torch.Generator | None = None,
) -> tuple[TensorDictBase, torch.Tensor, torch.Tensor]:
    """Mixup (Zhang et al. 2018) of a batch of network inputs and their targets.

    Every row i is blended with a random partner j of the same group:
    ``x_i <- lam_i x_i + (1 - lam_i) x_j`` and ``y_i <- lam_i y_i + (1 - lam_i) y_j`` with
    ``lam_i ~ Beta(alpha, alpha)`` per row. ``uint8`` pixels are scaled to [0, 1] floats.

    Args:
        inputs: tensordict of batch shape ``(N,)`` (e.g. ``pixels``, ``state``).
        labels: float targets ``(N,)``.
        alpha: Beta parameter (> 0).
        groups: group of each row (e.g. milestone); ``None``: one group.
        generator: optional RNG.

    Returns:
        the mixed inputs, the mixed labels and the ``lam`` of each row.

    Example:
        >>> x = TensorDict(state=torch.tensor([[0.0], [1.0]]), batch_size=[2])
        >>> _, y, lam = mixup(x, torch.tensor([0.0, 1.0]), alpha=10.0)
        >>> y.shape, lam.shape
        (torch.Size([2]), torch.Size([2]))
    """
    n = labels.shape[0]
    if groups is None:
        groups = torch.zeros(n, dtype=torch.long, device=labels.device)
    a = torch.full((n,), float(alpha), dtype=torch.float64)
    # Beta sampling has no generator argument: draw it from two Gamma variates.
    if generator is None:
        lam = torch.distributions.Beta(a, a).sample()
    else:
        ga = torch._standard_gamma(a, generator=generator)
        gb = torch._standard_gamma(a, generator=generator)
        lam = ga / (ga + gb)
    lam = lam.to(device=labels.device, dtype=torch.float32)
    partner = _same_group_partner(groups, generator)

    def blend(x: torch.Tensor) -> torch.Tensor:
        if x.dtype == torch.uint8:
            x = x.float().div_(255.0)
        w = lam.reshape(n, *([1] * (x.ndim - 1)))
        return w * x + (1.0 - w) * x[partner]

    mixed = inputs.apply(blend)
    return mixed, lam * labels + (1.0 - lam) * labels[partner], lam


class VICELoss(LossModule):
    """Multi-task VICE loss for K success classifiers (see the module docstring).

    Args:
        classifiers: the K classifiers (:class:`SuccessClassifiers`).
        examples: the positives: a tensordict ``(N,)`` of milestone examples with the
            classifiers' observation keys and an int64 milestone index
            (``MilestoneSet.examples``), or a
            :class:`~avail_torchrl.milestones.format.MilestoneSet` (its ``.examples``).

    Keyword Args:
        mixup_alpha: Beta parameter of mixup (paper: 10); 0 disables mixup.
        label_smoothing: two-class label smoothing (paper: 0.1).
        shift_pad: random-shift padding of positive images (DrQ: 4); 0 disables it.
        state_noise_std: std of the Gaussian noise on positive states (paper: 0.02).
        augment_negatives: apply the same random shift and state noise to the negatives
            (default ``True``, a deviation from the appendix, see the module docstring).
        compute_metrics: compute the accuracy / logit metrics (one extra forward without
            gradients when mixup is on).
        generator: optional RNG for positives, augmentations and mixup.

    Example:
        >>> clf = SuccessClassifiers(2, cameras=(), state_key="state", state_dim=3)
        >>> examples = TensorDict(
        ...     state=torch.randn(10, 3), milestone=torch.arange(10) % 2, batch_size=[10]
        ... )
        >>> loss = VICELoss(clf, examples)
        >>> negatives = TensorDict(
        ...     {"milestone": torch.tensor([0, 1, 1]), ("next", "state"): torch.randn(3, 3)},
        ...     batch_size=[3],
        ... )
        >>> out = loss(negatives)
        >>> out["loss_classifier"].backward()
    """

    @dataclass
    class _AcceptedKeys:
        """Tensordict keys read by the loss (observation keys belong to the classifiers).

        Attributes:
            milestone: root key of a negative's milestone (the buffer it came from / the
                acting policy). Defaults to ``"milestone"``; may be absent when K=1.
            next: sub-tensordict of a negative holding the observation whose reward the
                classifier gives. Defaults to ``"next"``.
            example_milestone: milestone index of a positive example. Defaults to
                ``"milestone"``.
        """

        milestone: NestedKey = "milestone"
        next: NestedKey = "next"
        example_milestone: NestedKey = "milestone"

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    _METRIC_KEYS = (
        "accuracy",
        "accuracy_positive",
        "accuracy_negative",
        "logit_positive",
        "logit_negative",
        "mean_logit",
    )

    def __init__(
        self,
        classifiers: SuccessClassifiers,
        examples,
        *,
        mixup_alpha: float = MIXUP_ALPHA,
        label_smoothing: float = LABEL_SMOOTHING,
        shift_pad: int = SHIFT_PAD,
        state_noise_std: float = STATE_NOISE_STD,
        augment_negatives: bool = True,
        compute_metrics: bool = True,
        generator: torch.Generator | None = None,
    ) -> None:
        super().__init__()
        self.classifiers = classifiers
        self.mixup_alpha = float(mixup_alpha)
        self.label_smoothing = float(label_smoothing)
        self.shift_pad = int(shift_pad)
        self.state_noise_std = float(state_noise_std)
        self.augment_negatives = augment_negatives
        self.compute_metrics = compute_metrics
        self.generator = generator
        self.set_examples(examples)

    # -- positives -----------------------------------------------------------------------
    def set_examples(self, examples) -> None:
        """Replace the positive examples (a tensordict or a ``MilestoneSet``)."""
        if hasattr(examples, "examples") and not isinstance(examples, TensorDictBase):
            examples = examples.examples
        k = self.classifiers.num_milestones
        key = self.tensor_keys.example_milestone
        obs = examples.select(*self.classifiers.in_keys).reshape(-1)
        m = examples.get(key, None)
        if m is None:
            if k != 1:
                raise KeyError(f"examples need a {key!r} entry with {k} classifiers")
            m = torch.zeros(obs.batch_size, dtype=torch.long)
        m = m.reshape(-1).long()
        if m.numel() and (int(m.min()) < 0 or int(m.max()) >= k):
            raise IndexError(f"example milestones must lie in [0, {k})")
        order = torch.argsort(m, stable=True)
        self._examples = obs[order]
        self._example_counts = torch.bincount(m, minlength=k)
        self._example_starts = torch.cumsum(self._example_counts, 0) - self._example_counts

    def sample_positives(self, milestone: torch.Tensor) -> TensorDictBase:
        """One random example of milestone ``milestone[i]`` for every row i (with
        replacement)."""
        m = milestone.reshape(-1).cpu()
        counts = self._example_counts[m]
        if (counts == 0).any():
            missing = sorted(set(m[counts == 0].tolist()))
            raise ValueError(f"no milestone examples for milestone(s) {missing}")
        u = torch.rand(m.shape, generator=self.generator)
        idx = self._example_starts[m] + (u * counts).long().clamp_max(counts - 1)
        return self._examples[idx]

    # -- pieces (overridable) ------------------------------------------------------------
    def negatives_milestone(self, negatives: TensorDictBase) -> torch.Tensor:
        m = negatives.get(self.tensor_keys.milestone, None)
        if m is None:
            if self.classifiers.num_milestones != 1:
                raise KeyError(f"negatives need a {self.tensor_keys.milestone!r} entry")
            return torch.zeros(negatives.numel(), dtype=torch.long)
        return m.reshape(-1).long()

    def augment(self, inputs: TensorDictBase) -> TensorDictBase:
        """Random shift of the images and Gaussian noise on the states (in place)."""
        pixels = inputs.get(PIXELS, None)
        if pixels is not None and self.shift_pad > 0:
            inputs.set(PIXELS, random_shift(pixels, self.shift_pad, generator=self.generator))
        state = inputs.get(STATE, None)
        if state is not None and self.state_noise_std > 0:
            noise = torch.randn(state.shape, generator=self.generator).to(state.device)
            inputs.set(STATE, state + self.state_noise_std * noise)
        return inputs

    def make_batch(
        self, negatives: TensorDictBase
    ) -> tuple[TensorDictBase, torch.Tensor, torch.Tensor]:
        """Balanced classifier batch: ``(inputs (2N,), labels (2N,), milestone (2N,))``,
        positives first."""
        clf = self.classifiers
        m = self.negatives_milestone(negatives)
        neg_obs = negatives.get(self.tensor_keys.next).select(*clf.in_keys).reshape(-1)
        neg = clf.inputs(neg_obs)
        if self.augment_negatives:
            neg = self.augment(neg)
        pos = self.augment(clf.inputs(self.sample_positives(m)))
        inputs = torch.cat([pos, neg.to(pos.device)], 0)
        n = m.numel()
        labels = torch.cat([torch.ones(n), torch.zeros(n)]).to(clf.device)
        milestone = torch.cat([m, m]).to(clf.device)
        return inputs, labels, milestone

    def classifier_loss(self, logits: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
        return F.binary_cross_entropy_with_logits(logits, targets)

    @torch.no_grad()
    def metrics(self, logits: torch.Tensor, n_pos: int) -> dict[str, torch.Tensor]:
        pos, neg = logits[:n_pos], logits[n_pos:]
        acc_pos = (pos > 0).float().mean()
        acc_neg = (neg <= 0).float().mean()
        return {
            "accuracy": 0.5 * (acc_pos + acc_neg),
            "accuracy_positive": acc_pos,
            "accuracy_negative": acc_neg,
            "logit_positive": pos.mean(),
            "logit_negative": neg.mean(),
            "mean_logit": logits.mean(),
        }

    # -- LossModule ----------------------------------------------------------------------
    def _forward_value_estimator_keys(self, **kwargs) -> None:
        """No value estimator: a classifier loss has no value keys to forward (LossModule hook)."""

    @property
    def in_keys(self) -> list[NestedKey]:
        nxt = self.tensor_keys.next
        nxt = nxt if isinstance(nxt, tuple) else (nxt,)
        keys = [(*nxt, *(k if isinstance(k, tuple) else (k,))) for k in self.classifiers.in_keys]
        return [self.tensor_keys.milestone, *keys]

    @property
    def out_keys(self) -> list[str]:
        return ["loss_classifier", *(self._METRIC_KEYS if self.compute_metrics else ())]

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Loss of one classifier step on a batch of negative transitions.

        Args:
            tensordict: negatives ``(...)`` with root ``milestone`` (optional when K=1)
                and the observation under ``"next"``.

        Returns:
            a tensordict with ``loss_classifier`` and detached metrics.
        """
        inputs, labels, milestone = self.make_batch(tensordict)
        n_pos = labels.shape[0] // 2
        targets = label_smoothing(labels, self.label_smoothing)
        if self.mixup_alpha > 0:
            train_inputs, targets, _ = mixup(
                inputs, targets, self.mixup_alpha, milestone, generator=self.generator
            )
        else:
            train_inputs = inputs
        logits = self.classifiers.forward_inputs(train_inputs, milestone)
        out = {"loss_classifier": self.classifier_loss(logits, targets)}
        if self.compute_metrics:
            with torch.no_grad():
                clean = self.classifiers.forward_inputs(inputs, milestone, deterministic=True)
            out.update(self.metrics(clean, n_pos))
        return TensorDict(out, batch_size=[])

    def make_optimizer(self, lr: float = LEARNING_RATE, **kwargs) -> torch.optim.Optimizer:
        """Adam over the classifiers' parameters (paper: lr 3e-4)."""
        return torch.optim.Adam(self.classifiers.parameters(), lr=lr, **kwargs)
