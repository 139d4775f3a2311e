"""Throughput and memory of the AVAIL system (issue 8), side by side with the plain baselines.

Sections (``--sections``, all by default):

- ``buffer``: replay-buffer bytes per transition against the raw bytes of one observation
  (goal <= 1.1x: pixels stored once, uint8), for
  :class:`~avail_torchrl.data.compact.CompactPixelStorage` and TorchRL's plain
  :class:`~torchrl.data.LazyMemmapStorage`, inside ``MilestoneReplayBuffers`` (K = 3,
  T = 100-step segments taken in turn by the milestones, written ``frames_per_batch`` rows
  at a time as the recipes do). Also: write cost per transition, sample cost per batch
  (the VICE reward is not included: it is the same for both), checkpoint size.
  Layouts: ``valve`` (ValvePickup-v0: two 84x84 cameras, state 29, action 22, one row per
  write) and ``lite_pixels`` (ValvePickupLite-v0 pixels: 48x48, state and action of the
  env, ten rows per write). Synthetic frames (random uint8): bytes do not depend on content.
- ``collect``: collection steps/s of the bare environment against the full chain
  (environment + ActionSafety + TaskSwitch + policy, then the VICE reward of every
  collected transition), built with the recipe's factories (``recipes/utils.py``) on the
  ``valve_lite_pixels`` profile.
- ``updates``: update throughput, copied from ``bench/results/updates.json`` (run
  ``bench/updates.py`` first).
- ``memory``: resident memory of a ``recipes/avail.py`` run of ``valve_lite`` (sampled from
  ``/proc`` every 0.5 s). Issue 8 asks for 100k steps; the default here is a few thousand
  steps with a buffer small enough to fill early (``--memory-steps``,
  ``--memory-capacity``) and DroQ updates off (``--memory-utd``) so the run fits a session.

Usage::

    OMP_NUM_THREADS=1 python bench/throughput.py                       # ~3-5 minutes
    OMP_NUM_THREADS=1 python bench/throughput.py --sections buffer --capacity 2000
    OMP_NUM_THREADS=1 python bench/throughput.py --sections memory --memory-steps 100000 \\
        --memory-capacity 20000 --memory-utd 4                             # issue 8's run

Writes ``bench/results/throughput.json`` (and ``throughput_memory.png``).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import torch  # noqa: E402
from tensordict import TensorDict  # noqa: E402

from avail_torchrl.data.compact import (  # noqa: E402
    CompactRandomSampler,
    make_compact_storage,
    storage_nbytes,
)
from avail_torchrl.data.milestone_buffers import MilestoneReplayBuffers, make_storage  # noqa: E402

REPO = Path(__file__).resolve().parent.parent
RESULTS = REPO / "bench" / "results"
LAYOUTS = {
    # name: image size, state dim, action dim, rows per write (recipe frames_per_batch)
    "valve": (84, 29, 22, 1),
    "lite_pixels": (48, None, None, 10),  # state/action dims read from the env
}
SECTIONS = ("buffer", "collect", "updates", "memory")


# ----------------------------------------------------------------------------- buffer
def _lite_dims() -> tuple[int, int]:
    try:
        import gymnasium as gym

        import avail_torchrl.envs  # noqa: F401

        env = gym.make("avail_torchrl/ValvePickupLite-v0", pixels=False)
        dims = env.observation_space["state"].shape[0], env.action_space.shape[0]
        env.close()
        return dims
    except Exception:  # the env is another engineer's: fall back on the DroQ bench's dims
        return 8, 4


def _segment(frame0: dict, horizon: int, size: int, state: int, action: int, z: int, gen):
    """One T-step segment of a reset-free trajectory, as the collector writes it."""
    frames = {
        k: torch.cat(
            [
                frame0[k][None],
                torch.randint(0, 256, (horizon, size, size, 3), generator=gen, dtype=torch.uint8),
            ]
        )
        for k in ("cam0", "cam1")
    }
    done = torch.zeros(horizon, 1, dtype=torch.bool)
    done[-1] = True
    td = TensorDict(
        {
            "cam0": frames["cam0"][:-1],
            "cam1": frames["cam1"][:-1],
            "state": torch.randn(horizon, state, generator=gen),
            "action": torch.rand(horizon, action, generator=gen) * 2 - 1,
            "milestone": torch.full((horizon,), z),
            "segment_step": torch.arange(horizon),
            "done": torch.zeros(horizon, 1, dtype=torch.bool),
            "terminated": torch.zeros(horizon, 1, dtype=torch.bool),
            "truncated": torch.zeros(horizon, 1, dtype=torch.bool),
            "next": {
                "cam0": frames["cam0"][1:],
                "cam1": frames["cam1"][1:],
                "state": torch.randn(horizon, state, generator=gen),
                "reward": torch.zeros(horizon, 1),
                "done": done,
                "terminated": torch.zeros(horizon, 1, dtype=torch.bool),
                "truncated": done.clone(),
            },
        },
        [horizon],
    )
    return td, {k: v[-1] for k, v in frames.items()}


def _dir_bytes(path: Path) -> int:
    """Bytes actually allocated on disk under ``path`` (sparse files count what is written)."""
    return sum(f.stat().st_blocks * 512 for f in path.rglob("*") if f.is_file())


def bench_buffer(
    layout: str, capacity: int, k: int, horizon: int, fills: float, n_samples: int = 20
) -> dict:
    size, state, action, rows_per_write = LAYOUTS[layout]
    if state is None:
        state, action = _lite_dims()
    obs_bytes = 2 * size * size * 3 + 4 * state
    n_steps = int(fills * capacity * k)
    gen = torch.Generator().manual_seed(0)
    out = {
        "image": size,
        "state": state,
        "action": action,
        "rows_per_write": rows_per_write,
        "capacity_per_milestone": capacity,
        "milestones": k,
        "horizon": horizon,
        "steps": n_steps,
        "obs_bytes": obs_bytes,
    }
    with tempfile.TemporaryDirectory(prefix="bench_rb_") as tmp:
        tmp = Path(tmp)
        kinds = {
            "compact": dict(
                storage_factory=make_compact_storage(tmp / "compact"),
                sampler_factory=lambda z: CompactRandomSampler(),
            ),
            "plain_memmap": dict(storage_factory=make_storage("memmap", tmp / "plain")),
        }
        built = {}
        for name, kw in kinds.items():
            rbs = MilestoneReplayBuffers(k, capacity=capacity, batch_size=256, **kw)
            frame = {c: torch.zeros(size, size, 3, dtype=torch.uint8) for c in ("cam0", "cam1")}
            write_s, written, z = 0.0, 0, 0
            gen.manual_seed(0)
            while written < n_steps:
                seg, frame = _segment(frame, horizon, size, state, action, z, gen)
                for a in range(0, horizon, rows_per_write):
                    chunk = seg[a : a + rows_per_write]
                    t0 = time.perf_counter()
                    rbs.extend(chunk)
                    write_s += time.perf_counter() - t0
                written += horizon
                z = (z + 1) % k
            storages = [rb.storage for rb in rbs.buffers]
            nbytes = sum(storage_nbytes(s) for s in storages)
            stored = sum(s.max_size for s in storages)
            disk = _dir_bytes(tmp / ("compact" if name == "compact" else "plain"))
            t0 = time.perf_counter()
            rbs.dumps(tmp / f"ckpt_{name}")
            dump_s = time.perf_counter() - t0
            ckpt = _dir_bytes(tmp / f"ckpt_{name}")
            valid = (
                sum(s.num_valid() for s in storages) / sum(len(s) for s in storages)
                if name == "compact"
                else 1.0
            )
            out[name] = {
                "bytes_per_transition": nbytes / stored,
                "ratio_to_obs": nbytes / stored / obs_bytes,
                "disk_bytes_per_transition": disk / stored,
                "disk_ratio_to_obs": disk / stored / obs_bytes,
                "write_us_per_transition": write_s / written * 1e6,
                "checkpoint_bytes_per_transition": ckpt / stored,
                "checkpoint_s": dump_s,
                "sampleable_fraction": valid,
            }
            built[name] = rbs
        # Sampling, alternated between the two kinds (the machine is shared: interleaving
        # exposes both to the same load); median over calls.
        times = {name: [] for name in built}
        for i in range(3 + n_samples):
            for name, rbs in built.items():
                t0 = time.perf_counter()
                rbs.sample_milestone(i % k)
                if i >= 3:  # warm-up
                    times[name].append(time.perf_counter() - t0)
        for name, rbs in built.items():
            out[name]["sample_ms_per_batch256"] = sorted(times[name])[len(times[name]) // 2] * 1e3
            for s in (rb.storage for rb in rbs.buffers):
                s.cleanup()
    return out


# ----------------------------------------------------------------------------- collect
def bench_collect(steps: int, profile: str) -> dict:
    sys.path.insert(0, str(REPO / "recipes"))
    from utils import (  # noqa: PLC0415
        CONFIG_DIR,
        make_base_env,
        make_env,
        make_method_spec,
        make_milestone_set,
        make_networks,
        make_predictor,
        make_vice,
        reward_transform,
    )

    from avail_torchrl.config import make_config

    torch.manual_seed(0)
    with tempfile.TemporaryDirectory(prefix="bench_collect_") as tmp:
        run_dir = Path(tmp)
        cfg = make_config(
            profile,
            ["task_predictor.kind=naive", "milestones.n=20", "milestones.n_labelled=0"],
            CONFIG_DIR,
        )
        ms = make_milestone_set(cfg, run_dir)
        spec = make_method_spec(cfg, ms)
        predictor = make_predictor(cfg, ms, spec, run_dir)
        bare = make_base_env(cfg)
        bare.set_seed(0)
        bare.rollout(10, break_when_any_done=False)
        t0 = time.perf_counter()
        bare.rollout(steps, break_when_any_done=False)
        bare_s = time.perf_counter() - t0
        env = make_env(cfg, predictor, spec)
        env.set_seed(0)
        nets = make_networks(cfg, env, spec, torch.device("cpu"))
        vice = make_vice(cfg, env, spec, torch.device("cpu"))
        with torch.no_grad():
            env.rollout(10, nets.policy, break_when_any_done=False)
            t0 = time.perf_counter()
            data = env.rollout(steps, nets.policy, break_when_any_done=False)
            chain_s = time.perf_counter() - t0
            vice_s = 0.0
            if vice is not None:
                for z in spec.vice_milestones:
                    rows = data[data["milestone"] == z]
                    if len(rows):
                        t0 = time.perf_counter()
                        reward_transform("vice", vice, None, cfg)(rows)
                        vice_s += time.perf_counter() - t0
    return {
        "profile": profile,
        "steps": steps,
        "bare_env_steps_per_s": steps / bare_s,
        "chain_steps_per_s": steps / chain_s,
        "chain_plus_vice_steps_per_s": steps / (chain_s + vice_s),
        "vice_us_per_transition": vice_s / steps * 1e6,
        "chain_over_bare": bare_s / chain_s,
    }


# ----------------------------------------------------------------------------- updates
def copy_updates() -> dict:
    path = RESULTS / "updates.json"
    if not path.is_file():
        return {"skipped": "run bench/updates.py first"}
    data = json.loads(path.read_text())
    return {
        prof: {m: r["updates_per_s"] for m, r in p["methods"].items()}
        for prof, p in data.get("profiles", {}).items()
    }


# ----------------------------------------------------------------------------- memory
def _rss_mb(pid: int) -> float | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        return None
    return None


def bench_memory(
    steps: int, capacity: int, utd: float, profile: str, overrides: list[str] = ()
) -> dict:
    with tempfile.TemporaryDirectory(prefix="bench_mem_") as tmp:
        cmd = [
            sys.executable,
            str(REPO / "recipes" / "avail.py"),
            "--profile",
            profile,
            f"run_dir={tmp}/run",
            f"collector.total_frames={steps}",
            f"collector.init_random_frames={min(1000, steps // 4)}",
            f"buffer.capacity={capacity}",
            f"droq.utd={utd}",
            "task_predictor.kind=naive",
            "milestones.n=20",
            "milestones.n_labelled=0",
            "logger.wandb=disabled",
            "logger.progress=false",
            f"eval.every={10 * steps}",
            f"checkpoint.every={10 * steps}",
            *overrides,
        ]
        t0 = time.perf_counter()
        # stderr to a file: a pipe nobody reads fills up and blocks the run
        with open(f"{tmp}/stderr.txt", "w+") as err_file:
            proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.DEVNULL, stderr=err_file)
            series = []
            while proc.poll() is None:
                rss = _rss_mb(proc.pid)
                if rss is not None:
                    series.append((time.perf_counter() - t0, rss))
                time.sleep(0.5)
            err_file.seek(0)
            err = err_file.read()
    if proc.returncode != 0 or len(series) < 4:
        return {"skipped": f"recipe failed (rc {proc.returncode}): {err[-600:]}"}
    third = max(1, len(series) // 3)
    mid = sum(r for _, r in series[third : 2 * third]) / max(1, len(series[third : 2 * third]))
    last = sum(r for _, r in series[-third:]) / third
    return {
        "profile": profile,
        "steps": steps,
        "capacity_per_milestone": capacity,
        "utd": utd,
        "overrides": list(overrides),
        "wall_s": series[-1][0],
        "rss_peak_mb": max(r for _, r in series),
        "rss_middle_third_mb": mid,
        "rss_last_third_mb": last,
        "growth_last_vs_middle": last / mid - 1,
        "series": series,
    }


def plot_memory(mem: dict, path: Path) -> None:
    from avail_torchrl.plotting import pyplot, save_figure

    t, rss = zip(*mem["series"])
    fig, ax = pyplot().subplots(figsize=(6, 3.5))
    ax.plot(t, rss)
    ax.set_xlabel("wall time (s)")
    ax.set_ylabel("resident memory (MB)")
    ax.set_title(f"{mem['profile']}: {mem['steps']} steps, buffer {mem['capacity_per_milestone']}")
    save_figure(fig, path)


# ----------------------------------------------------------------------------- main
def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0],
        epilog=__doc__.split("Usage::")[1],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--sections", nargs="+", default=list(SECTIONS), choices=SECTIONS)
    parser.add_argument("--layouts", nargs="+", default=list(LAYOUTS), choices=list(LAYOUTS))
    parser.add_argument("--capacity", type=int, default=600, help="buffer rows per milestone")
    parser.add_argument("--milestones", type=int, default=3)
    parser.add_argument("--horizon", type=int, default=100, help="segment length T")
    parser.add_argument("--fills", type=float, default=1.5, help="steps written / capacity")
    parser.add_argument("--collect-steps", type=int, default=300)
    parser.add_argument("--collect-profile", default="valve_lite_pixels")
    parser.add_argument("--memory-steps", type=int, default=3000)
    parser.add_argument("--memory-capacity", type=int, default=300, help="fills by ~1k steps")
    parser.add_argument("--memory-utd", type=float, default=0)
    parser.add_argument(
        "--memory-overrides", nargs="*", default=[], help="more recipe overrides (key=value)"
    )
    parser.add_argument("--memory-profile", default="valve_lite")
    parser.add_argument("--out", type=Path, default=RESULTS / "throughput.json")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)

    # sections not run this time keep their last figures (each section runs on its own)
    res: dict = json.loads(args.out.read_text()) if args.out.is_file() else {}
    res.update({"machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} "
                "cores (shared)", "threads": 1})  # fmt: skip
    if "buffer" in args.sections:
        res["buffer"] = {
            lay: bench_buffer(lay, args.capacity, args.milestones, args.horizon, args.fills)
            for lay in args.layouts
        }
        print(f"\nreplay buffer, T={args.horizon}, K={args.milestones}, goal <= 1.1x obs bytes")
        hdr = "layout       storage        B/transition  x obs  disk x obs  write us  sample ms"
        print(hdr + "  ckpt x obs  sampleable")
        for lay, r in res["buffer"].items():
            for name in ("compact", "plain_memmap"):
                m = r[name]
                print(
                    f"{lay:<12} {name:<14} {m['bytes_per_transition']:>12.0f}  "
                    f"{m['ratio_to_obs']:>5.3f}  {m['disk_ratio_to_obs']:>10.3f}  "
                    f"{m['write_us_per_transition']:>8.1f}  {m['sample_ms_per_batch256']:>9.2f}  "
                    f"{m['checkpoint_bytes_per_transition'] / r['obs_bytes']:>10.3f}  "
                    f"{m['sampleable_fraction']:>10.4f}"
                )
    if "collect" in args.sections:
        try:
            res["collect"] = bench_collect(args.collect_steps, args.collect_profile)
            c = res["collect"]
            print(f"\ncollection ({c['profile']}, {c['steps']} steps, random-init policy)")
            print(f"  bare env            {c['bare_env_steps_per_s']:8.1f} steps/s")
            print(f"  env+safety+switch+pi {c['chain_steps_per_s']:7.1f} steps/s")
            print(f"  ... + VICE reward   {c['chain_plus_vice_steps_per_s']:8.1f} steps/s")
        except Exception as err:  # other engineers' pieces may be in flux
            res["collect"] = {"skipped": f"{type(err).__name__}: {err}"}
            print(f"\ncollection skipped: {res['collect']['skipped']}")
    if "updates" in args.sections:
        res["updates"] = copy_updates()
        print("\nupdates/s (from bench/results/updates.json):")
        for prof, methods in res["updates"].items():
            print(f"  {prof}: {methods}")
    if "memory" in args.sections:
        res["memory"] = bench_memory(
            args.memory_steps,
            args.memory_capacity,
            args.memory_utd,
            args.memory_profile,
            args.memory_overrides,
        )
        m = res["memory"]
        if "skipped" in m:
            print(f"\nmemory skipped: {m['skipped']}")
        else:
            print(
                f"\nresident memory, {m['profile']} {m['steps']} steps: peak "
                f"{m['rss_peak_mb']:.0f} MB, middle third {m['rss_middle_third_mb']:.0f} MB, "
                f"last third {m['rss_last_third_mb']:.0f} MB ({100 * m['growth_last_vs_middle']:+.1f} %)"
            )
            plot_memory(m, args.out.with_name(args.out.stem + "_memory.png"))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(res, indent=2))
    print(f"\nwrote {args.out}")
    return res


if __name__ == "__main__":
    main()
