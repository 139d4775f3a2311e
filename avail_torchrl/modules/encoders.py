"""Image encoders shared by the success classifiers, the task predictor and DroQ.

Images travel through the system as ``uint8`` arrays in the camera's layout
``(..., H, W, 3)``, one key per camera (see :mod:`avail_torchrl.milestones`). Networks
want one ``(..., 3 * n_cameras, H, W)`` float tensor: :func:`stack_cameras` builds it
(still ``uint8``, so random shifts and replay storage stay cheap) and
:class:`PixelEncoder` scales it to [-0.5, 0.5] before the convolutions.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn
from torchrl.modules import ConvNet


def stack_cameras(images: Sequence[torch.Tensor]) -> torch.Tensor:
    """Concatenate ``(..., H, W, 3)`` camera images into one ``(..., 3 * n, H, W)`` tensor.

    The dtype is kept (``uint8`` stays ``uint8``).

    Example:
        >>> cam0 = torch.zeros(8, 84, 84, 3, dtype=torch.uint8)
        >>> stack_cameras([cam0, cam0]).shape
        torch.Size([8, 6, 84, 84])
    """
    if not images:
        raise ValueError("stack_cameras needs at least one camera image")
    return torch.cat([img.movedim(-1, -3) for img in images], dim=-3)


def conv_output_size(size: int, kernel: int = 3, stride: int = 1) -> int:
    """Side length after an unpadded convolution."""
    return (size - kernel) // stride + 1


class PixelEncoder(nn.Module):
    """The paper's base encoder: Conv(3, 3, 32, 2) + 3 x Conv(3, 3, 32, 1), ReLU.

    Appendix table "Shared RL Hyperparameters" gives the convolutions. The paper is silent
    on what follows them; we follow DrQ (Kostrikov et al. 2020) and DrQ-v2 and project the
    flattened maps with Linear -> LayerNorm -> tanh to ``feature_dim`` features, which keeps
    the heads small (35 x 35 x 32 = 39,200 flat features at 84 x 84). ``feature_dim=None``
    returns the flat maps unprojected.

    Args:
        in_channels: channels of the stacked input, ``3 * n_cameras``.
        image_size: input side length (square images), e.g. 84.
        channels: filters per convolution (paper: 32).
        num_layers: number of convolutions; the first has stride 2 (paper: 4).
        feature_dim: size of the projection, or ``None`` for none (DrQ: 50).

    Example:
        >>> enc = PixelEncoder(in_channels=6, image_size=84)
        >>> x = torch.randint(0, 255, (4, 6, 84, 84), dtype=torch.uint8)
        >>> enc(x).shape
        torch.Size([4, 50])
    """

    def __init__(
        self,
        in_channels: int,
        image_size: int,
        channels: int = 32,
        num_layers: int = 4,
        feature_dim: int | None = 50,
    ) -> None:
        super().__init__()
        strides = [2] + [1] * (num_layers - 1)
        self.convnet = ConvNet(
            in_features=in_channels,
            num_cells=[channels] * num_layers,
            kernel_sizes=3,
            strides=strides,
            activation_class=nn.ReLU,
        )
        side = image_size
        for s in strides:
            side = conv_output_size(side, 3, s)
        if side <= 0:
            raise ValueError(f"image_size={image_size} is too small for {num_layers} convolutions")
        self.flat_dim = channels * side * side
        self.in_channels = in_channels
        self.image_size = image_size
        if feature_dim is None:
            self.projection = nn.Identity()
            self.out_features = self.flat_dim
        else:
            self.projection = nn.Sequential(
                nn.Linear(self.flat_dim, feature_dim), nn.LayerNorm(feature_dim), nn.Tanh()
            )
            self.out_features = feature_dim

    def forward(self, pixels: torch.Tensor) -> torch.Tensor:
        """Encode ``(..., C, H, W)`` images (``uint8`` in [0, 255] or float in [0, 1])."""
        if pixels.dtype == torch.uint8:
            pixels = pixels.float().div_(255.0)
        batch = pixels.shape[:-3]
        x = self.convnet((pixels - 0.5).reshape(-1, *pixels.shape[-3:]))
        return self.projection(x).reshape(*batch, -1)
