"""Deployed-policy evaluation of a run's policy snapshots (EARL, Sharma et al. 2021).

For every snapshot in ``RUN_DIR/policies`` and every milestone z, ``eval.episodes``
episodes start from random initial states (a true reset of the task); pi_z acts
deterministically for its horizon T, and the episode succeeds when the milestone's
ground-truth criterion (appendix "Valve3 Task") holds at its last step. A ``task`` row
runs the whole method instead: the run's own task predictor picks the milestone every T
steps for ``eval.task_steps`` steps (default the K segments of the method's graph), and
success is the final milestone's criterion at the end.

Writes ``RUN_DIR/eval/eval.csv`` and ``eval.json`` (one row per snapshot, milestone),
``RUN_DIR/plots/eval_success.png`` and an mp4 per milestone of the last snapshot.

Usage::

    python recipes/evaluate.py runs/valve_lite_avail_learned_s0 [--episodes 10] [--no-video]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

sys.path.insert(0, str(Path(__file__).parent))

from utils import (  # noqa: E402
    CONFIG_DIR,
    gym_env,
    make_env,
    make_method_spec,
    make_milestone_set,
    make_networks,
    make_predictor,
    write_json,
)

from avail_torchrl.config import make_config  # noqa: E402
from avail_torchrl.modules.task_predictors import TaskPredictor  # noqa: E402
from avail_torchrl.plotting import plot_curves, write_video  # noqa: E402


class FixedTaskPredictor(TaskPredictor):
    """Always the same milestone: evaluates one pi_z on its own."""

    def __init__(self, num_milestones: int, milestone: int) -> None:
        super().__init__(num_milestones)
        self.milestone = milestone

    def forward(self, tensordict: TensorDictBase) -> torch.Tensor:
        return torch.full(tensordict.batch_size, self.milestone, dtype=torch.long)


def _frames(env) -> np.ndarray | None:
    try:
        return np.asarray(gym_env(env).render())
    except Exception:  # no render mode: no video
        return None


def random_initial_state(env) -> None:
    """A true reset of the reset-free task (``options={"hard": True}``): a random initial
    state. Segment ends inside the episode then stay reset-free, as during training."""
    gym_env(env).unwrapped.reset(options={"hard": True})


def run_episodes(
    env, policy, steps: int, episodes: int, success_key: str, video: bool = False
) -> tuple[float, list[np.ndarray]]:
    """Success rate of ``episodes`` episodes of ``steps`` steps, and the frames of the first."""
    wins, frames = 0, []
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        for ep in range(episodes):
            random_initial_state(env)
            td = env.reset()
            for _ in range(steps):
                step, td = env.step_and_maybe_reset(policy(td))
                if video and ep == 0:
                    frame = _frames(env)
                    if frame is not None:
                        frames.append(frame)
            wins += bool(step["next", success_key].item())
    return wins / max(episodes, 1), frames


def evaluate_run(
    run_dir: str | Path, episodes: int | None = None, video: bool = True
) -> list[dict]:
    run_dir = Path(run_dir)
    cfg = make_config(run_dir / "config.yaml", [], CONFIG_DIR)
    episodes = int(episodes or cfg.eval.episodes)
    ms = make_milestone_set(cfg, run_dir)
    spec = make_method_spec(cfg, ms)
    task_predictor = make_predictor(cfg, ms, spec, run_dir)
    if video:
        cfg.env.kwargs = {**cfg.env.kwargs, "render_mode": "rgb_array"}
    snapshots = sorted((run_dir / "policies").glob("step_*.pt"))
    if not snapshots:
        raise FileNotFoundError(f"{run_dir}/policies holds no policy snapshot")
    K = spec.num_milestones
    horizons = spec.graph.horizons.tolist()
    final_key = spec.success_keys[-1] if spec.success_keys[-1] else f"success_{ms.graph.names[-1]}"

    rows = []
    for z in range(K + 1):
        is_task = z == K
        key = final_key if is_task else spec.success_keys[z]
        if key is None:
            continue  # e.g. R3L's perturbation policy has no success criterion
        name = "task" if is_task else spec.graph.names[z]
        env = make_env(cfg, task_predictor if is_task else FixedTaskPredictor(K, z), spec)
        env.set_seed(cfg.seed + 1000)
        nets = make_networks(cfg, env, spec, "cpu")
        # whole-task episodes get the same number of steps for every method (a K=1 baseline
        # keeps practising its one milestone), so that methods compare on equal budgets
        steps = int(cfg.eval.get("task_steps") or sum(horizons)) if is_task else horizons[z]
        for snap in snapshots:
            blob = torch.load(snap, weights_only=False)
            nets.policy.load_state_dict(blob["policy"])
            want_video = video and snap == snapshots[-1]
            rate, frames = run_episodes(env, nets.policy, steps, episodes, key, want_video)
            rows.append(
                {"step": blob["frames"], "milestone": name, "success": rate, "episodes": episodes}
            )
            print(f"step {blob['frames']:>8}  {name:<12} success {rate:.2f} ({episodes} episodes)")
            if frames:
                write_video(np.stack(frames), run_dir / "videos" / f"{name}.mp4")
        env.close()
    rows.sort(key=lambda r: (r["step"], r["milestone"]))

    out = run_dir / "eval"
    out.mkdir(exist_ok=True)
    with open(out / "eval.csv", "w") as f:
        f.write("step,milestone,success,episodes\n")
        for r in rows:
            f.write(f"{r['step']},{r['milestone']},{r['success']},{r['episodes']}\n")
    write_json(out / "eval.json", {"run": run_dir.name, "rows": rows})
    curves = {}
    for name in dict.fromkeys(r["milestone"] for r in rows):
        pts = [(r["step"], r["success"]) for r in rows if r["milestone"] == name]
        curves[name] = ([p[0] for p in pts], [p[1] for p in pts])
    plot_curves(
        curves, run_dir / "plots" / "eval_success.png", title=f"{run_dir.name}: deployed policies"
    )
    return rows


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("run_dir")
    parser.add_argument("--episodes", type=int, default=None, help="default: eval.episodes")
    parser.add_argument("--no-video", action="store_true")
    args = parser.parse_args(argv)
    evaluate_run(args.run_dir, args.episodes, video=not args.no_video)


if __name__ == "__main__":
    main()
