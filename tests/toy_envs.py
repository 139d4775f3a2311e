"""Small TorchRL environments for unit tests (no MuJoCo, no rendering cost).

:class:`ToyPixelEnv` has the observation layout of the AVAIL tasks (see
``docs/conventions.md``): two ``uint8 (H, W, 3)`` cameras ``cam0`` and ``cam1`` and a
``float32`` proprioceptive ``state``, with a continuous action. It is deterministic given
its seed, batch-size capable, and never done on its own (reset-free tasks end segments
through ``truncated``, written by transforms such as ``TaskSwitch``).

Dynamics: ``state[:2]`` is a point in ``[-1, 1]^2`` moved by ``step_size * action[:2]``
(clipped); ``state[2]`` is ``tanh`` of the step count over 10 and ``state[3:]`` (if any)
repeats ``state[:2]`` scaled by 0.5, so every dimension carries signal. ``cam0`` draws a
bright square at the point's position on a dark background; ``cam1`` draws the same
square mirrored left-right with a different colour, so the two cameras differ. The
environment reward is ``-||state[:2]||`` (a reward transform usually overwrites it).

Example:
    >>> from torchrl.envs.utils import check_env_specs
    >>> env = ToyPixelEnv(batch_size=(2,), seed=0)
    >>> check_env_specs(env)
    >>> td = env.rollout(3)
    >>> td["next", "cam0"].shape
    torch.Size([2, 3, 16, 16, 3])
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

__all__ = ["ToyPixelEnv", "make_toy_env", "toy_transitions"]


class ToyPixelEnv(EnvBase):
    """A point mass seen by two tiny cameras; see the module docstring.

    Args:
        image_size: camera side length (square images).
        state_dim: size of ``state`` (at least 3).
        action_dim: size of the action (at least 2; extra dimensions are ignored).
        step_size: how far a unit action moves the point per step.
        batch_size: the env's batch size, e.g. ``(4,)``.
        seed: seed of the initial positions (``set_seed`` changes it).
        device: device of the tensors.
    """

    def __init__(
        self,
        image_size: int = 16,
        state_dim: int = 4,
        action_dim: int = 2,
        step_size: float = 0.2,
        batch_size: Sequence[int] | torch.Size = (),
        seed: int = 0,
        device: torch.device | str | None = None,
    ) -> None:
        if state_dim < 3:
            raise ValueError("state_dim must be >= 3")
        if action_dim < 2:
            raise ValueError("action_dim must be >= 2")
        super().__init__(batch_size=torch.Size(batch_size), device=device)
        self.image_size = image_size
        self.state_dim = state_dim
        self.action_dim = action_dim
        self.step_size = step_size
        bs = self.batch_size
        self.observation_spec = Composite(
            cam0=Bounded(0, 255, (*bs, image_size, image_size, 3), dtype=torch.uint8),
            cam1=Bounded(0, 255, (*bs, image_size, image_size, 3), dtype=torch.uint8),
            state=Unbounded((*bs, state_dim), dtype=torch.float32),
            shape=bs,
        )
        self.action_spec = Bounded(-1.0, 1.0, (*bs, action_dim), dtype=torch.float32)
        self.reward_spec = Unbounded((*bs, 1), dtype=torch.float32)
        self.full_done_spec = Composite(
            done=Categorical(2, (*bs, 1), dtype=torch.bool),
            terminated=Categorical(2, (*bs, 1), dtype=torch.bool),
            truncated=Categorical(2, (*bs, 1), dtype=torch.bool),
            shape=bs,
        )
        self._set_seed(seed)

    # -- seeding -------------------------------------------------------------------------
    def _set_seed(self, seed: int | None) -> None:
        self._generator = torch.Generator().manual_seed(int(seed or 0))

    # -- observation model ---------------------------------------------------------------
    def render_point(self, point: torch.Tensor, mirror: bool = False) -> torch.Tensor:
        """Draw ``point`` (..., 2) in [-1, 1] as a 3x3 square on a ``uint8`` image."""
        size = self.image_size
        pix = ((point.clamp(-1, 1) + 1) * 0.5 * (size - 1)).round().long()
        col, row = pix[..., 0], pix[..., 1]
        if mirror:
            col = size - 1 - col
        grid = torch.arange(size, device=point.device)
        near_r = (grid - row.unsqueeze(-1)).abs() <= 1  # (..., H)
        near_c = (grid - col.unsqueeze(-1)).abs() <= 1  # (..., W)
        mask = near_r.unsqueeze(-1) & near_c.unsqueeze(-2)  # (..., H, W)
        colour = torch.tensor(
            [40, 200, 250] if mirror else [250, 200, 40], dtype=torch.uint8, device=point.device
        )
        img = torch.full((*mask.shape, 3), 20, dtype=torch.uint8, device=point.device)
        return torch.where(mask.unsqueeze(-1), colour, img)

    def observe(self, point: torch.Tensor, step_count: torch.Tensor) -> TensorDict:
        """Observation for ``point`` (..., 2) after ``step_count`` (..., 1) steps."""
        extra = self.state_dim - 3
        parts = [point, torch.tanh(step_count.float() / 10.0)]
        if extra:
            parts.append((0.5 * point).repeat_interleave((extra + 1) // 2, dim=-1)[..., :extra])
        state = torch.cat(parts, -1).to(torch.float32)
        return TensorDict(
            cam0=self.render_point(point),
            cam1=self.render_point(point, mirror=True),
            state=state,
            batch_size=point.shape[:-1],
        )

    # -- EnvBase hooks -------------------------------------------------------------------
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        bs = self.batch_size
        point = torch.rand((*bs, 2), generator=self._generator) * 1.6 - 0.8
        point = point.to(self.device)
        step_count = torch.zeros((*bs, 1), dtype=torch.int64, device=self.device)
        reset_mask = None if tensordict is None else tensordict.get("_reset", None)
        if reset_mask is not None and self._point is not None:
            # Partial reset of a batched env: keep the entries that are not reset.
            keep = ~reset_mask.reshape(*bs, 1)
            point = torch.where(keep, self._point, point)
            step_count = torch.where(keep, self._step_count, step_count)
        self._point, self._step_count = point, step_count
        out = self.observe(point, step_count)
        out.update(self.full_done_spec.zero())
        return out

    # Positions and step counts live in the env object (one per worker in Serial/ParallelEnv).
    _point: torch.Tensor | None = None
    _step_count: torch.Tensor | None = None

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get(self.action_key)[..., :2].to(self._point)
        point = (self._point + self.step_size * action.clamp(-1, 1)).clamp(-1, 1)
        step_count = self._step_count + 1
        self._point, self._step_count = point, step_count
        out = self.observe(point, step_count)
        out.set("reward", -point.norm(dim=-1, keepdim=True))
        out.update(self.full_done_spec.zero())  # never done on its own
        return out


def make_toy_env(**kwargs) -> ToyPixelEnv:
    """Picklable factory for Serial/ParallelEnv (``functools.partial(make_toy_env, ...)``)."""
    return ToyPixelEnv(**kwargs)


def toy_transitions(
    n: int,
    num_milestones: int = 1,
    image_size: int = 16,
    state_dim: int = 4,
    seed: int = 0,
    milestone_key: str | None = "milestone",
) -> TensorDict:
    """``n`` random transitions in the layout a collector writes to a replay buffer.

    Root: observation, ``action``, ``milestone`` (int64, uniform over ``num_milestones``;
    left out when ``milestone_key`` is ``None``); ``("next", ...)``: the next observation,
    ``reward``, ``done``, ``terminated``, ``truncated``.

    Example:
        >>> td = toy_transitions(8, num_milestones=3)
        >>> td["next", "cam0"].shape, td["milestone"].shape
        (torch.Size([8, 16, 16, 3]), torch.Size([8]))
    """
    env = ToyPixelEnv(image_size=image_size, state_dim=state_dim, batch_size=(n,), seed=seed)
    gen = torch.Generator().manual_seed(seed + 1)
    td = env.reset()
    td["action"] = torch.rand((n, env.action_dim), generator=gen) * 2 - 1
    td = env.step(td)
    if milestone_key is not None:
        td[milestone_key] = torch.randint(0, num_milestones, (n,), generator=gen)
    return td
