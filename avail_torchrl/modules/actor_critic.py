"""Actor and critic factories for AVAIL's DroQ agents, from pixels or from state.

The paper's networks (appendix table "Shared RL Hyperparameters"):

- base encoder Conv(3, 3, 32, 2) + 3 x Conv(3, 3, 32, 1)
  (:class:`~avail_torchrl.modules.encoders.PixelEncoder`, with DrQ's Linear -> LayerNorm ->
  tanh projection to 50 features);
- actor FC(256, 256) -> FC(256, 2 |A|): the table writes FC(256, 22) = FC(256, |A|); a SAC
  TanhNormal policy needs a location and a scale per action dimension, so the last layer
  has ``2 |A|`` outputs (as in SAC, DrQ and DroQ);
- critic FC(256, 256) -> FC(256, 1), each hidden block Linear -> Dropout -> LayerNorm ->
  ReLU (DroQ, Hiraoka et al. 2021; dropout 0.01, the reference default).

Layout of what :func:`make_droq_networks` builds (why):

- ``encoder``: stacks the camera images, encodes them and concatenates the proprioceptive
  ``state``, writing ``"features"``. It is **one** module shared by the actor and both
  critics, trained by the critic loss only; the actor sees detached features (DrQ,
  Kostrikov et al. 2020). It lives outside the actor and critic so that
  :class:`~avail_torchrl.objectives.droq.DroQLoss` runs it once per augmented batch
  instead of once per network (TorchRL's ``SACLoss`` would otherwise hold one encoder copy
  per critic plus one for the actor, each run on every batch).
- ``actor``, ``qvalue``: the heads, reading ``"features"`` (plus ``"action"`` for the
  critic). These are what the loss is given.
- ``policy``: ``encoder`` followed by the actor head, sharing their modules, for collectors
  and evaluation (reads raw observations, writes ``"action"``).
- K milestones (``num_milestones=K``): the heads become
  :class:`~avail_torchrl.modules.multihead.MilestoneMLP` (one actor and one critic head per
  milestone, routed by the ``"milestone"`` key); the encoder stays shared across milestones.
  Sharing it is our choice (the paper says "separate policies ... with separate critics" but
  not whether the encoder is separate): it divides the encoder cost by K, every milestone's
  data trains the features the others use, and the task graph needs one feature space anyway.
- state-only mode (``pixel_keys=()``): no encoder; the heads read ``state`` directly.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from tensordict.nn import (
    NormalParamExtractor,
    ProbabilisticTensorDictModule,
    TensorDictModule,
    TensorDictSequential,
)
from tensordict.utils import NestedKey
from torch import nn
from torchrl.data import Bounded, TensorSpec
from torchrl.modules import ProbabilisticActor, ValueOperator

from avail_torchrl.modules.distributions import FastTanhNormal
from avail_torchrl.modules.encoders import PixelEncoder, stack_cameras
from avail_torchrl.modules.multihead import MilestoneMLP, make_mlp

__all__ = [
    "DroQNetworks",
    "ObservationEncoder",
    "make_actor_head",
    "make_droq_networks",
    "make_encoder",
    "make_qvalue_head",
]

#: Key under which the encoder writes the image features concatenated with the state.
FEATURES_KEY = "features"


class ObservationEncoder(nn.Module):
    """Cameras (``uint8 (..., H, W, 3)`` each) + optional state -> one feature vector.

    Stacks the cameras with :func:`stack_cameras` (the channel stack of DrQ), encodes them
    with a :class:`PixelEncoder` and concatenates the proprioceptive state, which the paper
    feeds to the policy together with the images ("raw image observations" and "the
    robot's joint encoders").

    Args:
        pixel_encoder: the image encoder (its ``in_channels`` must be ``3 * num_cameras``).
        num_cameras: how many camera tensors :meth:`forward` receives first.
        use_state: whether a state tensor follows the cameras.

    Example:
        >>> enc = ObservationEncoder(PixelEncoder(6, 16), num_cameras=2, use_state=True)
        >>> cam = torch.zeros(4, 16, 16, 3, dtype=torch.uint8)
        >>> enc(cam, cam, torch.zeros(4, 5)).shape
        torch.Size([4, 55])
    """

    def __init__(self, pixel_encoder: PixelEncoder, num_cameras: int, use_state: bool) -> None:
        super().__init__()
        self.pixel_encoder = pixel_encoder
        self.num_cameras = num_cameras
        self.use_state = use_state

    def forward(self, *inputs: torch.Tensor) -> torch.Tensor:
        cams = inputs[: self.num_cameras]
        feat = self.pixel_encoder(stack_cameras(cams))
        if self.use_state:
            feat = torch.cat([feat, inputs[self.num_cameras].to(feat.dtype)], dim=-1)
        return feat


def make_encoder(
    pixel_keys: Sequence[NestedKey] = ("cam0", "cam1"),
    image_size: int = 84,
    state_key: NestedKey | None = "state",
    feature_dim: int | None = 50,
    channels: int = 32,
    num_layers: int = 4,
    out_key: NestedKey = FEATURES_KEY,
) -> TensorDictModule:
    """The shared observation encoder as a :class:`TensorDictModule`.

    Args:
        pixel_keys: camera keys, ``uint8 (..., H, W, 3)`` each.
        image_size: camera side length.
        state_key: proprioceptive state key concatenated to the image features, or ``None``.
        feature_dim: size of the DrQ projection (50), ``None`` for the flat conv maps.
        channels: filters per convolution (paper: 32).
        num_layers: convolutions (paper: 4, the first with stride 2).
        out_key: where the features are written.

    Example:
        >>> enc = make_encoder(image_size=16)
        >>> from tensordict import TensorDict
        >>> cam = torch.zeros(4, 16, 16, 3, dtype=torch.uint8)
        >>> enc(TensorDict(cam0=cam, cam1=cam, state=torch.zeros(4, 5), batch_size=[4]))[
        ...     "features"
        ... ].shape
        torch.Size([4, 55])
    """
    pixel_keys = list(pixel_keys)
    pix = PixelEncoder(
        in_channels=3 * len(pixel_keys),
        image_size=image_size,
        channels=channels,
        num_layers=num_layers,
        feature_dim=feature_dim,
    )
    module = ObservationEncoder(pix, num_cameras=len(pixel_keys), use_state=state_key is not None)
    in_keys = pixel_keys + ([state_key] if state_key is not None else [])
    return TensorDictModule(module, in_keys=in_keys, out_keys=[out_key])


def _head(
    in_features: int,
    out_features: int,
    num_cells: Sequence[int],
    num_milestones: int | None,
    dropout: float = 0.0,
    layer_norm: bool = False,
) -> nn.Module:
    """A plain MLP (one task) or K per-milestone MLPs; same hidden-block order."""
    if num_milestones is not None:
        return MilestoneMLP(
            in_features,
            out_features,
            num_milestones,
            num_cells=num_cells,
            activation_class=nn.ReLU,
            dropout=dropout,
            layer_norm=layer_norm,
        )
    # the paper's (and SAC's) ReLU, not TorchRL's Tanh default
    return make_mlp(in_features, out_features, num_cells, nn.ReLU, dropout, layer_norm)


def make_actor_head(
    action_spec: TensorSpec,
    in_features: int,
    in_keys: Sequence[NestedKey] = (FEATURES_KEY,),
    num_cells: Sequence[int] = (256, 256),
    num_milestones: int | None = None,
    milestone_key: NestedKey = "milestone",
    action_key: NestedKey = "action",
) -> ProbabilisticActor:
    """SAC TanhNormal actor: FC(256, 256) -> FC(2 |A|) -> (loc, scale), bounded by the spec.

    Args:
        action_spec: the env's (bounded) action spec.
        in_features: total size of ``in_keys``.
        in_keys: inputs concatenated into the MLP.
        num_cells: hidden sizes (paper: 256, 256).
        num_milestones: ``None`` for one task; K for K heads routed by ``milestone_key``.
        milestone_key: the milestone index key (read only with ``num_milestones``).
        action_key: where the action is written.

    Example:
        >>> spec = Bounded(-1.0, 1.0, (2,))
        >>> actor = make_actor_head(spec, in_features=3, in_keys=["state"])
        >>> from tensordict import TensorDict
        >>> actor(TensorDict(state=torch.zeros(5, 3), batch_size=[5]))["action"].shape
        torch.Size([5, 2])
    """
    action_dim = int(action_spec.shape[-1])
    net = _head(in_features, 2 * action_dim, num_cells, num_milestones)
    keys = list(in_keys) + ([milestone_key] if num_milestones is not None else [])
    module = TensorDictModule(_LocScale(net), in_keys=keys, out_keys=["loc", "scale"])
    return _probabilistic_actor(module, action_spec, action_key)


class _LocScale(nn.Module):
    """``net`` then ``NormalParamExtractor``: the policy's (loc, scale) in one module call.

    TorchRL's SAC recipe wraps ``nn.Sequential(net, NormalParamExtractor())`` in one
    TensorDictModule; the K-head ``net`` takes two inputs (features, milestone), which
    ``nn.Sequential`` cannot pass, hence this module. One TensorDictModule instead of a
    TensorDictSequential of two saves ~0.1-0.2 ms per actor call on a CPU core (two per
    update).
    """

    def __init__(self, net: nn.Module) -> None:
        super().__init__()
        self.net = net
        self.extractor = NormalParamExtractor()

    def forward(self, *inputs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.extractor(self.net(*inputs))


class _ProbabilisticActor(ProbabilisticActor):
    """A :class:`~torchrl.modules.ProbabilisticActor` that finds its distribution module once.

    tensordict's ``build_dist_from_params`` (run by every ``get_dist``, i.e. twice per DroQ
    update) lists all submodules to find the last probabilistic one; with K heads that is
    a walk over every head's layers per call. The module is fixed once built, so it is found
    on the first call and kept (outside ``_modules``; deep copies remap it).
    """

    def build_dist_from_params(self, tensordict: TensorDictBase):
        dest = self.__dict__.get("_dist_module")
        if dest is None:
            modules = [m for m in self.modules() if isinstance(m, ProbabilisticTensorDictModule)]
            if not modules:
                return super().build_dist_from_params(tensordict)
            dest = self.__dict__["_dist_module"] = modules[-1]
        return dest.get_dist(tensordict)


def _probabilistic_actor(
    module: nn.Module, action_spec: TensorSpec, action_key: NestedKey
) -> ProbabilisticActor:
    if isinstance(action_spec, Bounded):
        low, high = action_spec.space.low, action_spec.space.high
    else:
        low, high = -1.0, 1.0
    return _ProbabilisticActor(
        module=module,
        in_keys=["loc", "scale"],
        out_keys=[action_key],
        spec=action_spec,
        distribution_class=FastTanhNormal,
        distribution_kwargs={"low": low, "high": high},
    )


def make_qvalue_head(
    in_features: int,
    in_keys: Sequence[NestedKey] = (FEATURES_KEY, "action"),
    num_cells: Sequence[int] = (256, 256),
    dropout: float = 0.01,
    layer_norm: bool = True,
    num_milestones: int | None = None,
    milestone_key: NestedKey = "milestone",
    out_key: NestedKey = "state_action_value",
) -> ValueOperator:
    """DroQ critic Q(s, a): FC(256, 256) -> FC(1), blocks Linear -> Dropout -> LayerNorm -> ReLU.

    Args:
        in_features: total size of ``in_keys`` (features + action).
        in_keys: inputs concatenated into the MLP (the action among them).
        num_cells: hidden sizes (paper: 256, 256).
        dropout: dropout rate (DroQ reference: 0.01; ``0`` and ``layer_norm=False`` give
            SAC's plain critic).
        layer_norm: LayerNorm after dropout (DroQ).
        num_milestones: ``None`` for one task; K for K heads routed by ``milestone_key``.
        milestone_key: the milestone index key.
        out_key: where Q is written.

    Example:
        >>> q = make_qvalue_head(in_features=5, in_keys=["state", "action"])
        >>> from tensordict import TensorDict
        >>> td = TensorDict(state=torch.zeros(4, 3), action=torch.zeros(4, 2), batch_size=[4])
        >>> q(td)["state_action_value"].shape
        torch.Size([4, 1])
    """
    net = _head(in_features, 1, num_cells, num_milestones, dropout=dropout, layer_norm=layer_norm)
    keys = list(in_keys) + ([milestone_key] if num_milestones is not None else [])
    return ValueOperator(net, in_keys=keys, out_keys=[out_key])


@dataclass
class DroQNetworks:
    """What :func:`make_droq_networks` returns.

    Attributes:
        policy: encoder + actor head (raw observations -> ``action``), for collectors and
            evaluation; shares its modules with ``encoder`` and ``actor``.
        actor: the actor head (``features`` -> ``action``), for the loss.
        qvalue: the critic head (``features``, ``action`` -> ``state_action_value``).
        encoder: the shared observation encoder, ``None`` in state-only mode.
    """

    policy: ProbabilisticActor
    actor: ProbabilisticActor
    qvalue: ValueOperator
    encoder: TensorDictModule | None


def make_droq_networks(
    action_spec: TensorSpec,
    *,
    pixel_keys: Sequence[NestedKey] = ("cam0", "cam1"),
    image_size: int = 84,
    state_key: NestedKey | None = "state",
    state_dim: int | None = None,
    feature_dim: int | None = 50,
    num_cells: Sequence[int] = (256, 256),
    dropout: float = 0.01,
    layer_norm: bool = True,
    num_milestones: int | None = None,
    milestone_key: NestedKey = "milestone",
    action_key: NestedKey = "action",
) -> DroQNetworks:
    """Build the paper's DroQ actor, critic and shared encoder (pixels) or state-only heads.

    Args:
        action_spec: the env's action spec (bounded).
        pixel_keys: camera keys; ``()`` for the state-only mode (no encoder).
        image_size: camera side length (84 in the paper, 48 in the Lite tasks).
        state_key: proprioceptive state key (``None``: images only).
        state_dim: size of the state (required with ``state_key``).
        feature_dim: encoder projection size (DrQ: 50; ``None`` for the flat maps).
        num_cells: hidden sizes of actor and critic (paper: 256, 256).
        dropout: critic dropout (DroQ: 0.01).
        layer_norm: critic LayerNorm (DroQ).
        num_milestones: ``None`` for one task; K for K actor and critic heads.
        milestone_key: key of the milestone index.
        action_key: action key.

    Example:
        >>> spec = Bounded(-1.0, 1.0, (2,))
        >>> nets = make_droq_networks(spec, image_size=16, state_dim=4, num_milestones=3)
        >>> from tensordict import TensorDict
        >>> cam = torch.zeros(5, 16, 16, 3, dtype=torch.uint8)
        >>> td = TensorDict(cam0=cam, cam1=cam, state=torch.zeros(5, 4),
        ...                 milestone=torch.zeros(5, dtype=torch.long), batch_size=[5])
        >>> nets.policy(td)["action"].shape
        torch.Size([5, 2])
    """
    action_dim = int(action_spec.shape[-1])
    pixel_keys = list(pixel_keys)
    if state_key is not None and state_dim is None:
        raise ValueError("state_dim is required when state_key is set")
    if not pixel_keys and state_key is None:
        raise ValueError("need pixel_keys, a state_key, or both")
    if pixel_keys:
        encoder = make_encoder(pixel_keys, image_size, state_key=state_key, feature_dim=feature_dim)
        in_features = encoder.module.pixel_encoder.out_features + (state_dim or 0)
        feature_keys = [FEATURES_KEY]
    else:
        encoder = None
        in_features = int(state_dim)
        feature_keys = [state_key]
    actor = make_actor_head(
        action_spec,
        in_features,
        in_keys=feature_keys,
        num_cells=num_cells,
        num_milestones=num_milestones,
        milestone_key=milestone_key,
        action_key=action_key,
    )
    qvalue = make_qvalue_head(
        in_features + action_dim,
        in_keys=[*feature_keys, action_key],
        num_cells=num_cells,
        dropout=dropout,
        layer_norm=layer_norm,
        num_milestones=num_milestones,
        milestone_key=milestone_key,
    )
    if encoder is None:
        policy = actor
    else:
        # Same module objects as ``encoder`` and ``actor``: training the loss trains this.
        policy = _probabilistic_actor(
            TensorDictSequential(encoder, actor.module[0]), action_spec, action_key
        )
    return DroQNetworks(policy=policy, actor=actor, qvalue=qvalue, encoder=encoder)
