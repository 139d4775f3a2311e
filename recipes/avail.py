"""AVAIL: autonomous, reset-free, multi-milestone RL from milestone images.

Paper Algorithm 1 ("AVAIL (Autonomy ViA mILestones)"):

1. before RL, load and validate the milestone set and train the task predictor p(z|s);
2. loop: every T steps ``TaskSwitch`` asks p(z|s) which milestone z to practise; pi_z acts;
   each transition goes to B_z; pi_z and Q_z take G DroQ updates per environment step on
   samples of B_z whose VICE rewards are recomputed with the current classifier; the
   classifier of z takes one step on z's examples (positives) against B_z (negatives).
   The environment is reset once, at the start.

Usage::

    python recipes/avail.py --profile quick
    python recipes/avail.py --profile valve_lite method=sac_vice seed=1
    python recipes/avail.py --profile valve_lite milestones.dir=my_task collector.total_frames=100000
    python recipes/avail.py --resume runs/valve_lite_avail_learned_s0

Profiles are ``recipes/config/*.yaml``; ``key.sub=value`` overrides any entry.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import torch
from tensordict import TensorDictBase
from torchrl._utils import timeit
from tqdm import tqdm

sys.path.insert(0, str(Path(__file__).parent))

from utils import (  # noqa: E402
    CONFIG_DIR,
    check_config,
    check_milestones_match_env,
    default_run_dir,
    make_buffers,
    make_collector,
    make_droq,
    make_env,
    make_loggers,
    make_method_spec,
    make_milestone_set,
    make_networks,
    make_predictor,
    make_rnd,
    make_vice,
    resolve_device,
    save_config,
    scalars_dir,
)

from avail_torchrl.checkpointing import CheckpointManager, rng_state, set_rng_state  # noqa: E402
from avail_torchrl.config import ConfigError, make_config  # noqa: E402
from avail_torchrl.milestones import MilestoneSetError  # noqa: E402
from avail_torchrl.objectives import make_update_step  # noqa: E402
from avail_torchrl.plotting import plot_curves, read_scalars  # noqa: E402


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--profile", default="quick", help="recipes/config/<profile>.yaml")
    parser.add_argument("--resume", metavar="RUN_DIR", help="continue a run from its checkpoint")
    parser.add_argument("overrides", nargs="*", help="key.sub=value config overrides")
    return parser.parse_args(argv)


def load_run_config(args: argparse.Namespace):
    if args.resume:
        run_dir = Path(args.resume)
        if not (run_dir / "config.yaml").is_file():
            raise ConfigError(f"--resume {run_dir}: no config.yaml there (not a run folder)")
        return make_config(run_dir / "config.yaml", args.overrides, CONFIG_DIR), run_dir
    cfg = make_config(args.profile, args.overrides, CONFIG_DIR)
    run_dir = Path(cfg.run_dir) if cfg.run_dir else default_run_dir(cfg, args.profile)
    if (run_dir / "checkpoints" / "latest").exists():
        raise ConfigError(f"{run_dir} holds a run already: continue it with --resume {run_dir}")
    return cfg, run_dir


def step_metrics(data: TensorDictBase, spec) -> dict[str, float]:
    """Continuing metrics of one collected batch (EARL's continuing evaluation)."""
    out = {}
    milestone = data["milestone"].reshape(-1)
    for z, (name, key) in enumerate(zip(spec.graph.names, spec.success_keys, strict=True)):
        mask = milestone == z
        out[f"train/steps_{name}"] = float(mask.sum())
        if key is not None and mask.any() and ("next", key) in data.keys(True):
            out[f"train/success_{name}"] = float(data["next", key].reshape(-1)[mask].float().mean())
    if ("next", "resets") in data.keys(True):
        # the first placement counts as one reset; interventions are the ones after it
        out["train/interventions"] = float(data["next", "resets"].max()) - 1
    if "switch_count" in data.keys():
        out["train/switches"] = float(data["switch_count"].reshape(-1)[-1])
    return out


def main(argv=None) -> Path:
    args = parse_args(argv)
    cfg, run_dir = load_run_config(args)
    check_config(cfg)
    run_dir.mkdir(parents=True, exist_ok=True)
    save_config(cfg, run_dir)
    torch.manual_seed(cfg.seed)
    device = resolve_device(cfg)

    # -- before RL: the milestone set (validated) and the task predictor ------------------
    ms = make_milestone_set(cfg, run_dir)
    check_milestones_match_env(cfg, ms)
    spec = make_method_spec(cfg, ms)
    predictor = make_predictor(cfg, ms, spec, run_dir)

    # -- the pieces -------------------------------------------------------------------------
    env = make_env(cfg, predictor, spec)
    env.set_seed(cfg.seed)
    nets = make_networks(cfg, env, spec, device)
    droq = make_droq(cfg, nets, spec, device)
    vice = make_vice(cfg, env, spec, device)
    rnd = make_rnd(cfg, env) if "rnd" in spec.rewards else None
    buffers = make_buffers(cfg, spec, run_dir, vice, rnd)
    ckpt = CheckpointManager(run_dir)

    def training_state() -> dict:
        state = {
            "frames": frames,
            "updates": updates,
            "droq": droq.loss.state_dict(),
            "optimizers": {k: o.state_dict() for k, o in droq.optimizers.items()},
            "rng": rng_state(),
            "loggers": [lg.state_dict() for lg in loggers],
            "wandb_id": wandb_id,
        }
        if vice is not None:
            state["vice"] = vice.classifiers.state_dict()
            state["vice_optimizer"] = vice.optimizer.state_dict()
        if rnd is not None:
            state["rnd"] = rnd.transform.state_dict()
            state["rnd_optimizer"] = rnd.optimizer.state_dict()
        return state

    frames, updates, wandb_id, restored = 0, 0, None, None
    if args.resume and ckpt.latest() is not None:
        restored = ckpt.load(ckpt.latest(), {"buffers": buffers})
        frames, updates = restored["frames"], restored["updates"]
        wandb_id = restored["wandb_id"]
        droq.loss.load_state_dict(restored["droq"])
        for k, o in droq.optimizers.items():
            o.load_state_dict(restored["optimizers"][k])
        if vice is not None:
            vice.classifiers.load_state_dict(restored["vice"])
            vice.optimizer.load_state_dict(restored["vice_optimizer"])
        if rnd is not None:
            rnd.transform.load_state_dict(restored["rnd"])
            rnd.optimizer.load_state_dict(restored["rnd_optimizer"])
        set_rng_state(restored["rng"])
        print(
            f"resumed {run_dir} at step {frames}: {sum(buffers.lengths())} transitions "
            f"in buffers {buffers.lengths()}, {updates} updates"
        )
    loggers = make_loggers(cfg, run_dir, wandb_id)
    if restored is not None:
        for lg, s in zip(loggers, restored["loggers"], strict=False):
            lg.load_state_dict(s)
    wandb_id = getattr(getattr(loggers[-1], "experiment", None), "id", None)

    total = int(cfg.collector.total_frames)
    if frames >= total:
        print(f"{run_dir}: already at {frames}/{total} frames")
        return run_dir
    collector = make_collector(cfg, env, nets.policy, frames, device)

    # -- updates ----------------------------------------------------------------------------
    droq_step = make_update_step(droq.loss, droq.optimizers.values(), droq.target_updater)

    def update_policy(z: int) -> dict:
        """One DroQ step of pi_z and Q_z on B_z (VICE rewards recomputed as it samples)."""
        loss_td = droq_step(buffers.sample_milestone(z).to(device))
        return {k: float(v) for k, v in loss_td.items() if v.numel() == 1}

    def update_classifiers() -> dict:
        """One VICE step of every classifier whose buffer holds data.

        The paper steps classifier z on D_z vs B_z while z practises. The K classifiers
        share stacked parameters and one Adam, which would keep moving an idle classifier
        on stale momentum, so every classifier with data steps together, each on its own
        positives and its own buffer's negatives (``vice.batch_size`` of each).
        """
        ready = [z for z in spec.vice_milestones if buffers.ready(z, 2)]
        if not ready:
            return {}
        vice.classifiers.train()
        # raw rows: negatives need observations only, not B_z's recomputed VICE reward
        negatives = torch.cat(
            [buffers.sample_milestone(z, cfg.vice.batch_size, transform=False) for z in ready], 0
        ).to(device)
        out = vice.loss(negatives)
        vice.optimizer.zero_grad(set_to_none=True)
        out["loss_classifier"].backward()
        vice.optimizer.step()
        return {f"vice/{k}": float(v.detach()) for k, v in out.items() if v.numel() == 1}

    @torch.no_grad()
    def classifier_metrics() -> dict:
        """Per-milestone classifier accuracy on fresh positives and negatives (for logs)."""
        out = {}
        for z in spec.vice_milestones:
            if buffers.ready(z, 2):
                negatives = buffers.sample_milestone(z, cfg.vice.batch_size, transform=False)
                m = vice.loss(negatives.to(device))
                for k in ("accuracy_positive", "accuracy_negative", "mean_logit"):
                    out[f"vice/{k}_{names[z]}"] = float(m[k])
        return out

    def update_rnd(z: int) -> dict:
        out = rnd.loss(buffers.sample_milestone(z).to(device))
        rnd.optimizer.zero_grad(set_to_none=True)
        out["loss_predictor"].backward()
        rnd.optimizer.step()
        return {"loss_rnd": float(out["loss_predictor"])}

    # -- the loop ---------------------------------------------------------------------------
    names = spec.graph.names
    warmup = max(int(cfg.collector.init_random_frames), cfg.buffer.batch_size)
    log_every, ckpt_every, snap_every = (
        int(cfg.logger.log_every),
        int(cfg.checkpoint.every),
        int(cfg.eval.every),
    )
    window: dict[str, list[float]] = {}
    droq_rate = [UpdateRate(cfg.droq.utd) for _ in names]
    vice_rate = UpdateRate(cfg.vice.steps_per_iter)
    pbar = tqdm(
        total=total,
        initial=frames,
        disable=not cfg.logger.progress,
        unit="step",
        dynamic_ncols=True,
    )
    t0, f0 = time.time(), frames
    for data in collector:
        with timeit("extend"):
            buffers.extend(data.reshape(-1))
        prev, frames = frames, frames + data.numel()
        metrics = step_metrics(data, spec)
        if frames >= warmup:
            counts = torch.bincount(data["milestone"].reshape(-1), minlength=len(names)).tolist()
            for z, n_z in enumerate(counts):
                if n_z == 0 or not buffers.ready(z, cfg.buffer.batch_size):
                    continue
                with timeit("update/droq"):
                    for _ in range(droq_rate[z].take(n_z)):
                        metrics.update({f"{k}_{names[z]}": v for k, v in update_policy(z).items()})
                        updates += 1
                if spec.rewards[z] == "rnd":
                    with timeit("update/rnd"):
                        for _ in range(n_z):
                            metrics.update(update_rnd(z))
            if vice is not None:
                with timeit("update/vice"):
                    for _ in range(vice_rate.take(data.numel())):
                        metrics.update(update_classifiers())
        for k, v in metrics.items():
            window.setdefault(k, []).append(v)
        pbar.update(data.numel())
        pbar.set_postfix(milestone=names[int(data["milestone"].reshape(-1)[-1])], updates=updates)

        if frames // log_every > prev // log_every or frames >= total:
            row = {k: sum(v) / len(v) for k, v in window.items()}
            if vice is not None:
                row.update(classifier_metrics())
            row.update({f"time/{k}": v for k, v in timeit.todict(percall=False).items()})
            row["time/steps_per_s"] = (frames - f0) / max(time.time() - t0, 1e-9)
            row["train/updates"] = updates
            for name, n in zip(names, buffers.lengths(), strict=True):
                row[f"buffer/{name}"] = n
            for lg in loggers:
                lg.log_metrics(row, step=frames)
            success = " ".join(
                f"{n}={row[f'train/success_{n}']:.2f}" for n in names if f"train/success_{n}" in row
            )
            tqdm.write(
                f"[{frames}/{total}] {row['time/steps_per_s']:.1f} steps/s, updates {updates}, "
                f"success {success or '-'}, buffers {buffers.lengths()}"
            )
            window.clear()
            timeit.erase()
        if frames // snap_every > prev // snap_every or frames >= total:
            save_policy_snapshot(run_dir, frames, nets.policy)
        if frames // ckpt_every > prev // ckpt_every or frames >= total:
            with timeit("checkpoint"):
                ckpt.save(frames, training_state(), {"buffers": buffers})
                write_training_plots(run_dir, names)
        if frames >= total:
            break
    pbar.close()
    collector.shutdown()
    write_training_plots(run_dir, names)
    if cfg.eval.get("at_end"):
        from evaluate import evaluate_run

        evaluate_run(run_dir)
    print(f"done: {run_dir} ({frames} steps)")
    return run_dir


class UpdateRate:
    """Updates owed at a rate per environment step that may be fractional (e.g. 0.5: one
    classifier step every other environment step); the fraction carries over."""

    def __init__(self, rate: float) -> None:
        self.rate, self.credit = float(rate), 0.0

    def take(self, steps: int) -> int:
        self.credit += self.rate * steps
        n = int(self.credit)
        self.credit -= n
        return n


def save_policy_snapshot(run_dir: Path, frames: int, policy: torch.nn.Module) -> Path:
    """A policy snapshot for later evaluation, written atomically without pausing training."""
    out = run_dir / "policies" / f"step_{frames:010d}.pt"
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_suffix(".tmp")
    torch.save({"frames": frames, "policy": policy.state_dict()}, tmp)
    os.replace(tmp, out)
    return out


def write_training_plots(run_dir: Path, names) -> None:
    scalars = read_scalars(scalars_dir(run_dir))
    curves = {n: scalars[f"train/success_{n}"] for n in names if f"train/success_{n}" in scalars}
    plot_curves(
        curves,
        run_dir / "plots" / "train_success.png",
        title=f"{run_dir.name}: fraction of steps in success, per milestone",
    )


if __name__ == "__main__":
    try:
        main()
    except (MilestoneSetError, ConfigError) as err:
        print(f"avail: {err}", file=sys.stderr)
        sys.exit(2)
