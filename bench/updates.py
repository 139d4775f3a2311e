"""Updates per second: DroQLoss vs TorchRL's SACLoss vs bare PyTorch, same networks and batch.

One update = zero grads, loss forward, backward of the summed losses, one Adam step
(``fused=True``, as the recipes' optimisers; ``--adam`` picks another) and the soft target
update (tau 0.005); the TorchRL rows run it through
:func:`~avail_torchrl.objectives.droq.make_update_step` with a plain TorchRL ``SoftUpdate``
(as ``recipes/utils.py`` builds it), which ``make_update_step`` steps with one fused lerp.
Profiles:

- ``state``: state-only networks (state 29, action 22: ValvePickup-v0), batch 256;
- ``valve_lite``: the lead's ``valve_lite`` recipe: state 15, action 4, K = 3 heads (the
  batch is one milestone's, as ``sample_milestone`` gives), batch 128 as the recipe
  (``recipes/config/valve_lite.yaml``: ``buffer.batch_size`` 128, ``droq.utd`` 2; it was
  256 here before, which made the fixed per-update overheads weigh less);
- ``lite48``: the CPU profile of the Lite pixel recipes: 48 x 48 x 6 + state 8, action 4,
  batch 128;
- ``pixel84``: the paper's networks at 84 x 84 x 6 (two cameras) + state 29, action 22,
  batch 256 (seconds per update on a CPU core: a few iterations).

All critics: FC(256, 256), Linear -> Dropout(0.01) -> LayerNorm -> ReLU blocks.

Methods (all on the networks of :func:`avail_torchrl.modules.actor_critic.make_droq_networks`,
whose dropout layers are ``GeometricDropout``):

- ``bare``: a hand-written PyTorch DroQ/SAC update of the same modules (two critic copies
  called in a Python loop, dropout active in the targets, shared encoder, one random shift
  of s and of s', TanhNormal written out, critic frozen for the actor loss, one Adam over
  everything, foreach lerp soft update; with K heads, the head of the batch's milestone) -
  what TorchRL's machinery is compared to (see :func:`bare_step`);
- ``droq_m1``: :class:`~avail_torchrl.objectives.droq.DroQLoss` with M = L = 1 and its
  defaults (critics evaluated by its loop, ``deactivate_vmap=True``);
  ``droq_m1_tdsoft``: the same with TorchRL's own ``SoftUpdate.step`` (per-leaf lerp over
  tensordicts) instead of the fused one; ``droq_m1_vmap``: with TorchRL's vmap over the
  critics (SACLoss's default); ``droq_m1_k1``: the K-head profile's sizes with one head;
  ``droq_m1_compile``: ``make_update_step(..., compile=True)`` (timed after compiling;
  not in the default methods: compiling takes minutes on one core);
- ``droq``: DroQLoss with its defaults M = L = 2 (DrQ; state-only: forced to 1);
- ``sac``: TorchRL's :class:`~torchrl.objectives.SACLoss` (squared error, vmapped critics)
  on the same networks. With pixels, SACLoss cannot share one encoder between actor and
  critics: it is given the critic as ``encoder -> head`` and the actor as
  ``encoder -> head`` (the policy), so each of the two critics gets its own encoder copy and
  the actor backpropagates into its own (no random shift). That is what a plain SACLoss
  user gets.

Goals (issue 6): TorchRL machinery <= 15 % over bare PyTorch (``droq_m1 / bare``), DroQ
with M = L = 1 <= 1.2 x SAC's update (``droq_m1 / sac``).

Results (``bench/results/updates.json``, ``updates.png``; one CPU thread, fused Adam,
medians of interleaved updates (60 per method; 150 for ``valve_lite``). ``state`` and
``valve_lite`` ran on an idle 2-core machine after the actor changes below (second column
pair: a second run); ``lite48`` and ``pixel84`` are kept from earlier runs, with other jobs
sharing the cores (``pixel84`` with torch's default Adam): there the actor's Python is
<0.1 % of an update. Ratios within one run are what to compare):

==========  ===============  =========  =======  ======  ===========================
profile     method           ms/update  vs bare  vs sac  second run (ms, vs bare)
==========  ===============  =========  =======  ======  ===========================
state       bare                  28.9     1.00    0.73
state       droq_m1               30.6     1.06    0.77
state       droq_m1_vmap          40.0     1.38    1.01
state       droq                  30.8     1.06    0.78
state       sac                   39.6     1.37    1.00
valve_lite  bare                  17.6     1.00    0.67  17.7  1.00
valve_lite  droq_m1               19.9     1.13    0.76  20.1  1.13
valve_lite  droq_m1_tdsoft        20.8     1.18    0.79  21.0  1.18
valve_lite  droq_m1_vmap          26.1     1.48    1.00  26.2  1.48
valve_lite  droq_m1_k1            19.5     1.11    0.74  19.5  1.10
valve_lite  sac                   26.2     1.49    1.00  26.2  1.48
lite48      bare                 594.6     1.00    0.32
lite48      droq_m1              595.3     1.00    0.32
lite48      droq_m1_vmap         597.7     1.01    0.32
lite48      droq                1194.2     2.01    0.64
lite48      sac                 1865.5     3.14    1.00
pixel84     bare                3710.9     1.00    0.31
pixel84     droq_m1             3708.3     1.00    0.31
pixel84     droq_m1_vmap        3692.8     1.00    0.31
pixel84     droq                7397.6     1.99    0.61
pixel84     sac                12080.0     3.26    1.00
==========  ===============  =========  =======  ======  ===========================

Both goals are met on every profile: TorchRL's machinery costs 1.00-1.13 x bare PyTorch and
DroQ with M = L = 1 costs 0.31-0.77 x SAC's update. ``valve_lite`` (K = 3, batch 128) was
the tight one: 1.16-1.24 x in earlier runs on a shared machine, and the commit before the
actor changes gave, on the same idle machine minutes earlier, bare 17.8 ms, ``droq_m1`` 20.8
ms (1.17 x), ``droq_m1_k1`` 20.4 ms (1.15 x).

Findings, the actor (K = 1 too). SAC's actor path runs twice per update (actor loss, target)
and cost ~1.2 ms per call more than the actor's MLP alone at batch 128 (the bare policy's
written-out TanhNormal is ~0.4 ms): TorchRL's
``TanhNormal.rsample_and_log_prob`` goes through ``Independent(Normal)``, the transform
chain and its log-determinants, and its ``SafeTanh`` autograd Function binds its
arguments with ``inspect.signature`` on every call (~0.25 ms); the actor was also a
TensorDictSequential of two TensorDictModules (MLP, then ``NormalParamExtractor``). Now
the actor is one TensorDictModule whose module returns (loc, scale) (as TorchRL's SAC
recipe builds it) and its distribution is
:class:`~avail_torchrl.modules.distributions.FastTanhNormal`: ``TanhNormal`` with that
call in closed form, from the same draw (tested equal to ``TanhNormal``: actions,
log-probabilities, gradients). Measured per call (get_dist + rsample_and_log_prob, batch
128, min of 5, other jobs on the cores): 2.11-2.36 ms before, 1.86-2.02 ms after. What is left over bare (~2 ms
per update) is spread over ~700 more Python calls per update (tensordict ``select`` /
``clone`` / ``exclude``, ``TanhNormal`` construction with its bound checks, ~0.15 ms, the
value estimator, the TD error for priorities), a few microseconds each.

Findings, K heads. The K = 3 surplus was Python per parameter leaf and per head call: (1)
TorchRL's ``SoftUpdate.step`` iterates its tensordicts and lerps leaf by leaf, for every
head's targets (2 x 30 stacked leaves): ``make_update_step`` now steps a plain
``SoftUpdate`` with one ``torch._foreach_lerp_`` over cached flat lists, exactly the same
update of every head (idle heads too: their targets may still lag their online weights,
so restricting the update to the batch's heads would change the targets; it would save
~0.2 ms more, not worth it); ``droq_m1_tdsoft`` is the difference (~1 ms here; 3.8 ms under
cProfile). (2) SACLoss swaps ``actor_network_params`` into the actor (``to_module``) for
both actor calls although they are the actor's own parameters; DroQLoss skips the swap
while the module holds exactly those leaves. (3) every MilestoneMLP call checked its rows
with a host sync (8 per update), and the critic loop sliced and swapped in all three heads'
leaves: DroQLoss now checks the batch's milestone once, pins the heads to it
(``single_milestone``), indexes the temperature with a number and swaps in only that head's
critic leaves. (4) tensordict's ``get_dist`` walks every submodule (every head's layers) to
find the distribution module: the actor of ``make_droq_networks`` finds it once.
Tested: the fused update equals TorchRL's for every head after N steps; the one-milestone
fast paths give SACLoss's routed losses and gradients.

Findings, earlier (state profile). The state-profile overhead over ``bare`` was not
compute: with the old vmapped critics the op-level profiler counted about as much aten
time for DroQ as for ``bare``; the 1.16-1.24x was Python around them: ``vmap`` +
``to_module`` + tensordict batching (~1.8 ms per critic forward+backward here) and
LayerNorm's vmap decomposition. DroQLoss loops over the two critics, swapping the stacked
parameters' slices into the module directly (``_qvalue_loop``; TorchRL's own
``deactivate_vmap`` pseudo-vmap and ``torch.func.functional_call`` were slower).
Separately, ``aten::bernoulli_`` (dropout masks, ~1 ms per 2 x 256 x 256) was the largest
non-matmul op; ``GeometricDropout`` draws the same masks from ~p n geometric gaps (0.13
ms). ``torch.compile`` of the update works on CPU (K = 1: compiles in ~1.5-4 min; earlier
run, default Adam: 58.0 ms, 1.20 x bare on ``state``) but did not beat the eager loop here;
with K heads the data-dependent routing breaks the graph and it was slower: keep it off on
CPU. The GPU goal (160 updates/s at paper scale on one H100) is not measured: this task
had no GPU.

Usage::

    OMP_NUM_THREADS=1 python bench/updates.py                      # all profiles
    OMP_NUM_THREADS=1 python bench/updates.py --profiles state --iters 40
    OMP_NUM_THREADS=1 python bench/updates.py --profiles valve_lite --methods bare,droq_m1

Writes ``bench/results/updates.json`` (profiles not rerun are kept) and ``updates.png``.
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import statistics
import time
from pathlib import Path

import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictSequential
from torch import nn
from torchrl.data import Bounded
from torchrl.objectives import SACLoss, SoftUpdate

from avail_torchrl.modules.actor_critic import make_droq_networks
from avail_torchrl.objectives.droq import DroQLoss, make_update_step
from avail_torchrl.transforms.random_shift import random_shift

RESULTS = Path(__file__).parent / "results"

PROFILES = {
    # name: image size (None: state only), state dim, action dim, batch, K heads (None: one
    # task; with K the batch is milestone 1's), timed iterations, default methods
    "state": {
        "image": None, "state": 29, "action": 22, "batch": 256, "milestones": None,
        "iters": 60,
        # droq_m1_compile: compiling takes minutes on one core; run it with --methods
        "methods": ("bare", "droq_m1", "droq_m1_vmap", "droq", "sac"),
    },
    # batch 128 and UTD 2: recipes/config/valve_lite.yaml
    "valve_lite": {
        "image": None, "state": 15, "action": 4, "batch": 128, "milestones": 3,
        "iters": 150,
        "methods": ("bare", "droq_m1", "droq_m1_tdsoft", "droq_m1_vmap", "droq_m1_k1", "sac"),
    },
    "lite48": {
        "image": 48, "state": 8, "action": 4, "batch": 128, "milestones": None,
        "iters": 6, "methods": ("bare", "droq_m1", "droq_m1_vmap", "droq", "sac"),
    },
    "pixel84": {
        "image": 84, "state": 29, "action": 22, "batch": 256, "milestones": None,
        "iters": 2, "methods": ("bare", "droq_m1", "droq_m1_vmap", "droq", "sac"),
    },
}  # fmt: skip
METHODS = (
    "bare", "droq_m1", "droq_m1_tdsoft", "droq_m1_vmap", "droq_m1_k1", "droq", "sac",
    "droq_m1_compile",
)  # fmt: skip
TAU, GAMMA, LR = 0.005, 0.99, 3e-4


def make_batch(p: dict) -> TensorDict:
    n, image = p["batch"], p["image"]
    obs = {"state": torch.randn(n, p["state"])}
    nxt = {"state": torch.randn(n, p["state"])}
    if image:
        for d in (obs, nxt):
            for cam in ("cam0", "cam1"):
                d[cam] = torch.randint(0, 255, (n, image, image, 3), dtype=torch.uint8)
    if p["milestones"]:
        # one milestone's buffer B_z, as the recipes sample (z = 1)
        obs["milestone"] = nxt["milestone"] = torch.full((n,), 1)
    nxt["reward"] = torch.randn(n, 1)
    nxt["done"] = torch.zeros(n, 1, dtype=torch.bool)
    nxt["terminated"] = torch.zeros(n, 1, dtype=torch.bool)
    return TensorDict(
        {**obs, "action": torch.rand(n, p["action"]) * 2 - 1, "next": nxt}, batch_size=[n]
    )


def make_nets(p: dict, milestones: int | None = None):
    spec = Bounded(-1.0, 1.0, (p["action"],))
    pixel_keys = ("cam0", "cam1") if p["image"] else ()
    return make_droq_networks(
        spec,
        pixel_keys=pixel_keys,
        image_size=p["image"] or 84,
        state_dim=p["state"],
        num_milestones=milestones,
    )


class TorchRLSoftUpdate(SoftUpdate):
    """TorchRL's SoftUpdate stepped by its own ``step`` (a subclass, so that
    :func:`make_update_step` does not replace it with the fused lerp): ``droq_m1_tdsoft``."""

    def step(self) -> None:
        super().step()


def make_adam(params, adam: str) -> torch.optim.Optimizer:
    """Adam 3e-4; ``adam`` picks torch's implementation (the same for every method; the
    recipes' is ``fused``)."""
    kwargs = {"foreach": {"foreach": True}, "fused": {"fused": True}}.get(adam, {})
    return torch.optim.Adam(params, lr=LR, **kwargs)


