"""``make_*`` factories of the AVAIL recipes (layout of pytorch/rl's sota-implementations).

Each factory builds one piece from the config; ``avail.py`` holds the training loop and
``evaluate.py`` the deployed-policy evaluation. Methods (``cfg.method``) are the paper's
comparison (section "Simulated Comparison") on the same machinery:

=================  ===========================================  ==================
method             milestones (reward)                          task predictor
=================  ===========================================  ==================
avail              the milestone set's K (VICE)                 ``task_predictor.kind``
sac_vice           pickup only (VICE from pickup images)        K=1
sac_sparse         pickup only (true sparse success reward)     K=1
forward_backward   pickup, put_back (VICE; put_back positives   naive (alternate)
                   are the set's valve-centred-on-table images)
r3l                pickup (VICE), perturb (RND novelty bonus)   naive (alternate)
=================  ===========================================  ==================
"""

from __future__ import annotations

import json
import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import yaml
from tensordict import TensorDict, TensorDictBase
from torch import nn
from torchrl.collectors import Collector
from torchrl.envs import Compose, GymEnv, RenameTransform, Transform, TransformedEnv
from torchrl.envs.transforms import RNDTransform
from torchrl.objectives import SoftUpdate
from torchrl.objectives.rnd import RNDLoss
from torchrl.record.loggers import CSVLogger, Logger
from torchrl.record.loggers.wandb import WandbLogger

import avail_torchrl.envs  # noqa: F401  (registers the gymnasium ids)
from avail_torchrl.config import Config, ConfigError
from avail_torchrl.data.compact import CompactRandomSampler, make_compact_storage
from avail_torchrl.data.milestone_buffers import MilestoneReplayBuffers, make_storage
from avail_torchrl.envs.torchrl_env import make_valve_env
from avail_torchrl.milestones import (
    Milestone,
    MilestoneGraph,
    MilestoneSet,
    MilestoneSetError,
    load_milestone_set,
)
from avail_torchrl.modules.actor_critic import DroQNetworks, make_droq_networks
from avail_torchrl.modules.classifiers import SuccessClassifiers
from avail_torchrl.modules.task_predictors import TaskPredictor, make_task_predictor
from avail_torchrl.objectives.droq import DroQLoss
from avail_torchrl.objectives.vice import VICELoss
from avail_torchrl.transforms.action_safety import ActionSafety
from avail_torchrl.transforms.task_switch import TaskSwitch
from avail_torchrl.transforms.vice_reward import VICEReward

CONFIG_DIR = Path(__file__).parent / "config"
METHODS = ("avail", "sac_vice", "sac_sparse", "forward_backward", "r3l")


# ----------------------------------------------------------------------------- run


def resolve_device(cfg: Config) -> torch.device:
    if cfg.device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(cfg.device)


def default_run_dir(cfg: Config, profile: str) -> Path:
    name = f"{Path(str(profile)).stem}_{cfg.method}"
    if cfg.method == "avail":
        name += f"_{cfg.task_predictor.kind}"
        if cfg.milestone_reward != "vice":
            name += f"_{cfg.milestone_reward}"
    return Path("runs") / f"{name}_s{cfg.seed}"


def check_config(cfg: Config) -> None:
    """Refuse a config that cannot run, before any compute is spent."""
    problems = []
    if cfg.method not in METHODS:
        problems.append(f"method '{cfg.method}' is unknown (choose from {', '.join(METHODS)})")
    if cfg.milestone_reward not in ("vice", "ground_truth"):
        problems.append(f"milestone_reward '{cfg.milestone_reward}' is not vice or ground_truth")
    if cfg.task_predictor.kind not in ("learned", "naive", "oracle"):
        problems.append(f"task_predictor.kind '{cfg.task_predictor.kind}' is unknown")
    for key in ("total_frames", "frames_per_batch"):
        if int(cfg.collector[key]) <= 0:
            problems.append(f"collector.{key} must be positive")
    if cfg.droq.utd < 0 or cfg.vice.steps_per_iter < 0:
        problems.append("droq.utd and vice.steps_per_iter must be >= 0")
    if cfg.buffer.storage not in ("compact", "memmap", "tensor"):
        problems.append("buffer.storage must be compact, memmap or tensor")
    if cfg.logger.wandb not in ("offline", "online", "disabled"):
        problems.append("logger.wandb must be offline, online or disabled")
    if problems:
        raise ConfigError("bad config:\n" + "\n".join(f"  - {p}" for p in problems))


# ----------------------------------------------------------------------------- milestones


