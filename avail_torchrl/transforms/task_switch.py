"""``TaskSwitch``: pick the milestone to practise every T steps, without resetting the world.

AVAIL (paper, "Multi-Task Learning without Oracles" and Algorithm 1) runs one milestone's
policy pi_z for a segment of T steps (T=100 in every experiment), then asks a task
predictor ``p_task(z | s)`` which milestone to practise next from the current observation:
"Rather than re-sample this task indicator at every step, we sample it every T steps and
keep it fixed during data collection. This scheme [...] allows each sub-problem to be
treated effectively as a separate MDP."

How it meets TorchRL (see ``docs/conventions.md``, "Reset-free"):

* The last step of a segment is marked ``truncated`` (and ``done``), never ``terminated``:
  every milestone is its own MDP, and losses bootstrap through the segment end.
* A collector resets an env whose ``done`` is set; :meth:`TaskSwitch._reset` then queries the
  predictor on the observation the env returns (the current one: the AVAIL tasks are
  reset-free, see :class:`avail_torchrl.envs.ResetFree`) and starts the next segment.
* The segment state, ``milestone`` and ``segment_step``, is part of the env's specs (both
  observation and state, as :class:`~torchrl.envs.transforms.StepCounter` does), so it
  travels with the tensordict through ``SerialEnv``/``ParallelEnv`` and batched envs.
* In a transition, root ``milestone`` is the milestone whose policy acted and
  ``("next", "milestone")`` is the same milestone (the next state's value is Q_z's; the next
  segment's milestone only appears at the root of the following transition).
* Statistics users watch are observations too: ``milestone_steps`` (K steps counters),
  ``milestone_segments`` (K segment counters: how often each milestone was chosen) and
  ``switch_count`` (how often the milestone changed between consecutive segments).

One piece of state cannot come through the tensordict: TorchRL's ``maybe_reset`` (used by
collectors and ``rollout``) hands ``_reset`` only the reset flags, not the previous
observation. What the reset needs from the past -- the milestone that just finished (for
the naive schedule and ``switch_count``) and the cumulative statistics -- is therefore
mirrored in the transform at every step (``_memory``); it is per transform instance, hence
per worker in a ``ParallelEnv`` of transformed envs and batched over a transformed batched
env, and taken from the tensordict instead whenever the reset receives it.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, fields
from typing import TYPE_CHECKING

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Bounded, Categorical, Composite
from torchrl.envs import Transform

if TYPE_CHECKING:  # the predictors import the transforms package (random shift)
    from avail_torchrl.modules.task_predictors import TaskPredictor

__all__ = ["TaskSwitch"]

_INT64_MAX = torch.iinfo(torch.int64).max


class TaskSwitch(Transform):
    """Run each milestone for a segment of T steps, then let a task predictor choose the next.

    Args:
        predictor: a :class:`~avail_torchrl.modules.task_predictors.TaskPredictor`
            (learned, naive or oracle). It is called with the reset observation plus the
            previous ``milestone`` (``-1`` before the first segment) and returns the next
            milestone of each batch element.
        horizons: segment length T, one int for all milestones or one per milestone
            (``graph.horizons``). Default 100 (paper, all experiments).
        num_milestones: K; default ``predictor.num_milestones``.
        track_stats: write ``milestone_steps``, ``milestone_segments`` and
            ``switch_count``.

    Keys (``_AcceptedKeys``, change with :meth:`set_keys` before the transform is used):
        milestone: active milestone, int64 of the batch shape.
        segment_step: steps taken in the current segment (0 at the segment's first step).
        milestone_steps: int64 ``(K,)``: steps acted by each milestone.
        milestone_segments: int64 ``(K,)``: segments started per milestone.
        switch_count: int64: times the chosen milestone differed from the previous one.
        done, truncated: the done entries a segment end sets.

    Offline (replay buffer, ``nn.Sequential``) the transform is the identity: transitions
    already carry their ``milestone`` and truncation flags.

    Example:
        >>> from torchrl.envs import PendulumEnv, TransformedEnv
        >>> from avail_torchrl.modules.task_predictors import NaiveTaskPredictor
        >>> env = TransformedEnv(PendulumEnv(), TaskSwitch(NaiveTaskPredictor(3), horizons=5))
        >>> td = env.rollout(12, break_when_any_done=False)
        >>> td["milestone"].tolist()
        [0, 0, 0, 0, 0, 1, 1, 1, 1, 1, 2, 2]
        >>> td["next", "truncated"].squeeze(-1).nonzero().squeeze(-1).tolist()
        [4, 9]
    """

    invertible = False

    @dataclass
    class _AcceptedKeys:
        milestone: NestedKey = "milestone"
        segment_step: NestedKey = "segment_step"
        milestone_steps: NestedKey = "milestone_steps"
        milestone_segments: NestedKey = "milestone_segments"
        switch_count: NestedKey = "switch_count"
        done: NestedKey = "done"
        truncated: NestedKey = "truncated"

    def __init__(
        self,
        predictor: TaskPredictor,
        horizons: int | Sequence[int] | torch.Tensor = 100,
        num_milestones: int | None = None,
        track_stats: bool = True,
    ) -> None:
        if num_milestones is None:
            num_milestones = getattr(predictor, "num_milestones", None)
        if num_milestones is None:
            if isinstance(horizons, int):
                raise ValueError("TaskSwitch needs num_milestones (or a predictor that has it)")
            num_milestones = len(horizons)
        horizons = torch.as_tensor(horizons, dtype=torch.long).reshape(-1)
        if horizons.numel() == 1:
            horizons = horizons.expand(num_milestones).clone()
        if horizons.numel() != num_milestones:
            raise ValueError(f"got {horizons.numel()} horizons for {num_milestones} milestones")
        if (horizons < 1).any():
            raise ValueError(f"horizons must be >= 1, got {horizons.tolist()}")
        self.tensor_keys = self._AcceptedKeys()
        super().__init__(in_keys=[], out_keys=self._keys_written(track_stats))
        self.predictor = predictor
        self.num_milestones = int(num_milestones)
        self.track_stats = bool(track_stats)
        self.register_buffer("horizons", horizons)
        self._memory: TensorDictBase | None = None

    @classmethod
    def from_graph(cls, predictor: TaskPredictor, graph, **kwargs) -> TaskSwitch:
        """A ``TaskSwitch`` with the per-milestone horizons of a ``MilestoneGraph``."""
        return cls(
            predictor, horizons=graph.horizons, num_milestones=graph.num_milestones, **kwargs
        )

    # -- keys --------------------------------------------------------------------------
    def _keys_written(self, track_stats: bool) -> list[NestedKey]:
        k = self.tensor_keys
        keys = [k.milestone, k.segment_step]
        if track_stats:
            keys += [k.milestone_steps, k.milestone_segments, k.switch_count]
        return keys

    def set_keys(self, **kwargs: NestedKey) -> TaskSwitch:
        """Rename keys (see ``_AcceptedKeys``); call before the transform is attached."""
        valid = {f.name for f in fields(self._AcceptedKeys)}
        for key, value in kwargs.items():
            if key not in valid:
                raise ValueError(f"{key} is not an accepted key of TaskSwitch ({sorted(valid)})")
            setattr(self.tensor_keys, key, value)
        self.out_keys = self._keys_written(self.track_stats)
        return self

    # -- specs -------------------------------------------------------------------------
    def _segment_specs(self, shape: torch.Size, device) -> dict[NestedKey, object]:
        k = self.tensor_keys
        return {
            k.milestone: Categorical(
                self.num_milestones, shape=shape, dtype=torch.int64, device=device
            ),
            k.segment_step: Bounded(0, _INT64_MAX, shape=shape, dtype=torch.int64, device=device),
        }

    def _stats_specs(self, shape: torch.Size, device) -> dict[NestedKey, object]:
        k = self.tensor_keys
        kshape = (*shape, self.num_milestones)
        return {
            k.milestone_steps: Bounded(
                0, _INT64_MAX, shape=kshape, dtype=torch.int64, device=device
            ),
            k.milestone_segments: Bounded(
                0, _INT64_MAX, shape=kshape, dtype=torch.int64, device=device
            ),
            k.switch_count: Bounded(0, _INT64_MAX, shape=shape, dtype=torch.int64, device=device),
        }

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        shape, device = observation_spec.shape, observation_spec.device
        specs = self._segment_specs(shape, device)
        if self.track_stats:
            specs.update(self._stats_specs(shape, device))
        for key, spec in specs.items():
            observation_spec[key] = spec
        return observation_spec

    def transform_input_spec(self, input_spec: Composite) -> Composite:
        # milestone and segment_step are state: batched envs pass state entries to step()
        input_spec = super().transform_input_spec(input_spec)
        if input_spec.get("full_state_spec", None) is None:
            input_spec["full_state_spec"] = Composite(
                shape=input_spec.shape, device=input_spec.device
            )
        for key, spec in self._segment_specs(input_spec.shape, input_spec.device).items():
            input_spec["full_state_spec"][key] = spec
        return input_spec

    def transform_done_spec(self, done_spec: Composite) -> Composite:
        k = self.tensor_keys
        if k.truncated not in done_spec.keys(True, True):
            ref = done_spec[k.done]
            done_spec[k.truncated] = Categorical(
                2, shape=ref.shape, dtype=torch.bool, device=ref.device
            )
        return done_spec

    # -- memory (what reset cannot receive through the tensordict) -----------------------
    def _get_memory(self, batch_size: torch.Size, device) -> TensorDictBase:
        mem = self._memory
        if mem is None or mem.batch_size != batch_size:
            k = self.num_milestones
            mem = TensorDict(
                {
                    "milestone": torch.full(batch_size, -1, dtype=torch.long),
                    "segment_step": torch.zeros(batch_size, dtype=torch.long),
                    "milestone_steps": torch.zeros((*batch_size, k), dtype=torch.long),
                    "milestone_segments": torch.zeros((*batch_size, k), dtype=torch.long),
                    "switch_count": torch.zeros(batch_size, dtype=torch.long),
                },
                batch_size=batch_size,
                device=device,
            )
            self._memory = mem
        elif device is not None and mem.device != torch.device(device):
            mem = self._memory = mem.to(device)
        return mem

    def clone(self) -> TaskSwitch:
        out = super().clone()
        out._memory = None
        return out

    # -- helpers -----------------------------------------------------------------------
    def _reset_mask(self, tensordict: TensorDictBase | None, batch_size: torch.Size, device):
        reset = None if tensordict is None else tensordict.get("_reset", None)
        if reset is None:
            return torch.ones(batch_size, dtype=torch.bool, device=device)
        if reset.ndim > len(batch_size):
            reset = reset.flatten(len(batch_size), -1).any(-1)
        return reset.reshape(batch_size).to(device)

    def _as_done_shape(self, flag: torch.Tensor, done: torch.Tensor) -> torch.Tensor:
        extra = done.ndim - flag.ndim
        return flag.reshape(*flag.shape, *([1] * extra)).expand_as(done)

    def query(self, observation: TensorDictBase, previous: torch.Tensor) -> torch.Tensor:
        """Ask the predictor for the next milestone; override to post-process its choice.

        Args:
            observation: the tensordict the env returned at reset (flat or batched).
            previous: the milestone that just ended (``-1`` before the first segment).
        """
        query = observation.clone(False)
        query.set(self.tensor_keys.milestone, previous)
        with torch.no_grad():
            choice = self.predictor(query)
        choice = choice.reshape(observation.batch_size).to(previous.device).long()
        if choice.numel() and ((choice < 0) | (choice >= self.num_milestones)).any():
            raise ValueError(
                f"the task predictor returned milestones {choice.unique().tolist()} outside "
                f"[0, {self.num_milestones})"
            )
        return choice

    # -- env hooks ---------------------------------------------------------------------
    def _reset(
        self, tensordict: TensorDictBase | None, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        k = self.tensor_keys
        batch_size, device = tensordict_reset.batch_size, tensordict_reset.device
        mem = self._get_memory(batch_size, device)
        reset = self._reset_mask(tensordict, batch_size, device)
        previous = None if tensordict is None else tensordict.get(k.milestone, None)
        previous = mem["milestone"] if previous is None else previous.reshape(batch_size)
        seg_step = None if tensordict is None else tensordict.get(k.segment_step, None)
        seg_step = mem["segment_step"] if seg_step is None else seg_step.reshape(batch_size)

        milestone = previous.clone()
        if reset.all():
            milestone = self.query(tensordict_reset, previous)
        elif reset.any():
            milestone[reset] = self.query(tensordict_reset[reset], previous[reset])
        segment_step = torch.where(reset, torch.zeros_like(seg_step), seg_step)

        tensordict_reset.set(k.milestone, milestone)
        tensordict_reset.set(k.segment_step, segment_step)
        if k.truncated not in tensordict_reset.keys(True, True):
            # the base env had no truncated entry: the spec now has one (transform_done_spec)
            done = tensordict_reset.get(k.done, None)
            if done is not None:
                tensordict_reset.set(k.truncated, torch.zeros_like(done))
        mem["milestone"] = milestone
        mem["segment_step"] = segment_step
        if self.track_stats:
            onehot = torch.nn.functional.one_hot(milestone, self.num_milestones)
            mem["milestone_segments"] += onehot * reset.unsqueeze(-1)
            mem["switch_count"] += reset & (previous >= 0) & (milestone != previous)
            self._write_stats(tensordict_reset, mem)
        return tensordict_reset

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        k = self.tensor_keys
        batch_size, device = next_tensordict.batch_size, next_tensordict.device
        mem = self._get_memory(batch_size, device)
        milestone = tensordict.get(k.milestone, None)
        milestone = mem["milestone"] if milestone is None else milestone.reshape(batch_size)
        seg_step = tensordict.get(k.segment_step, None)
        seg_step = mem["segment_step"] if seg_step is None else seg_step.reshape(batch_size)
        segment_step = seg_step + 1
        # the transition belongs to the milestone that acted, next state included
        next_tensordict.set(k.milestone, milestone)
        next_tensordict.set(k.segment_step, segment_step)

        end = segment_step >= self.horizons.to(milestone.device)[milestone.clamp_min(0)]
        done = next_tensordict.get(k.done)
        truncated = next_tensordict.get(k.truncated, None)
        end_ = self._as_done_shape(end, done)
        truncated = end_ if truncated is None else truncated | end_
        next_tensordict.set(k.truncated, truncated)
        next_tensordict.set(k.done, done | end_)

        mem["milestone"] = milestone
        mem["segment_step"] = segment_step
        if self.track_stats:
            mem["milestone_steps"] += torch.nn.functional.one_hot(milestone, self.num_milestones)
            self._write_stats(next_tensordict, mem)
        return next_tensordict

    def _write_stats(self, out: TensorDictBase, mem: TensorDictBase) -> None:
        k = self.tensor_keys
        out.set(k.milestone_steps, mem["milestone_steps"].clone())
        out.set(k.milestone_segments, mem["milestone_segments"].clone())
        out.set(k.switch_count, mem["switch_count"].clone())

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Offline: identity (stored transitions already carry milestones and flags)."""
        return tensordict

    def stats(self) -> dict[str, torch.Tensor]:
        """The current counters (batch-shaped tensors), e.g. for logging from a recipe."""
        if self._memory is None:
            return {}
        return {key: value.clone() for key, value in self._memory.items()}

    def __repr__(self) -> str:
        return (
            f"{self.__class__.__name__}(predictor={type(self.predictor).__name__}, "
            f"horizons={self.horizons.tolist()})"
        )