# -- TorchRL losses ------------------------------------------------------------------------
def torchrl_step(p: dict, method: str, adam: str):
    torch.manual_seed(0)
    milestones = None if method == "droq_m1_k1" else p["milestones"]
    nets = make_nets(p, milestones)
    if method == "sac":
        if nets.encoder is None:
            actor, qvalue = nets.actor, nets.qvalue
        else:
            actor = nets.policy
            qvalue = TensorDictSequential(nets.encoder, nets.qvalue)
        loss = SACLoss(actor, qvalue, loss_function="l2")
    else:
        m = 2 if method == "droq" else 1
        loss = DroQLoss(
            nets.actor,
            nets.qvalue,
            nets.encoder,
            num_augmentations=m,
            num_target_augmentations=m,
            num_milestones=milestones,
            deactivate_vmap=not method.endswith("_vmap"),
        )
    loss.make_value_estimator(gamma=GAMMA)
    # as recipes/utils.py make_droq: a plain SoftUpdate, which make_update_step steps with
    # one fused lerp; droq_m1_tdsoft keeps TorchRL's per-leaf step
    updater = (TorchRLSoftUpdate if method.endswith("_tdsoft") else SoftUpdate)(loss, tau=TAU)
    optim = make_adam(loss.parameters(), adam)
    # the same update for SACLoss (make_update_step only calls loss(batch))
    return make_update_step(loss, optim, updater, compile=method.endswith("_compile"))


