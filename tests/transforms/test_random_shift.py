"""RandomShift: DrQ's replicate-pad-then-crop shift, as a function and a TorchRL transform."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, ReplayBuffer

from avail_torchrl.transforms.random_shift import (
    RandomShift,
    random_shift,
    sample_shifts,
    shift_images,
)

from contract import TransformContract


def _reference_shift(img: torch.Tensor, dy: int, dx: int, pad: int) -> torch.Tensor:
    """DrQ's definition, literally: replicate-pad by ``pad``, crop at (pad + dy, pad + dx)."""
    c, h, w = img.shape
    padded = torch.nn.functional.pad(img[None].float(), (pad,) * 4, mode="replicate")[0]
    return padded[:, pad + dy : pad + dy + h, pad + dx : pad + dx + w].to(img.dtype)


def _recover_shift(src: torch.Tensor, out: torch.Tensor, pad: int) -> set[tuple[int, int]]:
    """All shifts within ``pad`` that map ``src`` (C, H, W) to ``out``."""
    return {
        (dy, dx)
        for dy in range(-pad, pad + 1)
        for dx in range(-pad, pad + 1)
        if torch.equal(_reference_shift(src, dy, dx, pad), out)
    }


def test_matches_replicate_pad_then_crop():
    torch.manual_seed(0)
    img = torch.randint(0, 255, (5, 3, 12, 10), dtype=torch.uint8)
    shifts = torch.tensor([[0, 0], [4, -4], [-3, 2], [1, 4], [-4, -1]])
    out = shift_images(img, shifts)
    for i, (dy, dx) in enumerate(shifts.tolist()):
        torch.testing.assert_close(out[i], _reference_shift(img[i], dy, dx, 4))


@pytest.mark.parametrize("dtype", [torch.uint8, torch.float32])
def test_shape_dtype_and_bounded_shift(dtype):
    torch.manual_seed(1)
    pad = 3
    img = (torch.rand(4, 2, 6, 16, 16) * 255).to(dtype)  # two leading batch dims
    out = random_shift(img, pad=pad)
    assert out.shape == img.shape and out.dtype == dtype
    flat_src, flat_out = img.reshape(-1, 6, 16, 16), out.reshape(-1, 6, 16, 16)
    for src, o in zip(flat_src, flat_out):
        # every output is some shift of its own input by at most pad pixels
        assert _recover_shift(src, o, pad), "output is not a bounded shift of the input"


def test_per_sample_shifts_differ():
    torch.manual_seed(2)
    # identical images in the batch: different outputs can only come from different shifts
    img = torch.randint(0, 255, (1, 3, 20, 20), dtype=torch.uint8).expand(64, 3, 20, 20)
    out = random_shift(img, pad=4)
    distinct = {o.numpy().tobytes() for o in out}
    assert len(distinct) > 20
    # the same shift across the channels of one image (one crop per image, as in DrQ)
    for src, o in zip(img[:8], out[:8]):
        assert _recover_shift(src, o, 4)


def test_sample_shifts_range_and_covering():
    s = sample_shifts((4000,), pad=2, generator=torch.Generator().manual_seed(0))
    assert s.shape == (4000, 2) and s.dtype == torch.long
    assert s.min() == -2 and s.max() == 2
    assert len({tuple(x) for x in s.tolist()}) == 25


def test_channels_last_equals_channels_first():
    torch.manual_seed(3)
    hwc = torch.randint(0, 255, (6, 16, 16, 3), dtype=torch.uint8)
    shifts = sample_shifts((6,), 4)
    out = shift_images(hwc, shifts, channels_last=True)
    assert out.shape == hwc.shape
    ref = shift_images(hwc.permute(0, 3, 1, 2), shifts).permute(0, 2, 3, 1)
    torch.testing.assert_close(out, ref)


def test_pad_zero_is_identity_and_bad_shapes_raise():
    img = torch.rand(2, 3, 8, 8)
    assert random_shift(img, pad=0) is img
    with pytest.raises(ValueError):
        shift_images(img, torch.zeros(3, 2, dtype=torch.long))
    with pytest.raises(ValueError):
        RandomShift(pad=-1)


def test_transform_on_tensor_and_generator_reproducible():
    x = torch.randint(0, 255, (8, 6, 20, 20), dtype=torch.uint8)
    a = RandomShift(channels_last=False, generator=torch.Generator().manual_seed(5))(x)
    b = RandomShift(channels_last=False, generator=torch.Generator().manual_seed(5))(x)
    assert torch.equal(a, b) and not torch.equal(a, x)


def test_replay_buffer_shifts_root_and_next_independently_storage_untouched():
    data = TensorDict(
        {
            "cam0": torch.randint(0, 255, (16, 16, 16, 3), dtype=torch.uint8),
            "state": torch.randn(16, 4),
        },
        [16],
    )
    data["next"] = data.clone()  # next image == image: only the shifts can tell them apart
    rb = ReplayBuffer(storage=LazyTensorStorage(16), batch_size=16)
    rb.append_transform(RandomShift(in_keys=["cam0", ("next", "cam0")], pad=4))
    rb.extend(data)
    sample = rb[:]
    raw = rb.storage[:]
    # storage is never augmented (rb[:] hands the transform the storage's own tensordict)
    assert torch.equal(raw["cam0"], data["cam0"])
    assert torch.equal(raw["next", "cam0"], data["next", "cam0"])
    assert torch.equal(sample["state"], data["state"])  # other keys untouched
    assert not torch.equal(sample["cam0"], sample["next", "cam0"])
    for i in range(4):
        src = data["cam0"][i].permute(2, 0, 1)
        assert _recover_shift(src, sample["cam0"][i].permute(2, 0, 1), 4)


def _make_shift() -> RandomShift:
    return RandomShift(in_keys=["cam0", "cam1"], pad=2)


class TestRandomShiftContract(TransformContract):
    """TorchRL's transform contract (envs, Serial/ParallelEnv, Compose, model, buffers)."""

    inverse_skip_reason = "RandomShift is an augmentation: it has no inverse"

    def make_transform(self):
        return _make_shift()

    def check_rollout(self, td):
        assert td["next", "cam0"].dtype == torch.uint8
        assert td["next", "cam0"].shape[-3:] == (16, 16, 3)

    def check_transition(self, td):
        assert td["cam0"].dtype == torch.uint8 and td["cam0"].shape[-3:] == (16, 16, 3)
