"""``cosim`` (and ``python -m cosim``): the command line, with a Ctrl-C during its start, while
the modules load, taken as every later one is (``cosim: interrupted``, exit 130)."""

from __future__ import annotations

import sys


def main() -> int:
    try:
        from cosim.cli import main as cli_main
    except KeyboardInterrupt:
        print("cosim: interrupted", file=sys.stderr)
        return 130
    return cli_main()


if __name__ == "__main__":
    sys.exit(main())
