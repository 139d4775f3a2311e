"""Action bounds and rate limits in the env chain, so one recipe can drive a real robot."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Composite, Unbounded
from torchrl.envs import Transform


class ActionSafety(Transform):
    """Clamp each action to ``[low, high]`` and its change per step to ``max_delta``.

    Position-controlled hands and arms are damaged by commands outside their range and
    by large jumps between consecutive commands; on a real robot this transform sits
    last before the hardware. It acts on the way in (``inv``): the action the base env
    receives is ``clamp(prev + clamp(a - prev, -max_delta, max_delta), low, high)``.
    The previous applied action lives in the env state (``prev_action_key``, a spec
    entry), so the limit holds inside ``SerialEnv``/``ParallelEnv`` and batched envs. A
    reset keeps the last applied action (reset-free segments must not jump): collectors
    reset with only the ``"_reset"`` flags in the tensordict, so the transform also keeps
    its own copy of the last applied action; ``initial`` is used before any step.

    Args:
        low, high: action bounds (floats or tensors broadcastable to the action).
        max_delta: largest change of any action component per step; ``None`` for no limit.
        initial: the action assumed before the first step (default: the bounds' middle).

    Example:
        >>> from torchrl.envs import GymEnv, TransformedEnv
        >>> env = TransformedEnv(GymEnv("Pendulum-v1"), ActionSafety(-1.0, 1.0, 0.1))  # doctest: +SKIP
        >>> td = env.rollout(5)  # doctest: +SKIP
        >>> (td["next", "safety_prev_action"].diff(dim=0).abs() <= 0.1 + 1e-6).all()  # doctest: +SKIP
        tensor(True)
    """

    @dataclass
    class _AcceptedKeys:
        """Keys read and written.

        Attributes:
            action: the policy's action (read on the way in).
            prev_action: the last applied action, kept in the env state.
        """

        action: NestedKey = "action"
        prev_action: NestedKey = "safety_prev_action"

    def __init__(
        self,
        low: float | torch.Tensor = -1.0,
        high: float | torch.Tensor = 1.0,
        max_delta: float | None = None,
        initial: float | torch.Tensor | None = None,
    ) -> None:
        keys = self._AcceptedKeys()
        super().__init__(in_keys=[], out_keys=[keys.prev_action], in_keys_inv=[keys.action])
        self.keys = keys
        self.register_buffer("low", torch.as_tensor(low, dtype=torch.float32))
        self.register_buffer("high", torch.as_tensor(high, dtype=torch.float32))
        if initial is None:
            initial = (self.low + self.high) / 2
        self.register_buffer("initial", torch.as_tensor(initial, dtype=torch.float32))
        self.max_delta = max_delta
        self._last_applied: torch.Tensor | None = None

    def safe_action(self, action: torch.Tensor, prev: torch.Tensor | None) -> torch.Tensor:
        """The action the hardware receives."""
        if self.max_delta is not None and prev is not None:
            delta = (action - prev).clamp(-self.max_delta, self.max_delta)
            action = prev + delta
        return torch.maximum(torch.minimum(action, self.high), self.low)

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get(self.keys.action, None)
        if action is not None:
            prev = tensordict.get(self.keys.prev_action, None)
            tensordict.set(self.keys.action, self.safe_action(action, prev))
        return tensordict

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        # ``tensordict`` has been through ``inv``: its action is the one applied.
        applied = tensordict.get(self.keys.action).clone()
        self._last_applied = applied
        next_tensordict.set(self.keys.prev_action, applied)
        return next_tensordict

    def _reset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        shape = self.parent.full_action_spec[self.keys.action].shape
        prev = None if tensordict is None else tensordict.get(self.keys.prev_action, None)
        if prev is None and self._last_applied is not None and self._last_applied.shape == shape:
            prev = self._last_applied
        if prev is None:
            prev = self.initial.expand(shape).clone()
        tensordict_reset.set(self.keys.prev_action, prev)
        return tensordict_reset

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        # Offline (replay buffer, model): nothing to do, actions are already stored.
        return tensordict

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        action_spec = self.parent.full_action_spec[self.keys.action]
        observation_spec[self.keys.prev_action] = Unbounded(
            shape=action_spec.shape, dtype=action_spec.dtype, device=action_spec.device
        )
        return observation_spec
