"""DrQ random-shift image augmentation, as a function, inside losses and as a TorchRL transform.

DrQ (Kostrikov, Yarats and Fergus 2020, "Image Augmentation Is All You Need") pads each
image by ``pad`` pixels, repeating the boundary pixels, and crops a random window of the
original size back out: every image of a batch moves by its own integer shift in
``[-pad, pad]`` along each axis. AVAIL (appendix "Reinforcement Learning from Images")
applies it to the agent's observations and to the VICE classifier's positives.

Replicate-padding followed by a crop equals reading the original image at clamped
coordinates, so :func:`random_shift` gathers rows and columns with clamped indices and never
materialises the padded image. ``gather`` works on any dtype, so ``uint8`` images stay
``uint8`` (cheap in replay buffers; :class:`~avail_torchrl.modules.encoders.PixelEncoder`
scales them). DrQ-v2 shifts by fractional amounts with a bilinear ``grid_sample``; we keep
DrQ's integer shift, which the paper describes ("pad ... with boundary pixels before taking a
random crop").
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.envs.transforms import Transform

__all__ = ["RandomShift", "random_shift", "sample_shifts", "shift_images"]

#: DrQ's padding for 84 x 84 images.
DEFAULT_PAD = 4


def sample_shifts(
    batch_shape: Sequence[int] | torch.Size,
    pad: int = DEFAULT_PAD,
    *,
    device: torch.device | str | None = None,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """Draw one ``(dy, dx)`` integer shift per image, uniformly in ``[-pad, pad]``.

    Args:
        batch_shape: the leading (batch) shape of the images to shift.
        pad: largest shift in pixels along each axis.
        device: where to put the shifts.
        generator: optional RNG for reproducible shifts.

    Returns:
        a ``long`` tensor of shape ``(*batch_shape, 2)``.

    Example:
        >>> sample_shifts((5,), pad=4).shape
        torch.Size([5, 2])
    """
    return torch.randint(
        -pad, pad + 1, (*batch_shape, 2), device=device, generator=generator, dtype=torch.long
    )


def shift_images(
    images: torch.Tensor, shifts: torch.Tensor, *, channels_last: bool = False
) -> torch.Tensor:
    """Shift each image by its own integer ``(dy, dx)``, repeating border pixels.

    ``out[..., i, j] = images[..., clamp(i + dy, 0, H - 1), clamp(j + dx, 0, W - 1)]``, which
    is DrQ's replicate-pad-then-crop with the crop window offset by ``(pad + dy, pad + dx)``.

    Args:
        images: ``(..., C, H, W)`` images (``(..., H, W, C)`` with ``channels_last``), any dtype.
        shifts: ``long`` tensor ``(..., 2)`` whose leading shape is the images' batch shape
            (everything before the three image dimensions).
        channels_last: whether images are in the camera layout ``(..., H, W, C)``.

    Returns:
        the shifted images, same shape, dtype and layout as ``images``.

    Example:
        >>> x = torch.arange(16, dtype=torch.uint8).reshape(1, 1, 4, 4)
        >>> shift_images(x, torch.tensor([[1, 0]]))[0, 0, :, 0]
        tensor([ 4,  8, 12, 12], dtype=torch.uint8)
    """
    if images.ndim < 3:
        raise ValueError(f"images need at least 3 dims (C, H, W), got shape {images.shape}")
    x = images.movedim(-1, -3) if channels_last else images
    batch = x.shape[:-3]
    if shifts.shape != (*batch, 2):
        raise ValueError(f"shifts must have shape {(*batch, 2)}, got {tuple(shifts.shape)}")
    c, h, w = x.shape[-3:]
    x = x.reshape(-1, c, h, w)
    shifts = shifts.reshape(-1, 2).to(x.device)
    n = x.shape[0]
    rows = (torch.arange(h, device=x.device) + shifts[:, :1]).clamp_(0, h - 1)  # (n, h)
    cols = (torch.arange(w, device=x.device) + shifts[:, 1:]).clamp_(0, w - 1)  # (n, w)
    # One gather over the flattened (h * w) plane: it keeps any dtype and reads each
    # pixel once (5x faster here than advanced indexing or replicate-padding a copy).
    index = (rows.view(n, h, 1) * w + cols.view(n, 1, w)).view(n, 1, h * w).expand(n, c, h * w)
    x = x.reshape(n, c, h * w).gather(-1, index)
    x = x.reshape(*batch, c, h, w)
    return x.movedim(-3, -1) if channels_last else x


def random_shift(
    images: torch.Tensor,
    pad: int = DEFAULT_PAD,
    *,
    channels_last: bool = False,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """DrQ random shift: every image of the batch moves by its own shift in ``[-pad, pad]``.

    Args:
        images: ``(..., C, H, W)`` (or ``(..., H, W, C)`` with ``channels_last``), ``uint8``
            or float; every leading index is one image with its own shift.
        pad: replicate-padding size, i.e. the largest shift (DrQ: 4 at 84 x 84).
        channels_last: whether images are in the camera layout ``(..., H, W, C)``.
        generator: optional RNG.

    Returns:
        shifted images with the input's shape, dtype and layout.

    Example:
        >>> x = torch.randint(0, 255, (8, 6, 84, 84), dtype=torch.uint8)
        >>> y = random_shift(x)
        >>> y.shape, y.dtype
        (torch.Size([8, 6, 84, 84]), torch.uint8)
    """
    if pad == 0:
        return images
    batch = images.shape[:-3]
    shifts = sample_shifts(batch, pad, device=images.device, generator=generator)
    return shift_images(images, shifts, channels_last=channels_last)


class RandomShift(Transform):
    """DrQ random-shift augmentation (Kostrikov et al. 2020) as a TorchRL transform.

    Each image (each index of the leading batch dimensions) is replicate-padded by ``pad``
    pixels and randomly cropped back to its size, with a fresh shift at every call. Shapes,
    dtypes and specs are unchanged, so no spec is transformed.

    Where it runs:

    - appended to a replay buffer (``rb.append_transform(RandomShift(...))``): ``forward``
      sees whole transitions, so name both ``"cam0"`` and ``("next", "cam0")`` in ``in_keys``
      to shift observations and next observations (independently, as DrQ does);
    - offline on any tensordict, or directly on a tensor: ``t(images)`` shifts a tensor
      (handy inside losses, e.g. the VICE classifier's positives);
    - inside an env, on reset and step outputs. That is rarely wanted for the agent's own
      observations, but works (keys are then relative to ``"next"``).

    It stays active in ``eval()`` mode on purpose: :meth:`ReplayBuffer.append_transform`
    puts transforms in eval mode.

    Args:
        in_keys: image entries to shift. Defaults to ``("cam0", "cam1")``, the camera keys of
            ``docs/conventions.md``.
        out_keys: where to write the shifted images; defaults to ``in_keys`` (in place).
        pad: replicate-padding size = largest shift, in pixels (DrQ: 4 for 84 x 84).
        channels_last: ``True`` for the camera layout ``(..., H, W, 3)`` that envs and
            milestone sets store (default, to match ``in_keys``); ``False`` for network
            layout ``(..., C, H, W)``, e.g. after
            :func:`~avail_torchrl.modules.encoders.stack_cameras`.
        generator: optional RNG for reproducible shifts.

    Example:
        >>> from tensordict import TensorDict
        >>> td = TensorDict(
        ...     {"cam0": torch.zeros(4, 48, 48, 3, dtype=torch.uint8)}, batch_size=[4]
        ... )
        >>> RandomShift(in_keys=["cam0"])(td)["cam0"].shape
        torch.Size([4, 48, 48, 3])
        >>> RandomShift(channels_last=False)(torch.zeros(4, 6, 84, 84)).shape
        torch.Size([4, 6, 84, 84])
    """

    def __init__(
        self,
        in_keys: Sequence[NestedKey] | None = None,
        out_keys: Sequence[NestedKey] | None = None,
        *,
        pad: int = DEFAULT_PAD,
        channels_last: bool = True,
        generator: torch.Generator | None = None,
    ) -> None:
        if in_keys is None:
            in_keys = ["cam0", "cam1"]
        if out_keys is None:
            out_keys = list(in_keys)
        if pad < 0:
            raise ValueError(f"pad must be >= 0, got {pad}")
        super().__init__(in_keys=list(in_keys), out_keys=list(out_keys))
        self.pad = pad
        self.channels_last = channels_last
        self.generator = generator

    def shift(self, images: torch.Tensor) -> torch.Tensor:
        """Shift a tensor of images with this transform's ``pad`` and layout."""
        return random_shift(
            images, self.pad, channels_last=self.channels_last, generator=self.generator
        )

    def _apply_transform(self, obs: torch.Tensor) -> torch.Tensor:
        return self.shift(obs)

    def forward(self, tensordict: TensorDictBase | torch.Tensor) -> TensorDictBase | torch.Tensor:
        """Shift the ``in_keys`` of a tensordict, or a tensor of images directly."""
        if isinstance(tensordict, torch.Tensor):
            return self.shift(tensordict)
        # Shallow copy first: ``rb[:]`` hands transforms the storage's own tensordict
        # (LazyTensorStorage returns it for a full slice), so setting keys on it would
        # overwrite the raw data with augmented images.
        return super().forward(tensordict.copy())

    def _reset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        # Reset outputs are observations too; shift them like step outputs.
        return self._call(tensordict_reset)

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(in_keys={self.in_keys}, out_keys={self.out_keys}, "
            f"pad={self.pad}, channels_last={self.channels_last})"
        )
