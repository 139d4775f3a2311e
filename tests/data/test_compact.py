"""CompactPixelStorage: pixels stored once, next frames rebuilt exactly, invalid rows never sampled."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict, assert_close
from torchrl.collectors import Collector
from torchrl.data import LazyMemmapStorage, LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs import TransformedEnv

from avail_torchrl.data.compact import (
    SUCCESSOR,
    UNKNOWN,
    CompactPixelStorage,
    CompactRandomSampler,
    make_compact_storage,
    storage_nbytes,
)
from avail_torchrl.data.milestone_buffers import MilestoneReplayBuffers, make_storage
from avail_torchrl.modules.task_predictors import NaiveTaskPredictor
from avail_torchrl.transforms.task_switch import TaskSwitch

from toy_envs import ToyPixelEnv

CAMS = ("cam0", "cam1")


class FrameStream:
    """Reset-free pixel trajectories cut into segments, as one buffer B_z receives them.

    Consecutive segments of one buffer usually do not continue each other (the other
    milestones' segments ran in between): ``jump`` starts the next segment on a fresh
    frame. The last step of each segment has ``("next", "done")`` set.
    """

    def __init__(self, seed: int, size: int = 4) -> None:
        self.gen = torch.Generator().manual_seed(seed)
        self.size = size
        self.frame = self._new()
        self.t = 0

    def _new(self) -> dict[str, torch.Tensor]:
        return {
            k: torch.randint(0, 256, (self.size, self.size, 3), generator=self.gen).to(torch.uint8)
            for k in CAMS
        }

    def segment(self, length: int, jump: bool, done: bool = True) -> TensorDict:
        if jump:
            self.frame = self._new()
        rows = []
        for i in range(length):
            nxt = self._new()
            self.t += 1
            rows.append(
                TensorDict(
                    {
                        **self.frame,
                        "state": torch.full((3,), float(self.t)),
                        "action": torch.randn(2, generator=self.gen),
                        "next": {
                            **nxt,
                            "state": torch.full((3,), float(self.t + 1)),
                            "reward": torch.randn(1, generator=self.gen),
                            "done": torch.tensor([done and i == length - 1]),
                        },
                    },
                    [],
                )
            )
            self.frame = nxt
        return torch.stack(rows)


def _random_writes(seed: int, n_rows: int, max_seg: int = 12):
    """Batches of random segment lengths, random extend splits (a segment across calls)."""
    stream = FrameStream(seed)
    gen = torch.Generator().manual_seed(seed + 100)
    data = []
    while sum(len(d) for d in data) < n_rows:
        length = int(torch.randint(1, max_seg + 1, (1,), generator=gen))
        jump = bool(torch.rand(1, generator=gen) < 0.7)  # else: the same env continues
        data.append(stream.segment(length, jump=jump))
    data = torch.cat(data)
    cuts = torch.randint(1, 9, (len(data),), generator=gen).cumsum(0)
    cuts = [0, *[int(c) for c in cuts if c < len(data)], len(data)]
    return [data[a:b] for a, b in zip(cuts[:-1], cuts[1:])]


def _buffers(capacity: int, tmp_path=None, **kw):
    scratch = None if tmp_path is None else tmp_path / "compact"
    compact = TensorDictReplayBuffer(
        storage=CompactPixelStorage(capacity, scratch_dir=scratch, **kw),
        sampler=CompactRandomSampler(),
        batch_size=16,
    )
    plain = TensorDictReplayBuffer(storage=LazyTensorStorage(capacity), batch_size=16)
    return compact, plain


def _check_rows(compact: TensorDictReplayBuffer, plain: TensorDictReplayBuffer, index):
    got = compact.storage.get(index)
    want = plain.storage.get(index)
    assert set(got.keys(True, True)) == set(want.keys(True, True))
    assert_close(got, want, rtol=0, atol=0)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_rebuilt_next_frames_equal_written_with_wraparound(seed):
    compact, plain = _buffers(37, side_capacity=37)
    for batch in _random_writes(seed, 150):
        compact.extend(batch)
        plain.extend(batch)
        storage = compact.storage
        valid = storage.valid_mask().nonzero().squeeze(-1)
        # only the newest row waits for its successor (side storage large enough here)
        assert len(storage) - valid.numel() <= 1
        _check_rows(compact, plain, valid)
        # the newest row is still served exactly by get (frame held in memory)
        _check_rows(compact, plain, torch.arange(len(storage)))
    # the ring wrapped several times and frames were really dropped from the rows
    refs = storage._storage["_next_ref"]
    assert (refs == SUCCESSOR).sum() > 20 and (refs >= 0).sum() > 0
    assert ("next", "cam0") not in storage._storage.keys(True)
    # slices and ints read like the plain storage
    _check_rows(compact, plain, slice(None))
    _check_rows(compact, plain, 5)


def test_samples_never_include_unknown_rows_and_are_exact():
    compact, plain = _buffers(40, side_capacity=2)  # tiny side ring: slots get recycled
    default = TensorDictReplayBuffer(storage=compact.storage, batch_size=64)  # RandomSampler
    for batch in _random_writes(3, 120, max_seg=4):
        compact.extend(batch)
        plain.extend(batch)
        if compact.storage.num_valid() == 0:
            continue
        for rb in (compact, default):
            sample = rb.sample(64)
            idx = sample["index"]
            assert compact.storage.valid_mask(idx).all()
            ref = plain.storage.get(idx)
            for key in CAMS:
                assert torch.equal(sample["next", key], ref["next", key])
    storage = compact.storage
    n_unknown = int((storage._storage["_next_ref"] == UNKNOWN).sum())
    assert n_unknown > 1  # recycled side slots made rows unservable...
    assert storage.num_valid() == len(storage) - n_unknown  # ...and only those


def test_single_newest_row_is_not_sampled():
    stream = FrameStream(0)
    rb = TensorDictReplayBuffer(
        storage=CompactPixelStorage(10), sampler=CompactRandomSampler(), batch_size=4
    )
    rb.extend(stream.segment(1, jump=True, done=False))
    with pytest.raises(RuntimeError, match="known next observation"):
        rb.sample()
    rb.extend(stream.segment(3, jump=False, done=False))
    assert rb.storage.num_valid() == 3
    assert set(rb.sample(200)["index"].tolist()) == {0, 1, 2}


def test_done_row_whose_successor_shows_the_same_frame_uses_no_side_slot():
    # K = 1 baselines: the next segment continues in the same buffer, frames match
    stream = FrameStream(0)
    compact, plain = _buffers(50)
    for _ in range(4):
        seg = stream.segment(10, jump=False, done=True)
        compact.extend(seg)
        plain.extend(seg)
    assert len(compact.storage._side) == 0
    _check_rows(compact, plain, torch.arange(39))


def test_dumps_loads_roundtrip_and_resume(tmp_path):
    writes = _random_writes(4, 90)
    compact, plain = _buffers(30, tmp_path, side_capacity=8)
    for batch in writes[:-1]:
        compact.extend(batch)
        plain.extend(batch)
    compact.dumps(tmp_path / "ckpt")
    # a fresh process: new storage in another scratch folder, loaded from the checkpoint
    resumed = TensorDictReplayBuffer(
        storage=CompactPixelStorage(30, side_capacity=8, scratch_dir=tmp_path / "resumed"),
        sampler=CompactRandomSampler(),
        batch_size=16,
    )
    resumed.loads(tmp_path / "ckpt")
    assert len(resumed) == len(plain)
    assert torch.equal(resumed.storage.valid_mask(), compact.storage.valid_mask())
    assert len(resumed.storage._side) == len(compact.storage._side) > 0
    _check_rows(resumed, plain, torch.arange(len(plain)))
    # the resumed run continues: its first row decides the pending row's next frame
    last = writes[-1]
    resumed.extend(last)
    plain.extend(last)
    _check_rows(resumed, plain, resumed.storage.valid_mask().nonzero().squeeze(-1))
    # a restart on another frame (the pending frame goes to the side storage)
    restart = FrameStream(99).segment(5, jump=True)
    pending_pos = resumed.storage._pending_pos
    resumed.extend(restart)
    plain.extend(restart)
    assert resumed.storage._storage["_next_ref"][pending_pos] >= 0  # spilled, still served
    assert resumed.storage.num_valid() == len(resumed) - 1
    _check_rows(resumed, plain, resumed.storage.valid_mask().nonzero().squeeze(-1))
    # state_dict round trip too
    other = CompactPixelStorage(30, side_capacity=8)
    other.load_state_dict(resumed.storage.state_dict())
    assert_close(other.get(torch.arange(30)), plain.storage.get(torch.arange(30)), rtol=0, atol=0)


def test_milestone_buffers_with_collector_and_checkpoint(tmp_path):
    k = 2
    env = TransformedEnv(
        ToyPixelEnv(seed=0, image_size=8), TaskSwitch(NaiveTaskPredictor(k), horizons=[5, 7])
    )
    collector = Collector(
        env, None, frames_per_batch=11, total_frames=88, auto_register_policy_transforms=False
    )
    compact = MilestoneReplayBuffers(
        k,
        capacity=30,
        batch_size=32,
        storage_factory=make_compact_storage(tmp_path / "live"),
        sampler_factory=lambda z: CompactRandomSampler(),
    )
    plain = MilestoneReplayBuffers(k, capacity=30, batch_size=32)
    for batch in collector:
        compact.extend(batch.reshape(-1))
        plain.extend(batch.reshape(-1))
    collector.shutdown()
    for z in range(k):
        rb, ref = compact.buffers[z], plain.buffers[z]
        sample = compact.sample_milestone(z)
        assert (sample["milestone"] == z).all()
        want = ref.storage.get(sample["index"])
        for key in ("cam0", "cam1"):
            assert torch.equal(sample["next", key], want["next", key])
        # reset-free segments within B_z: most frames come from the successor row
        assert (rb.storage._storage["_next_ref"] == SUCCESSOR).float().mean() > 0.6
    compact.dumps(tmp_path / "ckpt")
    again = MilestoneReplayBuffers(
        k,
        capacity=30,
        batch_size=32,
        storage_factory=make_compact_storage(tmp_path / "live2"),
        sampler_factory=lambda z: CompactRandomSampler(),
    )
    again.loads(tmp_path / "ckpt")
    for z in range(k):
        restored = again.buffers[z].storage
        assert torch.equal(restored.valid_mask(), compact.buffers[z].storage.valid_mask())
        valid = restored.valid_mask().nonzero().squeeze(-1)
        assert valid.numel() > 20
        assert_close(restored.get(valid), plain.buffers[z].storage.get(valid), rtol=0, atol=0)


def _paper_scale_segments(n_segments: int, horizon: int = 100, size: int = 84) -> TensorDict:
    """Transitions with ValvePickup-v0's layout (two 84x84 cameras, state 29, action 22)."""
    n = horizon
    frames = torch.randint(0, 256, (n + 1, size, size, 3), dtype=torch.uint8)
    done = torch.zeros(n, 1, dtype=torch.bool)
    done[-1] = True
    seg = TensorDict(
        {
            "cam0": frames[:-1],
            "cam1": frames[:-1].flip(-2),
            "state": torch.randn(n, 29),
            "action": torch.randn(n, 22),
            "milestone": torch.zeros(n, dtype=torch.long),
            "segment_step": torch.arange(n),
            "next": {
                "cam0": frames[1:],
                "cam1": frames[1:].flip(-2),
                "state": torch.randn(n, 29),
                "reward": torch.randn(n, 1),
                "done": done,
                "terminated": torch.zeros(n, 1, dtype=torch.bool),
                "truncated": done,
            },
        },
        [n],
    )
    return seg


def test_bytes_per_transition_within_goal(tmp_path):
    capacity = 1000
    compact = TensorDictReplayBuffer(
        storage=CompactPixelStorage(capacity, scratch_dir=tmp_path / "c"), batch_size=4
    )
    plain = TensorDictReplayBuffer(
        storage=LazyMemmapStorage(capacity, scratch_dir=tmp_path / "p"), batch_size=4
    )
    for _ in range(capacity // 100):
        seg = _paper_scale_segments(1)
        compact.extend(seg)
        plain.extend(seg)
    obs_bytes = 2 * 84 * 84 * 3 + 29 * 4
    ratio = storage_nbytes(compact.storage) / capacity / obs_bytes
    plain_ratio = storage_nbytes(plain.storage) / capacity / obs_bytes
    assert ratio <= 1.1, ratio
    assert plain_ratio > 1.9, plain_ratio
    # every segment end found a side slot: all rows but the newest can be sampled
    assert compact.storage.num_valid() == capacity - 1


def test_state_only_data_passes_through():
    storage = CompactPixelStorage(10)
    rb = TensorDictReplayBuffer(storage=storage, batch_size=4)
    data = TensorDict({"state": torch.randn(5, 3), ("next", "state"): torch.randn(5, 3)}, [5])
    rb.extend(data)
    assert not storage.compact and storage.num_valid() == 5
    assert_close(rb[:], data.set("index", torch.arange(5)), rtol=0, atol=0)
    assert make_storage  # the plain factory stays available for state-only profiles


def test_resume_on_the_same_frame_links_and_out_of_order_overwrite_invalidates(tmp_path):
    stream = FrameStream(5)
    compact, plain = _buffers(20, side_capacity=4)
    first = stream.segment(6, jump=True, done=False)
    compact.extend(first)
    plain.extend(first)
    compact.dumps(tmp_path / "ckpt")
    resumed = TensorDictReplayBuffer(storage=CompactPixelStorage(20, side_capacity=4))
    resumed.loads(tmp_path / "ckpt")
    more = stream.segment(4, jump=False, done=False)  # the env goes on where it stopped
    resumed.extend(more)
    plain.extend(more)
    storage = resumed.storage
    assert storage._storage["_next_ref"][5] == SUCCESSOR
    _check_rows(resumed, plain, torch.arange(9))
    # overwrite slot 3 out of ring order: row 2 can no longer take its frame from slot 3
    other = FrameStream(6).segment(1, jump=True, done=False)[0]
    storage[3] = other
    plain.storage[3] = other
    assert not storage.valid_mask(torch.tensor([2]))[0]
    valid = storage.valid_mask().nonzero().squeeze(-1)
    # row 2 lost its frame; row 3 is now the newest (pending); the old newest row 9 was
    # moved to the side storage, so it stays servable
    assert set(range(10)) - set(valid.tolist()) == {2, 3}
    _check_rows(resumed, plain, valid)
