"""The paper's simulated comparison (section "Simulated Comparison") on ValvePickupLite-v0.

Runs ``recipes/avail.py`` on the ``valve_lite`` profile (state observations, an ablation of
the paper's pixel setting) for every method and seed, for the same number of environment
steps, then ``recipes/evaluate.py`` on each run's policy snapshots (EARL's deployed-policy
protocol: episodes from random initial states, ground-truth success). Methods:

===================  =====================================================================
``avail_learned``    AVAIL, learned task predictor p(z|s) (the paper's method)
``avail_oracle``     AVAIL, the oracle task graph (appendix algorithm "Valve3 Task Graph")
``avail_naive``      AVAIL, milestones in a fixed cycle
``sac_vice``         SAC (DroQ) with a VICE reward from pickup images only (K=1)
``sac_sparse``       SAC (DroQ) with the true sparse pickup reward
``forward_backward`` pick up, then put back (K=2, VICE)
``r3l``              a pickup VICE policy alternating with an RND perturbation controller
===================  =====================================================================

Every run sees the same milestone set (captured once, 300 examples per milestone, seed 0).
The headline figure is the ``task`` row of the evaluation: from a random initial state the
method runs ``eval.task_steps`` = 300 steps (its own predictor switching every T = 100) and
succeeds if the valve is picked up at the end. Per-milestone rows (pi_z alone for T steps
from a random initial state) are reported where a method has that milestone.

Budget (``--help`` defaults): 7 methods x 3 seeds x 8,000 steps, two runs at a time on the
two cores (``--jobs 2``). Measured: seeds 1 and 2 (14 runs; beside them only short profiling
jobs and one 8-minute test run) took 71.6 minutes: 410-560 s of training per run (DroQ
UTD 2 x batch 128 plus VICE; ``sac_sparse`` has no classifier, the AVAIL variants the
most) and 49-95 s of evaluation (4 snapshots x 10 episodes per row), so all 21 runs take
~107 minutes here, over the ~90 the bench was planned for; ``--seeds 2`` (~72 minutes) or
``--frames 6000`` fit in 90. 8,000 steps is far short of the paper's budget (its real-robot
runs take days): this bench compares the methods on equal, small budgets; it does not
reproduce the paper's final success rates.

Interrupted, it resumes: a run with an evaluation is not run again, a run with a checkpoint
continues with ``--resume``.

Usage::

    OMP_NUM_THREADS=1 python bench/learning.py                        # ~107 minutes here
    OMP_NUM_THREADS=1 python bench/learning.py --quick                # smoke run, ~5 minutes
    OMP_NUM_THREADS=1 python bench/learning.py --methods avail_learned sac_vice --seeds 1

Writes ``bench/results/learning.json`` (every run's evaluation and the summary table) and
``bench/results/learning.png`` (task success against environment steps per method, mean
and range over seeds).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
RESULTS = REPO / "bench" / "results"
RECIPE = REPO / "recipes" / "avail.py"
EVALUATE = REPO / "recipes" / "evaluate.py"

#: method name -> recipe overrides
METHODS: dict[str, list[str]] = {
    "avail_learned": ["method=avail", "task_predictor.kind=learned"],
    "avail_oracle": ["method=avail", "task_predictor.kind=oracle"],
    "avail_naive": ["method=avail", "task_predictor.kind=naive"],
    "sac_vice": ["method=sac_vice"],
    "sac_sparse": ["method=sac_sparse"],
    "forward_backward": ["method=forward_backward"],
    "r3l": ["method=r3l"],
}
SUCCESS_THRESHOLD = 0.8


def child_env() -> dict[str, str]:
    return {
        **os.environ,
        "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"),
        "OMP_NUM_THREADS": "1",
        "WANDB_MODE": "disabled",
    }


def run_logged(cmd: list[str], log: Path) -> None:
    with open(log, "a") as f:
        f.write(f"$ {' '.join(cmd)}\n")
        f.flush()
        res = subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT, env=child_env())
    if res.returncode != 0:
        raise RuntimeError(f"{cmd[1]} failed (exit {res.returncode}); see {log}")


def capture_milestones(out: Path, n: int) -> Path:
    """One milestone set for every run (the same demonstrations for every method)."""
    if (out / "graph.yaml").is_file():
        return out
    cmd = [
        sys.executable, "-m", "avail_torchrl.milestones.cli", "capture",
        "--env", "avail_torchrl/ValvePickupLite-v0", "--out", str(out), "--n", str(n),
        "--env-arg", "privileged_state=true",
    ]  # fmt: skip
    out.parent.mkdir(parents=True, exist_ok=True)
    subprocess.run(cmd, check=True, env=child_env(), capture_output=True)
    return out


def train_and_evaluate(
    method: str, seed: int, args: argparse.Namespace, milestones: Path
) -> list[dict]:
    """One method and seed: train (or resume), then evaluate its snapshots."""
    run_dir = args.runs / f"{method}_s{seed}"
    result = run_dir / "eval" / "eval.json"
    if result.is_file():
        return json.loads(result.read_text())["rows"]
    log = args.runs / f"{method}_s{seed}.log"
    t0 = time.time()
    if (run_dir / "checkpoints" / "latest").exists():
        train = [sys.executable, str(RECIPE), "--resume", str(run_dir)]
    else:
        train = [
            sys.executable, str(RECIPE), "--profile", "valve_lite", *METHODS[method],
            f"seed={seed}", f"run_dir={run_dir}", f"milestones.dir={milestones}",
            f"collector.total_frames={args.frames}",
            f"eval.every={max(args.frames // args.snapshots, 1)}",
            f"checkpoint.every={max(args.frames // args.snapshots, 1)}",
            "logger.wandb=disabled", "logger.progress=false",
            *args.overrides,
        ]  # fmt: skip
    run_logged(train, log)
    t1 = time.time()
    evaluate = [
        sys.executable, str(EVALUATE), str(run_dir), "--episodes", str(args.episodes),
        "--no-video",
    ]  # fmt: skip
    run_logged(evaluate, log)
    print(
        f"  {method} seed {seed}: trained {t1 - t0:.0f} s, evaluated {time.time() - t1:.0f} s",
        flush=True,
    )
    return json.loads(result.read_text())["rows"]


def curves_of(rows: list[dict], milestone: str) -> tuple[list[int], list[float]]:
    pts = sorted((r["step"], r["success"]) for r in rows if r["milestone"] == milestone)
    return [p[0] for p in pts], [p[1] for p in pts]


def summarise(runs: dict[str, dict[int, list[dict]]]) -> dict[str, dict]:
    """Final success per milestone (mean, std, min, max over seeds) and steps to 80% task."""
    summary = {}
    for method, by_seed in runs.items():
        if not by_seed:
            continue
        names = sorted({r["milestone"] for rows in by_seed.values() for r in rows})
        entry: dict = {"seeds": sorted(by_seed)}
        for name in names:
            finals = []
            for rows in by_seed.values():
                steps, success = curves_of(rows, name)
                if steps:
                    finals.append(success[-1])
            entry[name] = {
                "mean": float(np.mean(finals)),
                "std": float(np.std(finals)),
                "min": float(np.min(finals)),
                "max": float(np.max(finals)),
            }
        # steps to 80%: the first snapshot where the mean task success over seeds reaches it
        per_seed = [curves_of(rows, "task") for rows in by_seed.values()]
        steps = per_seed[0][0]
        reached = None
        if all(s == steps for s, _ in per_seed) and steps:
            mean = np.mean([succ for _, succ in per_seed], axis=0)
            hits = [st for st, m in zip(steps, mean, strict=True) if m >= SUCCESS_THRESHOLD]
            reached = hits[0] if hits else None
        entry["steps_to_80pct_task"] = reached
        summary[method] = entry
    return summary


def print_table(summary: dict[str, dict]) -> None:
    cols = ("task", "reach", "reposition", "pickup")
    print(f"\n{'method':<18}" + "".join(f"{c:>16}" for c in cols) + f"{'steps to 80%':>14}")
    for method, entry in summary.items():
        cells = []
        for c in cols:
            cells.append(f"{entry[c]['mean']:.2f} ± {entry[c]['std']:.2f}" if c in entry else "-")
        reached = entry["steps_to_80pct_task"]
        print(
            f"{method:<18}"
            + "".join(f"{c:>16}" for c in cells)
            + f"{reached if reached is not None else '-':>14}"
        )


def plot(runs: dict[str, dict[int, list[dict]]], path: Path) -> None:
    from avail_torchrl.plotting import pyplot, save_figure

    plt = pyplot()
    fig, ax = plt.subplots(figsize=(7, 4.2))
    for method, by_seed in runs.items():
        per_seed = [curves_of(rows, "task") for rows in by_seed.values()]
        per_seed = [c for c in per_seed if c[0]]
        if not per_seed:
            continue
        n = min(len(s) for s, _ in per_seed)
        steps = per_seed[0][0][:n]
        success = np.array([succ[:n] for _, succ in per_seed])
        (line,) = ax.plot(steps, success.mean(0), marker="o", label=method)
        ax.fill_between(steps, success.min(0), success.max(0), color=line.get_color(), alpha=0.15)
    ax.set_xlabel("environment steps (reset-free training)")
    ax.set_ylabel("pickup success (deployed, whole task)")
    ax.set_ylim(-0.03, 1.03)
    ax.set_title("ValvePickupLite-v0 (state): mean and range over seeds")
    ax.legend(fontsize=8)
    save_figure(fig, path)


def main() -> None:
    p = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0]
        + " Default budget: ~107 minutes on 2 cores (measured).",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=__doc__.split("\n\n", 1)[1],
    )
    p.add_argument("--methods", nargs="+", default=list(METHODS), choices=list(METHODS))
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument("--frames", type=int, default=8000, help="environment steps per run")
    p.add_argument("--snapshots", type=int, default=4, help="evaluated snapshots per run")
    p.add_argument("--episodes", type=int, default=10, help="episodes per row and snapshot")
    p.add_argument("--milestones-n", type=int, default=300, help="examples per milestone")
    p.add_argument("--jobs", type=int, default=2, help="runs at a time (one core each)")
    p.add_argument("--runs", type=Path, default=REPO / "bench" / "runs" / "learning")
    p.add_argument("--out", type=Path, default=RESULTS / "learning.json")
    p.add_argument("--quick", action="store_true", help="smoke run: 2 methods, 1 seed, 600 steps")
    p.add_argument("overrides", nargs="*", help="extra recipe overrides for every run")
    args = p.parse_args()
    if args.quick:
        args.methods, args.seeds, args.frames = ["avail_learned", "sac_vice"], 1, 600
        args.snapshots, args.episodes, args.milestones_n = 2, 2, 30
        args.runs = args.runs.with_name(args.runs.name + "_quick")
        args.overrides = [
            "collector.init_random_frames=200", "task_predictor.steps=100",
            "milestones.n=30", *args.overrides,
        ]  # fmt: skip
    args.runs.mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    milestones = capture_milestones(args.runs / "milestones", args.milestones_n)
    jobs = [(m, s) for s in range(args.seeds) for m in args.methods]
    print(f"{len(jobs)} runs of {args.frames} steps, {args.jobs} at a time; logs in {args.runs}")
    runs: dict[str, dict[int, list[dict]]] = {m: {} for m in args.methods}
    with ThreadPoolExecutor(args.jobs) as pool:
        futures = {pool.submit(train_and_evaluate, m, s, args, milestones): (m, s) for m, s in jobs}
        for fut, (m, s) in futures.items():
            runs[m][s] = fut.result()
    summary = summarise(runs)
    print_table(summary)
    data = {
        "env": "avail_torchrl/ValvePickupLite-v0",
        "profile": "valve_lite",
        "frames": args.frames,
        "seeds": args.seeds,
        "episodes": args.episodes,
        "overrides": args.overrides,
        "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores",
        "wall_s": time.time() - t0,
        "summary": summary,
        "runs": {m: {str(s): rows for s, rows in by_seed.items()} for m, by_seed in runs.items()},
    }
    out = args.out if not args.quick else args.out.with_name("learning_quick.json")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(data, indent=1))
    plot(runs, out.with_suffix(".png"))
    print(f"wrote {out} and {out.with_suffix('.png')} ({data['wall_s'] / 60:.1f} min)")


if __name__ == "__main__":
    main()
