"""Measurement: multi-task VICE success classifiers on ValvePickup-v0 milestones.

Trains the K=3 success classifiers of the Valve3 task (reach, reposition, pickup) with
:class:`~avail_torchrl.objectives.vice.VICELoss` -- positives: the milestone set (300
examples per phase, appendix, captured by
:func:`avail_torchrl.envs.milestone_sampler.capture_from_env`); negatives: the agent's
own experience, here random-action rollouts of the reset-free env (what an untrained
agent collects) -- and evaluates them on held-out states labelled by the environment's
ground truth (``success_reach``, ``success_reposition``, ``success_pickup``):

* ``random``: random settled states (``sample_states(env, "random", ...)``), other seed;
* ``scripted``: rollouts of the privileged scripted controller
  (:func:`avail_torchrl.envs.rollout_scripted`) with action noise, other seeds.

Neither set is used in training. Per milestone it reports ROC AUC (rank statistic, ties
counted half) and balanced accuracy at the classifier's own threshold (logit 0, p = 0.5),
on both sets together and on each. Goal: AUC >= 0.95 for every milestone.

CPU profile (default): images captured at 32 x 32 (``--image-size``; the paper uses 84 x
84, see NOTES' compute table), the paper's classifier otherwise (4 convs, 3 x FC(512) with
Dropout(0.5), mixup alpha 10, label smoothing 0.1, random shift, Adam 3e-4), 64 negatives
+ 64 positives per classifier step (paper: 256), all three classifiers each step, 500
steps. The random shift is DrQ's 4 px at 84 px scaled to the image (2 px at 32 px,
``--shift-pad``): the same shift relative to the scene. 4 px at 32 px moves the valve by an
eighth of the frame, and the reposition predicate is a 0.1 m threshold on its position.

The milestone examples (``capture_from_env``, seed 0; 300 per phase) cover each
milestone's ground-truth success region as it occurs along the task
(:mod:`avail_torchrl.envs.milestone_sampler`): reach examples show the hand within 0.1 m
of the valve with the valve anywhere -- off-centre or centred, on the table or held up to
the pickup target -- hovering or grasping; reposition examples show the centred valve with
the hand anywhere, or held up above the centre. Earlier sets were "oracle-consistent"
(reach only with the valve off-centre, reposition only on the table), which left most
ground-truth positives of the scripted states -- the valve centred and lifted, where both
predicates still hold -- without any example.

Measured (default command, one CPU core, 6-9 minutes; ROC AUC on all / random /
scripted held-out states; balanced accuracy at logit 0 on all)::

    milestone    all    random  scripted  bal.acc
    reach       0.974   0.967   0.984     0.874
    reposition  0.951   0.897   0.995     0.886
    pickup      1.000   1.000   1.000     0.983

The goal (AUC >= 0.95 on all held-out states) is met for every milestone; on the random
states alone reposition stays at 0.90: random states put the valve uniformly over the
tethered disc, so 46 % of them lie within 2 cm of the 0.1 m threshold (about a pixel of a
32 x 32 frame); the AUC is 0.99 on the random states outside that band and 0.72 inside
it. One seed (0) measured. How the figures moved (AUC reach / reposition / pickup on all
states; 500 steps with the 4 px shift not measured):

* oracle-consistent examples, 150 steps, shift 4 px: 0.725 / 0.661 / 1.000;
* examples covering the predicates (reposition on the table only), 150 steps, shift 4 px:
  0.864 / 0.821 / 1.000; shift 2 px: 0.756 / 0.769 / 1.000 (150 steps is still far from
  converged: held-out examples vs ground-truth negatives 0.90 / 0.94);
* reach examples also lifted over the centre, reposition examples lifted below the pickup
  region, 300 steps, shift 2 px: 0.969 / 0.864 / 1.000 -- the reposition classifier scored
  the scripted pickup states (valve 0.1-0.14 m up) below the on-table ones;
* reposition examples lifted to any height (the current set), 500 steps, 2 px: above;
  curve (steps 100 / 200 / 300 / 400 / 500): reach 0.905 / 0.917 / 0.969 / 0.973 /
  0.974, reposition 0.823 / 0.876 / 0.929 / 0.946 / 0.951.

Images only by default. With the 29-D proprioceptive state (``--state``) and the earlier
examples, the classifiers latched onto the finger joints (reach examples were posed with
open fingers, closure <= 0.3) and scored grasping states lowest: AUC 0.35 / 0.51 / 1.00
(150 steps, 32 px); not re-measured with the current examples.

The negatives are unlabelled experience (``--negative-sources``; successes are not
filtered out, as in VICE): random-action play and random settled states, seeds disjoint
from the evaluation's.

A diagnostic compares held-out milestone *examples* (same posers, another seed) with the
ground-truth negatives: it separates what the classifiers learn (the examples'
distribution) from the gap between the examples and the ground-truth predicates. With the
current examples the two agree (0.95 / 0.95 / 1.00 vs 0.97 / 0.95 / 1.00); with the
oracle-consistent ones they parted (400 steps: 0.95 / 0.97 / 1.00 against ground-truth
AUC 0.63 / 0.64 / 1.00).

Usage::

    OMP_NUM_THREADS=1 python bench/vice.py               # default budget (6-9 minutes)
    OMP_NUM_THREADS=1 python bench/vice.py --quick       # smoke run, < 1 minute
    OMP_NUM_THREADS=1 python bench/vice.py --image-size 84 --steps 2000 --batch-size 256

Writes ``bench/results/vice.json``; milestone sets are cached under ``--cache``.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from tensordict import TensorDict  # noqa: E402

import avail_torchrl.envs  # noqa: E402, F401  (registers the gymnasium ids)
from avail_torchrl.envs import VALVE_MILESTONES, rollout_scripted  # noqa: E402
from avail_torchrl.envs.milestone_sampler import capture_from_env, sample_states  # noqa: E402
from avail_torchrl.milestones.format import load_milestone_set  # noqa: E402
from avail_torchrl.modules.classifiers import SuccessClassifiers  # noqa: E402
from avail_torchrl.objectives.vice import SHIFT_PAD, VICELoss  # noqa: E402

RESULTS = Path(__file__).parent / "results"
ENV_ID = "avail_torchrl/ValvePickup-v0"
OBS_KEYS = ("cam0", "cam1", "state")


def roc_auc(scores: torch.Tensor, labels: torch.Tensor) -> float:
    """Probability that a positive scores above a negative (ties count half)."""
    pos, neg = scores[labels], scores[~labels]
    if pos.numel() == 0 or neg.numel() == 0:
        return float("nan")
    diff = pos.unsqueeze(1) - neg.unsqueeze(0)
    return ((diff > 0).float() + 0.5 * (diff == 0).float()).mean().item()


def balanced_accuracy(scores: torch.Tensor, labels: torch.Tensor, threshold=0.0) -> float:
    pred = scores > threshold
    if labels.all() or (~labels).all():
        return float("nan")
    return 0.5 * ((pred[labels]).float().mean() + (~pred[~labels]).float().mean()).item()


def to_td(obs: dict[str, np.ndarray]) -> TensorDict:
    n = len(obs["state"])
    return TensorDict({k: torch.as_tensor(np.asarray(obs[k])) for k in OBS_KEYS}, [n])


def random_experience(env_kwargs: dict, steps: int, segment: int, seed: int) -> TensorDict:
    """Negatives: uniform-random actions, a fresh random initial state every segment."""
    env = gym.make(ENV_ID, reset_free=False, **env_kwargs)
    env.action_space.seed(seed)
    out = []
    try:
        for s in range(0, steps, segment):
            obs, _ = env.reset(seed=seed + s)
            for _ in range(min(segment, steps - s)):
                obs, *_ = env.step(env.action_space.sample())
                out.append({k: obs[k] for k in OBS_KEYS})
    finally:
        env.close()
    return to_td({k: np.stack([o[k] for o in out]) for k in OBS_KEYS})


def experience(env_kwargs: dict, n: int, sources: str, seed: int) -> TensorDict:
    """The negatives: unlabelled experience (successes are not filtered out, as in VICE).

    ``play``: uniform-random actions (an untrained agent); ``states``: random settled states
    (broad coverage of the reset-free state space); ``scripted``: noisy scripted rollouts
    (a competent agent). Seeds differ from the evaluation's.
    """
    names = sources.split(",")
    parts = []
    for i, name in enumerate(names):
        m = n // len(names)
        if name == "play":
            parts.append(random_experience(env_kwargs, m, 100, seed + i))
        elif name == "states":
            env = gym.make(ENV_ID, **env_kwargs)
            try:
                env.reset(seed=seed + i)
                obs, _ = sample_states(env, "random", m, np.random.default_rng(seed + i))
            finally:
                env.close()
            parts.append(to_td(obs))
        elif name == "scripted":
            for j in range(max(1, m // 80)):
                r = rollout_scripted(
                    ENV_ID, steps=80, seed=seed + 100 * i + j, action_noise=0.3, **env_kwargs
                )
                parts.append(to_td({k: r.observations[k][1:] for k in OBS_KEYS}))
        else:
            raise ValueError(f"unknown negative source {name!r}")
    return torch.cat(parts)


def evaluation_states(env_kwargs: dict, n_random: int, scripted_seeds, steps: int, noise, seed):
    """Held-out states with ground-truth labels: random settled + scripted rollouts."""
    env = gym.make(ENV_ID, **env_kwargs)
    sets = {}
    try:
        env.reset(seed=seed)
        obs, info = sample_states(env, "random", n_random, np.random.default_rng(seed))
        sets["random"] = (to_td(obs), info)
    finally:
        env.close()
    obs_parts, info_parts = [], []
    for s in scripted_seeds:
        r = rollout_scripted(ENV_ID, steps=steps, seed=s, action_noise=noise, **env_kwargs)
        obs_parts.append({k: r.observations[k][1:] for k in OBS_KEYS})
        info_parts.append({k: r.info[k][1:] for k in r.info})
    sets["scripted"] = (
        to_td({k: np.concatenate([o[k] for o in obs_parts]) for k in OBS_KEYS}),
        {k: np.concatenate([i[k] for i in info_parts]) for k in info_parts[0]},
    )
    return sets


@torch.no_grad()
def evaluate(clf: SuccessClassifiers, sets, heldout=None) -> dict:
    results = {}
    all_scores, all_labels = [], []
    for name, (obs, info) in sets.items():
        scores = torch.cat([clf.logits(chunk, deterministic=True) for chunk in obs.split(256)])
        labels = torch.stack(
            [torch.as_tensor(info[f"success_{m}"]).bool() for m in VALVE_MILESTONES], -1
        )
        all_scores.append(scores)
        all_labels.append(labels)
        results[name] = per_milestone(scores, labels)
    results["all"] = per_milestone(torch.cat(all_scores), torch.cat(all_labels))
    if heldout is not None:
        # Diagnostic: held-out milestone examples (same posers, another seed) against the
        # ground-truth negatives of the evaluation states.
        scores, labels = torch.cat(all_scores), torch.cat(all_labels)
        for z, m in enumerate(VICE_NAMES):
            pos = clf.logit(heldout.positives(z), z, deterministic=True)
            neg = scores[~labels[:, z], z]
            s = torch.cat([pos, neg])
            lab = torch.cat(
                [torch.ones_like(pos, dtype=torch.bool), torch.zeros_like(neg, dtype=torch.bool)]
            )
            results["all"][m]["auc_heldout_examples"] = roc_auc(s, lab)
    return results


def per_milestone(scores, labels) -> dict:
    return {
        m: {
            "auc": roc_auc(scores[:, z], labels[:, z]),
            "balanced_accuracy": balanced_accuracy(scores[:, z], labels[:, z]),
            "n_positive": int(labels[:, z].sum()),
            "n_negative": int((~labels[:, z]).sum()),
        }
        for z, m in enumerate(VICE_NAMES)
    }


VICE_NAMES = tuple(VALVE_MILESTONES)


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--image-size", type=int, default=32, help="camera side (paper: 84)")
    p.add_argument("--n", type=int, default=300, help="milestone examples per phase")
    p.add_argument("--steps", type=int, default=500, help="classifier steps")
    p.add_argument("--batch-size", type=int, default=64, help="negatives per classifier step")
    p.add_argument("--lr", type=float, default=3e-4)
    p.add_argument(
        "--shift-pad",
        type=int,
        default=None,
        help="random-shift pad of positive images (default: DrQ's 4 px at 84 px, scaled to "
        "--image-size, i.e. the same shift relative to the scene)",
    )
    p.add_argument("--feature-dim", type=int, default=None, help="conv projection (paper: none)")
    p.add_argument(
        "--state",
        action="store_true",
        help="also feed the 29-D proprioceptive state (default: images only, see docstring)",
    )
    p.add_argument("--negatives", type=int, default=3000, help="experience states (negatives)")
    p.add_argument(
        "--negative-sources",
        default="play,states",
        help="comma-separated: play (random actions), states (random settled), scripted",
    )
    p.add_argument("--eval-random", type=int, default=400, help="held-out random states")
    p.add_argument("--eval-scripted", type=int, default=6, help="held-out scripted rollouts")
    p.add_argument("--eval-every", type=int, default=100)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--cache", type=Path, default=Path("/tmp/avail_vice_bench"))
    p.add_argument("--out", type=Path, default=RESULTS / "vice.json")
    p.add_argument("--quick", action="store_true", help="smoke run (tiny budget)")
    args = p.parse_args(argv)
    if args.quick:
        args.n, args.steps, args.negatives = 40, 30, 300
        args.eval_random, args.eval_scripted, args.eval_every = 60, 1, 30
    torch.set_num_threads(1)
    torch.manual_seed(args.seed)
    env_kwargs = {"image_size": args.image_size}
    t0 = time.time()

    # the cache key includes the sampler's source, so a changed sampler never reuses old sets
    import avail_torchrl.envs.milestone_sampler as sampler

    version = hashlib.sha1(Path(sampler.__file__).read_bytes()).hexdigest()[:8]
    set_dir = args.cache / f"valve_{args.image_size}px_n{args.n}_s{args.seed}_{version}"
    if not (set_dir / "graph.yaml").exists():
        capture_from_env(ENV_ID, set_dir, n=args.n, seed=args.seed, n_labelled=0, **env_kwargs)
    ms = load_milestone_set(set_dir)
    held_dir = args.cache / f"valve_{args.image_size}px_n100_s{args.seed + 1}_heldout_{version}"
    if not (held_dir / "graph.yaml").exists():
        capture_from_env(ENV_ID, held_dir, n=100, seed=args.seed + 1, n_labelled=0, **env_kwargs)
    heldout = load_milestone_set(held_dir)
    negatives = experience(env_kwargs, args.negatives, args.negative_sources, 10_000 + args.seed)
    seeds = [20_000 + args.seed + i for i in range(args.eval_scripted)]
    sets = evaluation_states(env_kwargs, args.eval_random, seeds, 80, 0.1, 30_000 + args.seed)
    t_data = time.time() - t0

    clf = SuccessClassifiers.from_milestone_set(
        ms, use_state=args.state, feature_dim=args.feature_dim
    )
    if args.shift_pad is None:
        args.shift_pad = max(1, round(SHIFT_PAD * args.image_size / 84))
    loss = VICELoss(clf, ms.examples, shift_pad=args.shift_pad)
    opt = loss.make_optimizer(lr=args.lr)
    k, b = clf.num_milestones, args.batch_size
    milestone = torch.arange(k).repeat_interleave(b)
    curve = []
    t1 = time.time()
    for step in range(1, args.steps + 1):
        # Every classifier gets its own batch of negatives each step (shared pool here:
        # with no policies yet, all milestones' experience is the same random play).
        idx = torch.randint(0, negatives.numel(), (k * b,))
        batch = TensorDict({"next": negatives[idx], "milestone": milestone}, [k * b])
        out = loss(batch)
        opt.zero_grad()
        out["loss_classifier"].backward()
        opt.step()
        if step % args.eval_every == 0 or step == args.steps:
            clf.eval()
            ev = evaluate(clf, sets, heldout)
            clf.train()
            row = {"step": step, "seconds": time.time() - t1, **out.detach().to_dict()}
            row = {key: float(v) for key, v in row.items()}
            row["auc"] = {m: ev["all"][m]["auc"] for m in VICE_NAMES}
            curve.append(row)
            aucs = " ".join(f"{m}={row['auc'][m]:.3f}" for m in VICE_NAMES)
            print(
                f"step {step:5d}  {row['seconds']:6.0f}s  loss {row['loss_classifier']:.3f}  "
                f"train acc {row['accuracy']:.3f}  AUC {aucs}",
                flush=True,
            )
    t_train = time.time() - t1
    clf.eval()
    final = evaluate(clf, sets, heldout)

    print(f"\nVICE classifiers on {ENV_ID} ({args.image_size}px, {args.steps} steps)")
    print(f"{'milestone':<11} {'set':<9} {'AUC':>6} {'bal.acc':>8} {'n+':>5} {'n-':>5}")
    for m in VICE_NAMES:
        for name in ("all", "random", "scripted"):
            r = final[name][m]
            print(
                f"{m:<11} {name:<9} {r['auc']:6.3f} {r['balanced_accuracy']:8.3f} "
                f"{r['n_positive']:5d} {r['n_negative']:5d}"
            )
    print(
        "held-out milestone examples vs ground-truth negatives (diagnostic), AUC: "
        + ", ".join(f"{m}={final['all'][m]['auc_heldout_examples']:.3f}" for m in VICE_NAMES)
    )
    goal = all(final["all"][m]["auc"] >= 0.95 for m in VICE_NAMES)
    print(f"goal AUC >= 0.95 for every milestone: {'met' if goal else 'NOT met'}")
    result = {
        "env_id": ENV_ID,
        "config": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()},
        "classifier": repr(clf),
        "examples_per_milestone": ms.counts() if hasattr(ms, "counts") else None,
        "negatives": negatives.numel(),
        "eval_states": {name: obs.numel() for name, (obs, _) in sets.items()},
        "seconds": {"data": t_data, "train": t_train},
        "final": final,
        "curve": curve,
        "goal_auc_0.95_met": goal,
    }
    torch.save(clf.state_dict(), args.cache / "classifiers.pt")  # for offline analysis
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2))
    print(f"wrote {args.out}")
    return result


if __name__ == "__main__":
    main()