def make_milestone_set(cfg: Config, run_dir: Path) -> MilestoneSet:
    """Load and validate ``cfg.milestones.dir``, or capture one from the simulated task.

    A bad set raises :class:`MilestoneSetError` here, before anything trains.
    """
    if cfg.milestones.dir:
        return load_milestone_set(cfg.milestones.dir)
    out = run_dir / "milestones"
    if not (out / "graph.yaml").is_file():
        from avail_torchrl.envs.milestone_sampler import capture_from_env

        capture_from_env(
            cfg.env.id,
            out,
            n=cfg.milestones.n,
            seed=cfg.seed,
            n_labelled=cfg.milestones.n_labelled,
            overwrite=True,
            image_size=cfg.env.image_size,
            privileged_state=cfg.env.privileged_state,
            **cfg.env.kwargs,
        )
    return load_milestone_set(out)


def check_milestones_match_env(cfg: Config, ms: MilestoneSet) -> None:
    """Refuse a milestone set the env's observations cannot be compared with, before training."""
    env = make_base_env(cfg)
    obs = env.observation_spec
    env.close()
    cams = [k for k in ("cam0", "cam1") if cfg.env.pixels and k in obs]
    state_dim = obs["state"].shape[-1] if "state" in obs else None
    problems = []
    for cam in cams:
        if cam not in ms.cameras:
            problems.append(f"the env's camera '{cam}' has no images in the set")
    side = obs[cams[0]].shape[-2] if cams else None
    if side is not None and ms.image_shape[0] != side:
        problems.append(
            f"images are {ms.image_shape[1]}x{ms.image_shape[0]}, the env's are {side}x{side} "
            f"(env.image_size={cfg.env.image_size})"
        )
    if ms.state_dim is not None and state_dim is not None and ms.state_dim != state_dim:
        problems.append(
            f"states.npy holds {ms.state_dim}-D states, the env's state is {state_dim}-D "
            "(env.privileged_state appends the valve pose: capture with "
            "--env-arg privileged_state=true for state-only runs)"
        )
    if not cams and ms.state_dim is None:
        problems.append("a state-only run (env.pixels=false) needs states.npy in the set")
    indices = cfg.milestones.state_indices
    if indices is not None and ms.state_dim is not None:
        bad = [i for i in indices if not 0 <= int(i) < ms.state_dim]
        if bad:
            problems.append(
                f"milestones.state_indices {list(indices)} name entries {bad} outside the "
                f"set's {ms.state_dim}-D states"
            )
    if problems:
        raise MilestoneSetError(ms.root, problems)


@dataclass
class MethodSpec:
    """What a method trains: its milestones, their positives and their reward sources."""

    graph: MilestoneGraph
    positives: TensorDict  # examples with "milestone" renumbered to this method's graph
    rewards: list[str]  # per milestone: "vice" | "sparse:<info key>" | "rnd"
    predictor_kind: str
    success_keys: list[str | None] = field(default_factory=list)  # ground truth per milestone

    @property
    def num_milestones(self) -> int:
        return self.graph.num_milestones

    @property
    def vice_milestones(self) -> list[int]:
        return [z for z, r in enumerate(self.rewards) if r == "vice"]


def _relabel(ms: MilestoneSet, picks: list[tuple[str, int]]) -> TensorDict:
    parts = []
    for name, z in picks:
        pos = ms.positives(name).clone()
        pos["milestone"] = torch.full_like(pos["milestone"], z)
        parts.append(pos)
    return torch.cat(parts, 0)


def make_method_spec(cfg: Config, ms: MilestoneSet) -> MethodSpec:
    """The milestones, positives and rewards of ``cfg.method`` (module docstring)."""
    method = cfg.method
    if method == "avail":
        graph = ms.graph
        # ablation: each milestone's ground-truth success flag instead of its classifier
        true_reward = cfg.milestone_reward == "ground_truth"
        return MethodSpec(
            graph,
            ms.examples.clone(),
            [f"sparse:success_{n}" if true_reward else "vice" for n in graph.names],
            cfg.task_predictor.kind,
            [f"success_{n}" for n in graph.names],
        )
    final = ms.graph.names[-1]  # the task's last milestone (pickup for the valve tasks)
    if method in ("sac_vice", "sac_sparse"):
        graph = MilestoneGraph((Milestone(final, final),))
        reward = "vice" if method == "sac_vice" else f"sparse:success_{final}"
        return MethodSpec(
            graph, _relabel(ms, [(final, 0)]), [reward], "naive", [f"success_{final}"]
        )
    if method == "forward_backward":
        # "Put back": the object resting where the task starts from; the set's milestone
        # before the final one (reposition: valve centred on the table) shows that state.
        back = ms.graph.names[-2] if ms.graph.num_milestones > 1 else final
        graph = MilestoneGraph((Milestone(final, "put_back"), Milestone("put_back", final)))
        return MethodSpec(
            graph,
            _relabel(ms, [(final, 0), (back, 1)]),
            ["vice", "vice"],
            "naive",
            [f"success_{final}", f"success_{back}"],
        )
    if method == "r3l":
        graph = MilestoneGraph((Milestone(final, "perturb"), Milestone("perturb", final)))
        return MethodSpec(
            graph, _relabel(ms, [(final, 0)]), ["vice", "rnd"], "naive", [f"success_{final}", None]
        )
    raise ConfigError(f"method '{method}' is unknown (choose from {', '.join(METHODS)})")


