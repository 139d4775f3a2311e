"""Agreement of the learned task predictor p(z|s) with the oracle task graph on held-out states.

The paper trains p_task(z | s) on the milestone images labelled with their next milestone
plus extra labelled states, and compares it with the oracle "Valve3 Task Graph" (appendix)
in ``DHandValvePickup-v0``. This bench:

1. captures a milestone set of ``avail_torchrl/ValvePickup-v0`` with
   ``capture_from_env`` (examples of reach / reposition / pickup labelled by the graph's
   next milestone, plus random settled states labelled by the oracle);
2. trains :class:`~avail_torchrl.modules.task_predictors.LearnedTaskPredictor` on
   ``MilestoneSet.predictor_data()`` (the paper's architecture: 4 convs, 3 x FC(512) with
   dropout 0.5; cameras + proprioceptive state);
3. measures how often its argmax equals ``oracle_milestone`` on held-out states that were
   not in the set: random settled states (another seed) and states visited by the scripted
   controller (with action noise), per source, per oracle class, as a confusion matrix, and
   against the majority-class baseline.

Two label sources are compared on the same architecture (``--labels``):

* ``set``: ``predictor_data()`` of the captured set, i.e. what a user gives (the paper's
  recipe with ``VALVE_GRAPH``);
* ``oracle``: states drawn by the same posers (``sample_states``) but every one labelled
  with the oracle's choice -- what the architecture reaches when the labels are
  consistent with the oracle.

The set's reach examples cover the reach predicate along the task (the hand at the valve
wherever the valve is, so that the VICE classifiers learn the predicate, ``bench/vice.py``);
about half of them have the valve centred and carry the graph label ``reposition`` where
the oracle practises pickup -- the set's only disagreement with the oracle (every
reposition and pickup example agrees). The extra labelled states
(:func:`~avail_torchrl.envs.milestone_sampler.labelled_states`, ``--n-labelled`` 2000:
1000 random settled states, as before, plus 1000 poses like the reach examples, all
labelled by the oracle) counter them. The table also reports agreement on the states
where the pickup has not succeeded (``success_pickup`` false).

Measured (``--labels set``, defaults, seed 0, one CPU core; agreement with the oracle on
held-out random / scripted / all states): 0.887 / 0.942 / 0.921 (majority class 0.573;
recall reach / reposition / pickup 0.70 / 0.88 / 0.98). With the earlier oracle-consistent
set (reach examples only off-centre, 1000 random labels) it was 0.887 / 0.961 / 0.933:
the widened examples cost 0.012. Other labels measured with the widened examples (all
held-out states): 1000 labels half random, half posed a third per milestone 0.884; 1000
labels 3/4 random, 1/4 reach poses 0.882, 1/4 centred reach poses 0.893; 2000 labels half
random, half centred reach poses 0.910.

Run: ``python bench/task_predictor.py --labels set`` (about 8 minutes on one CPU core;
``--labels both`` adds the oracle-labelled control). CPU-budget deviations from the paper,
all flags: 48 x 48 pixels (paper 84), batch 64 (paper 256), 1500 steps at the paper's lr
3e-4 (lr 1e-3 failed to fit for some initialisations), no random-shift augmentation
(``--augment`` turns it on; it cost agreement in a short run, as absolute position in the
frame is what the oracle thresholds).
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from tensordict import TensorDict  # noqa: E402

import avail_torchrl.envs  # noqa: E402,F401  (registers the gymnasium ids)
from avail_torchrl.envs import VALVE_MILESTONES  # noqa: E402
from avail_torchrl.envs.milestone_sampler import capture_from_env, sample_states  # noqa: E402
from avail_torchrl.envs.scripted import rollout_scripted  # noqa: E402
from avail_torchrl.milestones.format import load_milestone_set  # noqa: E402
from avail_torchrl.modules.task_predictors import LearnedTaskPredictor  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"


def parse_args() -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--env-id", default="avail_torchrl/ValvePickup-v0")
    p.add_argument("--n-examples", type=int, default=200, help="examples per milestone")
    p.add_argument(
        "--n-labelled",
        type=int,
        default=2000,
        help="extra oracle-labelled states (half random, half centred reach poses)",
    )
    p.add_argument("--steps", type=int, default=1500, help="training steps")
    p.add_argument("--image-size", type=int, default=48, help="camera side (paper: 84)")
    p.add_argument(
        "--labels", choices=("set", "oracle", "both"), default="both", help="see module doc"
    )
    p.add_argument("--batch-size", type=int, default=64, help="paper: 256 (GPU)")
    p.add_argument(
        "--lr", type=float, default=3e-4, help="paper: 3e-4 (1e-3 diverged for some inits)"
    )
    p.add_argument("--no-state", action="store_true", help="images only")
    p.add_argument(
        "--augment", action="store_true", help="random shift + state noise (paper, classifiers)"
    )
    p.add_argument("--n-random", type=int, default=300, help="held-out random states")
    p.add_argument("--n-rollouts", type=int, default=6, help="held-out scripted rollouts")
    p.add_argument("--rollout-steps", type=int, default=80)
    p.add_argument("--action-noise", type=float, default=0.3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--save", type=Path, default=None, help="save the trained predictor here")
    p.add_argument("--out", type=Path, default=RESULTS / "task_predictor.json")
    return p.parse_args()


def held_out_random(env_id: str, n: int, seed: int, **env_kwargs) -> tuple[TensorDict, dict]:
    env = gym.make(env_id, **env_kwargs)
    try:
        env.reset(seed=seed)
        obs, info = sample_states(env, "random", n, np.random.default_rng(seed))
    finally:
        env.close()
    return as_td(obs), info


def held_out_scripted(
    env_id: str, rollouts: int, steps: int, noise: float, seed: int, **env_kwargs
):
    obs_parts, info_parts = [], []
    for i in range(rollouts):
        out = rollout_scripted(env_id, steps=steps, seed=seed + i, action_noise=noise, **env_kwargs)
        obs_parts.append(out.observations)
        info_parts.append(out.info)
    obs = {k: np.concatenate([o[k] for o in obs_parts]) for k in obs_parts[0]}
    info = {k: np.concatenate([i[k] for i in info_parts]) for k in info_parts[0]}
    return as_td(obs), info


def oracle_labelled_data(env_id: str, n: int, n_random: int, seed: int, **env_kwargs) -> TensorDict:
    """Milestone and random states (same posers as the set) labelled by the oracle."""
    env = gym.make(env_id, **env_kwargs)
    try:
        env.reset(seed=seed)
        rng = np.random.default_rng(seed)
        parts = []
        for name in (*VALVE_MILESTONES, "random"):
            count = n_random if name == "random" else n
            if count <= 0:
                continue
            obs, info = sample_states(env, name, count, rng)
            td = as_td({k: v for k, v in obs.items() if k in ("cam0", "cam1", "state")})
            td["next_milestone"] = torch.as_tensor(info["oracle_milestone"]).long()
            parts.append(td)
    finally:
        env.close()
    return torch.cat(parts)


def label_conflict(train_sets: dict, n_examples: int) -> float | None:
    """Share of the set's milestone examples whose graph label is not the oracle's choice.

    Both data sets pose the same states in the same order (same seed and posers), so the
    first ``n_examples`` rows are the same states with the two labellings.
    """
    if "set" not in train_sets or "oracle" not in train_sets:
        return None
    a, b = train_sets["set"][:n_examples], train_sets["oracle"][:n_examples]
    if not torch.equal(a["state"], b["state"]):
        return None
    return float((a["next_milestone"] != b["next_milestone"]).float().mean())


def as_td(obs: dict) -> TensorDict:
    n = len(next(iter(obs.values())))
    return TensorDict({k: torch.as_tensor(np.asarray(v)) for k, v in obs.items()}, [n])


def evaluate(predictor: LearnedTaskPredictor, obs: TensorDict, info: dict, k: int) -> dict:
    with torch.no_grad():
        pred = torch.cat([predictor(chunk) for chunk in obs.split(128)]).numpy()
    oracle = np.asarray(info["oracle_milestone"]).astype(np.int64)
    not_done = ~np.asarray(info["success_pickup"]).astype(bool)
    counts = np.bincount(oracle, minlength=k)
    confusion = np.zeros((k, k), dtype=np.int64)
    np.add.at(confusion, (oracle, pred), 1)
    return {
        "n": int(len(oracle)),
        "agreement": float((pred == oracle).mean()),
        "agreement_pickup_not_done": float((pred == oracle)[not_done].mean())
        if not_done.any()
        else float("nan"),
        "n_pickup_not_done": int(not_done.sum()),
        "majority_baseline": float(counts.max() / counts.sum()),
        "oracle_counts": counts.tolist(),
        "recall_per_oracle_class": {
            name: float(confusion[z, z] / counts[z]) if counts[z] else float("nan")
            for z, name in enumerate(VALVE_MILESTONES)
        },
        "confusion_oracle_x_pred": confusion.tolist(),
    }


def train(args, data: TensorDict, ms) -> tuple[LearnedTaskPredictor, dict, float]:
    predictor = LearnedTaskPredictor.from_milestone_set(
        ms, state_dim=None if args.no_state else ms.state_dim
    )
    t = time.time()
    hist = predictor.fit(
        data,
        steps=args.steps,
        batch_size=args.batch_size,
        lr=args.lr,
        augment=args.augment,
        seed=args.seed,
    )
    return predictor, hist, time.time() - t


def main() -> None:
    args = parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(args.seed)
    env_kwargs = {"image_size": args.image_size}
    t0 = time.time()
    with tempfile.TemporaryDirectory() as tmp:
        root = capture_from_env(
            args.env_id,
            Path(tmp) / "set",
            n=args.n_examples,
            seed=args.seed,
            n_labelled=args.n_labelled,
            **env_kwargs,
        )
        ms = load_milestone_set(root)
    train_sets = {}
    if args.labels in ("set", "both"):
        train_sets["set"] = ms.predictor_data()
    if args.labels in ("oracle", "both"):
        train_sets["oracle"] = oracle_labelled_data(
            args.env_id, args.n_examples, args.n_labelled, args.seed, **env_kwargs
        )
    t_data = time.time() - t0
    conflict = label_conflict(train_sets, 3 * args.n_examples)
    k = ms.graph.num_milestones

    # held-out states: never the capture seed
    t1 = time.time()
    rnd_obs, rnd_info = held_out_random(args.env_id, args.n_random, args.seed + 1000, **env_kwargs)
    scr_obs, scr_info = held_out_scripted(
        args.env_id,
        args.n_rollouts,
        args.rollout_steps,
        args.action_noise,
        args.seed + 2000,
        **env_kwargs,
    )
    keys = ("cam0", "cam1", "state")
    both_obs = torch.cat([rnd_obs.select(*keys), scr_obs.select(*keys)])
    both_info = {
        key: np.concatenate([np.asarray(rnd_info[key]), np.asarray(scr_info[key])])
        for key in ("oracle_milestone", "success_pickup")
    }
    held_out = {
        "random": (rnd_obs, rnd_info),
        "scripted": (scr_obs, scr_info),
        "all_held_out": (both_obs, both_info),
    }
    t_held = time.time() - t1

    results, seconds = {}, {"data": t_data, "held_out_states": t_held}
    for label, data in train_sets.items():
        predictor, hist, t_train = train(args, data, ms)
        seconds[f"train_{label}"] = t_train
        if args.save is not None:
            predictor.save(args.save.with_name(f"{args.save.stem}_{label}{args.save.suffix}"))
        res = {name: evaluate(predictor, o, i, k) for name, (o, i) in held_out.items()}
        res["train_set"] = {
            "n": data.numel(),
            "label_counts": torch.bincount(data["next_milestone"], minlength=k).tolist(),
            "accuracy_on_training_labels": predictor.accuracy(data),
            "final_loss": hist["loss"][-1],
        }
        results[label] = res

    print(f"\nTask predictor vs oracle task graph on held-out {args.env_id} states")
    print(
        f"(set: {args.n_examples}/milestone + {args.n_labelled} labelled; {args.image_size}px; "
        f"{args.steps} steps x {args.batch_size}; inputs: cameras"
        f"{'' if args.no_state else ' + state'})\n"
    )
    header = (
        f"{'labels':<8}{'states':<14}{'n':>6}{'agree':>8}{'agree*':>8}{'majority':>10}"
        "  recall reach/repos/pickup"
    )
    print(header)
    print("-" * len(header))
    for label, res in results.items():
        for name in held_out:
            r = res[name]
            rec = "/".join(f"{v:.2f}" for v in r["recall_per_oracle_class"].values())
            print(
                f"{label:<8}{name:<14}{r['n']:>6}{r['agreement']:>8.3f}"
                f"{r['agreement_pickup_not_done']:>8.3f}{r['majority_baseline']:>10.3f}  {rec}"
            )
    print("\n agree*: on states where the pickup has not succeeded.")
    for label, res in results.items():
        print(
            f" {label}: training-label accuracy "
            f"{res['train_set']['accuracy_on_training_labels']:.3f}; confusion (rows oracle, "
            f"cols predicted) {res['all_held_out']['confusion_oracle_x_pred']}"
        )
    if conflict is not None:
        print(f" set examples whose graph label differs from the oracle's: {conflict:.3f}")
    print(" time: " + ", ".join(f"{key} {v:.1f}s" for key, v in seconds.items()))

    out = {
        "config": {k_: (str(v) if isinstance(v, Path) else v) for k_, v in vars(args).items()},
        "results": results,
        "set_example_label_conflict_with_oracle": conflict,
        "seconds": seconds,
        "goal_agreement": 0.9,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=2))
    print(f" wrote {args.out}")


if __name__ == "__main__":
    main()
