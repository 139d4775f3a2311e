"""One replay buffer per milestone (the paper's B_z), with writes routed by ``milestone``.

AVAIL keeps "separate critics Q_z and replay buffers B_z" (paper, "Algorithm Summary and
Implementation Details"); Algorithm 1 stores the data of a segment of pi_z in B_z and
updates pi_z and Q_z "using samples from B_z". A collector batch mixes milestones (a
segment ends mid-batch), so writes are routed row by row by the transition's root
``milestone`` -- the milestone whose policy acted (``docs/conventions.md``).

:class:`MilestoneReplayBuffers` is TorchRL's :class:`~torchrl.data.ReplayBufferEnsemble`
with ``routing_key="milestone"`` over K :class:`~torchrl.data.TensorDictReplayBuffer`
members: ``extend`` routes (one member write per milestone present, stable order),
``buffers[z]`` / :meth:`sample_milestone` sample one milestone's buffer,
:meth:`lengths` reports the fill of each. Checkpointing (:meth:`dumps` / :meth:`loads`)
writes each member with its own ``ReplayBuffer.dumps`` (storage, sampler, writer and RNG)
in one sub-folder per milestone, which keeps every member restorable on its own.
"""

from __future__ import annotations

import functools
import os
from collections.abc import Callable, Sequence
from pathlib import Path

import torch
from tensordict import TensorDictBase
from torchrl.data import (
    LazyMemmapStorage,
    LazyTensorStorage,
    ReplayBufferEnsemble,
    TensorDictReplayBuffer,
)
from torchrl.data.replay_buffers import Sampler, Storage
from torchrl.envs import Transform

__all__ = ["MilestoneReplayBuffers", "make_storage"]

StorageFactory = Callable[[int, int], Storage]


_EMPTY = "EMPTY"  # marks the checkpoint folder of a member that held no data


def _tensor_storage(capacity: int, z: int, device) -> Storage:
    return LazyTensorStorage(capacity, device=device)


def _memmap_storage(capacity: int, z: int, scratch_dir, device) -> Storage:
    sub = None if scratch_dir is None else str(Path(scratch_dir) / f"milestone_{z}")
    return LazyMemmapStorage(capacity, scratch_dir=sub, device=device)


def make_storage(
    kind: str = "tensor",
    scratch_dir: str | os.PathLike | None = None,
    device: torch.device | str | None = None,
) -> StorageFactory:
    """A storage factory ``(capacity, milestone) -> Storage`` for :class:`MilestoneReplayBuffers`.

    Args:
        kind: ``"tensor"`` (:class:`~torchrl.data.LazyTensorStorage`, in memory) or
            ``"memmap"`` (:class:`~torchrl.data.LazyMemmapStorage`, on disk: what
            paper-scale pixel buffers need).
        scratch_dir: for ``"memmap"``: parent folder; milestone z writes in
            ``scratch_dir/milestone_z`` (a reused folder raises, so give each run its own).
        device: storage device.

    Example:
        >>> factory = make_storage("tensor")
        >>> type(factory(100, 0)).__name__
        'LazyTensorStorage'
    """
    device = "cpu" if device is None else device
    if kind == "tensor":
        return functools.partial(_tensor_storage, device=device)
    if kind == "memmap":
        return functools.partial(_memmap_storage, scratch_dir=scratch_dir, device=device)
    raise ValueError(f"unknown storage kind {kind!r}: use 'tensor' or 'memmap'")


