"""Speed of the tethered-valve tasks, against gymnasium-robotics' AdroitHandRelocate-v1.

Measures control steps per second with random actions, physics only and with both cameras
rendered every step, for ``avail_torchrl/ValvePickup-v0`` (two 84x84 cameras),
``avail_torchrl/ValvePickupLite-v0`` (two 48x48) and, as a reference under the same
renderer settings (offscreen buffer = image size, no shadows, no multisampling,
``numslices=8``, ``numstacks=4``, tendons and sites hidden, shadow/reflection/skybox
off), ``AdroitHandRelocate-v1`` (its two cameras, 84x84). Goals (issue 3): ValvePickup
>= 250 steps/s with cameras, Lite >= 500 on a 2-core machine. The machine is shared, so
the load average is recorded before and after.

It also samples a few milestone states of each task (:mod:`avail_torchrl.envs.milestone_sampler`)
and saves one PNG per camera per milestone, plus a contact sheet per task, beside the JSON.

Usage::

    MUJOCO_GL=egl OMP_NUM_THREADS=1 python bench/envs.py            # ~1 minute
    python bench/envs.py --steps 1000 --repeats 5 --no-adroit
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import cv2  # noqa: E402
import gymnasium as gym  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

import avail_torchrl.envs  # noqa: E402, F401
from avail_torchrl.envs.milestone_sampler import capture_from_env  # noqa: E402
from avail_torchrl.milestones.format import load_milestone_set  # noqa: E402

REPO = Path(__file__).resolve().parent.parent
RESULTS = REPO / "bench" / "results"
TASKS = {
    "ValvePickup-v0": ("avail_torchrl/ValvePickup-v0", 84, 250),
    "ValvePickupLite-v0": ("avail_torchrl/ValvePickupLite-v0", 48, 500),
}


def _rate(step, n: int, repeats: int) -> tuple[float, float]:
    """Median control steps/s over ``repeats`` runs of ``n`` steps: (wall clock, CPU time).

    The CPU-time rate (this process's CPU seconds, all threads, Mesa's included) is what
    one uncontended core gives; on a shared machine the wall-clock rate falls with the load.
    """
    wall, cpu = [], []
    for _ in range(repeats):
        t, c = time.perf_counter(), time.process_time()
        for _ in range(n):
            step()
        wall.append(n / (time.perf_counter() - t))
        cpu.append(n / max(time.process_time() - c, 1e-9))
    return float(np.median(wall)), float(np.median(cpu))


def bench_valve(
    env_id: str, pixels: bool, n: int, repeats: int, seed: int = 0
) -> tuple[float, float]:
    env = gym.make(env_id, pixels=pixels)
    env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    shape = env.action_space.shape
    for _ in range(10):  # warm-up (renderer context, caches)
        env.step(rng.uniform(-1, 1, shape).astype(np.float32))
    rate = _rate(lambda: env.step(rng.uniform(-1, 1, shape).astype(np.float32)), n, repeats)
    env.close()
    return rate


def random_policy_stats(env_id: str, steps: int, seed: int = 0) -> dict:
    """How often uniform random actions meet each milestone in a reset-free run.

    The paper's single-goal baselines fail on this task because, reset-free and without a
    shaped reward, exploration never sees the goal; milestones give earlier phases a signal.
    """
    env = gym.make(env_id, pixels=False)
    _, info = env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    shape = env.action_space.shape
    counts = {k: 0 for k in ("success_reach", "success_reposition", "success_pickup")}
    radius = []
    for _ in range(steps):
        _, _, _, _, info = env.step(rng.uniform(-1, 1, shape).astype(np.float32))
        for k in counts:
            counts[k] += int(info[k])
        radius.append(float(np.linalg.norm(info["object_pos"][:2])))
    env.close()
    out = {f"{k}_rate": round(v / steps, 4) for k, v in counts.items()}
    out["valve_radius_mean"] = round(float(np.mean(radius)), 4)
    out["steps"] = steps
    return out


def _tune_renderer(model: mujoco.MjModel, size: int) -> None:
    """The valve tasks' renderer settings, applied to a foreign model (NOTES)."""
    model.vis.global_.offwidth = size
    model.vis.global_.offheight = size
    model.vis.quality.shadowsize = 0
    model.vis.quality.offsamples = 0
    model.vis.quality.numslices = 8
    model.vis.quality.numstacks = 4


