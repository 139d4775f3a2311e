"""K success classifiers, one per milestone, batched over stacked parameters.

AVAIL learns one binary success classifier ``p_z(o | s)`` per milestone z (paper, section
"Visual Multi-Task Policy and Reward Learning from User Milestones"), each trained with
VICE (Fu et al. 2018) on z's milestone examples against the agent's own experience for z.
:class:`SuccessClassifiers` holds the K networks as *one* set of stacked parameters (a
:class:`~tensordict.nn.TensorDictParams` of leading dimension K, built with
:meth:`TensorDict.from_modules`) and evaluates them with :func:`torch.vmap` over a
parameter-free ("meta") copy of the network, the way TorchRL's losses batch their critic
ensembles. No Python loop runs over the K networks.

Architecture (appendix table "Shared Classifier Hyperparameters")::

    Conv(3, 3, 32, 2) + 3 x Conv(3, 3, 32, 1)     # PixelEncoder, on the stacked cameras
    [concat proprioceptive state]                 # by configuration
    3 x [FC(512) -> ReLU -> Dropout(0.5)]
    FC(1)                                         # the logit

The table goes straight from the convolutions to FC(512), so by default the flat
feature maps are used unprojected (``feature_dim=None``: 35 x 35 x 32 = 39,200 features at
84 x 84). ``feature_dim=50`` adds the DrQ projection of
:class:`~avail_torchrl.modules.encoders.PixelEncoder` (Linear -> LayerNorm -> tanh), a
cheaper profile for CPUs. ``cameras=()`` gives a state-only classifier (state-based runs).

Three ways to evaluate:

* :meth:`SuccessClassifiers.logits` -- the K logits of every row, ``(..., K)``;
* :meth:`SuccessClassifiers.logit` -- the logit of each row's own milestone, ``(...)``,
  computed by that milestone's classifier only. Rows of one milestone (the usual case: a
  batch from one buffer B_z, or K=1) take a single call of classifier z; rows of several
  milestones are grouped into a ``(K, M)`` padded layout and run once through the vmapped
  ensemble, M being the largest group;
* :meth:`SuccessClassifiers.forward_stacked` -- classifier k on the k-th slice of a
  ``(K, ...)`` input, the shape used to train all K at once.

Dropout follows the module's ``training`` flag, except where ``deterministic=True`` is
passed: rewards are computed that way (eval-mode outputs) without touching the module's
mode, which the VICE loss owns.

Optimiser note: the K networks share one leaf per parameter. A classifier that gets no
rows in a step gets exact-zero gradients, and Adam's running moments keep moving it for a
while after it was last trained; :class:`~avail_torchrl.objectives.vice.VICELoss` therefore
trains every milestone that has negatives at each step.
"""

from __future__ import annotations

import copy
from collections.abc import Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictParams
from tensordict.utils import NestedKey
from torch import nn

from avail_torchrl.modules.encoders import PixelEncoder, stack_cameras

__all__ = ["SuccessClassifierNet", "SuccessClassifiers"]

#: Appendix "Shared Classifier Hyperparameters": 3 x FC(512) -> ReLU -> Dropout(0.5).
DEFAULT_NUM_CELLS = (512, 512, 512)
DEFAULT_DROPOUT = 0.5
PIXELS = "pixels"
STATE = "state"


def _is_functorch_wrapped(t: torch.Tensor) -> bool:
    """Whether ``t`` is batched by an outer ``vmap`` (then no data-dependent branching)."""
    return torch._C._functorch.is_functorch_wrapped_tensor(t)


