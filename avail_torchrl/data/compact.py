"""A memory-mapped replay storage that keeps each camera frame once (issue 7).

AVAIL's replay buffers hold pixel transitions for days (paper, "Algorithm Summary and
Implementation Details": one buffer B_z per milestone, reset-free). A plain
:class:`~torchrl.data.LazyMemmapStorage` stores every frame twice: as the observation of
row t and again as ``("next", cam)`` of row t-1. :class:`CompactPixelStorage` stores it
once: on write it drops ``("next", cam)`` wherever it equals ``cam`` of the row written
right after it (the next ring slot), and keeps the others (segment ends, the first row
after a restart, any mismatch) in a small memory-mapped side storage. On read it rebuilds
``("next", cam)`` for every row, so samplers, writers, transforms (``VICEReward`` reads
``("next", "cam0")``) and ``ReplayBuffer.dumps/loads`` see what a plain storage returns.

Why equality instead of trusting ``done``: within B_z a transition's next observation is
the next row's observation except at segment ends, across process restarts and at ring
overwrites -- but a pixel comparison (cheap against the write itself) makes the rebuild
exact by construction, also for a done row whose successor happens to show the same frame
(K = 1 baselines: the next segment goes to the same buffer) and for any writer that breaks
the assumption. TorchRL's :class:`~torchrl.data.FlatStorageCheckpointer` does a similar
compaction only inside checkpoints; the live storage still holds every frame twice.

Row states (column ``_next_ref``):

- ``-1`` (``SUCCESSOR``): next pixels = ``cam`` of slot ``(i + 1) % capacity``;
- ``>= 0``: slot of the side storage holding the next pixels;
- ``-2`` (``UNKNOWN``): not known on disk: the newest row (its successor is not written;
  its next pixels wait in memory and are checkpointed, see :meth:`dumps`), a row whose
  side slot was recycled, or one whose successor slot was overwritten out of order.
  Such rows are never sampled (:meth:`CompactPixelStorage.random_valid_index`).
"""

from __future__ import annotations

import functools
import json
import math
import os
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import torch
from tensordict import NestedKey, TensorDict, TensorDictBase
from torchrl.data import LazyMemmapStorage, RandomSampler
from torchrl.data.replay_buffers import Storage

__all__ = [
    "SUCCESSOR",
    "UNKNOWN",
    "CompactPixelStorage",
    "CompactRandomSampler",
    "make_compact_storage",
    "storage_nbytes",
]

SUCCESSOR = -1
UNKNOWN = -2
_REF = "_next_ref"
_OWNER = "_owner"
_SIDE_DIR = "_compact_side"
_META = "compact_metadata.json"
_PENDING = "compact_pending.pt"


def storage_nbytes(storage: Storage) -> int:
    """Bytes held by an initialised tensor storage (all leaves, side storage included)."""
    total = 0
    inner = getattr(storage, "_storage", None)
    if isinstance(inner, TensorDictBase):
        total += sum(t.numel() * t.element_size() for t in inner.values(True, True))
    elif isinstance(inner, torch.Tensor):
        total += inner.numel() * inner.element_size()
    side = getattr(storage, "_side", None)
    if side is not None and side.initialized:
        total += storage_nbytes(side)
    return total


