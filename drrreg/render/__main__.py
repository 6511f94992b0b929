"""``python -m drrreg.render --check``: which headless GL platforms work here, each tried in a fresh process.

A package's ``__main__`` is imported by nobody else, so it runs fresh (``python -m drrreg.render.context``
would re-run a module that importing `drrreg` has loaded already)."""

import argparse
import os
import subprocess
import sys

from .context import PLATFORMS, GLUnavailableError, create_context


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m drrreg.render",
                                     description="Report the headless GL platforms that work.")
    parser.add_argument("--check", action="store_true", help="try every platform, each in a fresh process")
    parser.add_argument("--platform", choices=PLATFORMS, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.platform:  # child process: one platform
        try:
            create_context(args.platform)
        except GLUnavailableError as exc:
            print(f"{args.platform}: {exc}")
            return 1
        from OpenGL import GL

        print(f"{args.platform}: {GL.glGetString(GL.GL_VERSION).decode()} on {GL.glGetString(GL.GL_RENDERER).decode()}")
        return 0
    failed = 0
    for name in PLATFORMS:
        env = {k: v for k, v in os.environ.items() if k != "PYOPENGL_PLATFORM"}
        proc = subprocess.run([sys.executable, "-m", "drrreg.render", "--platform", name], capture_output=True,
                              text=True, env=env)
        lines = (proc.stdout or proc.stderr).strip().splitlines()
        print(lines[-1] if lines else f"{name}: failed")
        failed += proc.returncode != 0
    return 1 if failed == len(PLATFORMS) else 0


if __name__ == "__main__":
    sys.exit(main())