class MilestoneReplayBuffers(ReplayBufferEnsemble):
    """K replay buffers, one per milestone; ``extend`` routes each row by its milestone.

    Args:
        num_milestones: K.
        capacity: transitions per buffer (one int, or one per milestone). The paper does not
            give a size; 1e6 per buffer is SAC's reference default -- CPU and pixel runs
            need far less, so there is no default here.
        batch_size: default sample size (paper: 256).
        storage_factory: ``(capacity, milestone) -> Storage``; default in-memory
            :class:`~torchrl.data.LazyTensorStorage` (see :func:`make_storage` for memmap).
        sampler_factory: ``(milestone) -> Sampler``; default uniform random sampling.
        transform_factory: ``(milestone) -> Transform`` applied at sampling (e.g. a
            ``VICEReward`` clone or ``RandomShift``); default none.
        milestone_key: routing key (root ``milestone`` of each transition).
        names: milestone names (for the checkpoint folders and :meth:`lengths`).

    Example:
        >>> from tensordict import TensorDict
        >>> rbs = MilestoneReplayBuffers(3, capacity=100, batch_size=4)
        >>> data = TensorDict({"obs": torch.randn(6, 2),
        ...                    "milestone": torch.tensor([0, 0, 2, 2, 2, 1])}, [6])
        >>> _ = rbs.extend(data)
        >>> rbs.lengths()
        [2, 1, 3]
        >>> rbs.sample_milestone(2)["milestone"].unique().tolist()
        [2]
    """

    def __init__(
        self,
        num_milestones: int,
        capacity: int | Sequence[int],
        batch_size: int | None = 256,
        storage_factory: StorageFactory | None = None,
        sampler_factory: Callable[[int], Sampler] | None = None,
        transform_factory: Callable[[int], Transform] | None = None,
        milestone_key: str = "milestone",
        names: Sequence[str] | None = None,
    ) -> None:
        if num_milestones < 1:
            raise ValueError(f"num_milestones must be >= 1, got {num_milestones}")
        capacities = (
            [int(capacity)] * num_milestones if isinstance(capacity, int) else list(capacity)
        )
        if len(capacities) != num_milestones:
            raise ValueError(f"got {len(capacities)} capacities for {num_milestones} milestones")
        if names is not None and len(names) != num_milestones:
            raise ValueError(f"got {len(names)} names for {num_milestones} milestones")
        storage_factory = storage_factory or make_storage("tensor")
        buffers = [
            self._make_buffer(z, capacities[z], batch_size, storage_factory, sampler_factory,
                              transform_factory)
            for z in range(num_milestones)
        ]  # fmt: skip
        super().__init__(*buffers, routing_key=milestone_key, batch_size=batch_size)
        self.num_milestones = int(num_milestones)
        self.default_batch_size = batch_size
        self.names = tuple(names) if names is not None else tuple(
            f"milestone_{z}" for z in range(num_milestones)
        )  # fmt: skip
        self.milestone_key = milestone_key

    @staticmethod
    def _make_buffer(
        z: int,
        capacity: int,
        batch_size: int | None,
        storage_factory: StorageFactory,
        sampler_factory: Callable[[int], Sampler] | None,
        transform_factory: Callable[[int], Transform] | None,
    ) -> TensorDictReplayBuffer:
        """Build member z; override for other buffer classes (e.g. prioritised)."""
        kwargs = {}
        if sampler_factory is not None:
            kwargs["sampler"] = sampler_factory(z)
        if transform_factory is not None:
            kwargs["transform"] = transform_factory(z)
        return TensorDictReplayBuffer(
            storage=storage_factory(capacity, z), batch_size=batch_size, **kwargs
        )

    # -- per-milestone access ----------------------------------------------------------
    @property
    def buffers(self) -> tuple[TensorDictReplayBuffer, ...]:
        """The K member buffers, in milestone order."""
        return tuple(self._rbs)

    def sample_milestone(
        self, milestone: int, batch_size: int | None = None, *, transform: bool = True
    ) -> TensorDictBase:
        """Sample B_z only (the paper's update of pi_z, Q_z).

        Args:
            milestone: z.
            batch_size: default the buffers' ``batch_size``.
            transform: apply B_z's transform (e.g. recompute the VICE reward). ``False``
                returns the stored transitions as they are, for a consumer that needs no
                reward (a classifier's negatives): it skips the transform's cost.
        """
        rb = self._rbs[milestone]
        if transform:
            return rb.sample(batch_size)
        index, _ = rb.sampler.sample(rb.storage, batch_size or self.default_batch_size)
        return rb.storage.get(index)

    def lengths(self) -> list[int]:
        """Number of transitions stored per milestone."""
        return [len(rb) for rb in self._rbs]

    def __len__(self) -> int:
        # ReplayBufferEnsemble's len is its number of members; here: transitions stored
        return sum(self.lengths())

    def ready(self, milestone: int, min_size: int) -> bool:
        """Whether B_z holds at least ``min_size`` transitions (e.g. before updates start)."""
        return len(self._rbs[milestone]) >= min_size

    # -- checkpointing -----------------------------------------------------------------
    def _member_dirs(self, path: Path) -> list[Path]:
        return [path / f"{z}_{name}" for z, name in enumerate(self.names)]

    def dumps(self, path: str | os.PathLike) -> None:
        """Write every member with ``ReplayBuffer.dumps``, one sub-folder per milestone.

        A milestone not practised yet has an uninitialised storage, which TorchRL cannot
        dump: its folder only holds an ``EMPTY`` marker.
        """
        path = Path(path)
        path.mkdir(parents=True, exist_ok=True)
        for rb, sub in zip(self._rbs, self._member_dirs(path)):
            if len(rb) == 0:
                sub.mkdir(parents=True, exist_ok=True)
                (sub / _EMPTY).touch()
            else:
                rb.dumps(sub)

    def loads(self, path: str | os.PathLike) -> None:
        """Restore what :meth:`dumps` wrote (same K, names and member components)."""
        path = Path(path)
        dirs = self._member_dirs(path)
        missing = [str(d) for d in dirs if not d.is_dir()]
        if missing:
            raise FileNotFoundError(f"milestone buffer checkpoint incomplete: {missing}")
        for rb, sub in zip(self._rbs, dirs):
            if not (sub / _EMPTY).exists():
                rb.loads(sub)

    def __repr__(self) -> str:
        fill = ", ".join(f"{n}={k}" for n, k in zip(self.names, self.lengths()))
        return f"{type(self).__name__}({fill})"