class CompactPixelStorage(LazyMemmapStorage):
    """:class:`~torchrl.data.LazyMemmapStorage` storing each camera frame once.

    See the module docstring for the layout. The storage is 1-D (``ndim=1``) and expects
    tensordict data with root pixel keys and their ``("next", key)`` counterparts; other
    keys (``("next", "state")``, rewards, flags) are stored as usual.

    Args:
        max_size: capacity in transitions.
        pixel_keys: observation keys stored once (default the two cameras ``cam0``,
            ``cam1`` of ``docs/conventions.md``). Keys absent from the data are ignored,
            so a state-only run degrades to a plain memmap storage.
        side_capacity: slots for next-frames that cannot come from the successor row. The
            default, ``ceil(side_fraction * max_size)``, covers one segment end per 25 rows
            (AVAIL's segments are T = 100 steps), i.e. 4 % of the pixel bytes. When it is
            full, the oldest slot is recycled and its row stops being sampled.
        side_fraction: see ``side_capacity``.
        next_key: the tensordict key of the next step (TorchRL's ``"next"``).
        scratch_dir, device, existsok, auto_cleanup: as for
            :class:`~torchrl.data.LazyMemmapStorage`; the side storage lives in
            ``scratch_dir/_compact_side``.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import TensorDictReplayBuffer
        >>> frames = torch.randint(0, 255, (6, 4, 4, 3), dtype=torch.uint8)
        >>> data = TensorDict({"cam0": frames[:-1], ("next", "cam0"): frames[1:]}, [5])
        >>> rb = TensorDictReplayBuffer(storage=CompactPixelStorage(10, pixel_keys=("cam0",)),
        ...                             sampler=CompactRandomSampler(), batch_size=8)
        >>> _ = rb.extend(data)
        >>> rb.storage.num_valid()  # the newest row waits for its successor
        4
        >>> s = rb.sample()
        >>> bool((s["next", "cam0"] == frames[s["index"] + 1]).all())
        True
    """

    def __init__(
        self,
        max_size: int,
        *,
        pixel_keys: Sequence[str] = ("cam0", "cam1"),
        side_capacity: int | None = None,
        side_fraction: float = 0.04,
        next_key: str = "next",
        scratch_dir: str | os.PathLike | None = None,
        device: torch.device | str = "cpu",
        existsok: bool = False,
        auto_cleanup: bool | None = None,
    ) -> None:
        super().__init__(
            max_size,
            scratch_dir=scratch_dir,
            device=device,
            existsok=existsok,
            auto_cleanup=auto_cleanup,
        )
        self.pixel_keys = tuple(pixel_keys)
        self.next_key = next_key
        if side_capacity is None:
            side_capacity = max(1, math.ceil(side_fraction * max_size))
        self.side_capacity = int(side_capacity)
        side_dir = None if scratch_dir is None else Path(scratch_dir) / _SIDE_DIR
        self._side = LazyMemmapStorage(
            self.side_capacity,
            scratch_dir=side_dir,
            device=device,
            existsok=existsok,
            auto_cleanup=auto_cleanup,
        )
        self._keys: tuple[str, ...] | None = None  # pixel keys present (set at 1st write)
        self._side_cursor = 0
        self._pending: dict[str, torch.Tensor] | None = None  # newest row's next frames
        self._pending_pos = -1

    # -- keys --------------------------------------------------------------------------
    def _next(self, key: str) -> NestedKey:
        return (self.next_key, key)

    @property
    def _next_keys(self) -> list[NestedKey]:
        return [self._next(k) for k in self._keys or ()]

    @property
    def compact(self) -> bool:
        """Whether pixels are being deduplicated (False for data without pixel keys)."""
        return bool(self._keys)

    # -- write -------------------------------------------------------------------------
    def set(
        self,
        cursor: int | Sequence[int] | slice | torch.Tensor,
        data: TensorDictBase,
        *,
        set_cursor: bool = True,
    ) -> None:
        if self._keys is None:
            present = set(data.keys(True, True))
            self._keys = tuple(
                k for k in self.pixel_keys if k in present and self._next(k) in present
            )
        if not self._keys:
            return super().set(cursor, data, set_cursor=set_cursor)
        if isinstance(cursor, int) or (isinstance(cursor, torch.Tensor) and cursor.ndim == 0):
            cursor, data = torch.as_tensor([int(cursor)]), data.unsqueeze(0)
        elif isinstance(cursor, slice):
            cursor = torch.arange(self.max_size)[cursor]
        idx = torch.as_tensor(cursor, dtype=torch.long).reshape(-1) % self.max_size
        if idx.numel() > self.max_size:  # only the last max_size rows survive anyway
            idx, data = idx[-self.max_size :], data[-self.max_size :]
        refs = self._plan_write(idx, data)
        stored = data.exclude(*self._next_keys)
        stored.set(_REF, refs)
        super().set(idx, stored, set_cursor=set_cursor)

    def _successor_match(
        self, next_frames: dict[str, torch.Tensor], frames: dict[str, torch.Tensor]
    ) -> torch.Tensor:
        """Row-wise: whether every camera's next frame equals the following row's frame."""
        match = None
        for key in self._keys:
            m = (next_frames[key] == frames[key]).flatten(1).all(1)
            match = m if match is None else match & m
        return match

    def _plan_write(self, idx: torch.Tensor, data: TensorDictBase) -> torch.Tensor:
        """Decide each new row's ``_next_ref``; fix the refs of rows the write affects."""
        # Plain tensors, not tensordict ops: with frames_per_batch = 1 (paper) this runs
        # once per environment step, so its fixed cost matters more than its per-row cost.
        n = idx.numel()
        cap = self.max_size
        nxt = {k: data.get(self._next(k)) for k in self._keys}
        obs = {k: data.get(k) for k in self._keys}
        refs = torch.full((n,), UNKNOWN, dtype=torch.long)
        # Within the write: successor row k+1 sits in the next ring slot and shows the frame.
        if n > 1:
            consecutive = idx[1:] == (idx[:-1] + 1) % cap
            match = self._successor_match(
                {k: v[:-1] for k, v in nxt.items()}, {k: v[1:] for k, v in obs.items()}
            )
            refs[:-1] = torch.where(consecutive & match, SUCCESSOR, UNKNOWN)
        spill = (refs[:-1] == UNKNOWN).nonzero().squeeze(-1)
        spill_owner = [idx[spill]] if spill.numel() else []
        spill_frames = [{k: v[spill] for k, v in nxt.items()}] if spill.numel() else []

        idx_list = idx.tolist()
        written = set(idx_list)
        length = len(self)
        if self.initialized and length > 0:
            ref_col = self._storage.get(_REF)
            # The newest row of the previous write: resolve it against this write's 1st row.
            p = self._pending_pos
            if self._pending is not None and p not in written:
                first = {k: v[:1] for k, v in obs.items()}
                if idx_list[0] == (p + 1) % cap and self._successor_match(self._pending, first)[0]:
                    ref_col[p] = SUCCESSOR
                else:
                    spill_owner.insert(0, torch.tensor([p]))
                    spill_frames.insert(0, self._pending)
            # A row whose successor slot is overwritten (out of ring order) loses its frame.
            for q in ((i - 1) % cap for i in idx_list):
                if q not in written and q != p and q < length and ref_col[q] == SUCCESSOR:
                    ref_col[q] = UNKNOWN
        self._pending = {k: v[n - 1 :].clone() for k, v in nxt.items()}
        self._pending_pos = idx_list[-1]
        if spill_owner:
            owners = torch.cat(spill_owner)
            frames = {k: torch.cat([f[k] for f in spill_frames]) for k in self._keys}
            slots = self._spill(owners, frames, written)
            pos_in_write = {i: j for j, i in enumerate(idx_list)}
            for owner, slot in zip(owners.tolist(), slots.tolist()):
                if owner in pos_in_write:
                    refs[pos_in_write[owner]] = slot
                elif slot >= 0:
                    self._storage.get(_REF)[owner] = slot
        return refs

    def _spill(
        self, owners: torch.Tensor, next_frames: dict[str, torch.Tensor], written: set[int]
    ) -> torch.Tensor:
        """Write next frames to the side ring; return their slots (-2 where none was kept)."""
        m = owners.numel()
        keep = min(m, self.side_capacity)
        slots = torch.full((m,), UNKNOWN, dtype=torch.long)
        slots[m - keep :] = (self._side_cursor + torch.arange(keep)) % self.side_capacity
        self._side_cursor = (self._side_cursor + keep) % self.side_capacity
        new = slots[m - keep :]
        if self._side.initialized and len(self._side) > 0 and self.initialized:
            # Recycled slots: their previous rows can no longer be rebuilt.
            known = new[new < len(self._side)]
            old_owner = self._side._storage.get(_OWNER)[known]
            ref_col = self._storage.get(_REF)
            length = len(self)
            for slot, o in zip(known.tolist(), old_owner.tolist()):
                if o not in written and 0 <= o < length and ref_col[o] == slot:
                    ref_col[o] = UNKNOWN
        side = TensorDict({self._next(k): v[m - keep :] for k, v in next_frames.items()}, [keep])
        side.set(_OWNER, owners[m - keep :])
        self._side.set(new, side)
        return slots

    # -- read --------------------------------------------------------------------------
    def _positions(self, index: Any) -> torch.Tensor:
        if isinstance(index, torch.Tensor) and index.dtype == torch.long:
            return index % max(self._len_along_dim0, 1)
        return torch.arange(self._len_along_dim0)[index]

    def get(self, index: int | Sequence[int] | slice | torch.Tensor) -> TensorDictBase:
        out = super().get(index)
        if not self.compact:
            return out
        pos = self._positions(index)
        scalar = pos.ndim == 0
        if scalar:
            out = out.unsqueeze(0)
        batch_shape = out.batch_size
        out = out.reshape(-1)
        pos = pos.reshape(-1)
        refs = out.get(_REF)
        # a slice reads a locked view of the memmap: rebuild into a new (unlocked) dict
        out = out.exclude(_REF).clone(recurse=False).unlock_()
        side_rows = (refs >= 0).nonzero().squeeze(-1)
        unknown_rows = (refs == UNKNOWN).nonzero().squeeze(-1)
        pending_rows = unknown_rows[pos[unknown_rows] == self._pending_pos]
        # One gather from the successor slots for every row (the cost of reading a plain
        # storage's next frames), then patch the few rows whose frame lives elsewhere.
        succ_pos = (pos + 1) % self.max_size
        for key in self._keys:
            frames = self._storage.get(key)[succ_pos]
            if side_rows.numel():
                frames[side_rows] = self._side._storage.get(self._next(key))[refs[side_rows]]
            if unknown_rows.numel():
                frames[unknown_rows] = 0  # never sampled: no stale frame leaks out
            if self._pending is not None and pending_rows.numel():
                frames[pending_rows] = self._pending[key][0]
            out.set(self._next(key), torch.as_tensor(frames))
        out = out.reshape(batch_shape)
        return out[0] if scalar else out

    # -- validity, sampling ------------------------------------------------------------
    def valid_mask(self, index: torch.Tensor | None = None) -> torch.Tensor:
        """Whether each row (or ``index``'s rows) has a known next observation on disk."""
        if not self.compact:
            n = len(self) if index is None else len(index)
            return torch.ones(n, dtype=torch.bool)
        ref = self._storage.get(_REF)
        ref = ref[: len(self)] if index is None else ref[index]
        return torch.as_tensor(ref) != UNKNOWN

    def num_valid(self) -> int:
        """Number of rows that can be sampled."""
        return int(self.valid_mask().sum()) if len(self) else 0

    def random_valid_index(self, batch_size: int) -> torch.Tensor:
        """Uniform random indices over the valid rows.

        Rejection sampling: invalid rows are a few per write (the newest row, recycled
        side slots), so redrawing them costs next to nothing and keeps the draw uniform.
        """
        if len(self) == 0:
            raise RuntimeError("Cannot sample from an empty storage.")
        index = Storage._rand_given_ndim(self, batch_size)
        for _ in range(16):
            bad = ~self.valid_mask(index)
            if not bad.any():
                return index
            index[bad] = Storage._rand_given_ndim(self, int(bad.sum()))
        valid = self.valid_mask().nonzero().squeeze(-1)
        if valid.numel() == 0:
            raise RuntimeError(
                "No transition with a known next observation yet (the newest row waits "
                "for its successor): write more before sampling."
            )
        pick = torch.randint(valid.numel(), (batch_size,), generator=self._rng)
        return valid[pick]

    def _rand_given_ndim(self, batch_size: int) -> torch.Tensor:
        # TorchRL's RandomSampler draws through this hook: route it to the valid rows so
        # a buffer built with the default sampler never serves an unknown next frame.
        return self.random_valid_index(batch_size)

    # -- checkpointing -----------------------------------------------------------------
    def _meta(self) -> dict[str, Any]:
        return {
            "keys": list(self._keys) if self._keys is not None else None,
            "side_cursor": self._side_cursor,
            "pending_pos": self._pending_pos,
            "side_capacity": self.side_capacity,
        }

    def _set_meta(self, meta: dict[str, Any], pending: dict[str, torch.Tensor] | None) -> None:
        if meta["side_capacity"] != self.side_capacity:
            raise ValueError(
                f"checkpoint side capacity {meta['side_capacity']} != {self.side_capacity}"
            )
        self._keys = tuple(meta["keys"]) if meta["keys"] is not None else None
        self._side_cursor = int(meta["side_cursor"])
        self._pending_pos = int(meta["pending_pos"])
        self._pending = pending

    def dumps(self, path: str | os.PathLike) -> None:
        """Write the rows (TorchRL's layout), the side storage and the pending frame."""
        path = Path(path)
        super().dumps(path)
        if self._side.initialized:
            self._side.dumps(path / _SIDE_DIR)
        if self._pending is not None:
            torch.save(self._pending, path / _PENDING)
        (path / _META).write_text(json.dumps(self._meta()))

    def loads(self, path: str | os.PathLike) -> None:
        path = Path(path)
        super().loads(path)
        if (path / _SIDE_DIR).is_dir():
            self._side.loads(path / _SIDE_DIR)
        pending = None
        if (path / _PENDING).exists():
            pending = torch.load(path / _PENDING)
        self._set_meta(json.loads((path / _META).read_text()), pending)

    def state_dict(self) -> dict[str, Any]:
        return {
            "main": super().state_dict(),
            "side": self._side.state_dict(),
            "meta": self._meta(),
            "pending": self._pending,
        }

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        super().load_state_dict(state_dict["main"])
        self._side.load_state_dict(state_dict["side"])
        self._set_meta(state_dict["meta"], state_dict["pending"])

    def _empty(self) -> None:
        super()._empty()
        self._side._empty()
        self._side_cursor, self._pending, self._pending_pos = 0, None, -1

    def cleanup(self) -> bool:
        side = self._side.cleanup()
        return super().cleanup() or side


