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

* Hidden blocks are Linear -> Dropout -> LayerNorm -> activation, the DroQ order (Hiraoka
  et al. 2021), which is also what :class:`torchrl.modules.MLP` builds from ``dropout`` and
  ``norm_class``.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict.nn import NormalParamExtractor, TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.data import Bounded, TensorSpec
from torchrl.modules import MLP, ProbabilisticActor, TanhNormal, ValueOperator

__all__ = [
    "MilestoneMLP",
    "make_milestone_actor",
    "make_milestone_qvalue",
]


def _is_functorch_wrapped(t: torch.Tensor) -> bool:
    """Whether ``t`` is a functorch wrapper (e.g. batched by ``vmap``): no ``.tolist()`` then."""
    return torch._C._functorch.is_functorch_wrapped_tensor(t)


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
        norm_kwargs = None
        if self.layer_norm:
            norm_kwargs = [{"normalized_shape": c} for c in self.num_cells]
        return MLP(
            in_features=self.in_features,
            out_features=self.out_features,
            num_cells=list(self.num_cells),
            activation_class=activation_class,
            dropout=self.dropout if self.dropout > 0 else None,
            norm_class=nn.LayerNorm if self.layer_norm else None,
            norm_kwargs=norm_kwargs,
        )

    def head_parameters(self, milestone: int):
        """Parameters of one head (e.g. for a per-milestone optimiser or logging)."""
        return self.heads[milestone].parameters()

    # -- routing ---------------------------------------------------------------------------
    def forward(self, *inputs: torch.Tensor | int) -> torch.Tensor:
        if len(inputs) < 2:
            raise TypeError("MilestoneMLP.forward expects (features..., milestone)")
        *features, milestone = inputs
        x = features[0] if len(features) == 1 else torch.cat(features, dim=-1)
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
        # one host sync: bin 0 counts values < 0, bin K + 1 values >= K
        counts = torch.bincount((flat_m + 1).clamp(0, k + 1), minlength=k + 2).tolist()
        if counts[0] or counts[-1]:
            raise IndexError(
                f"milestone values must lie in [0, {k}), got {flat_m.unique().tolist()}"
            )
        counts = counts[1:-1]
        present = [z for z, c in enumerate(counts) if c]
        if len(present) == 1:
            # the usual case (a batch from one buffer B_z): no gather, other heads untouched
            return self.heads[present[0]](x)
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


