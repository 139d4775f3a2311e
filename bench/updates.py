"""Updates per second: DroQLoss vs TorchRL's SACLoss vs bare PyTorch, same networks and batch.

One update = loss forward, backward of the summed losses, one Adam step and the soft target
update (tau 0.005). Profiles:

- ``state``: state-only networks (state 29, action 22: ValvePickup-v0), batch 256;
- ``pixel84``: the paper's networks at 84 x 84 x 6 (two cameras) + state 29, action 22,
  batch 256 (seconds per update on a CPU core: a few iterations);
- ``lite48``: the CPU profile of the Lite recipes: 48 x 48 x 6 + state 8, action 4, batch 128.

Methods (all on the networks of :func:`avail_torchrl.modules.actor_critic.make_droq_networks`):

- ``bare``: a hand-written PyTorch DroQ/SAC update of the same modules (two critic copies
  called in a Python loop, shared encoder, one random shift of s and of s', TanhNormal
  written out, critic frozen for the actor loss) - what TorchRL's machinery is compared to;
- ``droq_m1``: :class:`~avail_torchrl.objectives.droq.DroQLoss` with M = L = 1 (vmapped
  critics); ``droq_m1_novmap``: the same with ``deactivate_vmap=True``;
- ``droq``: DroQLoss with its defaults M = L = 2 (DrQ);
- ``sac``: TorchRL's :class:`~torchrl.objectives.SACLoss` (squared error) on the same
  networks. With pixels, SACLoss cannot share one encoder between actor and critics: it is
  given the critic as ``encoder -> head`` and the actor as ``encoder -> head`` (the policy),
  so each of the two critics gets its own encoder copy and the actor backpropagates into its
  own (no random shift). That is what a plain SACLoss user gets.

Goals (issue 6): TorchRL machinery <= 15 % over bare PyTorch (``droq_m1 / bare``), DroQ
with M = L = 1 <= 1.2 x SAC's update (``droq_m1 / sac``).

Usage::

    OMP_NUM_THREADS=1 python bench/updates.py                      # all profiles
    OMP_NUM_THREADS=1 python bench/updates.py --profiles state --iters 40

Writes ``bench/results/updates.json``.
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
from avail_torchrl.objectives.droq import DroQLoss
from avail_torchrl.transforms.random_shift import random_shift

RESULTS = Path(__file__).parent / "results"

PROFILES = {
    # name: image size (None: state only), state dim, action dim, batch, timed iterations
    "state": {"image": None, "state": 29, "action": 22, "batch": 256, "iters": 30},
    "pixel84": {"image": 84, "state": 29, "action": 22, "batch": 256, "iters": 2},
    "lite48": {"image": 48, "state": 8, "action": 4, "batch": 128, "iters": 6},
}
METHODS = ("bare", "droq_m1", "droq_m1_novmap", "droq", "sac")
TAU, GAMMA, LR = 0.005, 0.99, 3e-4


def make_batch(p: dict) -> TensorDict:
    n, image = p["batch"], p["image"]
    obs = {"state": torch.randn(n, p["state"])}
    nxt = {"state": torch.randn(n, p["state"])}
    if image:
        for d in (obs, nxt):
            for cam in ("cam0", "cam1"):
                d[cam] = torch.randint(0, 255, (n, image, image, 3), dtype=torch.uint8)
    nxt["reward"] = torch.randn(n, 1)
    nxt["done"] = torch.zeros(n, 1, dtype=torch.bool)
    nxt["terminated"] = torch.zeros(n, 1, dtype=torch.bool)
    return TensorDict(
        {**obs, "action": torch.rand(n, p["action"]) * 2 - 1, "next": nxt}, batch_size=[n]
    )


def make_nets(p: dict):
    spec = Bounded(-1.0, 1.0, (p["action"],))
    pixel_keys = ("cam0", "cam1") if p["image"] else ()
    return make_droq_networks(
        spec, pixel_keys=pixel_keys, image_size=p["image"] or 84, state_dim=p["state"]
    )


# -- TorchRL losses ------------------------------------------------------------------------
def torchrl_step(p: dict, method: str):
    torch.manual_seed(0)
    nets = make_nets(p)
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
            deactivate_vmap=method.endswith("novmap"),
        )
    loss.make_value_estimator(gamma=GAMMA)
    updater = SoftUpdate(loss, tau=TAU)
    optim = torch.optim.Adam(loss.parameters(), lr=LR)

    def step(td):
        out = loss(td)
        (out["loss_qvalue"] + out["loss_actor"] + out["loss_alpha"]).backward()
        optim.step()
        optim.zero_grad(set_to_none=True)
        updater.step()

    return step


# -- bare PyTorch ----------------------------------------------------------------------------
def _mlp(module: nn.Module) -> nn.Module:
    """The nn.MLP inside a TensorDictModule / ValueOperator."""
    return module.module


def bare_step(p: dict):
    """The same update written with plain PyTorch modules and tensors."""
    torch.manual_seed(0)
    nets = make_nets(p)
    encoder = nets.encoder.module if nets.encoder is not None else None
    actor_mlp = nets.actor.module[0][0].module
    extractor = nets.actor.module[0][1].module
    critics = nn.ModuleList([copy.deepcopy(_mlp(nets.qvalue)) for _ in range(2)])
    targets = copy.deepcopy(critics).requires_grad_(False)
    log_alpha = torch.zeros((), requires_grad=True)
    target_entropy = -float(p["action"])
    params = [*critics.parameters(), *actor_mlp.parameters(), log_alpha]
    if encoder is not None:
        params += list(encoder.parameters())
    optim = torch.optim.Adam(params, lr=LR)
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


def bench_profile(name: str, p: dict, iters: int, warmup: int, methods) -> dict:
    td = make_batch(p)
    steps = {m: bare_step(p) if m == "bare" else torchrl_step(p, m) for m in methods}
    for step in steps.values():
        for _ in range(warmup):
            step(td.clone())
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
        out[m] = {"ms_per_update": 1000 * med, "updates_per_s": 1 / med, "samples_ms": ts}
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--profiles", default="state,lite48,pixel84")
    p.add_argument("--methods", default=",".join(METHODS))
    p.add_argument("--iters", type=int, default=None, help="timed updates per method")
    p.add_argument("--warmup", type=int, default=1)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", type=Path, default=RESULTS / "updates.json")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    methods = args.methods.split(",")
    results = {"threads": args.threads, "device": "cpu", "profiles": {}}
    header = f"{'profile':9s}{'method':16s}{'ms/update':>11s}{'updates/s':>11s}{'vs bare':>9s}{'vs sac':>8s}"
    print(header)
    for name in args.profiles.split(","):
        prof = PROFILES[name]
        iters = args.iters or prof["iters"]
        warmup = args.warmup if name != "state" else max(args.warmup, 5)
        res = bench_profile(name, prof, iters, warmup, methods)
        for m, r in res.items():
            if "bare" in res:
                r["ratio_vs_bare"] = r["ms_per_update"] / res["bare"]["ms_per_update"]
            if "sac" in res:
                r["ratio_vs_sac"] = r["ms_per_update"] / res["sac"]["ms_per_update"]
            print(
                f"{name:9s}{m:16s}{r['ms_per_update']:11.1f}{r['updates_per_s']:11.2f}"
                f"{r.get('ratio_vs_bare', float('nan')):9.2f}{r.get('ratio_vs_sac', float('nan')):8.2f}",
                flush=True,
            )
        results["profiles"][name] = {"config": prof | {"iters": iters}, "methods": res}
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(results, indent=1))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