# -- bare PyTorch ----------------------------------------------------------------------------
def _mlp(module: nn.Module) -> nn.Module:
    """The nn.MLP inside a TensorDictModule / ValueOperator."""
    return module.module


def bare_step(p: dict, adam: str):
    """The same update written with plain PyTorch modules and tensors.

    Same math as DroQLoss with M = L = 1 (checked by reading both): two critics with
    Dropout -> LayerNorm blocks in train mode everywhere (targets included, each critic its
    own masks), min over the two target critics minus alpha log pi for the TD(0) target
    (bootstrapping on ``terminated``), squared error summed over critics and averaged over
    the batch, the actor on detached critics (and features), the temperature loss on
    -log_alpha (log pi + target entropy), one Adam step over all of it, then
    target <- (1 - tau) target + tau online. With K heads the batch is one milestone's, so
    the update is that of milestone 1's heads (what MilestoneMLP routes to).
    """
    torch.manual_seed(0)
    nets = make_nets(p, p["milestones"])
    encoder = nets.encoder.module if nets.encoder is not None else None
    loc_scale = nets.actor.module[0].module  # the actor's MLP, then NormalParamExtractor
    actor_mlp, extractor = loc_scale.net, loc_scale.extractor
    critic_mlp = _mlp(nets.qvalue)
    if p["milestones"]:
        actor_mlp, critic_mlp = actor_mlp.heads[1], critic_mlp.heads[1]
    critics = nn.ModuleList([copy.deepcopy(critic_mlp) for _ in range(2)])
    targets = copy.deepcopy(critics).requires_grad_(False)
    log_alpha = torch.zeros((), requires_grad=True)
    target_entropy = -float(p["action"])
    params = [*critics.parameters(), *actor_mlp.parameters(), log_alpha]
    if encoder is not None:
        params += list(encoder.parameters())
    optim = make_adam(params, adam)
    cams = ("cam0", "cam1")

    def features(td):
        if encoder is None:
            return td["state"]
        imgs = [random_shift(td[c], 4, channels_last=True) for c in cams]
        return encoder(*imgs, td["state"])

    def policy(f):
        loc, scale = extractor(actor_mlp(f))
        u = loc + scale * torch.randn_like(loc)
        a = torch.tanh(u)
        normal_lp = -((u - loc) ** 2) / (2 * scale**2) - scale.log() - 0.5 * math.log(2 * math.pi)
        log_prob = (normal_lp - 2 * (math.log(2) - u - nn.functional.softplus(-2 * u))).sum(-1)
        return a, log_prob

    def step(td):
        alpha = log_alpha.exp().detach()
        with torch.no_grad():
            f_next = features(td["next"])
            a_next, lp_next = policy(f_next)
            x = torch.cat([f_next, a_next], -1)
            q_next = torch.min(targets[0](x), targets[1](x)).squeeze(-1) - alpha * lp_next
            not_done = (~td["next", "terminated"]).squeeze(-1).float()
            y = td["next", "reward"].squeeze(-1) + GAMMA * not_done * q_next
        f = features(td)
        x = torch.cat([f, td["action"]], -1)
        loss_q = sum(((c(x).squeeze(-1) - y) ** 2).mean() for c in critics)
        a, lp = policy(f.detach())
        critics.requires_grad_(False)  # the actor loss must not train the critics
        x = torch.cat([f.detach(), a], -1)
        q_pi = torch.min(critics[0](x), critics[1](x)).squeeze(-1)
        critics.requires_grad_(True)
        loss_actor = (alpha * lp - q_pi).mean()
        loss_alpha = (-log_alpha * (lp.detach() + target_entropy)).mean()
        (loss_q + loss_actor + loss_alpha).backward()
        optim.step()
        optim.zero_grad(set_to_none=True)
        with torch.no_grad():
            torch._foreach_lerp_(list(targets.parameters()), list(critics.parameters()), TAU)

    return step