class SuccessClassifierNet(nn.Module):
    """One success classifier: pixel encoder, optional state, MLP head, one logit.

    Args:
        in_channels: channels of the stacked cameras (``3 * n_cameras``), or ``None`` for a
            state-only classifier.
        image_size: side length of the (square) images; required with ``in_channels``.
        state_dim: size of the proprioceptive state concatenated after the image
            features, or ``None`` for images only.
        channels: filters per convolution (paper: 32).
        num_conv: number of convolutions, the first with stride 2 (paper: 4).
        feature_dim: projection of the flat conv features (``None``: none, the paper's
            table; 50: DrQ's projection).
        num_cells: widths of the hidden FC layers (paper: 3 x 512).
        dropout: dropout after each hidden ReLU (paper: 0.5).

    Example:
        >>> net = SuccessClassifierNet(6, 16, state_dim=4)
        >>> net(torch.zeros(2, 6, 16, 16, dtype=torch.uint8), torch.zeros(2, 4)).shape
        torch.Size([2, 1])
    """

    def __init__(
        self,
        in_channels: int | None,
        image_size: int | None = None,
        state_dim: int | None = None,
        *,
        channels: int = 32,
        num_conv: int = 4,
        feature_dim: int | None = None,
        num_cells: Sequence[int] = DEFAULT_NUM_CELLS,
        dropout: float = DEFAULT_DROPOUT,
    ) -> None:
        super().__init__()
        if in_channels is None and state_dim is None:
            raise ValueError("a classifier needs images (in_channels) or a state (state_dim)")
        features = 0
        if in_channels is not None:
            if image_size is None:
                raise ValueError("image_size is required with in_channels")
            self.encoder = PixelEncoder(
                in_channels, image_size, channels, num_conv, feature_dim=feature_dim
            )
            features += self.encoder.out_features
        else:
            self.encoder = None
        self.state_dim = state_dim
        features += state_dim or 0
        layers: list[nn.Module] = []
        for width in num_cells:
            # Paper order FC -> ReLU -> Dropout (equal to FC -> Dropout -> ReLU, as dropout
            # only zeroes or scales by a positive constant).
            layers += [nn.Linear(features, width), nn.ReLU(), nn.Dropout(dropout)]
            features = width
        layers.append(nn.Linear(features, 1))
        self.head = nn.Sequential(*layers)

    def forward(self, pixels: torch.Tensor | None, state: torch.Tensor | None) -> torch.Tensor:
        """Logit ``(..., 1)`` of ``pixels`` ``(..., C, H, W)`` and/or ``state`` ``(..., D)``."""
        parts = []
        if self.encoder is not None:
            parts.append(self.encoder(pixels))
        if self.state_dim is not None:
            parts.append(state.to(torch.float32))
        return self.head(torch.cat(parts, -1) if len(parts) > 1 else parts[0])


def check_state_indices(
    indices: Sequence[int] | None, state_dim: int | None
) -> tuple[int, ...] | None:
    """Validate a selection of state entries against the state's size."""
    if indices is None:
        return None
    indices = tuple(int(i) for i in indices)
    if state_dim is None:
        raise ValueError("state_indices given without a state (state_key/state_dim)")
    bad = [i for i in indices if not 0 <= i < state_dim]
    if not indices or bad or len(set(indices)) != len(indices):
        raise ValueError(
            f"state_indices {list(indices)} must be distinct entries of a {state_dim}-D state"
        )
    return indices


