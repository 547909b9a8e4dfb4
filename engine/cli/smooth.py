"""``python -m engine smooth IN.jsonl --output OUT.jsonl``: smooth a fitted run.

The filters are ``engine.fitting.smooth``; this module is their command line only.
"""

from __future__ import annotations

from ..errors import EngineError
from ..fitting.smooth import METHODS, _check_strength, error_curve, smooth_file, write_curve
from .common import Parser, UsageError, check_writable, command, refuse_overwrite

PROG = "python -m engine smooth"


def build_parser() -> Parser:
    ap = Parser(prog=PROG, description="Smooth a fitted JSON Lines run (parameter curves, "
                "within joint limits).")
    ap.add_argument("input", help="JSON Lines from `python -m engine fit`")
    ap.add_argument("--output", required=True, help="smoothed JSON Lines to write")
    ap.add_argument("--strength", type=float, default=0.5, help="0 (off) .. 1 (strongest)")
    ap.add_argument("--method", choices=METHODS, default="savgol")
    ap.add_argument("--curve", help="also write the per-frame error curve as CSV")
    return ap


def _smooth(args) -> int:
    """Smooth the run for the parsed options."""
    try:
        _check_strength(args.strength)
    except ValueError as exc:
        raise UsageError(f"{PROG}: --{exc}") from None
    refuse_overwrite(PROG, args.output, input=args.input)
    refuse_overwrite(PROG, args.curve, input=args.input)
    check_writable(PROG, args.output)
    check_writable(PROG, args.curve, "--curve")
    try:
        frames = smooth_file(args.input, args.output, args.strength, method=args.method)
        curve = error_curve(frames)
        if args.curve:
            write_curve(args.curve, curve)
    except (ValueError, OSError) as exc:
        raise EngineError(str(exc)) from None
    bad = curve["frame"][curve["bad"]].tolist()
    print(
        f"smoothed {len(frames)} frames (strength {args.strength}, {args.method}); "
        f"max shift {1000.0 * curve['shift'].max():.1f} mm; "
        f"flagged frames: {bad if bad else 'none'}"
    )
    return 0


def main(argv: list[str] | None = None) -> int:
    return command(argv, build_parser, _smooth)
