"""VICE rewards from K success classifiers, as a TorchRL transform.

AVAIL's reward for milestone z is its success classifier's output on the next
observation, ``R_z = log p_z(o | s)`` (paper, section "Visual Multi-Task Policy and Reward
Learning from User Milestones": "the classifier probability ... or a monotonic
transformation of it (e.g. log p)"). In a transition, root ``milestone`` is the milestone
whose policy chose the action (``docs/conventions.md``), so the transform reads it at the
root and the observation at ``("next", ...)``.

Where it runs:

* **in a** :class:`~torchrl.envs.TransformedEnv`: ``_step`` reads ``milestone`` from the
  step's input tensordict and writes ``("next", "reward")``; the reward spec is replaced by
  an unbounded float spec. Put it after the transform that writes ``milestone``
  (``TaskSwitch``) in a ``Compose``;
* **inside** :class:`~torchrl.envs.SerialEnv` / :class:`~torchrl.envs.ParallelEnv`: each
  worker holds its own transform. Workers of a ``ParallelEnv`` hold a *copy* of the
  classifiers, frozen when the env was built, so their rewards go stale as the classifiers
  train -- for learning, recompute rewards in the replay buffer (next point);
* **appended to a replay buffer** (``rb.append_transform(t.clone())``): ``forward`` sees
  whole transitions and rewrites ``("next", "reward")`` at sample time with the current
  classifiers. VICE rewards move as the classifiers train, so a reward stored at
  collection time is stale (reference VICE recomputes rewards at every critic update).
  A transform has one parent: append ``t.clone()`` of the env's instance, which shares the
  classifiers. ``append_transform`` calls ``eval()``: :meth:`VICEReward.train` does not
  pass the mode on to the classifiers (the VICE loss owns their mode), and rewards are
  always computed without dropout and without gradients;
* **offline** on a tensordict: a transition (with ``"next"``) is handled as in a buffer; a
  tensordict without ``"next"`` gets its reward at the root from its root observation.

With K=1 the milestone key is optional: a single-task user gets a plain VICE reward.

Reward types (``reward_type``): ``"log_p"`` (default, the paper's ``log p``, computed as
``logsigmoid(logit)`` for stability), ``"logit"`` (``log p - log(1 - p)``, the reference
VICE reward) or ``"p"``.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Composite, Unbounded
from torchrl.envs.transforms import Transform

from avail_torchrl.modules.classifiers import SuccessClassifiers

__all__ = ["REWARD_TYPES", "VICEReward", "classifier_reward"]

REWARD_TYPES = ("log_p", "logit", "p")


def classifier_reward(logit: torch.Tensor, reward_type: str = "log_p") -> torch.Tensor:
    """Map a classifier logit to a reward: ``log p`` | ``logit`` | ``p``.

    Example:
        >>> classifier_reward(torch.tensor([0.0]), "log_p")
        tensor([-0.6931])
    """
    if reward_type == "log_p":
        return F.logsigmoid(logit)
    if reward_type == "logit":
        return logit
    if reward_type == "p":
        return torch.sigmoid(logit)
    raise ValueError(f"reward_type must be one of {REWARD_TYPES}, got {reward_type!r}")


def _as_tuple(key: NestedKey) -> tuple[str, ...]:
    return key if isinstance(key, tuple) else (key,)


class VICEReward(Transform):
    """Writes the VICE reward of the active milestone (see the module docstring).

    Args:
        classifiers: the K success classifiers (shared with the VICE loss).

    Keyword Args:
        reward_type: ``"log_p"`` (paper, default), ``"logit"`` or ``"p"``.
        milestone_key: root key of the active milestone (conventions.md: ``"milestone"``);
            optional in the data when K=1. Also settable with :meth:`set_keys`.
        reward_key: where the reward is written (``"reward"``, under ``"next"`` in
            transitions).
        next_key: sub-tensordict of a transition holding the next observation
            (``"next"``).

    Example:
        >>> from torchrl.envs import TransformedEnv
        >>> from toy_envs import ToyPixelEnv  # tests/toy_envs.py
        >>> clf = SuccessClassifiers(1, image_size=16, state_dim=4, feature_dim=50)
        >>> env = TransformedEnv(ToyPixelEnv(), VICEReward(clf))
        >>> data = env.rollout(3)
        >>> data["next", "reward"].shape
        torch.Size([3, 1])
        >>> from torchrl.data import LazyTensorStorage, ReplayBuffer
        >>> rb = ReplayBuffer(storage=LazyTensorStorage(100), batch_size=2)
        >>> rb.append_transform(env.transform.clone())  # rewards recomputed at sample()
        >>> rb.extend(data)
        >>> rb.sample()["next", "reward"].shape
        torch.Size([2, 1])
    """

    @dataclass
    class _AcceptedKeys:
        """Tensordict keys of :class:`VICEReward` (observation keys are the classifiers').

        Attributes:
            milestone: the active milestone, at the root of a transition.
                Defaults to ``"milestone"``.
            reward: the reward written, under ``next`` in a transition. Defaults to
                ``"reward"``.
            next: the sub-tensordict of a transition holding the next observation.
                Defaults to ``"next"``.
        """

        milestone: NestedKey = "milestone"
        reward: NestedKey = "reward"
        next: NestedKey = "next"

    def __init__(
        self,
        classifiers: SuccessClassifiers,
        *,
        reward_type: str = "log_p",
        milestone_key: NestedKey | None = None,
        reward_key: NestedKey = "reward",
        next_key: NestedKey = "next",
    ) -> None:
        if reward_type not in REWARD_TYPES:
            raise ValueError(f"reward_type must be one of {REWARD_TYPES}, got {reward_type!r}")
        self.tensor_keys = self._AcceptedKeys(
            milestone=milestone_key if milestone_key is not None else classifiers.milestone_key,
            reward=reward_key,
            next=next_key,
        )
        super().__init__(in_keys=self._keys_read(classifiers), out_keys=[reward_key])
        self.classifiers = classifiers
        self.reward_type = reward_type

    def _keys_read(self, classifiers: SuccessClassifiers) -> list[NestedKey]:
        return [*classifiers.in_keys, self.tensor_keys.milestone]

    def set_keys(self, **kwargs) -> VICEReward:
        """Rename keys (``milestone``, ``reward``, ``next``), as TorchRL losses do."""
        for name, value in kwargs.items():
            if name not in self._AcceptedKeys.__dataclass_fields__:
                raise ValueError(
                    f"{name} is not an accepted key; accepted: "
                    f"{list(self._AcceptedKeys.__dataclass_fields__)}"
                )
            setattr(self.tensor_keys, name, value)
        self.in_keys = self._keys_read(self.classifiers)
        self.out_keys = [self.tensor_keys.reward]
        return self

    # -- the reward ----------------------------------------------------------------------
    def milestone_of(self, tensordict: TensorDictBase) -> torch.Tensor | None:
        """The active milestone of each row, or ``None`` (allowed with K=1)."""
        m = tensordict.get(self.tensor_keys.milestone, None)
        if m is None and self.classifiers.num_milestones != 1:
            raise KeyError(
                f"{type(self).__name__}: {self.tensor_keys.milestone!r} not found; it is "
                f"needed with {self.classifiers.num_milestones} classifiers (put the "
                "transform that writes it, e.g. TaskSwitch, before this one)"
            )
        return m

    @torch.no_grad()
    def reward(self, observation: TensorDictBase, milestone: torch.Tensor | None) -> torch.Tensor:
        """Reward ``(..., 1)`` of ``observation`` (batch ``(...)``) for ``milestone``."""
        batch = observation.batch_size
        obs = observation.select(*self.classifiers.in_keys)
        if milestone is not None:
            milestone = milestone.reshape(batch)
        logit = self.classifiers.logit(obs, milestone, deterministic=True)
        reward = classifier_reward(logit, self.reward_type).unsqueeze(-1)
        device = observation.device
        return reward if device is None else reward.to(device)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        # The acting milestone is in the step's input (time t), the observation in its output.
        reward = self.reward(next_tensordict, self.milestone_of(tensordict))
        next_tensordict.set(self.tensor_keys.reward, reward)
        return next_tensordict

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        # Steps go through _step; reset outputs carry no reward.
        return next_tensordict

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Reward of transitions (replay buffer, offline): ``("next", reward)`` from root
        ``milestone`` and ``("next", <obs>)``; without ``"next"``, everything at the root.

        Returns a shallow copy with the reward set: ``rb[:]`` hands transforms the
        storage's own tensordict, and writing into it would overwrite the stored data.
        """
        tensordict = tensordict.clone(False)
        milestone = self.milestone_of(tensordict)
        nxt = tensordict.get(self.tensor_keys.next, None)
        if isinstance(nxt, TensorDictBase):
            tensordict.set(
                (*_as_tuple(self.tensor_keys.next), *_as_tuple(self.tensor_keys.reward)),
                self.reward(nxt, milestone),
            )
        else:
            tensordict.set(self.tensor_keys.reward, self.reward(tensordict, milestone))
        return tensordict

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        return tensordict

    # -- specs and modes -----------------------------------------------------------------
    def transform_output_spec(self, output_spec: Composite) -> Composite:
        reward_spec = output_spec["full_reward_spec"]
        key = self.tensor_keys.reward
        batch = output_spec.shape
        old = reward_spec.get(key, None) if key in reward_spec.keys(True) else None
        shape = old.shape if old is not None else (*batch, 1)
        reward_spec[key] = Unbounded(shape=shape, dtype=torch.float32, device=output_spec.device)
        return output_spec

    def train(self, mode: bool = True) -> VICEReward:
        """Set this transform's mode only: the classifiers' mode belongs to their loss
        (``ReplayBuffer.append_transform`` calls ``eval()``)."""
        self.training = mode
        return self

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(num_milestones={self.classifiers.num_milestones}, "
            f"reward_type={self.reward_type!r}, in_keys={self.in_keys}, "
            f"out_keys={self.out_keys})"
        )
