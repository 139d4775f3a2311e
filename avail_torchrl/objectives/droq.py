"""DroQ with DrQ image augmentation: the loss that trains each milestone's policy in AVAIL.

AVAIL (appendix "Reinforcement Learning from Images") trains every milestone policy with
DroQ (Hiraoka et al. 2021, "Dropout Q-Functions for Doubly Efficient Reinforcement
Learning") from images with DrQ's random shifts (Kostrikov et al. 2020, "Image Augmentation
Is All You Need"):

.. math::

    y_i = r_i + \\gamma \\frac{1}{L} \\sum_{l=1}^{L} V(f(s'_i, \\nu'_{i,l})), \\qquad
    \\mathcal{L}_Q = \\frac{1}{M} \\sum_{m=1}^{M} \\sum_{j=1}^{2}
        \\big(Q_{\\theta_j}(f(s_i, \\nu_{i,m}), a_i) - y_i\\big)^2,

with :math:`V(s') = \\min_j Q_{\\bar\\theta_j}(s', a') - \\alpha \\log \\pi(a'|s')`,
:math:`a' \\sim \\pi(\\cdot|s')` (SAC), and the actor's Q estimate averaged over the same M
shifts of :math:`s`. :class:`DroQLoss` is TorchRL's :class:`~torchrl.objectives.SACLoss`
(which gives the two vmapped critics, their target parameters for
:class:`~torchrl.objectives.SoftUpdate`, the value estimator, the temperature and its
tuning) plus what DroQ and DrQ add: the augmentation, the shared encoder and per-milestone
temperatures.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule, dispatch
from tensordict.utils import NestedKey
from torch import Tensor, nn
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.objectives import SACLoss, SoftUpdate
from torchrl.objectives.sac import compute_rsample_log_prob
from torchrl.objectives.utils import _vmap_func, distance_loss

from avail_torchrl.modules.multihead import MilestoneMLP, single_milestone
from avail_torchrl.transforms.random_shift import DEFAULT_PAD, random_shift

__all__ = ["DroQLoss", "FusedSoftUpdate", "fused_soft_update_", "make_update_step"]


class DroQLoss(SACLoss):
    """DroQ loss (Hiraoka et al. 2021) with DrQ random shifts (Kostrikov et al. 2020).

    Built on :class:`~torchrl.objectives.SACLoss` (SAC v2, two critics, min target): the
    target is SACLoss's ``_compute_target_v2`` (so its value estimator, target critic
    parameters and temperature), the critics are its vmapped Q-networks and the actor and
    temperature losses are its own. What DroQLoss adds:

    - **Dropout critics with dropout active in the targets.** The critics carry
      Linear -> Dropout -> LayerNorm -> ReLU blocks
      (:func:`~avail_torchrl.modules.actor_critic.make_qvalue_head`); the loss stays in
      ``train()`` mode when computing targets, and SACLoss vmaps the two critics with
      ``randomness="different"``, so each critic draws its own dropout mask.
    - **Random shifts.** The critic loss is averaged over ``num_augmentations`` (M) random
      shifts of s, the target over ``num_target_augmentations`` (L) random shifts of s'.
      The actor and temperature losses use the same M shifted copies of s (the appendix's
      :math:`\\frac{1}{M}\\sum_m Q(f(s_i), a_m)` with :math:`a_m \\sim \\pi(\\cdot|f(s_i))`).
    - **A shared encoder trained by the critic only.** ``encoder_network`` maps the raw
      observation to features once per shifted copy; the critic loss backpropagates into
      it, the actor reads the features detached. The features of s' (for the next action
      and the target critics) come from the online encoder without gradient: there is no
      target encoder (DrQ-v2; DrQ v1 soft-updates a copy of the encoder with the critic).
    - **K milestones.** With K-head actor and critics
      (:class:`~avail_torchrl.modules.multihead.MilestoneMLP`) every row is routed to the
      heads of its ``milestone``; ``num_milestones=K`` also gives each milestone its own
      temperature (the paper trains a separate SAC per milestone). One call updates the
      milestones present in the batch; the other heads and temperatures get no gradient.
      The target of a transition uses the heads of its root ``milestone`` (the policy that
      acted), also for s', whatever ``("next", "milestone")`` says.

    Defaults: the paper's appendix ("Shared RL Hyperparameters": gamma 0.99, target and
    actor update every step) for what it gives; Adam 3e-4, batch 256, ``tau=0.005`` for
    :class:`~torchrl.objectives.SoftUpdate` and the update-to-data ratio (DroQ: G=20) are
    set by the recipe's optimiser, sampler and loop, not here. Target entropy -|A| comes
    from the actor's action spec (``target_entropy="auto"``). Where the paper is silent:

    - M = L = 2: DrQ's setting (its paper's main results use K=2 target and M=2 Q
      augmentations; its official replay buffer returns two independently shifted copies of
      s and of s', every copy shifted, as here). DrQ-v2 uses M = L = 1, which halves the
      encoder cost.
    - ``pad=4``: DrQ at 84 x 84.
    - ``loss_function="l2"``: squared error as in SAC, DroQ and DrQ (SACLoss defaults to
      smooth L1); TorchRL's ``"l2"`` has no 1/2 factor.
    - ``alpha_init=1.0``: SACLoss's default and the DroQ/REDQ reference's (log alpha = 0).
      DrQ starts at 0.1.

    Speed (``bench/updates.py``, one CPU core): the critics are evaluated by a plain loop
    over their stacked parameters (:meth:`_qvalue_loop`, ``deactivate_vmap=True`` by
    default here; TorchRL's vmap with ``deactivate_vmap=False``), which was about 20 %
    faster per state update than vmap, and their dropout layers are
    :class:`~avail_torchrl.modules.multihead.GeometricDropout` (built by
    :func:`~avail_torchrl.modules.actor_critic.make_qvalue_head`). The loss math does not
    change with either. :func:`make_update_step` wraps one update, optionally compiled, and
    steps a plain :class:`~torchrl.objectives.SoftUpdate` with one fused lerp
    (:func:`fused_soft_update_`, the same update). On a batch of one milestone (checked once
    per call) the K-head networks are pinned to its head
    (:func:`~avail_torchrl.modules.multihead.single_milestone`), the temperature is indexed
    by a number and only that head's critic leaves are swapped in; SACLoss's ``to_module``
    of the actor's own parameters is skipped (:meth:`_actor_params_context`). Results equal
    the routed ones (tested).

    Dropout is on while the loss is in ``train()`` mode (the default). ``loss.eval()``
    switches it off in the critics and their targets: unlike SACLoss, whose functional
    networks sit outside ``_modules`` and ignore ``train``/``eval``, DroQLoss forwards the
    mode to them.

    Args:
        actor_network: the actor head, a ``ProbabilisticActor`` reading the encoder's
            output keys (pixels) or the observation (state-only).
        qvalue_network: the critic head, reading the same keys plus the action; expanded
            into ``num_qvalue_nets`` critics by SACLoss.
        encoder_network: the shared observation encoder, a ``TensorDictModule`` from the raw
            observation keys to the heads' feature keys; ``None`` for state-only networks.
        num_qvalue_nets: number of critics (DroQ: 2).
        num_augmentations: M, shifted copies of s for the critic, actor and temperature
            losses.
        num_target_augmentations: L, shifted copies of s' averaged in the target.
        image_keys: entries of the observation that are images and get shifted. Defaults
            to the encoder's in_keys that are neither ``state`` nor ``milestone`` when an
            encoder is given, else none (then M and L copies of a state would only
            resample dropout, so they are forced to 1).
        pad: largest shift in pixels (DrQ: 4).
        channels_last: images in the camera layout ``(..., H, W, C)`` (conventions) or not.
        num_milestones: K for one temperature per milestone (needs the ``milestone`` key in
            the batch); ``None`` for one temperature.
        loss_function: critic regression loss (``"l2"``).
        alpha_init: initial temperature.
        target_entropy: ``"auto"`` (-|A| from the action spec) or a number.
        **kwargs: other :class:`~torchrl.objectives.SACLoss` arguments (``action_spec``,
            ``fixed_alpha``, ``min_alpha``, ``max_alpha``, ...). ``reduction`` must be
            ``"mean"`` or ``"sum"``. ``deactivate_vmap`` defaults to ``True`` here (SACLoss:
            ``False``): the critic loop above; ``False`` vmaps the critics as SACLoss does.

    Example:
        >>> from torchrl.data import Bounded
        >>> from torchrl.objectives import SoftUpdate
        >>> from avail_torchrl.modules.actor_critic import make_droq_networks
        >>> spec = Bounded(-1.0, 1.0, (2,))
        >>> nets = make_droq_networks(spec, image_size=16, state_dim=4, num_milestones=3)
        >>> loss = DroQLoss(nets.actor, nets.qvalue, nets.encoder, num_milestones=3)
        >>> loss.make_value_estimator(gamma=0.99)
        >>> updater = SoftUpdate(loss, tau=0.005)
        >>> n = 8
        >>> cam = lambda: torch.randint(0, 255, (n, 16, 16, 3), dtype=torch.uint8)
        >>> td = TensorDict({
        ...     "cam0": cam(), "cam1": cam(), "state": torch.randn(n, 4),
        ...     "action": torch.rand(n, 2) * 2 - 1, "milestone": torch.full((n,), 1),
        ...     "next": {"cam0": cam(), "cam1": cam(), "state": torch.randn(n, 4),
        ...              "reward": torch.randn(n, 1), "done": torch.zeros(n, 1, dtype=torch.bool),
        ...              "terminated": torch.zeros(n, 1, dtype=torch.bool)},
        ... }, batch_size=[n])
        >>> out = loss(td)
        >>> sorted(out.keys())
        ['alpha', 'entropy', 'loss_actor', 'loss_alpha', 'loss_qvalue']
        >>> (out["loss_actor"] + out["loss_qvalue"] + out["loss_alpha"]).backward()
        >>> updater.step()
    """

    @dataclass
    class _AcceptedKeys(SACLoss._AcceptedKeys):
        """Tensordict keys DroQLoss reads and writes, on top of :class:`SACLoss`'s.

        Attributes:
            action, value, state_action_value, log_prob, priority, reward, done,
                terminated, priority_weight: as in :class:`~torchrl.objectives.SACLoss`.
            milestone (NestedKey): the milestone whose policy acted (int64, batch shape);
                routes K-head networks and per-milestone temperatures. Defaults to
                ``"milestone"`` (``docs/conventions.md``).
        """

        milestone: NestedKey = "milestone"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys

    encoder_network: TensorDictModule | None

    def __init__(
        self,
        actor_network: TensorDictModule,
        qvalue_network: TensorDictModule,
        encoder_network: TensorDictModule | None = None,
        *,
        num_qvalue_nets: int = 2,
        num_augmentations: int = 2,
        num_target_augmentations: int = 2,
        image_keys: Sequence[NestedKey] | None = None,
        pad: int = DEFAULT_PAD,
        channels_last: bool = True,
        num_milestones: int | None = None,
        loss_function: str = "l2",
        alpha_init: float = 1.0,
        target_entropy: str | float = "auto",
        **kwargs,
    ) -> None:
        reduction = kwargs.get("reduction") or "mean"
        if reduction not in ("mean", "sum"):
            raise ValueError(f"DroQLoss supports reduction 'mean' or 'sum', got {reduction!r}")
        if num_augmentations < 1 or num_target_augmentations < 1:
            raise ValueError("num_augmentations and num_target_augmentations must be >= 1")
        # A plain loop over the critics is faster than vmap here (bench/updates.py); see
        # ``_make_vmap``. ``deactivate_vmap=False`` gives TorchRL's vmap back.
        kwargs.setdefault("deactivate_vmap", True)
        super().__init__(
            actor_network,
            qvalue_network,
            num_qvalue_nets=num_qvalue_nets,
            loss_function=loss_function,
            alpha_init=alpha_init,
            target_entropy=target_entropy,
            **kwargs,
        )
        # A plain submodule, not a functional copy: its parameters are the ones the policy
        # uses, and there is no target encoder (see the class docstring).
        self.encoder_network = encoder_network
        if image_keys is None:
            if encoder_network is None:
                image_keys = ()
            else:
                skip = {"state", self.tensor_keys.milestone}
                image_keys = [k for k in encoder_network.in_keys if k not in skip]
        self.image_keys = list(image_keys)
        if not self.image_keys:
            num_augmentations = num_target_augmentations = 1
        self.num_augmentations = int(num_augmentations)
        self.num_target_augmentations = int(num_target_augmentations)
        self.pad = int(pad)
        self.channels_last = bool(channels_last)
        self.num_milestones = num_milestones
        if num_milestones is not None and num_milestones > 1:
            # One temperature per milestone: each pi_z is its own SAC agent in the paper.
            del self.log_alpha
            log_alpha = torch.full((num_milestones,), math.log(alpha_init))
            if self.fixed_alpha:
                self.register_buffer("log_alpha", log_alpha.to(self.alpha_init.device))
            else:
                self.register_parameter("log_alpha", nn.Parameter(log_alpha))
        # Index into log_alpha for the rows being processed (set inside forward only).
        self._alpha_index: Tensor | int | None = None
        # The milestone of every row of the batch in forward, when it is one (else None).
        self._batch_milestone: int | None = None
        self._in_keys = None

    def train(self, mode: bool = True) -> DroQLoss:
        """Set the mode of the loss and of its actor and critic networks (dropout)."""
        super().train(mode)
        # SACLoss keeps these modules in __dict__, out of reach of nn.Module.train.
        for name in ("actor_network", "qvalue_network"):
            net = getattr(self, name, None)
            if net is not None:
                net.train(mode)
        return self

    # -- critic ensemble -------------------------------------------------------------------
    def _make_vmap(self) -> None:
        """Set how the ``num_qvalue_nets`` critics are evaluated over stacked parameters.

        With ``deactivate_vmap=True`` (DroQLoss's default) and a critic that is a plain
        :class:`~tensordict.nn.TensorDictModule` (``ValueOperator``), :meth:`_qvalue_loop`
        replaces both ``vmap`` and TorchRL's pseudo-vmap: per update that removed about
        3 ms of vmap / ``to_module`` / tensordict bookkeeping on a 256 x 256 state critic
        (one core), and LayerNorm runs natively instead of its vmap decomposition. Each
        critic draws its own dropout masks either way (vmap's ``randomness="different"``).
        Other critics (e.g. a ``TensorDictSequential``) keep SACLoss's implementation.
        """
        super()._make_vmap()
        net = self.qvalue_network
        plain = (
            type(net).forward is TensorDictModule.forward
            and len(net.out_keys) == 1
            and not net._forward_hooks
            and not net._forward_pre_hooks
        )
        if self.deactivate_vmap and plain:
            self._vmap_qnetworkN0 = self._qvalue_loop
            # under torch.compile: a real vmap, which dynamo traces into one graph (the
            # loop's cached slices and module patching would make it recompile)
            self._vmap_for_compile = _vmap_func(
                self.qvalue_network, (None, 0), randomness=self.vmap_randomness
            )

    def _qvalue_loop(self, tensordict: TensorDictBase, params: TensorDictBase) -> TensorDictBase:
        """The critics' outputs ``[num_qvalue_nets, *batch, 1]`` (one call per critic).

        ``params`` are SACLoss's stacked critic parameters (online, target or detached).
        Each critic is the critic's inner module called on plain tensors with the slices
        ``params[i]`` put in place of its parameters (as ``to_module`` or
        :func:`torch.func.functional_call` do, without their per-call bookkeeping, which
        cost more than the 256 x 256 critic's matmuls here); gradients reach the stacked
        leaves through ``unbind``. The returned tensordict holds only the output key.
        """
        if torch.compiler.is_compiling():
            return self._vmap_for_compile(tensordict, params)
        net = self.qvalue_network
        inputs = tuple(tensordict.get(key) for key in net.in_keys)
        slots, leaves, per_net = self._critic_leaves(params)
        if per_net is None:  # a fresh graph: gradients flow to the stacked leaves
            per_net = list(zip(*(leaf.unbind(0) for leaf in leaves)))
        saved = [store[name] for store, name in slots]
        outs = []
        try:
            for values in per_net:
                for (store, name), value in zip(slots, values):
                    store[name] = value
                outs.append(net.module(*inputs))
        finally:
            for (store, name), value in zip(slots, saved):
                store[name] = value
        out = torch.stack(outs)
        return TensorDict._new_unsafe(
            {net.out_keys[0]: out}, batch_size=out.shape[:1] + tensordict.batch_size
        )

    def _critic_leaves(self, params: TensorDictBase) -> tuple[list, list, list | None]:
        """Where each leaf of ``params`` goes in the critic, the stacked leaves, and their
        per-critic slices where these can be reused (parameters without gradient).

        Cached per ``params`` object (online, target, detached: SACLoss keeps them): listing
        a tensordict's 10-30 leaves and slicing them took about as long as a critic layer.
        Reusing slices of the target and detached parameters is safe because the soft
        update and the optimiser change them in place. The ``_cache`` prefix lets
        LossModule's ``_erase_cache`` drop it with its own caches on ``.to()`` (``_apply``),
        when leaves may be replaced.
        """
        cache = self.__dict__.setdefault("_cache_critic_leaves", {})
        entry = cache.get(id(params))
        if entry is None or entry[0] is not params:
            keys, leaves = [], []
            for key, leaf in params.items(True, True):
                keys.append(key)
                leaves.append(leaf)
            slots = []
            for key in keys:
                # keys are relative to the TensorDictModule: ("module", <path>..., name)
                module = self.qvalue_network.get_submodule(".".join(key[:-1]))
                name = key[-1]
                store = module._parameters if name in module._parameters else module._buffers
                if name not in store:
                    raise KeyError(f"critic has no parameter or buffer {'.'.join(key)}")
                slots.append((store, name))
            per_net = None
            if not any(leaf.requires_grad for leaf in leaves):
                per_net = list(zip(*(leaf.unbind(0) for leaf in leaves)))
            heads = [self._critic_head_of(key) for key in keys]
            # ``params`` itself is kept so that its id cannot be reused by another object
            entry = cache[id(params)] = (params, slots, leaves, per_net, heads, {})
        z = self._batch_milestone
        heads, subsets = entry[4], entry[5]
        if z is None or all(h is None for h in heads):
            return entry[1], entry[2], entry[3]
        # Pinned to head z (single_milestone): the other heads are not called, so their
        # leaves need neither slicing nor swapping in (a third of the work with K = 3).
        sub = subsets.get(z)
        if sub is None:
            keep = [i for i, h in enumerate(heads) if h is None or h == z]
            _, slots, leaves, per_net = entry[:4]
            sub = subsets[z] = (
                [slots[i] for i in keep],
                [leaves[i] for i in keep],
                None if per_net is None else [tuple(v[i] for i in keep) for v in per_net],
            )
        return sub

    def _critic_head_of(self, key: tuple[str, ...]) -> int | None:
        """The head ``j`` of a :class:`MilestoneMLP` whose ``heads.j`` holds the critic leaf
        at ``key``, or ``None`` for a leaf outside any head."""
        module = self.qvalue_network
        for part, nxt in zip(key[:-2], key[1:-1]):
            if isinstance(module, MilestoneMLP) and part == "heads":
                return int(nxt)
            module = module.get_submodule(part)
        return None

    # -- keys ----------------------------------------------------------------------------
    def _observation_keys(self) -> list[NestedKey]:
        """Raw observation keys the loss needs (at the root and under ``"next"``)."""
        # getattr: SACLoss.__init__ sets keys before the encoder is registered
        encoder = getattr(self, "encoder_network", None)
        if encoder is not None:
            keys = list(encoder.in_keys)
            feats = set(encoder.out_keys)
        else:
            keys, feats = [], set()
        for k in (*self.actor_network.in_keys, *self.qvalue_network.in_keys):
            if k not in feats and k != self.tensor_keys.action and k not in keys:
                keys.append(k)
        return keys

    def _set_in_keys(self):
        obs = self._observation_keys()
        keys = [
            self.tensor_keys.action,
            ("next", self.tensor_keys.reward),
            ("next", self.tensor_keys.done),
            ("next", self.tensor_keys.terminated),
            *obs,
            *[("next", k) for k in obs if k != self.tensor_keys.milestone],
        ]
        self._in_keys = list(dict.fromkeys(keys))

    # -- augmentation and encoding --------------------------------------------------------
    def augment(self, observation: TensorDictBase, num_copies: int) -> TensorDictBase:
        """``num_copies`` copies of ``observation`` (batch ``[B]`` -> ``[num_copies, B]``),
        each image independently shifted; other entries are expanded views."""
        out = observation.expand(num_copies, *observation.batch_size).clone(False)
        for key in self.image_keys:
            img = observation.get(key)
            img = img.expand(num_copies, *img.shape)
            out.set(key, random_shift(img, self.pad, channels_last=self.channels_last))
        return out

    def encode(self, observation: TensorDictBase) -> TensorDictBase:
        """Run the shared encoder (if any); writes its feature keys in place."""
        if self.encoder_network is not None:
            self.encoder_network(observation)
        return observation

    def _observation(self, tensordict: TensorDictBase) -> TensorDictBase:
        return tensordict.select(*self._observation_keys(), strict=False)

    def _next_observation(self, tensordict: TensorDictBase) -> TensorDictBase:
        keys = [k for k in self._observation_keys() if k != self.tensor_keys.milestone]
        next_obs = tensordict.get("next").select(*keys, strict=False)
        milestone = tensordict.get(self.tensor_keys.milestone, None)
        if milestone is not None:
            # The value of s' under the policy that acted: root milestone, not next's.
            next_obs.set(self.tensor_keys.milestone, milestone)
        return next_obs

    # -- targets ---------------------------------------------------------------------------
    def compute_target(self, tensordict: TensorDictBase) -> Tensor:
        """Target y (batch shape ``[B]``), averaged over L shifts of s'; no gradient.

        The next action is sampled from the current actor on the online encoder's features
        of the shifted s'; the value is SACLoss's min over target critics minus
        alpha log pi, bootstrapped by its value estimator (TD(0) by default).
        """
        num = self.num_target_augmentations
        with torch.no_grad():
            next_obs = self.encode(self.augment(self._next_observation(tensordict), num))
            nxt = tensordict.get("next")
            for key in (
                self.tensor_keys.reward,
                self.tensor_keys.done,
                self.tensor_keys.terminated,
            ):
                value = nxt.get(key, None)
                if value is not None:
                    next_obs.set(key, value.expand(num, *value.shape))
            target_td = TensorDict._new_unsafe(
                {"next": next_obs}, batch_size=next_obs.batch_size, device=tensordict.device
            )
            self._alpha_index = self._milestone_index(tensordict, trailing=1)
            try:
                target = self._compute_target_v2(target_td)
            finally:
                self._alpha_index = None
            # r + gamma * mean_l V_l == mean_l (r + gamma * V_l): TD(0) is linear in V.
            return target.mean(0)

    # -- temperature ---------------------------------------------------------------------
    def _milestone_index(
        self, tensordict: TensorDictBase, trailing: int = 0
    ) -> Tensor | int | None:
        if self.num_milestones is None or self.num_milestones <= 1:
            return None
        if self._batch_milestone is not None:
            # one milestone's batch: its temperature broadcasts (no gather per row)
            return self._batch_milestone
        milestone = tensordict.get(self.tensor_keys.milestone).long()
        if milestone.shape != tensordict.batch_size:
            milestone = milestone.reshape(tensordict.batch_size)
        return milestone.reshape(*milestone.shape, *([1] * trailing))

    @property
    def _alpha(self) -> Tensor:
        if self.min_log_alpha is not None or self.max_log_alpha is not None:
            self.log_alpha.data.clamp_(self.min_log_alpha, self.max_log_alpha)
        with torch.no_grad():
            alpha = self.log_alpha.exp()
        if self._alpha_index is not None:
            alpha = alpha[self._alpha_index]
        return alpha

    def _alpha_loss(self, log_prob: Tensor) -> Tensor:
        if self.target_entropy is None:
            return torch.zeros_like(log_prob)
        log_alpha = self.log_alpha
        if self._alpha_index is not None:
            log_alpha = log_alpha[self._alpha_index]
        return -log_alpha * (log_prob + self.target_entropy)

    # -- milestone routing ------------------------------------------------------------------
    def _milestone_mlps(self) -> list[MilestoneMLP]:
        """The K-head modules of the actor and critic (cached: modules are not replaced)."""
        mlps = self.__dict__.get("_milestone_mlps_list")
        if mlps is None:
            nets = (self.actor_network, self.qvalue_network)
            mlps = [m for net in nets for m in net.modules() if isinstance(m, MilestoneMLP)]
            self.__dict__["_milestone_mlps_list"] = mlps
        return mlps

    def _single_batch_milestone(self, tensordict: TensorDictBase) -> int | None:
        """The milestone of every row when the batch is one milestone's, else ``None``.

        The usual batch comes from one buffer B_z. Checked once here (one host sync), it
        pins the K-head networks to that head for the whole loss
        (:func:`~avail_torchrl.modules.multihead.single_milestone`; they would otherwise check
        on each of their 6-8 calls) and indexes the temperature with a number. Mixed or
        out-of-range batches, and compiled code, keep per-row routing (and its errors).
        """
        has_heads = bool(self._milestone_mlps())
        if not has_heads and (self.num_milestones is None or self.num_milestones <= 1):
            return None
        if torch.compiler.is_compiling():
            return None
        milestone = tensordict.get(self.tensor_keys.milestone, None)
        if milestone is None or milestone.numel() == 0:
            return None
        lo, hi = torch.stack(torch.aminmax(milestone.reshape(-1).long())).tolist()
        k = [m.num_milestones for m in self._milestone_mlps()]
        if self.num_milestones is not None and self.num_milestones > 1:
            k.append(self.num_milestones)
        if lo != hi or not 0 <= lo < min(k):
            return None
        return lo

    # -- actor -----------------------------------------------------------------------------
    def _actor_params_context(self):
        """``actor_network_params.to_module(actor_network)``, or nothing when it is a no-op.

        SACLoss swaps ``actor_network_params`` into the actor for every actor call. Its
        parameters are the actor module's own (no target actor, no expansion), so the swap
        only costs the iteration over every head's leaves (~0.6 ms per call with K = 3
        here); it is skipped while each of the module's slots holds exactly its leaf.
        """
        if torch.compiler.is_compiling():
            return self.actor_network_params.to_module(
                self.actor_network, preserve_module_state=False
            )
        slots = self.__dict__.get("_cache_actor_slots")
        if slots is None:
            slots = []
            for key, leaf in self.actor_network_params.items(True, True):
                key = (key,) if isinstance(key, str) else key
                module = self.actor_network.get_submodule(".".join(key[:-1]))
                name = key[-1]
                store = module._parameters if name in module._parameters else module._buffers
                slots.append((store, name, leaf))
            self.__dict__["_cache_actor_slots"] = slots
        if all(store.get(name) is leaf for store, name, leaf in slots):
            return contextlib.nullcontext()
        return self.actor_network_params.to_module(self.actor_network, preserve_module_state=False)

    def actor_loss(self, tensordict: TensorDictBase) -> tuple[Tensor, dict[str, Tensor]]:
        """SACLoss's actor loss, without the actor's no-op parameter swap."""
        weights = self._maybe_get_priority_weight(tensordict)
        with set_exploration_type(ExplorationType.RANDOM), self._actor_params_context():
            dist = self.actor_network.get_dist(tensordict)
            a_reparm, log_prob = compute_rsample_log_prob(dist)
        td_q = tensordict.select(*self.qvalue_network.in_keys, strict=False)
        td_q.set(self.tensor_keys.action, a_reparm)
        td_q = self._vmap_qnetworkN0(td_q, self._cached_detached_qvalue_params)
        min_q = td_q.get(self.tensor_keys.state_action_value).min(0)[0].squeeze(-1)
        if log_prob.shape != min_q.shape:
            raise RuntimeError(f"Losses shape mismatch: {log_prob.shape} and {min_q.shape}")
        loss_actor = self._alpha * log_prob - min_q
        loss_actor = self._reduce_loss(loss_actor, tensordict=tensordict, weights=weights)
        return loss_actor, {"log_prob": log_prob.detach()}

    def _compute_target_v2(self, tensordict: TensorDictBase) -> Tensor:
        """SACLoss's SAC-v2 target, without the actor's no-op parameter swap.

        ``skip_done_states=True`` uses SACLoss's own implementation.
        """
        if self.skip_done_states:
            return super()._compute_target_v2(tensordict)
        tensordict = tensordict.clone(False)
        with torch.no_grad():
            with set_exploration_type(ExplorationType.RANDOM), self._actor_params_context():
                next_td = tensordict.get("next").copy()
                next_dist = self.actor_network.get_dist(next_td)
                next_action, next_log_prob = compute_rsample_log_prob(next_dist)
                next_td.set(self.tensor_keys.action, next_action)
            next_td = self._vmap_qnetworkN0(next_td, self.target_qvalue_network_params)
            value = next_td.get(self.tensor_keys.state_action_value)
            if value.shape[-next_log_prob.ndim :] != next_log_prob.shape:
                next_log_prob = next_log_prob.unsqueeze(-1)
            value = (value - self._alpha * next_log_prob).min(0)[0]
            tensordict.set(("next", self.value_estimator.tensor_keys.value), value)
            return self.value_estimator.value_estimate(tensordict).squeeze(-1)

    # -- losses ----------------------------------------------------------------------------
    def qvalue_loss(
        self, observation: TensorDictBase, target: Tensor, tensordict: TensorDictBase
    ) -> tuple[Tensor, dict[str, Tensor]]:
        """Critic loss on M encoded copies ``observation`` ``[M, B]`` against ``target`` ``[B]``.

        Summed over critics, averaged over the M copies, then reduced over the batch.
        """
        weights = self._maybe_get_priority_weight(tensordict)
        td_q = self._vmap_qnetworkN0(
            observation.select(*self.qvalue_network.in_keys, strict=False),
            self.qvalue_network_params,
        )
        pred = td_q.get(self.tensor_keys.state_action_value).squeeze(-1)  # [2, M, B]
        loss = distance_loss(pred, target.expand_as(pred), loss_function=self.loss_function)
        loss = loss.sum(0).mean(0)  # [B]
        loss = self._reduce_loss(loss, tensordict=tensordict, weights=weights)
        td_error = (pred - target).detach().abs().max(0)[0].mean(0)
        return loss, {"td_error": td_error}

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Losses ``loss_qvalue``, ``loss_actor``, ``loss_alpha`` and logs ``alpha``, ``entropy``.

        Writes the TD error (batch shape) to ``tensordict[priority]`` for prioritised replay.
        """
        if tensordict.ndim != 1:
            # Replay-buffer batches are flat; keep the [M, B] / [L, B] bookkeeping simple.
            tensordict = tensordict.reshape(-1)
        milestone = self._single_batch_milestone(tensordict)
        if milestone is None:
            return self._forward(tensordict)
        self._batch_milestone = milestone
        try:
            with single_milestone(self._milestone_mlps(), milestone):
                return self._forward(tensordict)
        finally:
            self._batch_milestone = None

    def _forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """The body of :meth:`forward` on a flat batch."""
        num = self.num_augmentations
        target = self.compute_target(tensordict)

        obs = self.augment(self._observation(tensordict), num)
        action = tensordict.get(self.tensor_keys.action)
        obs.set(self.tensor_keys.action, action.expand(num, *action.shape))
        obs = self.encode(obs)  # features with gradient into the encoder (critic loss only)
        loss_qvalue, metadata = self.qvalue_loss(obs, target, tensordict)

        # The actor and temperature see the same M copies, flattened, with detached features.
        actor_td = obs.exclude(self.tensor_keys.action).detach().reshape(-1)
        weights = self._maybe_get_priority_weight(tensordict)
        if weights is not None:
            actor_td.set(self.tensor_keys.priority_weight, weights.repeat(num))
        self._alpha_index = self._milestone_index(actor_td)
        try:
            loss_actor, metadata_actor = self.actor_loss(actor_td)
            log_prob = metadata_actor["log_prob"]
            loss_alpha = self._alpha_loss(log_prob)
            loss_alpha = self._reduce_loss(
                loss_alpha,
                tensordict=actor_td,
                weights=actor_td.get(self.tensor_keys.priority_weight, None),
            )
            alpha = self._alpha.mean()
        finally:
            self._alpha_index = None
        if self.reduction == "sum":
            # a sum over M * B rows: divide by M so that both losses are sums over B
            loss_actor = loss_actor / num
            loss_alpha = loss_alpha / num

        tensordict.set(self.tensor_keys.priority, metadata["td_error"])
        out = TensorDict(
            {
                "loss_actor": loss_actor,
                "loss_qvalue": loss_qvalue,
                "loss_alpha": loss_alpha,
                "alpha": alpha,
                "entropy": -log_prob.mean(),
            },
            batch_size=[],
        )
        self._clear_weakrefs(
            tensordict,
            out,
            "actor_network_params",
            "qvalue_network_params",
            "target_actor_network_params",
            "target_qvalue_network_params",
        )
        return out

    @property
    def out_keys(self):
        return ["loss_actor", "loss_qvalue", "loss_alpha", "alpha", "entropy"]

    @out_keys.setter
    def out_keys(self, values):
        self._out_keys = values


def make_update_step(
    loss: DroQLoss,
    optimizers: torch.optim.Optimizer | Iterable[torch.optim.Optimizer],
    target_updater: SoftUpdate | None = None,
    *,
    compile: bool = False,
    compile_mode: str | None = None,
) -> Callable[[TensorDictBase], TensorDictBase]:
    """One DroQ update as a function of a batch: losses, backward, optimiser steps, soft update.

    The update of AVAIL's inner loop (Algorithm 1: one gradient step of pi_z and Q_z on a
    batch of B_z; G of them per environment step): zero the gradients, ``loss(batch)``,
    backward of ``loss_actor + loss_qvalue + loss_alpha``, every optimiser's ``step()``,
    then ``target_updater.step()`` (tau 0.005 every update, the appendix's target update
    period 1). A plain :class:`~torchrl.objectives.SoftUpdate` (whose ``step`` is not
    overridden) is stepped by :func:`fused_soft_update_` instead: the same update of the
    same parameters, in one fused call (see :class:`FusedSoftUpdate`).

    ``compile=True`` runs everything but the soft update under :func:`torch.compile`
    (as TorchRL's SOTA SAC script does; the critics are then vmapped, which dynamo traces
    into the graph). The first calls compile (1-4 minutes on one CPU core for a state
    update), later calls reuse the graph; a different batch size recompiles. On CPU it did
    not beat the eager update (``bench/updates.py``, ``droq_m1_compile``), and with K-head
    networks the data-dependent milestone routing breaks the graph, which made it slower:
    leave it off on CPU. It is meant for GPUs (``compile_mode="reduce-overhead"`` adds CUDA
    graphs), not measured here.

    Args:
        loss: the DroQ loss (in ``train()`` mode: dropout on).
        optimizers: one optimiser or several (e.g. actor, critic, temperature).
        target_updater: the :class:`~torchrl.objectives.SoftUpdate` of ``loss``, or ``None``.
        compile: compile the update with :func:`torch.compile`.
        compile_mode: ``mode`` of :func:`torch.compile` (``None``: its default).

    Returns:
        ``step(batch) -> losses``: the detached output of ``loss`` (``loss_actor``,
        ``loss_qvalue``, ``loss_alpha``, ``alpha``, ``entropy``).

    Example:
        >>> from torchrl.data import Bounded
        >>> from avail_torchrl.modules.actor_critic import make_droq_networks
        >>> nets = make_droq_networks(Bounded(-1.0, 1.0, (2,)), pixel_keys=(), state_dim=3)
        >>> loss = DroQLoss(nets.actor, nets.qvalue)
        >>> loss.make_value_estimator(gamma=0.99)
        >>> optim = torch.optim.Adam(loss.parameters(), lr=3e-4)
        >>> step = make_update_step(loss, optim, SoftUpdate(loss, tau=0.005))
        >>> n = 4
        >>> td = TensorDict({"state": torch.randn(n, 3), "action": torch.zeros(n, 2),
        ...     "next": {"state": torch.randn(n, 3), "reward": torch.ones(n, 1),
        ...              "done": torch.zeros(n, 1, dtype=torch.bool),
        ...              "terminated": torch.zeros(n, 1, dtype=torch.bool)}}, batch_size=[n])
        >>> sorted(step(td).keys())
        ['alpha', 'entropy', 'loss_actor', 'loss_alpha', 'loss_qvalue']
    """
    if isinstance(optimizers, torch.optim.Optimizer):
        optimizers = [optimizers]
    optimizers = list(optimizers)
    soft_step = None
    if target_updater is not None:
        soft_step = target_updater.step
        if type(target_updater).step is SoftUpdate.step:
            # TorchRL's own SoftUpdate: the same lerp of the same pairs in one fused call
            def soft_step():
                fused_soft_update_(target_updater)

    def update(batch: TensorDictBase) -> TensorDictBase:
        for opt in optimizers:
            opt.zero_grad(set_to_none=True)
        out = loss(batch)
        (out["loss_actor"] + out["loss_qvalue"] + out["loss_alpha"]).backward()
        for opt in optimizers:
            opt.step()
        return out.detach()

    if compile:
        update = torch.compile(update, mode=compile_mode)

    def step(batch: TensorDictBase) -> TensorDictBase:
        out = update(batch)
        if soft_step is not None:
            # outside the compiled graph: SoftUpdate's in-place lerp on target buffers
            soft_step()
        return out

    return step


def _soft_update_pairs(updater: SoftUpdate) -> tuple[list[Tensor], list[Tensor]]:
    """The flat lists (targets, sources) that ``updater.step()`` lerps, cached on the loss.

    The pairs are those of TorchRL's :meth:`SoftUpdate.step`: every leaf of the updater's
    ``_sources`` (the source parameters that have a distinct target, as ``init_`` selected
    them) with the leaf of ``_targets`` under the same key prefixed by ``target_``. The
    cache lives in the loss's ``__dict__`` under a ``_cache`` name, so that LossModule's
    ``_erase_cache`` drops it whenever ``.to()`` / ``_apply`` may replace leaves; the
    optimiser and the update itself change the leaves in place, which keeps the lists valid.
    """
    loss = updater.loss_module
    cache = loss.__dict__.setdefault("_cache_soft_update_pairs", {})
    entry = cache.get(id(updater))
    if entry is None or entry[0] is not updater:
        sources, targets = updater._sources, updater._targets
        src_list, tgt_list = [], []
        for key, source in sources.items(True, True):
            key = (key,) if isinstance(key, str) else key
            target = targets.get(("target_" + key[0], *key[1:]))
            if target.requires_grad:
                raise RuntimeError("the target parameter is part of a graph.")
            # the tensors themselves, not ``.data`` aliases: a later ``p.data = ...`` (lazy
            # initialisation) changes what they hold, not which tensors they are
            src_list.append(source)
            tgt_list.append(target)
        # the updater is kept so that its id cannot be reused by another object
        entry = cache[id(updater)] = (updater, tgt_list, src_list)
    return entry[1], entry[2]


def fused_soft_update_(updater: SoftUpdate) -> None:
    """Step a :class:`~torchrl.objectives.SoftUpdate` in one ``torch._foreach_lerp_`` call.

    Exactly TorchRL's update, target <- target + (1 - eps) (source - target) for every
    pair ``updater.step()`` updates (every head's critic targets with K-head critics: an
    idle head's online weights did not move, but its target may still lag them, so it is
    updated too), with TorchRL's weight ``1 - eps``. TorchRL's ``step`` iterates its
    tensordicts and calls ``lerp_`` per leaf (about 3 ms per update for the 2 x 3 heads of
    ``valve_lite`` on one CPU core, ``bench/updates.py``); this reuses cached flat lists
    (:func:`_soft_update_pairs`) and one fused kernel.

    Args:
        updater: an initialised :class:`~torchrl.objectives.SoftUpdate` of a loss module.
    """
    if not updater.initialized:
        raise RuntimeError("the SoftUpdate must be initialised (init_()) before stepping")
    targets, sources = _soft_update_pairs(updater)
    with torch.no_grad():
        torch._foreach_lerp_(targets, sources, 1 - updater.eps)


class FusedSoftUpdate(SoftUpdate):
    """:class:`~torchrl.objectives.SoftUpdate` whose :meth:`step` is one fused lerp.

    The same construction, state dict and update as TorchRL's ``SoftUpdate`` (Polyak
    averaging of every target parameter, ``tau`` 0.005 in the paper's appendix); only
    :meth:`step` differs, running :func:`fused_soft_update_` over cached flat lists instead
    of iterating tensordicts leaf by leaf. :func:`make_update_step` does the same for a
    plain ``SoftUpdate``; use this class where the updater is stepped directly.

    Args:
        loss_module: the loss whose ``target_*_params`` are updated.
        eps: decay, ``1 - tau`` (exclusive with ``tau``).
        tau: Polyak weight.

    Example:
        >>> from torchrl.data import Bounded
        >>> from avail_torchrl.modules.actor_critic import make_droq_networks
        >>> nets = make_droq_networks(Bounded(-1.0, 1.0, (2,)), pixel_keys=(), state_dim=3)
        >>> loss = DroQLoss(nets.actor, nets.qvalue)
        >>> updater = FusedSoftUpdate(loss, tau=0.005)
        >>> updater.step()
    """

    def step(self) -> None:
        fused_soft_update_(self)