def make_predictor(cfg: Config, ms: MilestoneSet, spec: MethodSpec, run_dir: Path) -> TaskPredictor:
    """The task predictor p(z|s); the learned one is trained before RL and saved with the run."""
    if spec.predictor_kind == "learned":
        use_pixels = bool(cfg.env.pixels)
        use_state = ms.state_dim and (cfg.vice.use_state or not use_pixels)
        state_key = "state" if use_state else None
        return make_task_predictor(
            "learned",
            milestone_set=ms,
            path=run_dir / "task_predictor.pt",
            fit_kwargs=dict(
                steps=cfg.task_predictor.steps,
                batch_size=cfg.task_predictor.batch_size,
                lr=cfg.task_predictor.lr,
            ),
            sample=cfg.task_predictor.sample,
            cameras=ms.cameras if use_pixels else (),
            state_key=state_key,
            state_indices=cfg.milestones.state_indices if state_key else None,
        )
    return make_task_predictor(spec.predictor_kind, num_milestones=spec.num_milestones)


# ----------------------------------------------------------------------------- env


def make_base_env(cfg: Config, reset_free: bool = True, device: torch.device | None = None):
    """The task as a TorchRL env with the project's keys (``state``, ground truth).

    Built-in ``avail_torchrl/*`` tasks come through :func:`make_valve_env` (ground truth read
    from ``info``); any other gymnasium id (e.g. a real robot's env) through ``GymEnv`` with
    ``cfg.env.kwargs``, its ``observation`` renamed ``state`` when it has one.
    """
    if cfg.env.id.startswith("avail_torchrl/"):
        return make_valve_env(
            cfg.env.id,
            device=device,
            pixels=cfg.env.pixels,
            image_size=cfg.env.image_size,
            privileged_state=cfg.env.privileged_state,
            reset_free=reset_free,
            **cfg.env.kwargs,
        )
    env = GymEnv(cfg.env.id, device=device, **cfg.env.kwargs)
    if "observation" in env.observation_spec and "state" not in env.observation_spec:
        env = TransformedEnv(env, RenameTransform(["observation"], ["state"]))
    return env


def gym_env(env):
    """The gymnasium env at the bottom of a TorchRL env chain."""
    while not hasattr(env, "_env"):
        env = env.base_env
    return env._env


def make_env(
    cfg: Config,
    predictor: TaskPredictor,
    spec: MethodSpec,
    reset_free: bool = True,
    device: torch.device | None = None,
) -> TransformedEnv:
    """Task + safety + milestone switching: what the collector steps.

    Rewards are not computed here: VICE rewards move as the classifiers train, so they are
    recomputed when transitions are sampled (``make_buffers``).
    """
    safety = cfg.env.safety
    return TransformedEnv(
        make_base_env(cfg, reset_free=reset_free, device=device),
        Compose(
            ActionSafety(safety.low, safety.high, max_delta=safety.max_delta),
            TaskSwitch.from_graph(predictor, spec.graph),
        ),
    )


# ----------------------------------------------------------------------------- models


def observation_keys(cfg: Config, env: TransformedEnv) -> tuple[tuple[str, ...], int | None]:
    obs = env.observation_spec
    cams = tuple(k for k in ("cam0", "cam1") if cfg.env.pixels and k in obs.keys())
    state_dim = obs["state"].shape[-1] if "state" in obs.keys() else None
    return cams, state_dim


def make_networks(cfg: Config, env: TransformedEnv, spec: MethodSpec, device) -> DroQNetworks:
    cams, state_dim = observation_keys(cfg, env)
    nets = make_droq_networks(
        env.full_action_spec["action"],
        pixel_keys=cams,
        image_size=cfg.env.image_size,
        state_key="state",
        state_dim=state_dim,
        feature_dim=cfg.droq.feature_dim,
        num_cells=cfg.droq.num_cells,
        dropout=cfg.droq.dropout,
        num_milestones=spec.num_milestones,
    )
    # Materialise lazy modules with one real observation.
    with torch.no_grad():
        td = env.fake_tensordict()
        nets.policy(td)
    nets.policy.to(device)
    return nets


