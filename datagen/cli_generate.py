"""``polar6d generate CONFIG --out DIR``: render (or resume) a BOP + polarimetric dataset."""

from __future__ import annotations

import argparse


def _int_at_least(minimum: int):
    """An argparse type: an integer >= ``minimum``, with a message naming the bound."""

    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if v < minimum:
            raise argparse.ArgumentTypeError(f"expected an integer >= {minimum}, got {v}")
        return v

    return parse


_positive_int, _nonneg_int = _int_at_least(1), _int_at_least(0)


def _fraction(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not 0.0 <= v <= 1.0:
        raise argparse.ArgumentTypeError(f"expected a fraction in [0, 1], got {v}")
    return v


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("config", help="scene config (YAML, see scenes/README.md)")
    parser.add_argument("--out", required=True, help="dataset folder (created; rerun the command to resume)")
    parser.add_argument(
        "--frames", type=_positive_int, help="render at most N frames of the plan (default: all)"
    )
    parser.add_argument(
        "--workers", type=_nonneg_int, help="worker processes (default: one per core; 0 = in this process)"
    )
    parser.add_argument("--seed", type=_nonneg_int, help="override the config's dataset seed")
    parser.add_argument(
        "--executor", choices=["local", "ray"], default="local", help="local processes or Ray"
    )
    parser.add_argument("--address", help="Ray cluster address (default: start a local Ray)")
    parser.add_argument(
        "--render-threads", type=_positive_int, help="Dr.Jit threads per worker (default: cores / workers)"
    )
    parser.add_argument(
        "--validate",
        choices=["all", "sample", "off"],
        default="all",
        help="physics checks per frame (AoLP vs normals, Stokes inequality): all frames, every 10th, or off",
    )
    parser.add_argument(
        "--min-agreement",
        type=_fraction,
        help="warn about frames whose AoLP agreement on opaque objects is below this fraction (e.g. 0.85)",
    )
    parser.add_argument(
        "--strict", action="store_true", help="fail (exit 1) instead of warning (--min-agreement)"
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    from .runner import generate

    # a GenerateError (a Polar6dError) is the CLI's one-line input error
    res = generate(
        args.config,
        args.out,
        frames=args.frames,
        workers=args.workers,
        seed=args.seed,
        executor=args.executor,
        ray_address=args.address,
        render_threads=args.render_threads,
        validate=args.validate,
        min_agreement=args.min_agreement,
        fail_below=False,
        progress=not args.no_progress,
    )
    print(
        f"{res.root}: {res.n_rendered} frame(s) rendered, {res.n_resumed} kept from earlier runs"
        + (f", {res.n_redone} redone (missing/corrupt files)" if res.n_redone else "")
        + (f", {res.n_failed} failed (see dataset.json)" if res.n_failed else "")
        + f"; {res.n_selected} of {res.n_planned} planned frames in {res.seconds:.1f} s"
    )
    if res.low_agreement:
        print(f"{len(res.low_agreement)} frame(s) below AoLP agreement {args.min_agreement}")
        if args.strict:
            return 1
    return 1 if res.n_failed and args.strict else 0
