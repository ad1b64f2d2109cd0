"""``python -m sb3_dfbt``: the ``sb3-dfbt`` command."""

from sb3_dfbt.cli import main

if __name__ == "__main__":
    raise SystemExit(main())