@dataclass
class DroQParts:
    loss: DroQLoss
    target_updater: SoftUpdate
    optimizers: dict[str, torch.optim.Optimizer]


def make_droq(cfg: Config, nets: DroQNetworks, spec: MethodSpec, device) -> DroQParts:
    loss = DroQLoss(
        nets.actor,
        nets.qvalue,
        nets.encoder,
        num_augmentations=cfg.droq.num_augmentations,
        num_target_augmentations=cfg.droq.num_target_augmentations,
        num_milestones=spec.num_milestones,
        alpha_init=cfg.droq.alpha_init,
    ).to(device)
    loss.make_value_estimator(gamma=cfg.droq.gamma)
    actor_params = list(loss.actor_network_params.flatten_keys().values())
    critic_params = list(loss.qvalue_network_params.flatten_keys().values())
    if nets.encoder is not None:
        critic_params += list(nets.encoder.parameters())
    lr = cfg.droq.lr
    # fused Adam: one kernel per step instead of a loop over parameters (~5% of a state update)
    optimizers = {
        "actor": torch.optim.Adam(actor_params, lr=lr, fused=True),
        "critic": torch.optim.Adam(critic_params, lr=lr, fused=True),
        "alpha": torch.optim.Adam([loss.log_alpha], lr=lr, fused=True),
    }
    return DroQParts(loss, SoftUpdate(loss, tau=cfg.droq.tau), optimizers)


@dataclass
class ViceParts:
    classifiers: SuccessClassifiers
    loss: VICELoss
    optimizer: torch.optim.Optimizer


def make_vice(cfg: Config, env: TransformedEnv, spec: MethodSpec, device) -> ViceParts | None:
    if not spec.vice_milestones:
        return None
    cams, state_dim = observation_keys(cfg, env)
    use_state = state_dim is not None and (cfg.vice.use_state or not cams)
    classifiers = SuccessClassifiers(
        spec.num_milestones,
        cameras=cams,
        image_size=cfg.env.image_size if cams else None,
        state_key="state" if use_state else None,
        state_dim=state_dim if use_state else None,
        state_indices=cfg.milestones.state_indices if use_state else None,
        num_cells=cfg.vice.num_cells,
        dropout=cfg.vice.dropout,
    ).to(device)
    loss = VICELoss(
        classifiers,
        spec.positives,
        mixup_alpha=cfg.vice.mixup_alpha,
        label_smoothing=cfg.vice.label_smoothing,
    )
    return ViceParts(classifiers, loss, torch.optim.Adam(classifiers.parameters(), lr=cfg.vice.lr))


class SparseReward(Transform):
    """The true sparse reward (a ground-truth success flag), for the ``sac_sparse`` baseline."""

    def __init__(self, success_key: str) -> None:
        super().__init__(in_keys=[("next", success_key)], out_keys=[("next", "reward")])

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict = tensordict.copy()  # do not write into the storage's own tensordict
        flag = tensordict.get(self.in_keys[0]).float()
        tensordict.set(self.out_keys[0], flag.reshape(*tensordict.batch_size, 1))
        return tensordict


@dataclass
class RNDParts:
    transform: RNDTransform
    loss: RNDLoss
    optimizer: torch.optim.Optimizer


def make_rnd(cfg: Config, env: TransformedEnv) -> RNDParts:
    """R3L's perturbation reward: random network distillation on the next state (Burda et al.)."""
    _, state_dim = observation_keys(cfg, env)
    dim = cfg.r3l.rnd_dim

    def net():
        return nn.Sequential(nn.Linear(state_dim, 256), nn.ReLU(), nn.Linear(256, dim))

    target, predictor = net(), net()
    # keys relative to "next": the transform is applied to sampled transitions (_SharedRND)
    transform = RNDTransform(target, predictor, in_keys=["state"], out_keys=["reward"])
    transform._maybe_init_rms(torch.zeros(state_dim))  # share the running stats with the loss
    loss = RNDLoss(predictor, target, obs_rms=transform.obs_rms)
    loss.set_keys(observation=("next", "state"))
    return RNDParts(transform, loss, torch.optim.Adam(predictor.parameters(), lr=cfg.r3l.rnd_lr))


# ----------------------------------------------------------------------------- data


