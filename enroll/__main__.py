"""The `enroll` command's entry point (and `python -m enroll`).

It imports the CLI inside the Ctrl-C handler: loading open3d, h5py and OpenCV takes seconds on a
cold or busy machine, and a Ctrl-C then should be one line like any other, not a traceback.
"""

from __future__ import annotations

import sys


def main() -> int:
    try:
        from enroll.cli import main as cli_main
    except KeyboardInterrupt:
        sys.stderr.write("interrupted while starting: nothing was written\n")
        return 130
    return cli_main()


if __name__ == "__main__":
    sys.exit(main())
