"""Learning check: DroQ (G=20) vs SAC (G=1) on gymnasium Pendulum-v1, same networks.

DroQ (Hiraoka et al. 2021) should reach a mean deterministic evaluation return of -200 or
better within 2,500 environment steps (1,000 uniformly random steps first, updates from
step 1,000), where SAC with one update per step and the same networks is still far below.

Both agents use :func:`avail_torchrl.modules.actor_critic.make_droq_networks` in state-only
mode (actor FC(256, 256); critics FC(256, 256) with Dropout(0.01) -> LayerNorm blocks),
Adam 3e-4, batch 256, gamma 0.99, tau 0.005, target entropy -|A|. DroQ is
:class:`~avail_torchrl.objectives.droq.DroQLoss` with an update-to-data ratio G=20; SAC is
TorchRL's :class:`~torchrl.objectives.SACLoss` (squared-error critic loss) with G=1.

Cost: one DroQ run is 30,000 updates (about 20 ms each on an idle core, 40 ms on a busy
one), i.e. 10-20 minutes; SAC runs take under a minute. Results are rewritten after every
evaluation, so an interrupted run leaves its partial curves in the JSON.

Usage::

    OMP_NUM_THREADS=1 python bench/droq_pendulum.py            # the check: 2 seeds
    OMP_NUM_THREADS=1 python bench/droq_pendulum.py --quick    # smoke run, ~1 minute

Writes ``bench/results/droq_pendulum.json`` and ``bench/results/droq_pendulum.png``.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.envs import GymEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.objectives import SACLoss, SoftUpdate

from avail_torchrl.modules.actor_critic import make_droq_networks
from avail_torchrl.objectives.droq import DroQLoss

RESULTS = Path(__file__).parent / "results"
ENV_ID = "Pendulum-v1"
OBS_KEY = "observation"


def make_agent(algo: str, env: GymEnv, dropout: float):
    nets = make_droq_networks(
        env.action_spec, pixel_keys=(), state_key=OBS_KEY, state_dim=3, dropout=dropout
    )
    if algo == "droq":
        loss = DroQLoss(nets.actor, nets.qvalue)
    else:
        loss = SACLoss(nets.actor, nets.qvalue, loss_function="l2")
    loss.make_value_estimator(gamma=0.99)
    return nets.policy, loss


def evaluate(policy, env: GymEnv, episodes: int) -> float:
    returns = []
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        for _ in range(episodes):
            td = env.rollout(1000, policy, break_when_any_done=True)
            returns.append(td["next", "reward"].sum().item())
    return sum(returns) / len(returns)


def run(algo: str, seed: int, args, on_eval) -> dict:
    torch.manual_seed(seed)
    env, eval_env = GymEnv(ENV_ID), GymEnv(ENV_ID)
    env.set_seed(seed)
    eval_env.set_seed(seed + 10_000)
    policy, loss = make_agent(algo, env, args.dropout)
    optim = torch.optim.Adam(loss.parameters(), lr=args.lr)
    updater = SoftUpdate(loss, tau=args.tau)
    rb = ReplayBuffer(storage=LazyTensorStorage(args.total_steps), batch_size=args.batch_size)
    utd = args.utd if algo == "droq" else 1
    curve = {"step": [], "return": [], "wall_s": [], "updates": []}
    updates, t_update, t0 = 0, 0.0, time.perf_counter()
    td = env.reset()
    for step in range(1, args.total_steps + 1):
        if step <= args.random_steps:
            td = env.rand_action(td)
        else:
            with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
                td = policy(td)
        td, td_next = env.step_and_maybe_reset(td)
        rb.add(td.select(OBS_KEY, "action", "next"))
        td = td_next
        if step >= args.random_steps:
            tu = time.perf_counter()
            for _ in range(utd):
                out = loss(rb.sample())
                (out["loss_qvalue"] + out["loss_actor"] + out["loss_alpha"]).backward()
                optim.step()
                optim.zero_grad(set_to_none=True)
                updater.step()
            t_update += time.perf_counter() - tu
            updates += utd
        if step % args.eval_every == 0 and step >= args.random_steps:
            ret = evaluate(policy, eval_env, args.eval_episodes)
            curve["step"].append(step)
            curve["return"].append(ret)
            curve["wall_s"].append(time.perf_counter() - t0)
            curve["updates"].append(updates)
            print(f"{algo:5s} seed {seed} step {step:5d} return {ret:8.1f} "
                  f"({updates} updates, {time.perf_counter() - t0:6.0f} s)", flush=True)  # fmt: skip
            on_eval(curve | {"ms_per_update": 1000 * t_update / max(updates, 1)})
    env.close()
    eval_env.close()
    return curve | {"ms_per_update": 1000 * t_update / max(updates, 1)}


def summarise(runs: dict, threshold: float) -> dict:
    summary = {}
    for algo, by_seed in runs.items():
        per_seed = {}
        for seed, c in by_seed.items():
            hit = [s for s, r in zip(c["step"], c["return"]) if r >= threshold]
            per_seed[seed] = {
                "final_step": c["step"][-1] if c["step"] else None,
                "final_return": c["return"][-1] if c["return"] else None,
                "first_step_at_threshold": hit[0] if hit else None,
                "ms_per_update": c.get("ms_per_update"),
            }
        summary[algo] = per_seed
    return summary


def plot(runs: dict, threshold: float, path: Path) -> None:
    from avail_torchrl.plotting import pyplot, save_figure

    fig, ax = pyplot().subplots(figsize=(6, 4))
    colours = {"droq": "tab:blue", "sac": "tab:orange"}
    for algo, by_seed in runs.items():
        for i, (seed, c) in enumerate(by_seed.items()):
            label = f"{algo.upper()} (G={'20' if algo == 'droq' else '1'}) seed {seed}"
            ax.plot(c["step"], c["return"], "o-", color=colours.get(algo), alpha=1 - 0.4 * i,
                    label=label)  # fmt: skip
    ax.axhline(threshold, ls="--", color="grey", label=f"{threshold:g}")
    ax.set_xlabel("environment steps")
    ax.set_ylabel("mean deterministic eval return")
    ax.set_title("Pendulum-v1: DroQ vs SAC, same networks")
    ax.legend(fontsize=7)
    save_figure(fig, path, dpi=120)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--algos", default="sac,droq", help="comma-separated: droq, sac")
    p.add_argument("--seeds", default="0,1", help="comma-separated seeds")
    p.add_argument("--total-steps", type=int, default=2500)
    p.add_argument("--random-steps", type=int, default=1000)
    p.add_argument("--utd", type=int, default=20, help="DroQ's update-to-data ratio G")
    p.add_argument("--batch-size", type=int, default=256)
    p.add_argument("--lr", type=float, default=3e-4)
    p.add_argument("--tau", type=float, default=0.005)
    p.add_argument("--dropout", type=float, default=0.01)
    p.add_argument("--eval-every", type=int, default=250)
    p.add_argument("--eval-episodes", type=int, default=5)
    p.add_argument("--threshold", type=float, default=-200.0)
    p.add_argument("--quick", action="store_true", help="smoke run: 600 steps, G=2, 1 seed")
    p.add_argument("--out", type=Path, default=RESULTS / "droq_pendulum.json")
    args = p.parse_args()
    if args.quick:
        args.total_steps, args.random_steps, args.utd = 600, 300, 2
        args.eval_every, args.eval_episodes, args.seeds = 150, 2, "0"
    torch.set_num_threads(1)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    config = {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()}
    runs: dict = {}

    def write():
        data = {"config": config, "runs": runs, "summary": summarise(runs, args.threshold)}
        args.out.write_text(json.dumps(data, indent=1))
        plot(runs, args.threshold, args.out.with_suffix(".png"))

    for seed in [int(s) for s in args.seeds.split(",")]:
        for algo in args.algos.split(","):

            def on_eval(curve, algo=algo, seed=seed):
                runs.setdefault(algo, {})[str(seed)] = curve
                write()

            run(algo, seed, args, on_eval)

    summary = summarise(runs, args.threshold)
    print(f"\n{'algo':6s}{'seed':>5s}{'final step':>11s}{'final return':>13s}"
          f"{'first step >= thr':>18s}{'ms/update':>10s}")  # fmt: skip
    for algo, by_seed in summary.items():
        for seed, s in by_seed.items():
            first = s["first_step_at_threshold"]
            print(f"{algo:6s}{seed:>5s}{s['final_step']:>11d}{s['final_return']:>13.1f}"
                  f"{str(first):>18s}{s['ms_per_update']:>10.1f}")  # fmt: skip
    print(f"wrote {args.out} and {args.out.with_suffix('.png')}")


if __name__ == "__main__":
    main()