class SuccessClassifiers(nn.Module):
    """K success classifiers with stacked parameters, evaluated with ``torch.vmap``.

    Args:
        num_milestones: K, the number of classifiers.
        cameras: camera keys whose ``uint8 (H, W, 3)`` images are stacked with
            :func:`~avail_torchrl.modules.encoders.stack_cameras` (conventions.md). ``()``
            for a state-only classifier.
        image_size: side length of the camera images (required with cameras).
        state_key: key of the proprioceptive state fed after the conv features, or
            ``None`` to use images only.
        state_dim: size of the state (required with ``state_key``).
        state_indices: the entries of the state the classifiers read (default: all). A
            snapshot of a milestone is a static pose: its velocities are zero, while the
            agent's experience moves, so a classifier that reads velocities separates the
            examples from the experience by motion alone and its reward carries no signal
            about the pose. Pass the pose entries here (e.g. positions, not velocities).
        milestone_key: key of the row's milestone index (conventions.md: ``"milestone"``);
            optional in the tensordict when K=1.
        channels, num_conv, feature_dim, num_cells, dropout: see
            :class:`SuccessClassifierNet` (defaults: the paper's table).

    Example:
        >>> clf = SuccessClassifiers(3, cameras=("cam0", "cam1"), image_size=16, state_dim=4)
        >>> td = TensorDict(
        ...     cam0=torch.zeros(5, 16, 16, 3, dtype=torch.uint8),
        ...     cam1=torch.zeros(5, 16, 16, 3, dtype=torch.uint8),
        ...     state=torch.zeros(5, 4),
        ...     milestone=torch.tensor([0, 1, 2, 2, 0]),
        ...     batch_size=[5],
        ... )
        >>> clf.logits(td).shape, clf.logit(td).shape
        (torch.Size([5, 3]), torch.Size([5]))
    """

    def __init__(
        self,
        num_milestones: int,
        *,
        cameras: Sequence[str] = ("cam0", "cam1"),
        image_size: int | None = 84,
        state_key: NestedKey | None = "state",
        state_dim: int | None = None,
        state_indices: Sequence[int] | None = None,
        milestone_key: NestedKey = "milestone",
        channels: int = 32,
        num_conv: int = 4,
        feature_dim: int | None = None,
        num_cells: Sequence[int] = DEFAULT_NUM_CELLS,
        dropout: float = DEFAULT_DROPOUT,
    ) -> None:
        super().__init__()
        if num_milestones < 1:
            raise ValueError("num_milestones must be >= 1")
        if state_key is not None and state_dim is None:
            raise ValueError("state_dim is required with state_key (or pass state_key=None)")
        self.num_milestones = num_milestones
        self.cameras = tuple(cameras)
        self.image_size = image_size if self.cameras else None
        self.state_key = state_key
        self.state_indices = check_state_indices(state_indices, state_dim if state_key else None)
        self.state_dim = state_dim if state_key is not None else None
        if self.state_indices is not None:
            self.state_dim = len(self.state_indices)
        self.milestone_key = milestone_key
        self.config = dict(
            channels=channels,
            num_conv=num_conv,
            feature_dim=feature_dim,
            num_cells=tuple(num_cells),
            dropout=dropout,
        )
        in_channels = 3 * len(self.cameras) if self.cameras else None
        nets = [
            SuccessClassifierNet(in_channels, self.image_size, self.state_dim, **self.config)
            for _ in range(num_milestones)
        ]
        # One leaf per parameter, stacked over K (independent initialisations).
        self.params = TensorDictParams(TensorDict.from_modules(*nets))
        # Parameter-free skeletons: the stacked parameters are swapped in at call time.
        # Kept out of the module tree so that .parameters() and state_dict() only see
        # ``params``; one skeleton per dropout mode so that deterministic calls (rewards)
        # never flip the mode of a module the loss is training.
        skeleton = nets[0]
        TensorDict.from_module(skeleton).data.to("meta").to_module(skeleton)
        object.__setattr__(self, "_skeleton_train", skeleton.train())
        object.__setattr__(self, "_skeleton_eval", copy.deepcopy(skeleton).eval())

    @classmethod
    def from_milestone_set(
        cls, milestone_set, *, use_state: bool = True, use_pixels: bool = True, **kwargs
    ) -> SuccessClassifiers:
        """Build K classifiers matching a loaded milestone set (cameras, image size, state).

        Args:
            milestone_set: a :class:`~avail_torchrl.milestones.format.MilestoneSet`.
            use_state: feed the set's ``state`` (if it has one) after the image features.
            use_pixels: feed the cameras (``False``: state-only).
            **kwargs: forwarded to the constructor (e.g. ``feature_dim``).
        """
        state_dim = milestone_set.state_dim if use_state else None
        return cls(
            milestone_set.graph.num_milestones,
            cameras=tuple(milestone_set.cameras) if use_pixels else (),
            image_size=milestone_set.image_shape[0] if use_pixels else None,
            state_key="state" if state_dim else None,
            state_dim=state_dim,
            **kwargs,
        )

    # -- keys and inputs -----------------------------------------------------------------
    @property
    def in_keys(self) -> list[NestedKey]:
        """Observation keys read from a tensordict (cameras, then the state)."""
        keys: list[NestedKey] = list(self.cameras)
        if self.state_key is not None:
            keys.append(self.state_key)
        return keys

    @property
    def device(self) -> torch.device:
        return next(iter(self.params.values(True, True))).device

    def inputs(self, td: TensorDictBase) -> TensorDict:
        """Network inputs of a tensordict of observations: ``pixels`` (stacked cameras,
        ``(..., 3n, H, W)``, dtype kept) and/or ``state`` (float32), on the classifier's
        device. Augmentations and mixup act on this tensordict."""
        out = {}
        device = self.device
        if self.cameras:
            out[PIXELS] = stack_cameras([td.get(cam) for cam in self.cameras]).to(device)
        if self.state_key is not None:
            state = td.get(self.state_key).to(device=device, dtype=torch.float32)
            if self.state_indices is not None:
                state = state[..., list(self.state_indices)]
            out[STATE] = state
        return TensorDict(out, batch_size=td.batch_size, device=device)

    def _milestone_of(self, td: TensorDictBase, milestone: torch.Tensor | None) -> torch.Tensor:
        if milestone is None:
            milestone = td.get(self.milestone_key, None)
        if milestone is None:
            if self.num_milestones != 1:
                raise KeyError(
                    f"{self.milestone_key!r} not in the tensordict and no milestone given "
                    f"(needed with {self.num_milestones} classifiers)"
                )
            return torch.zeros(td.batch_size, dtype=torch.long, device=self.device)
        milestone = torch.as_tensor(milestone, device=self.device).long()
        return milestone.reshape(milestone.shape[: len(td.batch_size)]).expand(td.batch_size)

    # -- functional core -----------------------------------------------------------------
    def _skeleton(self, deterministic: bool) -> nn.Module:
        train = self.training and not deterministic
        return self._skeleton_train if train else self._skeleton_eval

    @staticmethod
    def _split(inputs: TensorDictBase) -> tuple[torch.Tensor | None, torch.Tensor | None]:
        return inputs.get(PIXELS, None), inputs.get(STATE, None)

    def _call_one(self, params: TensorDictBase, inputs: TensorDictBase, net: nn.Module):
        with params.to_module(net):
            return net(*self._split(inputs)).squeeze(-1)

    def forward_stacked(
        self, inputs: TensorDictBase, *, deterministic: bool = False, shared: bool = False
    ) -> torch.Tensor:
        """Classifier k on ``inputs[k]`` for every k at once.

        Args:
            inputs: network inputs (see :meth:`inputs`) of batch shape ``(K, ...)``; with
                ``shared=True`` of shape ``(...)``, seen by every classifier.
            deterministic: evaluate without dropout whatever the module's mode.
            shared: broadcast the same inputs to all K classifiers.

        Returns:
            logits of shape ``(K, ...)``.
        """
        net = self._skeleton(deterministic)

        def call(params, x):
            return self._call_one(params, x, net)

        # randomness="different": every classifier draws its own dropout masks.
        return torch.vmap(call, (0, None if shared else 0), randomness="different")(
            self.params, inputs
        )

    def forward_inputs(
        self, inputs: TensorDictBase, milestone: torch.Tensor, *, deterministic: bool = False
    ) -> torch.Tensor:
        """Logit of each row's milestone, computed by that milestone's classifier only.

        Args:
            inputs: network inputs of any batch shape ``(...)``.
            milestone: ``long`` milestone index per row, shape ``(...)``.
            deterministic: evaluate without dropout whatever the module's mode.
        """
        batch = inputs.batch_size
        flat = inputs.reshape(-1)
        m = milestone.reshape(-1).to(self.device)
        n = m.numel()
        if n == 0:
            return torch.zeros(batch, device=self.device)
        if _is_functorch_wrapped(m):
            # Under an outer vmap: no data-dependent branching; run all K and gather.
            all_logits = self.forward_stacked(flat, deterministic=deterministic, shared=True)
            return all_logits.gather(0, m.unsqueeze(0)).squeeze(0).reshape(batch)
        lo, hi = int(m.min()), int(m.max())
        if lo < 0 or hi >= self.num_milestones:
            raise IndexError(f"milestone indices must lie in [0, {self.num_milestones})")
        if lo == hi:
            # One milestone (one buffer's batch, or K=1): a single call of classifier z.
            out = self._call_one(self.params[lo], flat, self._skeleton(deterministic))
            return out.reshape(batch)
        # Several milestones: group rows into a (K, M) layout, M the largest group, run the
        # ensemble once, read each row back from its own classifier's slot.
        counts = torch.bincount(m, minlength=self.num_milestones)
        order = torch.argsort(m, stable=True)
        m_sorted = m[order]
        starts = torch.cumsum(counts, 0) - counts
        slot = torch.arange(n, device=m.device) - starts[m_sorted]
        width = int(counts.max())
        index = torch.zeros(self.num_milestones, width, dtype=torch.long, device=m.device)
        index[m_sorted, slot] = order
        grouped = self.forward_stacked(flat[index], deterministic=deterministic)  # (K, M)
        out_sorted = grouped[m_sorted, slot]
        return out_sorted[torch.argsort(order)].reshape(batch)

    # -- tensordict API ------------------------------------------------------------------
    def logits(self, td: TensorDictBase, *, deterministic: bool = False) -> torch.Tensor:
        """All K logits of each row of a tensordict of observations: ``(..., K)``."""
        inputs = self.inputs(td)
        out = self.forward_stacked(inputs, deterministic=deterministic, shared=True)
        return out.movedim(0, -1)

    def logit(
        self,
        td: TensorDictBase,
        milestone: torch.Tensor | int | None = None,
        *,
        deterministic: bool = False,
    ) -> torch.Tensor:
        """Logit of each row's milestone ``(...)``, from that milestone's classifier only.

        Args:
            td: observations (camera keys and/or state) of batch shape ``(...)``.
            milestone: index per row (or one int for all); default: read
                ``milestone_key`` from ``td``, or 0 when K=1 and the key is absent.
            deterministic: evaluate without dropout whatever the module's mode.
        """
        m = self._milestone_of(td, milestone)
        return self.forward_inputs(self.inputs(td), m, deterministic=deterministic)

    def forward(
        self, td: TensorDictBase, milestone: torch.Tensor | int | None = None
    ) -> torch.Tensor:
        """Same as :meth:`logit`."""
        return self.logit(td, milestone)

    def extra_repr(self) -> str:
        return (
            f"num_milestones={self.num_milestones}, cameras={self.cameras}, "
            f"image_size={self.image_size}, state_key={self.state_key!r}, "
            f"state_dim={self.state_dim}, {self.config}"
        )
