"""``avail-milestones``: validate, look at and capture milestone sets.

Examples::

    avail-milestones validate my_task
    avail-milestones show my_task -o sheet.png
    avail-milestones capture --camera 0 --camera 1 --milestones reach,grasp,lift --out my_task
    avail-milestones capture --env avail_torchrl/ValvePickup-v0 --out valve_set --n 300
    avail-milestones capture --env avail_torchrl/ValvePickupLite-v0 --out lite_set \\
        --env-arg privileged_state=true     # states with the valve pose (state-only runs)
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

import yaml

from avail_torchrl.milestones.format import MilestoneSet, MilestoneSetError, load_milestone_set

EXIT_INVALID = 2


def summary(ms: MilestoneSet) -> str:
    """A per-milestone table: images, cameras, size, states, next milestone."""
    h, w, c = ms.image_shape
    counts = ms.counts()
    rows = [f"{ms.root}: {ms.graph.num_milestones} milestones, cameras {', '.join(ms.cameras)}"]
    rows.append(f"{'#':>2}  {'milestone':<16}{'images':>7}  {'size':<9}{'T':>5}  next")
    for z, m in enumerate(ms.graph.milestones):
        rows.append(
            f"{z:>2}  {m.name:<16}{counts[m.name]:>7}  {f'{w}x{h}x{c}':<9}{m.horizon:>5}  {m.next}"
        )
    rows.append(
        f"state: {ms.state_dim if ms.state_dim is not None else 'none'}; "
        f"extra labelled states: {ms.labelled.numel()}"
    )
    return "\n".join(rows)


def _validate(args: argparse.Namespace) -> int:
    print(summary(load_milestone_set(args.dir)))
    return 0


def _show(args: argparse.Namespace) -> int:
    from avail_torchrl.milestones.contact_sheet import contact_sheet

    ms = load_milestone_set(args.dir)
    print(f"wrote {contact_sheet(ms, args.output, samples=args.samples, seed=args.seed)}")
    return 0


def _capture(args: argparse.Namespace) -> int:
    args.image_size_given = args.image_size is not None
    if args.image_size is None:
        args.image_size = 84
    if args.env:
        from avail_torchrl.envs.milestone_sampler import capture_from_env

        kwargs = {}
        for item in args.env_arg:
            key, sep, value = item.partition("=")
            if not sep:
                print(
                    f"avail-milestones capture: --env-arg {item!r} must be KEY=VALUE",
                    file=sys.stderr,
                )
                return EXIT_INVALID
            kwargs[key] = yaml.safe_load(value)
        if args.image_size_given:
            kwargs.setdefault("image_size", args.image_size)
        out = capture_from_env(args.env, args.out, n=args.n, seed=args.seed, **kwargs)
        print(summary(load_milestone_set(out)))
        return 0
    if not args.camera:
        print("avail-milestones capture: give --camera (one or more) or --env", file=sys.stderr)
        return EXIT_INVALID
    if not args.milestones:
        print("avail-milestones capture: give --milestones name1,name2,...", file=sys.stderr)
        return EXIT_INVALID
    from avail_torchrl.milestones.capture import MilestoneCapture, stdin_keys

    names = [n.strip() for n in args.milestones.split(",") if n.strip()]
    session = MilestoneCapture(args.camera, args.out, names, image_size=args.image_size)
    session.run(stdin_keys(), log=lambda msg: print(msg, file=sys.stderr, flush=True))
    try:
        print(summary(load_milestone_set(args.out)))
    except MilestoneSetError as err:  # e.g. a milestone still without snapshots
        print(f"captured so far; not yet a valid set:\n{err}", file=sys.stderr)
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="avail-milestones", description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("validate", help="check a milestone set and print its summary")
    p.add_argument("dir")
    p.set_defaults(func=_validate)

    p = sub.add_parser("show", help="write a labelled contact sheet of a milestone set")
    p.add_argument("dir")
    p.add_argument("-o", "--output", default="contact_sheet.png")
    p.add_argument("--samples", type=int, default=4, help="images per milestone and camera")
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=_show)

    p = sub.add_parser("capture", help="capture milestone snapshots (cameras or a simulated env)")
    p.add_argument("--out", required=True, help="milestone-set folder to write")
    p.add_argument(
        "--camera", action="append", default=[], help="device index or URL; repeat per camera"
    )
    p.add_argument("--milestones", help="comma-separated milestone names (camera capture)")
    p.add_argument(
        "--image-size", type=int, default=None, help="image side (default 84; --env: the env's)"
    )
    p.add_argument("--env", help="gymnasium id of a simulated task to sample milestones from")
    p.add_argument("--n", type=int, default=300, help="examples per milestone (--env)")
    p.add_argument(
        "--env-arg",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="keyword for the simulated env (--env), e.g. privileged_state=true; repeatable",
    )
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=_capture)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except MilestoneSetError as err:
        print(f"avail-milestones: {err}", file=sys.stderr)
        return EXIT_INVALID
    except OSError as err:
        print(f"avail-milestones: {err}", file=sys.stderr)
        return EXIT_INVALID


if __name__ == "__main__":
    sys.exit(main())
