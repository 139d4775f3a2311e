"""Task predictors: which milestone to practise next, given the current observation.

AVAIL ("Multi-Task Learning without Oracles" and Algorithm 1 of the paper) picks, after every
segment of T steps, the milestone z to practise next from the current state,
``z = argmax_z p_task(z | s)``, where ``p_task`` is trained by supervised learning before RL
starts on the milestone images labelled with their *next* milestone plus any extra
user-labelled states. The paper compares it with a hand-designed sequential schedule (the
"naive" task graph) and, in simulation, with the environment's ground-truth task graph
(appendix, "Valve3 Task Graph (Oracle Baseline)").

All three share one interface, :class:`TaskPredictor`: ``forward(td) -> LongTensor`` of the
td's batch shape. :class:`~avail_torchrl.transforms.task_switch.TaskSwitch` calls it at
every segment start with the reset observation, plus the previous ``milestone`` (``-1``
before the first segment).
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from tensordict import TensorDictBase
from torch import nn

from avail_torchrl.modules.classifiers import check_state_indices
from avail_torchrl.modules.encoders import PixelEncoder, stack_cameras
from avail_torchrl.transforms.random_shift import random_shift

__all__ = [
    "LearnedTaskPredictor",
    "NaiveTaskPredictor",
    "OracleTaskPredictor",
    "TaskPredictor",
    "make_task_predictor",
]


class TaskPredictor(nn.Module):
    """Interface: map a tensordict of observations to the next milestone of each element.

    Subclasses implement :meth:`forward` and set :attr:`num_milestones`.

    Args:
        num_milestones: K, the number of milestones of the graph.
    """

    def __init__(self, num_milestones: int) -> None:
        super().__init__()
        if num_milestones < 1:
            raise ValueError(f"num_milestones must be >= 1, got {num_milestones}")
        self.num_milestones = int(num_milestones)

    def forward(self, tensordict: TensorDictBase) -> torch.Tensor:  # pragma: no cover
        """Return an int64 tensor of shape ``tensordict.batch_size``."""
        raise NotImplementedError


# --------------------------------------------------------------------------- naive / oracle


class NaiveTaskPredictor(TaskPredictor):
    """The paper's hand-designed task graph: practise the milestones in order, cycling.

    "This hand-designed task graph encodes a heuristic strategy where each of the tasks are
    practiced sequentially" (paper, "Real-world task graph learning"). The next milestone is
    the one after the previous ``milestone`` in ``order``; before the first segment (previous
    milestone ``-1`` or absent) it is ``order[0]``.

    Args:
        num_milestones: K.
        order: the cycle, default ``range(K)`` (the ``graph.yaml`` order). Pass
            ``graph.next_index`` with ``follow_edges=True`` to follow the graph's edges instead.
        follow_edges: interpret ``order`` as a successor table (``order[z]`` follows ``z``).
        milestone_key: where the previous milestone is read.

    Example:
        >>> from tensordict import TensorDict
        >>> p = NaiveTaskPredictor(3)
        >>> p(TensorDict({"milestone": torch.tensor([-1, 0, 1, 2])}, [4])).tolist()
        [0, 1, 2, 0]
    """

    @dataclass
    class _AcceptedKeys:
        milestone: str = "milestone"

    def __init__(
        self,
        num_milestones: int,
        order: Sequence[int] | torch.Tensor | None = None,
        follow_edges: bool = False,
        milestone_key: str = "milestone",
    ) -> None:
        super().__init__(num_milestones)
        self.tensor_keys = self._AcceptedKeys(milestone=milestone_key)
        if order is None:
            order = range(self.num_milestones)
        order = torch.as_tensor(list(order) if not torch.is_tensor(order) else order).long()
        if order.numel() == 0 or ((order < 0) | (order >= self.num_milestones)).any():
            raise ValueError(f"order {order.tolist()} has milestones outside [0, {num_milestones})")
        if follow_edges:
            if order.numel() != self.num_milestones:
                raise ValueError("a successor table needs one entry per milestone")
            successor, first = order, 0
        else:
            # successor[z]: the element after z in the cycle (z not in the cycle: go to start)
            successor = torch.full((self.num_milestones,), int(order[0]), dtype=torch.long)
            successor[order] = order.roll(-1)
            first = int(order[0])
        self.register_buffer("successor", successor, persistent=False)
        self.first = first

    def forward(self, tensordict: TensorDictBase) -> torch.Tensor:
        prev = tensordict.get(self.tensor_keys.milestone, None)
        if prev is None:
            return torch.full(
                tensordict.batch_size, self.first, dtype=torch.long, device=tensordict.device
            )
        prev = prev.reshape(tensordict.batch_size).long()
        nxt = self.successor.to(prev.device)[prev.clamp_min(0)]
        return torch.where(prev < 0, torch.full_like(nxt, self.first), nxt)


class OracleTaskPredictor(TaskPredictor):
    """The environment's ground-truth task graph, read from ``oracle_milestone``.

    For ``ValvePickup*`` the env computes the appendix algorithm "Valve3 Task Graph (Oracle
    Baseline)" every step and the recipe puts it in the tensordict (an info key). For
    ablations and for measuring the learned predictor; never available on a real robot.

    Args:
        num_milestones: K.
        oracle_key: key of the env's choice.

    Example:
        >>> from tensordict import TensorDict
        >>> p = OracleTaskPredictor(3)
        >>> p(TensorDict({"oracle_milestone": torch.tensor([[2], [0]])}, [2])).tolist()
        [2, 0]
    """

    @dataclass
    class _AcceptedKeys:
        oracle_milestone: str = "oracle_milestone"

    def __init__(self, num_milestones: int, oracle_key: str = "oracle_milestone") -> None:
        super().__init__(num_milestones)
        self.tensor_keys = self._AcceptedKeys(oracle_milestone=oracle_key)

    def forward(self, tensordict: TensorDictBase) -> torch.Tensor:
        value = tensordict.get(self.tensor_keys.oracle_milestone, None)
        if value is None:
            raise KeyError(
                f"OracleTaskPredictor needs '{self.tensor_keys.oracle_milestone}' in the "
                "observation (an env info key; see the recipe's info reader)"
            )
        return value.reshape(tensordict.batch_size).long()


# --------------------------------------------------------------------------- learned


class LearnedTaskPredictor(TaskPredictor):
    """The paper's learned task graph: a classifier p(z | s) over observations.

    Trained by supervised learning before RL on ``MilestoneSet.predictor_data()``:
    milestone images labelled with the milestone to practise after them, plus extra
    labelled states (paper, "Multi-Task Learning without Oracles"). The architecture
    mirrors the success classifiers (appendix table "Shared Classifier Hyperparameters"):
    Conv(3, 3, 32, 2) + 3 x Conv(3, 3, 32, 1), then 3 x [FC(512) -> ReLU -> Dropout(0.5)],
    FC(K). The proprioceptive ``state`` (if ``state_dim``) is concatenated to the flat
    convolution features; with ``cameras=()`` the classifier is state-only. Prediction is
    ``argmax`` (Algorithm 1); ``sample=True`` samples ``z ~ p(z | s)`` instead (the text's
    "the agent samples a task from this learned model").

    Training (:meth:`fit`) follows the classifier table where it applies (Adam, lr 3e-4,
    batch 256) and the appendix's classifier augmentation (random crop of images,
    N(0, 0.02) noise on states); label smoothing is off by default (the paper gives 0.1
    for the VICE classifiers only).

    Args:
        num_milestones: K.
        cameras: camera keys stacked into the image input (``()``: state only).
        image_size: side of the (square) camera images.
        state_dim: size of ``state`` to concatenate, or ``None`` to ignore it.
        hidden: FC sizes (paper: 3 x 512).
        dropout: dropout after each FC block (paper: 0.5).
        channels, num_layers: the convolution trunk (paper: 32, 4).
        feature_dim: optional projection of the conv features (``None``: the paper's flat
            features, as in the success classifiers).
        sample: sample instead of argmax.
        state_key: key of the proprioceptive state.
        state_indices: the entries of the state read (default: all); see
            :class:`~avail_torchrl.modules.classifiers.SuccessClassifiers` (a milestone
            snapshot is static: leave its zero velocities out).

    Example:
        >>> from tensordict import TensorDict
        >>> p = LearnedTaskPredictor(3, cameras=(), state_dim=4, hidden=(32,))
        >>> data = TensorDict({"state": torch.randn(60, 4),
        ...                    "next_milestone": torch.arange(60) % 3}, [60])
        >>> _ = p.fit(data, steps=5)
        >>> p(data[:4]).shape
        torch.Size([4])
    """

    @dataclass
    class _AcceptedKeys:
        state: str = "state"
        label: str = "next_milestone"

    def __init__(
        self,
        num_milestones: int,
        cameras: Sequence[str] = ("cam0", "cam1"),
        image_size: int = 84,
        state_dim: int | None = None,
        hidden: Sequence[int] = (512, 512, 512),
        dropout: float = 0.5,
        channels: int = 32,
        num_layers: int = 4,
        feature_dim: int | None = None,
        sample: bool = False,
        state_key: str = "state",
        state_indices: Sequence[int] | None = None,
    ) -> None:
        super().__init__(num_milestones)
        self.config: dict[str, Any] = {
            "num_milestones": int(num_milestones),
            "cameras": tuple(cameras),
            "image_size": int(image_size),
            "state_dim": None if state_dim is None else int(state_dim),
            "hidden": tuple(int(h) for h in hidden),
            "dropout": float(dropout),
            "channels": int(channels),
            "num_layers": int(num_layers),
            "feature_dim": feature_dim,
            "sample": bool(sample),
            "state_key": state_key,
            "state_indices": None if state_indices is None else tuple(state_indices),
        }
        self.cameras = tuple(cameras)
        self.state_indices = check_state_indices(state_indices, state_dim)
        if self.state_indices is not None:
            state_dim = len(self.state_indices)
        self.state_dim = state_dim
        self.sample = bool(sample)
        self.tensor_keys = self._AcceptedKeys(state=state_key)
        if not self.cameras and state_dim is None:
            raise ValueError("LearnedTaskPredictor needs cameras, a state_dim, or both")
        in_features = 0
        self.encoder: nn.Module | None = None
        if self.cameras:
            self.encoder = PixelEncoder(
                in_channels=3 * len(self.cameras),
                image_size=image_size,
                channels=channels,
                num_layers=num_layers,
                feature_dim=feature_dim,
            )
            in_features += self.encoder.out_features
        if state_dim is not None:
            in_features += int(state_dim)
        layers: list[nn.Module] = []
        for h in hidden:
            # paper order: FC -> ReLU -> Dropout
            layers += [nn.Linear(in_features, h), nn.ReLU(), nn.Dropout(dropout)]
            in_features = h
        layers.append(nn.Linear(in_features, self.num_milestones))
        self.head = nn.Sequential(*layers)

    # -- inference ---------------------------------------------------------------------
    def features(self, tensordict: TensorDictBase, augment: bool = False) -> torch.Tensor:
        """Network input features of a flat ``(B,)`` tensordict."""
        parts = []
        if self.encoder is not None:
            pixels = stack_cameras([tensordict.get(c) for c in self.cameras])
            if augment:
                pixels = random_shift(pixels)
            parts.append(self.encoder(pixels))
        if self.state_dim is not None:
            state = tensordict.get(self.tensor_keys.state).float()
            if self.state_indices is not None:
                state = state[..., list(self.state_indices)]
            if augment:
                state = state + 0.02 * torch.randn_like(state)
            parts.append(state)
        return parts[0] if len(parts) == 1 else torch.cat(parts, -1)

    def logits(self, tensordict: TensorDictBase, augment: bool = False) -> torch.Tensor:
        """Unnormalised log p(z | s), shape ``(*batch, K)`` (dropout as per ``self.training``)."""
        batch = tensordict.batch_size
        flat = tensordict.reshape(-1)
        return self.head(self.features(flat, augment)).reshape(*batch, self.num_milestones)

    @torch.no_grad()
    def probs(self, tensordict: TensorDictBase) -> torch.Tensor:
        """p(z | s) in eval mode (dropout off), shape ``(*batch, K)``."""
        was_training = self.training
        self.eval()
        try:
            return self.logits(tensordict).softmax(-1)
        finally:
            self.train(was_training)

    def forward(self, tensordict: TensorDictBase) -> torch.Tensor:
        probs = self.probs(tensordict)
        if self.sample:
            return torch.distributions.Categorical(probs=probs).sample()
        return probs.argmax(-1)

    # -- training ----------------------------------------------------------------------
    def fit(
        self,
        data: TensorDictBase,
        steps: int = 2000,
        batch_size: int = 256,
        lr: float = 3e-4,
        augment: bool = True,
        label_smoothing: float = 0.0,
        balance: bool = True,
        seed: int | None = 0,
        log_every: int = 0,
    ) -> dict[str, list[float]]:
        """Supervised training on ``data`` (e.g. ``MilestoneSet.predictor_data()``).

        Args:
            data: a flat tensordict with the camera keys / ``state`` and the label key
                (``next_milestone``).
            steps: gradient steps.
            batch_size: minibatch size (paper's classifier batch: 256).
            lr: Adam learning rate (paper: 3e-4).
            augment: random shift of images and N(0, 0.02) state noise.
            label_smoothing: cross-entropy label smoothing.
            balance: sample classes uniformly (labels are unbalanced whenever several
                milestones share a next milestone, or extra labels are added).
            seed: seed of the minibatch sampling and augmentation.
            log_every: print the loss every ``log_every`` steps (0: never).

        Returns:
            ``{"loss": [...], "accuracy": [...]}`` per step (training minibatches).
        """
        labels = data.get(self.tensor_keys.label).reshape(-1).long()
        n = labels.numel()
        if n == 0:
            raise ValueError("no training data for the task predictor")
        gen = torch.Generator().manual_seed(seed) if seed is not None else None
        if seed is not None:
            torch.manual_seed(seed)
        if balance:
            counts = torch.bincount(labels, minlength=self.num_milestones).float()
            weights = (1.0 / counts.clamp_min(1))[labels]
        else:
            weights = torch.ones(n)
        optim = torch.optim.Adam(self.parameters(), lr=lr)
        history: dict[str, list[float]] = {"loss": [], "accuracy": []}
        self.train()
        device = next(self.parameters()).device
        for step in range(steps):
            idx = torch.multinomial(weights, min(batch_size, n), replacement=True, generator=gen)
            batch = data[idx].to(device)
            logits = self.logits(batch, augment=augment)
            target = labels[idx].to(device)
            loss = F.cross_entropy(logits, target, label_smoothing=label_smoothing)
            optim.zero_grad(set_to_none=True)
            loss.backward()
            optim.step()
            history["loss"].append(float(loss.detach()))
            history["accuracy"].append(float((logits.argmax(-1) == target).float().mean()))
            if log_every and (step + 1) % log_every == 0:
                print(f"task predictor step {step + 1}/{steps} loss {float(loss):.4f}")
        self.eval()
        return history

    @torch.no_grad()
    def accuracy(self, data: TensorDictBase, labels: torch.Tensor | None = None) -> float:
        """Fraction of ``data`` whose argmax prediction equals ``labels`` (or the label key)."""
        if labels is None:
            labels = data.get(self.tensor_keys.label)
        preds = torch.cat([self.probs(chunk).argmax(-1) for chunk in data.split(256)])
        return float((preds.cpu() == labels.reshape(-1).cpu()).float().mean())

    # -- persistence -------------------------------------------------------------------
    def save(self, path: str | os.PathLike) -> Path:
        """Write config + weights to ``path`` (one ``torch.save`` file)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        torch.save({"config": dict(self.config), "state_dict": self.state_dict()}, path)
        return path

    @classmethod
    def load(
        cls, path: str | os.PathLike, map_location: str | torch.device = "cpu"
    ) -> LearnedTaskPredictor:
        """Rebuild a predictor written by :meth:`save`."""
        blob = torch.load(path, map_location=map_location, weights_only=True)
        predictor = cls(**blob["config"])
        predictor.load_state_dict(blob["state_dict"])
        predictor.eval()
        return predictor

    @classmethod
    def from_milestone_set(cls, milestone_set: Any, **kwargs) -> LearnedTaskPredictor:
        """A predictor shaped for a loaded ``MilestoneSet`` (cameras, image size, state)."""
        kwargs.setdefault("cameras", tuple(milestone_set.cameras))
        kwargs.setdefault("image_size", int(milestone_set.image_shape[0]))
        kwargs.setdefault("state_dim", milestone_set.state_dim)
        return cls(milestone_set.graph.num_milestones, **kwargs)


# --------------------------------------------------------------------------- factory

PREDICTOR_KINDS = ("learned", "naive", "oracle")


def make_task_predictor(
    kind: str,
    num_milestones: int | None = None,
    milestone_set: Any = None,
    path: str | os.PathLike | None = None,
    fit: bool = True,
    fit_kwargs: Mapping[str, Any] | None = None,
    **kwargs: Any,
) -> TaskPredictor:
    """Build a task predictor from a config entry.

    Args:
        kind: ``"learned"`` | ``"naive"`` | ``"oracle"``.
        num_milestones: K; taken from ``milestone_set`` when given.
        milestone_set: a loaded ``MilestoneSet`` (for ``"learned"``: shapes and training
            data; for the others: K).
        path: for ``"learned"``: load this file if it exists, else train and save there.
        fit: for ``"learned"`` without a saved file: train on
            ``milestone_set.predictor_data()``.
        fit_kwargs: arguments of :meth:`LearnedTaskPredictor.fit`.
        **kwargs: constructor arguments of the chosen class.

    Example:
        >>> make_task_predictor("naive", num_milestones=3)
        NaiveTaskPredictor()
    """
    kind = kind.lower()
    if kind not in PREDICTOR_KINDS:
        raise ValueError(f"unknown task predictor kind {kind!r}; choose from {PREDICTOR_KINDS}")
    if num_milestones is None and milestone_set is not None:
        num_milestones = milestone_set.graph.num_milestones
    if kind == "learned" and path is not None and Path(path).is_file():
        return LearnedTaskPredictor.load(path)
    if num_milestones is None:
        raise ValueError("make_task_predictor needs num_milestones or a milestone_set")
    if kind == "naive":
        return NaiveTaskPredictor(num_milestones, **kwargs)
    if kind == "oracle":
        return OracleTaskPredictor(num_milestones, **kwargs)
    if milestone_set is not None:
        predictor = LearnedTaskPredictor.from_milestone_set(milestone_set, **kwargs)
    else:
        predictor = LearnedTaskPredictor(num_milestones, **kwargs)
    if fit:
        if milestone_set is None:
            raise ValueError("training a learned task predictor needs a milestone_set")
        predictor.fit(milestone_set.predictor_data(), **dict(fit_kwargs or {}))
    if path is not None:
        predictor.save(path)
    return predictor
