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


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The parser of every sub-command, or of ``command`` alone: `lsm info` then imports only
    app/commands/info.py and what it needs (no query, samples or server code: describing a map
    takes a fraction of a second); `lsm --help` and an unknown name import them all."""
    p = argparse.ArgumentParser(prog="lsm", description="LSM Inspector: evaluate and explore latent semantic maps.")
    from backend import __version__

    p.add_argument("--version", action="version", version=f"lsm-inspector {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name in [command] if command in COMMANDS else COMMANDS:
        try:
            mod = importlib.import_module(f"app.commands.{name}")
        except ModuleNotFoundError as e:
            if e.name == f"app.commands.{name}":
                continue  # command not built yet
            raise
        mod.register(sub)
    return p


def _command(argv: list[str]) -> str | None:
    """The sub-command named by ``argv`` (its first argument that is not an option), if any."""
    return next((a for a in argv if not a.startswith("-")), None)


def main(argv: list[str] | None = None) -> int:
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
    from backend.errors import LSMError

    argv = sys.argv[1:] if argv is None else list(argv)
    parser = build_parser(_command(argv))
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
