"""The `prhea` command (also `python -m prhea`): loads the command line, then runs it.

Loading it takes a second or two (MuJoCo, SciPy, Gymnasium). A Ctrl-C in that time is held
back until the imports are done, then stops the command with one line, as it does later
(`prhea.cli.main`)."""

from __future__ import annotations

import os
import sys

from prhea.stopping import interrupts_after


def main() -> int:
    try:
        with interrupts_after():
            from prhea.cli import main as run
    except KeyboardInterrupt:
        print("prhea: interrupted while starting; nothing was done", file=sys.stderr)
        return 130
    except RuntimeError as exc:  # MuJoCo refuses, at import, a MUJOCO_GL it does not know
        if "MUJOCO_GL" not in str(exc):
            raise
        print(
            f"prhea: error: MuJoCo does not know MUJOCO_GL={os.environ.get('MUJOCO_GL')!r}; "
            "use egl (headless, the default), osmesa or glfw, or unset it",
            file=sys.stderr,
        )
        return 2
    return run()


if __name__ == "__main__":
    sys.exit(main())
