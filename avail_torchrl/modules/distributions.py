"""Action distributions of the DroQ actors.

:class:`FastTanhNormal` is TorchRL's :class:`~torchrl.modules.TanhNormal` (the SAC policy
distribution of Haarnoja et al. 2018, appendix C) with its reparameterised sample-and-score,
the call SAC's actor loss and target make twice per update, written out in closed form.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import distributions as D
from torchrl.modules import TanhNormal
from torchrl.modules.distributions.continuous import SafeTanhTransform

_LOG_SQRT_2PI = 0.5 * math.log(2 * math.pi)
_LOG_2 = math.log(2.0)


class FastTanhNormal(TanhNormal):
    """TorchRL's ``TanhNormal`` whose ``rsample_and_log_prob`` is one closed-form expression.

    ``TanhNormal.rsample_and_log_prob`` draws the pre-tanh value through ``Independent`` and
    ``Normal``, squashes it through the transform chain and asks each transform for its
    log-determinant: 0.6-0.8 ms per call for a 128 x 4 batch on one CPU core, against ~0.4 ms
    for the same arithmetic written out (the difference, twice, is ~4 % of a ``valve_lite``
    DroQ update; ``bench/updates.py``).
    This class computes, from the same standard-normal draw ``eps`` (same generator calls,
    hence the same action for the same seed)::

        u = loc + scale * eps
        a = (high + low) / 2 + (high - low) / 2 * safe_tanh(u)
        log pi(a) = sum_event [ -eps^2 / 2 - log scale - log sqrt(2 pi)
                                - 2 (log 2 - u - softplus(-2 u)) - log((high - low) / 2) ]

    which is exactly what ``TanhNormal`` computes (the Normal log-density at ``u``, the
    stable tanh log-Jacobian of ``torch.distributions.TanhTransform``, the affine rescaling
    when the bounds are not [-1, 1], and ``safe_tanh``'s clamp of the action to
    1 - float resolution) up to float rounding; the tests compare both. One difference, in
    saturation only: where the clamp acts (|u| > 7.25 in float32) the gradient through the
    action is tanh's own, 1 - tanh(u)^2, where TorchRL's ``SafeTanh`` uses the clamped value;
    both are at most 2e-6 there. Everything else (construction, ``sample``,
    ``log_prob`` of given actions, ``deterministic_sample``) is ``TanhNormal``'s.

    Args: those of :class:`~torchrl.modules.TanhNormal`.

    Example:
        >>> loc, scale = torch.zeros(5, 2), torch.ones(5, 2)
        >>> dist = FastTanhNormal(loc, scale, low=-2.0, high=2.0)
        >>> action, log_prob = dist.rsample_and_log_prob()
        >>> action.shape, log_prob.shape
        (torch.Size([5, 2]), torch.Size([5]))
    """

    def rsample_and_log_prob(
        self, sample_shape: torch.Size | tuple[int, ...] = ()
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """A reparameterised action and its log-probability (see the class docstring)."""
        root = self.root_dist
        loc, scale = root.loc, root.scale
        # the draw Normal.rsample makes, so that seeded runs match TanhNormal's
        shape = torch.Size(sample_shape) + loc.shape
        eps = torch.empty(shape, dtype=loc.dtype, device=loc.device).normal_()
        u = loc + eps * scale
        tanh, affine = self._squash_parts()
        action = u.tanh()
        if isinstance(tanh, SafeTanhTransform):
            # TorchRL's safe tanh keeps the action off +-1; its autograd.Function costs
            # ~0.25 ms a call (argument binding), so clamp the value and keep tanh's gradient
            lim = 1.0 - torch.finfo(action.dtype).resolution
            action = action - (action - action.clamp(-lim, lim)).detach()
        log_prob = (
            -0.5 * eps.pow(2)
            - scale.log()
            - _LOG_SQRT_2PI
            - 2.0 * (_LOG_2 - u - F.softplus(-2.0 * u))
        )
        if affine is not None:
            action = affine.loc + affine.scale * action
            log_prob = log_prob - torch.as_tensor(affine.scale).abs().log()
        if self._event_dims:
            log_prob = log_prob.sum(tuple(range(-self._event_dims, 0)))
        return action, log_prob

    def _squash_parts(self) -> tuple[D.Transform, D.AffineTransform | None]:
        """The tanh transform and, for bounds other than [-1, 1], the affine rescaling."""
        t = self._t
        if isinstance(t, D.ComposeTransform):
            tanh, affine = t.parts
            return tanh, affine
        return t, None
