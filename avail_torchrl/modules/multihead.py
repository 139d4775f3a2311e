"""Per-milestone heads: K independent MLPs, each row routed to the head of its milestone.

AVAIL trains "a set of separate policies pi_z for each of the K sets of example images, with
separate critics Q_z and replay buffers B_z" (paper, "Algorithm Summary and Implementation
Details"). :class:`MilestoneMLP` holds the K heads of one network (actor or critic) in one
module, so that one TorchRL policy / one ``SACLoss`` serves every milestone: the tensordict's
``milestone`` entry (see ``docs/conventions.md``) picks the head of each batch element.

Design notes (why it is built this way):

* **One leaf per head, not one stacked leaf.** Every head owns its own parameters
  (``heads[z]`` is a TorchRL :class:`~torchrl.modules.MLP`). When a batch holds one
  milestone -- the usual case, since updates sample from one milestone's buffer B_z -- only
  ``heads[z]`` enters the graph, so the other heads' ``.grad`` stay ``None`` and Adam skips
  them. With a single stacked ``[K, ...]`` parameter the other heads would get zero
  gradients, yet Adam's running moments would keep moving them for tens of steps after every
  switch (and weight decay would shrink them): the heads would no longer be the paper's
  separately optimised networks. (Mixed batches pay for this with one call per milestone
  present instead of one batched matmul; with K = 3 heads that is cheap.)
* **Three routing paths, all vmap-safe.** TorchRL's ``SACLoss`` vmaps its critics over stacked
  critic parameters with ``in_dims=(None, 0)`` (``randomness="different"`` with dropout), so
  the ``milestone`` tensor it passes is a plain tensor even inside ``vmap``; that allows a
  data-dependent grouping:

  1. one milestone in the batch: a single call of ``heads[z]`` (no gather, no copy);
  2. several milestones: rows are sorted by milestone, each group runs through its head,
     and the outputs are put back in order (1x the compute of one head);
  3. ``milestone`` itself batched by ``vmap`` (data-dependent control flow impossible):
     every head runs on every row and the output of the row's head is gathered
     (K x the compute; gradients of the other heads are exact zeros).

  Path 1 costs one host sync per call; a caller that already knows the batch is one
  milestone's (a loss calls the actor and critics 6-8 times on rows of one batch) says so
  once with :func:`single_milestone`, and the heads skip the check.

* Hidden blocks are Linear -> Dropout -> LayerNorm -> activation, the DroQ order (Hiraoka
  et al. 2021), which is also what :class:`torchrl.modules.MLP` builds from ``dropout`` and
  ``norm_class`` (:func:`make_mlp`). The dropout layers are :class:`GeometricDropout`: the
  same masks' distribution, drawn from about ``p n`` instead of ``n`` random numbers on CPU
  (at DroQ's p = 0.01, ``bernoulli_`` was the largest non-matmul cost of a state update).
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Iterator, Sequence

import torch
from torch import nn
from torch.nn import functional as F
from torchrl.modules import MLP

__all__ = [
    "GeometricDropout",
    "MilestoneMLP",
    "make_mlp",
    "single_milestone",
    "sparse_dropout_mask",
]

#: Largest dropout rate for which :class:`GeometricDropout` draws sparse masks (measured on
#: one CPU core, 2 x 256 x 256 masks: 0.13 ms vs 1.2 ms at p = 0.01, 0.9 vs 1.6 ms at 0.2,
#: about even at 0.3).
SPARSE_DROPOUT_MAX_P = 0.25
#: Below this many elements the few extra ops of the sparse mask cost more than they save.
SPARSE_DROPOUT_MIN_NUMEL = 4096


def _is_functorch_wrapped(t: torch.Tensor) -> bool:
    """Whether ``t`` is a functorch wrapper (e.g. batched by ``vmap``): no ``.tolist()`` then."""
    return torch._C._functorch.is_functorch_wrapped_tensor(t)


class GeometricDropout(nn.Dropout):
    """:class:`torch.nn.Dropout` whose CPU masks cost O(p n) random numbers instead of O(n).

    Same distribution as ``nn.Dropout`` (inverted dropout: every element zeroed
    independently with probability ``p``, the others scaled by ``1 / (1 - p)``), drawn
    differently: the gaps between dropped elements of an i.i.d. Bernoulli(p) sequence are
    i.i.d. Geometric(p), so the dropped positions are the cumulative sums of about ``p n``
    geometric variates. At DroQ's ``p = 0.01`` that is 1 % of the random numbers
    ``bernoulli_`` draws; on these CPUs ``bernoulli_`` was ~15 % of a state-based DroQ
    update (``bench/updates.py``).

    The sparse path runs only where it is exact and faster: training mode, a CPU tensor of
    at least ``SPARSE_DROPOUT_MIN_NUMEL`` elements, ``0 < p <= SPARSE_DROPOUT_MAX_P``,
    outside ``torch.compile`` (whose fused kernels draw their own masks cheaply) and outside
    ``vmap`` (a mask drawn outside the vmapped dimension would be shared by every vmapped
    critic; there ``F.dropout`` with TorchRL's ``randomness="different"`` is used).
    Elsewhere it is ``nn.Dropout``. Being a subclass, TorchRL still recognises it as a
    random module (``vmap_randomness="different"``) and state dicts are unchanged.

    Args:
        p: probability of zeroing an element.
        inplace: as in :class:`torch.nn.Dropout`.

    Example:
        >>> drop = GeometricDropout(0.01)
        >>> y = drop(torch.ones(256, 256))
        >>> bool(((y == 0) | (y == 1 / 0.99)).all()), 0.005 < float((y == 0).float().mean()) < 0.015
        (True, True)
    """

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        p = self.p
        if (
            not self.training
            or not 0.0 < p <= SPARSE_DROPOUT_MAX_P
            or x.device.type != "cpu"
            or not x.dtype.is_floating_point
            or x.numel() < SPARSE_DROPOUT_MIN_NUMEL
            or torch.compiler.is_compiling()
            or _is_functorch_wrapped(x)
        ):
            return F.dropout(x, p, self.training, self.inplace)
        mask = sparse_dropout_mask(x.numel(), p, dtype=x.dtype).view(x.shape)
        return x.mul_(mask) if self.inplace else x * mask


def sparse_dropout_mask(
    numel: int, p: float, dtype: torch.dtype = torch.float32, generator=None
) -> torch.Tensor:
    """Flat inverted-dropout mask: 0 with probability ``p``, else ``1 / (1 - p)``.

    Drawn as cumulative sums of Geometric(p) gaps (see :class:`GeometricDropout`).
    """
    expected = numel * p
    # enough gaps to pass the end with overwhelming probability (+6 sd); topped up if not
    count = int(expected + 6.0 * math.sqrt(expected) + 8)
    # float64 + int64: exact for any gap and any position
    pos = torch.empty(count, dtype=torch.float64).geometric_(p, generator=generator)
    pos = pos.long().cumsum_(0).sub_(1)
    while pos[-1] < numel:  # one host read; the top-up almost never runs
        more = torch.empty(count, dtype=torch.float64).geometric_(p, generator=generator)
        pos = torch.cat([pos, more.long().cumsum_(0).add_(pos[-1])])
    mask = torch.full((numel + 1,), 1.0 / (1.0 - p), dtype=dtype)
    mask[pos.clamp_max_(numel)] = 0.0  # index ``numel`` is a sink for positions past the end
    return mask[:numel]


def make_mlp(
    in_features: int,
    out_features: int,
    num_cells: Sequence[int] = (256, 256),
    activation_class: type[nn.Module] = nn.ReLU,
    dropout: float = 0.0,
    layer_norm: bool = False,
) -> MLP:
    """A TorchRL :class:`~torchrl.modules.MLP` in the DroQ block order, with fast dropout.

    Hidden blocks are Linear -> Dropout -> LayerNorm -> activation (TorchRL's order with
    ``dropout`` and ``norm_class``; DroQ's, Hiraoka et al. 2021); its ``nn.Dropout`` layers
    are replaced by :class:`GeometricDropout` (same distribution, cheaper on CPU).

    Args:
        in_features: input size.
        out_features: output size.
        num_cells: hidden sizes (paper: 256, 256).
        activation_class: hidden activation (ReLU, the paper's; TorchRL's default is Tanh).
        dropout: dropout rate of the hidden blocks, ``0`` for none (DroQ: 0.01).
        layer_norm: LayerNorm in the hidden blocks (DroQ).

    Example:
        >>> mlp = make_mlp(4, 1, num_cells=(8,), dropout=0.01, layer_norm=True)
        >>> [type(m).__name__ for m in mlp]
        ['Linear', 'GeometricDropout', 'LayerNorm', 'ReLU', 'Linear']
    """
    num_cells = [int(c) for c in num_cells]
    mlp = MLP(
        in_features=in_features,
        out_features=out_features,
        num_cells=num_cells,
        activation_class=activation_class,
        dropout=dropout if dropout > 0 else None,
        norm_class=nn.LayerNorm if layer_norm else None,
        norm_kwargs=[{"normalized_shape": c} for c in num_cells] if layer_norm else None,
    )
    for i, layer in enumerate(mlp):
        if type(layer) is nn.Dropout:
            mlp[i] = GeometricDropout(layer.p)
    return mlp


class MilestoneMLP(nn.Module):
    """K independent MLPs; each batch element is computed by the head of its milestone.

    The paper learns one policy pi_z and one critic Q_z per milestone z (Algorithm 1); this
    module holds the K heads of one of them. Architecture defaults follow the appendix table
    "Shared RL Hyperparameters" (FC(256, 256)); dropout and LayerNorm are off by default
    and turned on for DroQ critics (Hiraoka et al. 2021: Linear -> Dropout -> LayerNorm ->
    ReLU).

    Args:
        in_features: size of the (concatenated) input features.
        out_features: size of each head's output.
        num_milestones: K, the number of heads.
        num_cells: hidden layer sizes of each head. Default ``(256, 256)`` (paper).
        activation_class: hidden activation. Default :class:`torch.nn.ReLU` (paper's
            reference DroQ/SAC; note TorchRL's MLP default is Tanh).
        dropout: dropout rate in the hidden blocks; ``0.0`` for none. DroQ uses ``0.01``.
        layer_norm: whether hidden blocks have a LayerNorm (after dropout, DroQ order).

    Inputs of :meth:`forward`: one or more feature tensors ``(..., d_i)`` (concatenated on
    the last dim, so ``sum(d_i) == in_features``) followed by ``milestone``: an int64 tensor
    of the batch shape ``(...)`` (a trailing singleton dim is accepted) or a Python int.

    Example:
        >>> net = MilestoneMLP(in_features=4, out_features=2, num_milestones=3, num_cells=(8,))
        >>> x = torch.randn(5, 4)
        >>> milestone = torch.tensor([0, 2, 2, 1, 0])
        >>> net(x, milestone).shape
        torch.Size([5, 2])
        >>> torch.allclose(net(x, milestone)[1], net.heads[2](x[1]))
        True
    """

    def __init__(
        self,
        in_features: int,
        out_features: int,
        num_milestones: int,
        num_cells: Sequence[int] = (256, 256),
        activation_class: type[nn.Module] = nn.ReLU,
        dropout: float = 0.0,
        layer_norm: bool = False,
    ) -> None:
        super().__init__()
        if num_milestones < 1:
            raise ValueError(f"num_milestones must be >= 1, got {num_milestones}")
        self.in_features = int(in_features)
        self.out_features = int(out_features)
        self.num_milestones = int(num_milestones)
        self.num_cells = tuple(int(c) for c in num_cells)
        self.dropout = float(dropout)
        self.layer_norm = bool(layer_norm)
        self.heads = nn.ModuleList(
            [self._make_head(activation_class) for _ in range(self.num_milestones)]
        )

    def _make_head(self, activation_class: type[nn.Module]) -> nn.Module:
        """Build one head; override to change the per-milestone architecture."""
        return make_mlp(
            self.in_features,
            self.out_features,
            self.num_cells,
            activation_class=activation_class,
            dropout=self.dropout,
            layer_norm=self.layer_norm,
        )

    #: The head every call runs while inside :func:`single_milestone` (``None``: route).
    milestone_hint: int | None = None

    def head_parameters(self, milestone: int):
        """Parameters of one head (e.g. for a per-milestone optimiser or logging)."""
        return self.heads[milestone].parameters()

    # -- routing ---------------------------------------------------------------------------
    def forward(self, *inputs: torch.Tensor | int) -> torch.Tensor:
        if len(inputs) < 2:
            raise TypeError("MilestoneMLP.forward expects (features..., milestone)")
        *features, milestone = inputs
        x = features[0] if len(features) == 1 else torch.cat(features, dim=-1)
        if self.milestone_hint is not None:
            # the caller checked that every row is this milestone's (single_milestone)
            return self.heads[self.milestone_hint](x)
        if isinstance(milestone, int):
            return self._run_head(milestone, x)
        milestone = self._align_milestone(milestone, x)
        if _is_functorch_wrapped(milestone):
            return self._forward_gather(x, milestone)
        return self._forward_grouped(x, milestone)

    def _run_head(self, z: int, x: torch.Tensor) -> torch.Tensor:
        if not 0 <= z < self.num_milestones:
            raise IndexError(f"milestone {z} out of range for {self.num_milestones} heads")
        return self.heads[z](x)

    def _align_milestone(self, milestone: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        batch = x.shape[:-1]
        if milestone.shape != batch and milestone.shape[-1:] == (1,):
            milestone = milestone.squeeze(-1)
        if milestone.shape != batch:
            # e.g. one milestone for a whole batch, or a batch over which x is broadcast
            milestone = milestone.expand(batch)
        return milestone.long()

    def _forward_grouped(self, x: torch.Tensor, milestone: torch.Tensor) -> torch.Tensor:
        """Data-dependent routing: one call per milestone present in the batch."""
        batch = x.shape[:-1]
        flat_m = milestone.reshape(-1)
        if flat_m.numel() == 0:
            return self.heads[0](x)
        k = self.num_milestones
        # the usual case first, with one op and one host sync: a single milestone
        lo, hi = torch.stack(torch.aminmax(flat_m)).tolist()
        if lo == hi:
            if not 0 <= lo < k:
                raise IndexError(f"milestone values must lie in [0, {k}), got {lo}")
            # a batch from one buffer B_z: no gather, the other heads untouched
            return self.heads[lo](x)
        # one host sync: bin 0 counts values < 0, bin K + 1 values >= K
        counts = torch.bincount((flat_m + 1).clamp(0, k + 1), minlength=k + 2).tolist()
        if counts[0] or counts[-1]:
            raise IndexError(
                f"milestone values must lie in [0, {k}), got {flat_m.unique().tolist()}"
            )
        counts = counts[1:-1]
        present = [z for z, c in enumerate(counts) if c]
        flat_x = x.reshape(-1, x.shape[-1])
        order = torch.argsort(flat_m, stable=True)
        groups = flat_x[order].split([counts[z] for z in present])
        out = torch.cat([self.heads[z](g) for z, g in zip(present, groups)])
        out = out[torch.argsort(order)]
        return out.reshape(*batch, out.shape[-1])

    def _forward_gather(self, x: torch.Tensor, milestone: torch.Tensor) -> torch.Tensor:
        """vmap-batched milestone: every head on every row, then pick the row's head."""
        outs = torch.stack([head(x) for head in self.heads], dim=0)  # (K, ..., out)
        index = milestone.unsqueeze(0).unsqueeze(-1).expand(1, *outs.shape[1:])
        return outs.gather(0, index).squeeze(0)

    def extra_repr(self) -> str:
        return (
            f"in_features={self.in_features}, out_features={self.out_features}, "
            f"num_milestones={self.num_milestones}, num_cells={self.num_cells}, "
            f"dropout={self.dropout}, layer_norm={self.layer_norm}"
        )


@contextlib.contextmanager
def single_milestone(modules: Sequence[MilestoneMLP], milestone: int | None) -> Iterator[None]:
    """Inside the block, every call of ``modules`` runs the head of ``milestone``.

    For a caller that has checked that all rows it will pass are ``milestone``'s (e.g. a
    loss on a batch of one buffer B_z: one check per batch instead of one host sync per
    head call). The outputs equal those of the routed call on such rows; rows of other
    milestones would get the wrong head, so the check is the caller's. ``None`` leaves
    routing on. Not for use inside ``torch.compile``. The pin is an attribute of the
    modules: another thread calling the same modules meanwhile (e.g. a threaded collector
    sharing the policy) would be pinned too; the recipes collect in the same thread.

    Args:
        modules: the :class:`MilestoneMLP` modules to pin.
        milestone: the milestone of every row, or ``None``.

    Example:
        >>> net = MilestoneMLP(in_features=4, out_features=2, num_milestones=3, num_cells=(8,))
        >>> x, z = torch.randn(5, 4), torch.full((5,), 2)
        >>> with single_milestone([net], 2):
        ...     y = net(x, z)
        >>> torch.equal(y, net(x, z))
        True
    """
    if milestone is None:
        yield
        return
    milestone = int(milestone)
    for m in modules:
        if not 0 <= milestone < m.num_milestones:
            raise IndexError(f"milestone {milestone} out of range for {m.num_milestones} heads")
    saved = [m.milestone_hint for m in modules]
    for m in modules:
        m.milestone_hint = milestone
    try:
        yield
    finally:
        for m, hint in zip(modules, saved):
            m.milestone_hint = hint
