"""Watch a trained controller: run a saved swing-up policy noise-free from rest and write it as an animated GIF.

    ctrnn-play runs/seed0/policy.pt --seconds 20 --out swingup.gif
    ctrnn-play swingup-seed13 --seconds 20                    # the controller shipped with the package
    ctrnn-play runs/sac_swingup/ctrnn/seed0/policy.pt         # a SAC or PPO recipe's actor on the swing-up

POLICY is a policy file (a swing-up run writes ``policy.pt``, its first balanced
network, else its best noise-free one, and ``final_policy.pt`` per learner; the SAC
and PPO recipes write their actor's ``policy.pt``) or the name of a shipped one;
it is read without running anything it carries, and a policy whose weights
are not finite (a diverged run's) is refused. The GIF
shows the pendulum to scale, a clock, and the traces of the angle, the torque
U, the value V (a learner's) and the context or memory unit most correlated with the hidden speed.
The command prints the run's return and whether it balanced: *balanced* is the
product's test on the first 6 s (its last 2 s all within 10 degrees of
upright), *robust* the same over the last 15 s of 20 s.
"""
from __future__ import annotations

import math
from pathlib import Path

import torch

from .._io import WriteError
from ..analysis.animation import CONTROL_PERIOD, gif_bytes, write_swingup_gif
from ..lifecycle.cli import CommandParser, check_run_arguments, out_problem
from ..lifecycle.limits import check_memory
from ..modules import load_policy
from ..modules.policy import shipped_policies

CPU_ONLY = "a policy plays on the CPU: use --device cpu"


def _verdict(value: bool | None, too_short: str) -> str:
    return too_short if value is None else ("yes" if value else "no")


def main(argv: list[str] | None = None) -> int:
    """Parses the command line, renders the GIF, prints the scores; a bad argument or file exits 2 (argparse)."""
    parser = CommandParser(description=__doc__)
    parser.add_argument("policy", type=Path, metavar="POLICY", help="a policy file (policy.pt, final_policy.pt)")
    parser.add_argument("--seconds", type=float, default=20.0, help="length of the run (default 20 s)")
    parser.add_argument("--out", type=Path, default=Path("swingup.gif"), help="the GIF to write (default swingup.gif)")
    parser.add_argument("--fps", type=float, default=10.0, help="frames per second, at most 20 (default 10)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    parser.add_argument("--device", default="cpu", help="where the policy runs: cpu (default)")
    args = parser.parse_args(argv)
    check_run_arguments(parser, args, cpu_only=CPU_ONLY)

    steps = args.seconds / CONTROL_PERIOD
    if not (math.isfinite(args.seconds) and args.seconds > 0 and abs(steps - round(steps)) < 1e-6):
        parser.error(f"--seconds must be a positive multiple of {CONTROL_PERIOD} s, got {args.seconds}")
    if not (math.isfinite(args.fps) and 0 < args.fps <= 1 / CONTROL_PERIOD):
        parser.error(f"--fps must lie in (0, {1 / CONTROL_PERIOD:g}], got {args.fps}")
    shipped = shipped_policies()
    if not args.policy.exists() and str(args.policy) in shipped:  # a controller installed with the package
        args.policy = shipped[str(args.policy)]
    if not args.policy.exists():
        parser.error(f"{args.policy}: no such policy file (nor a shipped one: {', '.join(sorted(shipped))})")
    if not args.policy.is_file():
        parser.error(f"{args.policy}: a folder, not a policy file")
    if args.out.is_dir():
        parser.error(f"--out {args.out}: a folder; name the GIF to write (e.g. {args.out / 'swingup.gif'})")
    if not args.out.parent.is_dir():
        parser.error(f"--out {args.out}: the folder {args.out.parent} does not exist")
    problem = out_problem(args.out.parent)
    if problem is not None:
        parser.error(f"--out {args.out}: cannot write there: {problem}")
    try:
        check_memory(gif_bytes(args.seconds, args.fps), f"--seconds {args.seconds:g} at --fps {args.fps:g}")
    except MemoryError as err:
        parser.error(str(err))
    torch.set_num_threads(args.threads)
    try:
        policy = load_policy(args.policy)
    except ValueError as err:  # load_policy names the file and what is wrong with it
        parser.error(str(err).strip().splitlines()[0])
    except Exception as err:  # noqa: BLE001 - a policy file of this format that does not build
        parser.error(f"{args.policy}: not a loadable policy file ({type(err).__name__}: "
                     f"{str(err).strip().splitlines()[0] if str(err).strip() else ''})")

    try:
        out = write_swingup_gif(policy, args.out, seconds=args.seconds, fps=args.fps)
    except WriteError as err:
        parser.exit(1, f"{parser.prog}: error: {err}\n")
    print(f"return: {out['return']:.6f} over {args.seconds:g} s ({out['steps']} steps"
          + (", over-rotated" if out["over_rotated"] else "") + ")")
    print(f"balanced: {_verdict(out['balanced'], 'n/a (shorter than a 6 s trial)')} "
          f"(the first 6 s: the last 2 s within 10 degrees of upright)")
    print(f"robust: {_verdict(out['robust_balanced'], 'n/a (shorter than 20 s)')} "
          f"(the first 20 s: the last 15 s within 10 degrees of upright)")
    print(f"wrote {args.out} ({out['frames']} frames, {out['render_s']:.1f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
