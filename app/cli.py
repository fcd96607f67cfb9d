"""The `lsm` command line. Each sub-command lives in app/commands/<name>.py and exposes
``register(subparsers)``, which adds its parser and sets ``func=run`` (``run(args) -> int``).

Every user-facing error is a ``backend.LSMError``: printed as one line, exit code 2.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

# Sub-command modules, in the order `lsm --help` lists them.
COMMANDS = ["info", "query", "importers", "samples", "eval", "figure", "serve"]


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="lsm", description="LSM Inspector: evaluate and explore latent semantic maps.")
    from backend import __version__

    p.add_argument("--version", action="version", version=f"lsm-inspector {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name in COMMANDS:
        try:
            mod = importlib.import_module(f"app.commands.{name}")
        except ModuleNotFoundError as e:
            if e.name == f"app.commands.{name}":
                continue  # command not built yet
            raise
        mod.register(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
    from backend.errors import LSMError

    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except LSMError as e:
        print(f"lsm {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"lsm {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
