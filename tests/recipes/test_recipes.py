"""The recipes end to end: quick AVAIL and baselines, kill-and-resume, evaluation."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
import yaml

ROOT = Path(__file__).resolve().parents[2]
RECIPE = ROOT / "recipes" / "avail.py"
EVALUATE = ROOT / "recipes" / "evaluate.py"
ENV = {**os.environ, "MUJOCO_GL": "egl", "OMP_NUM_THREADS": "1", "WANDB_MODE": "offline"}


def run(*args, timeout=600, check=True):
    res = subprocess.run(
        [sys.executable, *map(str, args)], capture_output=True, text=True, env=ENV, timeout=timeout
    )
    if check and res.returncode != 0:
        raise AssertionError(f"exit {res.returncode}\n{res.stdout[-3000:]}\n{res.stderr[-3000:]}")
    return res


@pytest.fixture(scope="module")
def milestones(tmp_path_factory):
    """One small captured milestone set shared by the runs (capture is tested elsewhere)."""
    out = tmp_path_factory.mktemp("ms") / "valve_lite"
    run(
        "-m", "avail_torchrl.milestones.cli", "capture", "--env",
        "avail_torchrl/ValvePickupLite-v0", "--out", out, "--n", 12,
        "--env-arg", "privileged_state=true",
    )  # fmt: skip
    return out


def quick(run_dir, milestones, *overrides):
    return [
        RECIPE, "--profile", "quick", f"run_dir={run_dir}", f"milestones.dir={milestones}",
        "logger.progress=false", *overrides,
    ]  # fmt: skip


def test_quick_avail_leaves_logs_checkpoint_plots_and_evaluation(tmp_path, milestones):
    run_dir = tmp_path / "avail"
    run(*quick(run_dir, milestones))
    assert (run_dir / "checkpoints" / "latest").is_file()
    assert (run_dir / "task_predictor.pt").is_file()
    scalars = run_dir / "logs" / run_dir.name / "scalars"
    assert (scalars / "train" / "updates.csv").is_file()
    assert (run_dir / "plots" / "train_success.png").stat().st_size > 1000
    assert list((run_dir / "wandb").rglob("*.wandb")), "wandb offline run missing"
    table = json.loads((run_dir / "eval" / "eval.json").read_text())["rows"]
    names = {r["milestone"] for r in table}
    assert names == {"reach", "reposition", "pickup", "task"}
    assert all(0.0 <= r["success"] <= 1.0 for r in table)
    assert (run_dir / "plots" / "eval_success.png").is_file()
    assert list((run_dir / "videos").glob("*.mp4"))


@pytest.mark.parametrize(
    "method,extra",
    [
        ("avail", ["task_predictor.kind=oracle"]),
        ("avail", ["task_predictor.kind=naive"]),
        ("sac_vice", []),
        ("sac_sparse", []),
        ("forward_backward", []),
        ("r3l", []),
    ],
)
def test_quick_methods_run(tmp_path, milestones, method, extra):
    run_dir = tmp_path / method
    run(*quick(run_dir, milestones, f"method={method}", "eval.at_end=false",
               "logger.wandb=disabled", "collector.total_frames=300", *extra))  # fmt: skip
    state = torch.load(
        run_dir
        / "checkpoints"
        / (run_dir / "checkpoints" / "latest").read_text().strip()
        / "state.pt",
        weights_only=False,
    )
    assert state["frames"] == 300
    assert state["updates"] > 0


def test_bad_milestone_set_refused_before_training(tmp_path, milestones):
    import shutil

    bad = tmp_path / "bad"
    shutil.copytree(milestones, bad)
    (bad / "reach" / "cam0" / "0003.png").write_bytes(b"\x89PNG truncated")
    res = run(*quick(tmp_path / "run", bad), check=False)
    assert res.returncode == 2
    assert "reach/cam0/0003.png" in res.stderr and "Traceback" not in res.stderr
    assert not (tmp_path / "run" / "checkpoints").exists()


def test_milestone_set_of_another_observation_refused(tmp_path, milestones):
    res = run(*quick(tmp_path / "run", milestones, "env.privileged_state=false"), check=False)
    assert res.returncode == 2
    assert "states.npy holds 15-D states, the env's state is 8-D" in res.stderr
    res = run(*quick(tmp_path / "run2", milestones, "milestones.state_indices=[0,15]"), check=False)
    assert res.returncode == 2
    assert "milestones.state_indices [0, 15] name entries [15] outside" in res.stderr


def test_bad_override_refused(tmp_path, milestones):
    res = run(*quick(tmp_path / "run", milestones, "collector.total_frame=5"), check=False)
    assert res.returncode == 2 and "collector.total_frame" in res.stderr


def latest_state(run_dir):
    name = (run_dir / "checkpoints" / "latest").read_text().strip()
    return torch.load(run_dir / "checkpoints" / name / "state.pt", weights_only=False)


def test_sigkill_then_resume_keeps_buffers_counters_and_optimizers(tmp_path, milestones):
    run_dir = tmp_path / "killed"
    args = quick(run_dir, milestones, "collector.total_frames=1200", "checkpoint.every=200",
                 "eval.at_end=false", "logger.wandb=disabled")  # fmt: skip
    proc = subprocess.Popen([sys.executable, *map(str, args)], env=ENV,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)  # fmt: skip
    deadline = time.time() + 400
    while time.time() < deadline:
        latest = run_dir / "checkpoints" / "latest"
        if latest.is_file() and latest_state(run_dir)["frames"] >= 400:
            break
        time.sleep(0.5)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    before = latest_state(run_dir)
    assert 400 <= before["frames"] < 1200
    res = run(RECIPE, "--resume", run_dir, "logger.progress=false")
    after = latest_state(run_dir)
    assert after["frames"] == 1200
    assert after["updates"] > before["updates"]

    # optimizer state continued: Adam's step counter grew from the checkpoint's
    def adam_steps(state):
        return max(float(s["step"]) for s in state["optimizers"]["critic"]["state"].values())

    assert adam_steps(after) > adam_steps(before) > 0
    # the buffers came back whole: one stored transition per checkpointed step
    resumed = next(line for line in res.stdout.splitlines() if line.startswith("resumed"))
    assert f"step {before['frames']}" in resumed
    assert f"{before['frames']} transitions" in resumed
    cfg = yaml.safe_load((run_dir / "config.yaml").read_text())
    assert cfg["collector"]["total_frames"] == 1200


def test_evaluate_command_writes_table(tmp_path, milestones):
    run_dir = tmp_path / "ev"
    run(*quick(run_dir, milestones, "eval.at_end=false", "logger.wandb=disabled",
               "collector.total_frames=200", "eval.every=100"))  # fmt: skip
    res = run(EVALUATE, run_dir, "--episodes", 2, "--no-video")
    rows = json.loads((run_dir / "eval" / "eval.json").read_text())["rows"]
    assert {r["step"] for r in rows} == {100, 200}
    assert all(r["episodes"] == 2 for r in rows)
    assert "success" in res.stdout
    assert (run_dir / "eval" / "eval.csv").read_text().startswith("step,milestone,success")


def test_update_rate_spreads_fractional_rates_over_steps():
    sys.path.insert(0, str(ROOT / "recipes"))
    from avail import UpdateRate

    half = UpdateRate(0.5)
    assert [half.take(1) for _ in range(6)] == [0, 1, 0, 1, 0, 1]
    assert UpdateRate(20).take(3) == 60
    quarter = UpdateRate(0.25)
    assert sum(quarter.take(10) for _ in range(30)) == 75