def make_milestone_actor(
    action_spec: TensorSpec,
    num_milestones: int,
    in_keys: Sequence[str] = ("state",),
    in_features: int | None = None,
    num_cells: Sequence[int] = (256, 256),
    activation_class: type[nn.Module] = nn.ReLU,
    milestone_key: str = "milestone",
    action_key: str = "action",
    backbone: nn.Module | None = None,
    scale_lb: float = 1e-4,
) -> ProbabilisticActor:
    """A K-head TanhNormal policy: a TorchRL :class:`ProbabilisticActor` routed by milestone.

    The policy reads ``in_keys`` and ``milestone_key`` from the tensordict, runs the head of
    each element's milestone, and samples a ``TanhNormal`` action bounded by ``action_spec``
    (SAC's actor, as in the paper's "Shared RL Hyperparameters": FC(256, 256), FC(256, |A|)
    per head). It honours :func:`torchrl.envs.utils.set_exploration_type` (``RANDOM``
    samples, ``DETERMINISTIC`` takes the tanh of the mean) and runs in a
    :class:`torchrl.collectors.Collector` once the env writes ``milestone`` into its
    observations (``TaskSwitch`` does).

    Args:
        action_spec: the env's action spec (bounded; its shape gives the action size).
        num_milestones: K.
        in_keys: observation keys concatenated into the heads' input. With ``backbone``
            these are the backbone's outputs.
        in_features: input size of the heads (the summed sizes of ``in_keys``); required.
        num_cells: hidden sizes of each head.
        activation_class: hidden activation.
        milestone_key: the key holding the milestone index.
        action_key: where the action is written.
        backbone: an optional :class:`~tensordict.nn.TensorDictModuleBase` run first (e.g.
            a pixel encoder writing a feature key); shared by all heads.
        scale_lb: lower bound of the Normal's scale.

    Example:
        >>> from torchrl.data import Bounded
        >>> spec = Bounded(-1.0, 1.0, shape=(2,))
        >>> actor = make_milestone_actor(spec, num_milestones=3, in_features=4)
        >>> from tensordict import TensorDict
        >>> td = TensorDict({"state": torch.randn(5, 4), "milestone": torch.tensor([0, 1, 2, 0, 1])}, [5])
        >>> actor(td)["action"].shape
        torch.Size([5, 2])
    """
    if in_features is None:
        raise ValueError(
            "make_milestone_actor needs in_features (size of the concatenated in_keys)"
        )
    action_dim = int(action_spec.shape[-1])
    heads = MilestoneMLP(
        in_features=in_features,
        out_features=2 * action_dim,
        num_milestones=num_milestones,
        num_cells=num_cells,
        activation_class=activation_class,
    )
    modules: list[nn.Module] = []
    if backbone is not None:
        modules.append(backbone)
    modules.append(
        TensorDictModule(heads, in_keys=[*in_keys, milestone_key], out_keys=["_actor_param"])
    )
    modules.append(
        TensorDictModule(
            NormalParamExtractor(scale_lb=scale_lb),
            in_keys=["_actor_param"],
            out_keys=["loc", "scale"],
        )
    )
    if isinstance(action_spec, Bounded):
        low, high = action_spec.space.low, action_spec.space.high
    else:
        low, high = -1.0, 1.0
    return ProbabilisticActor(
        module=TensorDictSequential(*modules),
        in_keys=["loc", "scale"],
        out_keys=[action_key],
        spec=action_spec,
        distribution_class=TanhNormal,
        distribution_kwargs={"low": low, "high": high},
        return_log_prob=False,
    )


def make_milestone_qvalue(
    num_milestones: int,
    in_features: int,
    in_keys: Sequence[str] = ("state", "action"),
    num_cells: Sequence[int] = (256, 256),
    activation_class: type[nn.Module] = nn.ReLU,
    dropout: float = 0.0,
    layer_norm: bool = False,
    milestone_key: str = "milestone",
    out_key: str = "state_action_value",
) -> ValueOperator:
    """A K-head Q(s, a) critic for TorchRL's ``SACLoss`` (and DroQ: ``dropout``, ``layer_norm``).

    ``SACLoss(actor, qvalue, num_qvalue_nets=2)`` expands the critic's parameters into 2 copies
    and vmaps over them; each copy holds K heads, and every Q-value is computed by the head
    of its sample's milestone.

    Args:
        num_milestones: K.
        in_features: size of the concatenated ``in_keys`` (observation + action).
        in_keys: keys concatenated into the input (the action among them).
        num_cells: hidden sizes (paper: FC(256, 256)).
        activation_class: hidden activation.
        dropout: DroQ dropout rate (0.01 in the reference; 0 for plain SAC).
        layer_norm: DroQ LayerNorm.
        milestone_key: key of the milestone index.
        out_key: key of the Q-value.

    Example:
        >>> q = make_milestone_qvalue(3, in_features=6, dropout=0.01, layer_norm=True)
        >>> from tensordict import TensorDict
        >>> td = TensorDict({"state": torch.randn(5, 4), "action": torch.randn(5, 2),
        ...                  "milestone": torch.zeros(5, dtype=torch.long)}, [5])
        >>> q(td)["state_action_value"].shape
        torch.Size([5, 1])
    """
    net = MilestoneMLP(
        in_features=in_features,
        out_features=1,
        num_milestones=num_milestones,
        num_cells=num_cells,
        activation_class=activation_class,
        dropout=dropout,
        layer_norm=layer_norm,
    )
    return ValueOperator(net, in_keys=[*in_keys, milestone_key], out_keys=[out_key])
