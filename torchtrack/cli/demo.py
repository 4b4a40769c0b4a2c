"""``torchtrack demo``: the whole system on built-in data, into a report folder."""

from __future__ import annotations

import argparse


def add_parser(sub) -> None:
    p = sub.add_parser("demo", help="run the end-to-end demo on built-in data",
                       description="Run the whole pipeline on built-in synthetic data and write a report folder.",
                       epilog="example: torchtrack demo --out out/demo",
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default="out/demo", help="report folder (default: out/demo)")
    p.add_argument("--quick", action="store_true", help="short clips and small database (for tests)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--device", default="cpu", help="cpu or cuda")
    p.add_argument("--rerun", default=None, metavar="OUT.rrd",
                   help="also write the personalised track as a Rerun recording (extra: torchtrack[viewer])")
    p.add_argument("--rerun-spawn", action="store_true", help="open the Rerun viewer and stream the track to it")
    p.set_defaults(func=run)


def run(args) -> int:
    from ..demo import run_demo

    report = run_demo(args.out, quick=args.quick, seed=args.seed, device=args.device, rerun=args.rerun,
                      rerun_spawn=args.rerun_spawn)
    print((report.out / "summary.md").read_text())
    return 0