def bench_profile(p: dict, iters: int, warmup: int, methods, adam: str) -> dict:
    td = make_batch(p)
    steps = {}
    for m in methods:
        if m.startswith("bare"):
            steps[m] = bare_step(p, adam)
        else:
            steps[m] = torchrl_step(p, m, adam)
    for m, step in steps.items():
        t0 = time.perf_counter()
        # compiling takes the first calls (and one recompile once Adam has its state)
        for _ in range(warmup + (3 if m.endswith("_compile") else 0)):
            step(td.clone())
        if m.endswith("_compile"):
            print(f"  ({m}: compiled and warmed up in {time.perf_counter() - t0:.0f} s)")
    times = {m: [] for m in methods}
    # Interleave methods so that load from other processes hits all of them alike.
    for _ in range(iters):
        for m, step in steps.items():
            batch = td.clone()
            t0 = time.perf_counter()
            step(batch)
            times[m].append(time.perf_counter() - t0)
    out = {}
    for m, ts in times.items():
        med = statistics.median(ts)
        out[m] = {"ms_per_update": 1000 * med, "updates_per_s": 1 / med, "samples_s": ts}
    return out


def main() -> None:
    p = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=__doc__.split("\n\n", 1)[1],
    )
    p.add_argument("--profiles", default="state,valve_lite", help=f"of {', '.join(PROFILES)}")
    p.add_argument(
        "--methods", default=None, help=f"of {', '.join(METHODS)} (default: per profile)"
    )
    p.add_argument("--iters", type=int, default=None, help="timed updates per method")
    p.add_argument("--warmup", type=int, default=5)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument(
        "--adam", choices=("default", "foreach", "fused"), default="fused",
        help="torch.optim.Adam implementation for every method (recipes: fused)",
    )  # fmt: skip
    p.add_argument("--out", type=Path, default=RESULTS / "updates.json")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    results = {"threads": args.threads, "device": "cpu", "adam": args.adam, "profiles": {}}
    if args.out.exists():  # keep the profiles not rerun (each says its Adam)
        old = json.loads(args.out.read_text())
        for name, prof in old.get("profiles", {}).items():
            prof["config"].setdefault("adam", old.get("adam", "default"))
            results["profiles"][name] = prof
    header = (
        f"{'profile':11s}{'method':17s}{'ms/update':>10s}{'updates/s':>10s}"
        f"{'vs bare':>9s}{'vs sac':>8s}"
    )
    print(header)
    for name in args.profiles.split(","):
        prof = PROFILES[name]
        methods = args.methods.split(",") if args.methods else list(prof["methods"])
        iters = args.iters or prof["iters"]
        warmup = args.warmup if prof["image"] is None else min(args.warmup, 1)
        res = bench_profile(prof, iters, warmup, methods, args.adam)
        for m, r in res.items():
            if "bare" in res:
                r["ratio_vs_bare"] = r["ms_per_update"] / res["bare"]["ms_per_update"]
            if "sac" in res:
                r["ratio_vs_sac"] = r["ms_per_update"] / res["sac"]["ms_per_update"]
            print(
                f"{name:11s}{m:17s}{r['ms_per_update']:10.1f}{r['updates_per_s']:10.2f}"
                f"{r.get('ratio_vs_bare', float('nan')):9.2f}"
                f"{r.get('ratio_vs_sac', float('nan')):8.2f}",
                flush=True,
            )
        config = {k: v for k, v in prof.items() if k != "methods"}
        config |= {"iters": iters, "adam": args.adam}
        results["profiles"][name] = {"config": config, "methods": res}
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(results, indent=1))
    plot(results, args.out.with_suffix(".png"))
    print(f"wrote {args.out} and {args.out.with_suffix('.png')}")


