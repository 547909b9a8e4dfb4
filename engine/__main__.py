"""``python -m engine COMMAND ...``: fit, evaluate, calibrate.

Each command lives in its own module, imported only when asked for, so ``--help`` and
errors are fast and a command's dependencies never load for another.
"""

from __future__ import annotations

import importlib
import sys

COMMANDS = {
    "fit": ("engine.cli", "fit the model to a point-cloud sequence, writing JSON Lines"),
    "evaluate": ("engine.evaluate", "synthesise clouds from BVH, score fits, write reports"),
    "calibrate": ("engine.calibrate", "estimate limb lengths and radii from a recording"),
    "smooth": ("engine.smooth", "smooth a fitted JSON Lines run within the joint limits"),
}


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help") or argv[0] not in COMMANDS:
        lines = ["usage: python -m engine COMMAND [options]", "", "commands:"]
        lines += [f"  {name:<10} {text}" for name, (_, text) in COMMANDS.items()]
        out = "\n".join(lines)
        if argv and argv[0] not in ("-h", "--help"):
            print(f"engine: unknown command {argv[0]!r}\n\n{out}", file=sys.stderr)
            return 2
        print(out)
        return 0
    module = importlib.import_module(COMMANDS[argv[0]][0])
    return int(module.main(argv[1:]) or 0)


if __name__ == "__main__":
    sys.exit(main())