def reward_transform(
    kind: str, vice: ViceParts | None, rnd: RNDParts | None, cfg: Config
) -> Transform:
    if kind == "vice":
        return VICEReward(vice.classifiers, reward_type=cfg.vice.reward)
    if kind.startswith("sparse:"):
        return SparseReward(kind.split(":", 1)[1])
    if kind == "rnd":
        return _SharedRND(rnd.transform)
    raise ConfigError(f"unknown reward source '{kind}'")


class _SharedRND(Transform):
    """R3L's novelty reward on sampled transitions, from TorchRL's env-side ``RNDTransform``.

    The ``RNDTransform`` is held in a list (not a submodule): the replay buffer's
    ``append_transform`` would set its parent and switch it to eval, freezing the running
    observation statistics it shares with ``RNDLoss``.
    """

    def __init__(self, rnd: RNDTransform) -> None:
        super().__init__()
        self.rnd = [rnd]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict = tensordict.copy()  # do not write into the storage's own tensordict
        self.rnd[0]._step(tensordict, tensordict.get("next"))
        return tensordict


def make_buffers(
    cfg: Config, spec: MethodSpec, run_dir: Path, vice: ViceParts | None, rnd: RNDParts | None
) -> MilestoneReplayBuffers:
    """One replay buffer per milestone; rewards are recomputed at sample time.

    ``buffer.storage``: ``compact`` (memory-mapped on disk in the run folder, camera frames
    stored once: a transition's next frame is read from its successor row), ``memmap``
    (plain TorchRL memmap) or ``tensor`` (RAM).
    """
    sampler = None
    if cfg.buffer.storage in ("compact", "memmap"):
        # A fresh scratch folder per process start (a reused memmap folder raises); the
        # live folders of earlier (killed) processes hold nothing the checkpoint lacks.
        for stale in (run_dir / "buffers").glob("pid*"):
            shutil.rmtree(stale, ignore_errors=True)
        scratch = run_dir / "buffers" / f"pid{os.getpid()}"
        if cfg.buffer.storage == "compact":
            storage = make_compact_storage(scratch)
            sampler = _compact_sampler
        else:
            storage = make_storage("memmap", scratch_dir=scratch)
    else:
        storage = make_storage("tensor")
    return MilestoneReplayBuffers(
        spec.num_milestones,
        capacity=cfg.buffer.capacity,
        batch_size=cfg.buffer.batch_size,
        storage_factory=storage,
        sampler_factory=sampler,
        transform_factory=lambda z: reward_transform(spec.rewards[z], vice, rnd, cfg),
        names=spec.graph.names,
    )


def _compact_sampler(z: int) -> CompactRandomSampler:
    return CompactRandomSampler()


def make_collector(
    cfg: Config, env: TransformedEnv, policy: nn.Module, frames_done: int, device
) -> Collector:
    remaining = int(cfg.collector.total_frames) - frames_done
    fpb = int(cfg.collector.frames_per_batch)
    return Collector(
        env,
        policy,
        frames_per_batch=fpb,
        total_frames=max(remaining, fpb),
        init_random_frames=max(int(cfg.collector.init_random_frames) - frames_done, 0),
        device=device,
    )


# ----------------------------------------------------------------------------- logs


def make_loggers(cfg: Config, run_dir: Path, wandb_id: str | None = None) -> list[Logger]:
    """CSV always; wandb offline unless ``logger.wandb=online`` (or ``disabled``)."""
    name = run_dir.name
    loggers: list[Logger] = [CSVLogger(name, log_dir=str(run_dir / "logs"))]
    if cfg.logger.wandb != "disabled":
        os.environ.setdefault("WANDB_SILENT", "true")
        loggers.append(
            WandbLogger(
                name,
                offline=cfg.logger.wandb == "offline",
                save_dir=str(run_dir),
                project=cfg.logger.project,
                id=wandb_id,
                config=cfg.to_dict(),
            )
        )
    return loggers


def scalars_dir(run_dir: Path) -> Path:
    return run_dir / "logs" / run_dir.name / "scalars"


def save_config(cfg: Config, run_dir: Path) -> None:
    (run_dir / "config.yaml").write_text(yaml.safe_dump(cfg.to_dict(), sort_keys=False))


def write_json(path: Path, data: dict) -> None:
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(data, indent=2, default=lambda o: np.asarray(o).tolist()))
    os.replace(tmp, path)


__all__ = [
    "MilestoneSetError",
    "make_base_env",
    "make_buffers",
    "make_collector",
    "make_droq",
    "make_env",
    "make_loggers",
    "make_method_spec",
    "make_milestone_set",
    "make_networks",
    "make_predictor",
    "make_rnd",
    "make_vice",
]