def bench_adroit(
    pixels: bool, n: int, repeats: int, size: int = 84, seed: int = 0
) -> tuple[float, float]:
    import gymnasium_robotics

    gym.register_envs(gymnasium_robotics)
    # no time limit: the bench steps past the registered 200 steps
    env = gym.make("AdroitHandRelocate-v1", max_episode_steps=None).unwrapped
    env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    shape = env.action_space.shape
    renderer = None
    if pixels:
        _tune_renderer(env.model, size)
        renderer = mujoco.Renderer(env.model, size, size)
        for flag in ("mjRND_SHADOW", "mjRND_REFLECTION", "mjRND_SKYBOX"):
            renderer.scene.flags[getattr(mujoco.mjtRndFlag, flag)] = 0
        opt = mujoco.MjvOption()
        opt.flags[mujoco.mjtVisFlag.mjVIS_TENDON] = 0
        opt.sitegroup[:] = 0
        cams = [env.model.camera(i).name for i in range(env.model.ncam)][:2]

    def step() -> None:
        env.step(rng.uniform(-1, 1, shape).astype(np.float32))
        if renderer is not None:
            for cam in cams:
                renderer.update_scene(env.data, camera=cam, scene_option=opt)
                renderer.render()

    for _ in range(10):
        step()
    rate = _rate(step, n, repeats)
    if renderer is not None:
        renderer.close()
    env.close()
    return rate


def bench_torchrl(env_id: str, n: int, repeats: int) -> tuple[float, float]:
    """Steps/s through TorchRL (``make_valve_env``, both cameras, ground-truth info)."""
    from avail_torchrl.envs.torchrl_env import make_valve_env

    env = make_valve_env(env_id, pixels=True)
    td = env.reset()

    def step() -> None:
        nonlocal td
        td = env.rand_step(td)
        td = td["next"]

    for _ in range(10):
        step()
    rate = _rate(step, n, repeats)
    env.close()
    return rate


def _rel(path: Path) -> str:
    path = path.resolve()
    return str(path.relative_to(REPO)) if path.is_relative_to(REPO) else str(path)


