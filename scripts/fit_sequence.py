"""The headless pipeline from a checkout: ``hpso_addon.headless`` (``blender --command hpso_fit``
where the extension is installed).

    blender --background --python-exit-code 1 --python scripts/fit_sequence.py -- INPUT ...
    .venv/bin/python scripts/fit_sequence.py INPUT ...    # where the bpy module is installed

The options and what the pipeline does: ``hpso_addon/headless.py``.
"""

from __future__ import annotations

import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from hpso_addon.headless import main, parse_args, script_argv  # noqa: E402, F401 - tests

if __name__ == "__main__":
    code = main(prog="fit_sequence")
    if code:
        sys.exit(code)