def plot(results: dict, path: Path) -> None:
    """One panel per profile: ms per update of each method, labelled with its ratio vs bare."""
    from avail_torchrl.plotting import pyplot, save_figure

    plt = pyplot()
    profiles = results["profiles"]
    fig, axes = plt.subplots(1, len(profiles), figsize=(4.2 * len(profiles), 3.6), squeeze=False)
    for ax, (name, prof) in zip(axes[0], profiles.items()):
        methods = prof["methods"]
        names = list(methods)
        ms = [methods[m]["ms_per_update"] for m in names]
        bars = ax.barh(names, ms, color=["0.5" if m.startswith("bare") else "C0" for m in names])
        for bar, m in zip(bars, names):
            ratio = methods[m].get("ratio_vs_bare")
            if ratio is not None:
                ax.text(bar.get_width(), bar.get_y() + bar.get_height() / 2,
                        f" {ratio:.2f}x", va="center", fontsize=8)  # fmt: skip
        ax.set_xlim(0, 1.25 * max(ms))
        ax.invert_yaxis()
        ax.set_xlabel("ms per update (1 CPU thread)")
        ax.set_title(name, fontsize=10)
    fig.suptitle("DroQ update cost; labels: ratio vs bare PyTorch", fontsize=10)
    fig.tight_layout()
    save_figure(fig, path)


if __name__ == "__main__":
    main()