class CompactRandomSampler(RandomSampler):
    """Uniform sampling over the rows of a :class:`CompactPixelStorage` that can be served.

    :class:`CompactPixelStorage` already routes TorchRL's default
    :class:`~torchrl.data.RandomSampler` to its valid rows; this class makes the choice
    explicit (and refuses a storage that cannot tell valid rows apart).

    Example:
        >>> sampler = CompactRandomSampler()
        >>> isinstance(sampler, RandomSampler)
        True
    """

    def sample(self, storage: Storage, batch_size: int) -> tuple[torch.Tensor, dict]:
        if not isinstance(storage, CompactPixelStorage):
            raise TypeError(f"{type(self).__name__} needs a CompactPixelStorage")
        return storage.random_valid_index(batch_size), {}


def _compact_storage(
    capacity: int,
    z: int,
    scratch_dir: str | os.PathLike | None,
    pixel_keys: Sequence[str],
    side_fraction: float,
) -> CompactPixelStorage:
    sub = None if scratch_dir is None else Path(scratch_dir) / f"milestone_{z}"
    return CompactPixelStorage(
        capacity, pixel_keys=pixel_keys, side_fraction=side_fraction, scratch_dir=sub
    )


def make_compact_storage(
    scratch_dir: str | os.PathLike | None = None,
    pixel_keys: Sequence[str] = ("cam0", "cam1"),
    side_fraction: float = 0.04,
) -> Callable[[int, int], CompactPixelStorage]:
    """A ``(capacity, milestone) -> Storage`` factory for ``MilestoneReplayBuffers``.

    Milestone z writes in ``scratch_dir/milestone_z`` (as ``make_storage("memmap")``).
    Pair it with ``sampler_factory=lambda z: CompactRandomSampler()`` (optional: the
    storage already keeps TorchRL's default sampler off invalid rows).

    Example:
        >>> factory = make_compact_storage(pixel_keys=("cam0",))
        >>> type(factory(100, 0)).__name__, factory(100, 0).side_capacity
        ('CompactPixelStorage', 4)
    """
    return functools.partial(
        _compact_storage,
        scratch_dir=scratch_dir,
        pixel_keys=tuple(pixel_keys),
        side_fraction=side_fraction,
    )
