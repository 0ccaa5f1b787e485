"""Safety benchmark: same as ``aircap bench safety [--episodes N] [--seed S] [--json]
[--backend compiled|python]`` (the compiled filter is the default; ``python``, the
reference, for the before/after comparison in one sitting)."""

import sys

from aircap.cli import main

if __name__ == "__main__":
    sys.exit(main(["bench", "safety", *sys.argv[1:]]))