def save_milestone_images(out_dir: Path, n: int = 4, seed: int = 0) -> list[str]:
    """One PNG per camera per milestone for each task, and a contact sheet per task."""
    paths = []
    with tempfile.TemporaryDirectory() as tmp:
        for task, (env_id, _, _) in TASKS.items():
            ms = load_milestone_set(capture_from_env(env_id, Path(tmp) / task, n=n, seed=seed))
            rows = []
            for name in ms.graph.names:
                pos = ms.positives(name)
                tiles = []
                for cam in ms.cameras:
                    img = pos[cam][0].numpy()
                    path = out_dir / f"envs_{task}_{name}_{cam}.png"
                    cv2.imwrite(str(path), img[..., ::-1])
                    paths.append(_rel(path))
                    tiles.append(np.concatenate([pos[cam][i].numpy() for i in range(n)], axis=1))
                rows.append(np.concatenate(tiles, axis=1))
            sheet = np.concatenate(rows, axis=0)
            scale = max(1, 256 // ms.image_shape[0])
            sheet = cv2.resize(sheet, None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)
            path = out_dir / f"envs_{task}_milestones_sheet.png"
            cv2.imwrite(str(path), sheet[..., ::-1])
            paths.append(_rel(path))
    return paths


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--steps", type=int, default=300, help="control steps per timing run")
    parser.add_argument("--repeats", type=int, default=3, help="timing runs (median reported)")
    parser.add_argument("--no-adroit", action="store_true", help="skip the Adroit reference")
    parser.add_argument("--no-torchrl", action="store_true", help="skip the TorchRL-wrapped rows")
    parser.add_argument("--no-images", action="store_true", help="skip the milestone images")
    parser.add_argument(
        "--random-steps", type=int, default=2000, help="reset-free random-policy steps per task"
    )
    parser.add_argument("--out", type=Path, default=RESULTS / "envs.json")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    args.out.parent.mkdir(parents=True, exist_ok=True)

    load_before = os.getloadavg()
    rows: dict[str, dict] = {}
    for task, (env_id, size, goal) in TASKS.items():
        phys = bench_valve(env_id, False, args.steps, args.repeats)
        cams = bench_valve(env_id, True, args.steps, args.repeats)
        rows[task] = _row(phys, cams, size)
        rows[task]["goal_two_cameras_steps_per_s"] = goal
        rows[task]["meets_goal_wall_clock"] = bool(cams[0] >= goal)
        rows[task]["meets_goal_per_cpu_s"] = bool(cams[1] >= goal)
        if not args.no_torchrl:
            trl = bench_torchrl(env_id, args.steps, args.repeats)
            rows[task]["torchrl_two_cameras_steps_per_s"] = round(trl[0], 1)
            rows[task]["torchrl_two_cameras_steps_per_cpu_s"] = round(trl[1], 1)
        rows[task]["random_policy"] = random_policy_stats(env_id, args.random_steps)
    if not args.no_adroit:
        phys = bench_adroit(False, args.steps, args.repeats)
        cams = bench_adroit(True, args.steps, args.repeats)
        rows["AdroitHandRelocate-v1"] = _row(phys, cams, 84)
    load_after = os.getloadavg()
    images = [] if args.no_images else save_milestone_images(args.out.parent)

    result = {
        "machine": {
            "cpus": os.cpu_count(),
            "platform": platform.platform(),
            "loadavg_before": [round(x, 2) for x in load_before],
            "loadavg_after": [round(x, 2) for x in load_after],
            "mujoco": mujoco.__version__,
            "MUJOCO_GL": os.environ.get("MUJOCO_GL"),
        },
        "settings": {
            "steps": args.steps,
            "repeats": args.repeats,
            "statistic": "median control steps/s, wall clock and per CPU second of this "
            "process; random actions; 8 Hz control",
            "renderer": "offscreen = image size, shadowsize 0, offsamples 0, numslices 8, "
            "numstacks 4, tendons+sites hidden, shadow/reflection/skybox off",
        },
        "results": rows,
        "milestone_images": images,
    }
    args.out.write_text(json.dumps(result, indent=2))
    print(_table(rows))
    print(
        f"load average before {load_before[0]:.2f}, after {load_after[0]:.2f} "
        f"({os.cpu_count()} cpus)"
    )
    print(f"wrote {args.out}" + (f" and {len(images)} images" if images else ""))
    return result


def _row(phys: tuple[float, float], cams: tuple[float, float], size: int) -> dict:
    return {
        "image_size": size,
        "physics_steps_per_s": round(phys[0], 1),
        "two_cameras_steps_per_s": round(cams[0], 1),
        "physics_steps_per_cpu_s": round(phys[1], 1),
        "two_cameras_steps_per_cpu_s": round(cams[1], 1),
    }


def _table(rows: dict[str, dict]) -> str:
    cols = (
        ("image", "image_size"),
        ("phys/s", "physics_steps_per_s"),
        ("2cams/s", "two_cameras_steps_per_s"),
        ("TorchRL/s", "torchrl_two_cameras_steps_per_s"),
        ("phys/cpu-s", "physics_steps_per_cpu_s"),
        ("2cams/cpu-s", "two_cameras_steps_per_cpu_s"),
        ("goal", "goal_two_cameras_steps_per_s"),
    )
    lines = [f"{'env':<24}" + "".join(f"{c:>12}" for c, _ in cols)]
    lines.append("-" * len(lines[0]))
    for name, r in rows.items():
        lines.append(f"{name:<24}" + "".join(f"{r.get(k, '-')!s:>12}" for _, k in cols))
    for name, r in rows.items():
        if "random_policy" in r:
            rp = r["random_policy"]
            lines.append(
                f"{name}: random policy, reset-free, {rp['steps']} steps: success rate reach "
                f"{rp['success_reach_rate']}, reposition {rp['success_reposition_rate']}, "
                f"pickup {rp['success_pickup_rate']}; mean valve radius {rp['valve_radius_mean']} m"
            )
    return "\n".join(lines)


if __name__ == "__main__":
    main()
