"""CLI flags of the query options, generated from ``backend.query.query_schema()``.

``--mode`` lists the registered modes; every option of the schema becomes one flag spelled by its
``cli`` name (or its name with dashes): a choice or number takes a value, a texts option takes
comma-separated phrases, a bool whose default is True becomes ``--no-<name>`` and one whose
default is False ``--<name>``. The help of a flag says which modes read it. A mode or an option
added to backend/query shows up here without editing this file.
"""

from __future__ import annotations

import argparse

from backend.errors import LSMError
from backend.query import QueryParams, TruthParams, query_schema

DEST = "qopt:"  # argparse dest prefix of the generated flags (cannot clash with a command's own)


def _spelling(o: dict) -> str:
    return o.get("cli") or o["name"].replace(".", "-").replace("_", "-")


def _flag(o: dict) -> str:
    """The flag of option ``o`` as typed on the command line."""
    if o["type"] == "bool":
        return f"--no-{_spelling(o)}" if o["default"] else f"--{_spelling(o)}"
    return f"--{_spelling(o)}"


def _default_text(o: dict) -> str:
    d = o["default"]
    return ",".join(d) if isinstance(d, list) else f"{d}"


def _add(group, o: dict, used_by: list[str], n_modes: int) -> None:
    who = "" if len(used_by) in (0, n_modes) else f"{', '.join(used_by)} mode{'s' if len(used_by) > 1 else ''}: "
    dest = DEST + o["name"]
    if o["type"] == "bool":
        group.add_argument(_flag(o), dest=dest, action="store_false" if o["default"] else "store_true",
                           default=o["default"], help=f"{who}{'turn off: ' if o['default'] else ''}{o['help']}")
    elif o["type"] == "choice":
        group.add_argument(_flag(o), dest=dest, choices=o["choices"], default=o["default"],
                           help=f"{who}{o['help']} (default {_default_text(o)})")
    elif o["type"] == "float":
        group.add_argument(_flag(o), dest=dest, type=float, default=o["default"], metavar="X",
                           help=f"{who}{o['help']} (default {_default_text(o)})")
    else:  # texts
        default = f" (default {_default_text(o)})" if o["default"] else ""
        group.add_argument(_flag(o), dest=dest, default=None, metavar="A,B",
                           help=f"{who}{o['help']}, comma-separated{default}")


def add_query_arguments(parser: argparse.ArgumentParser) -> None:
    """``--mode`` and one flag per query option (methods.md §2)."""
    schema = query_schema()
    modes = schema["modes"]
    names = [m["name"] for m in modes]
    g = parser.add_argument_group("query options (methods.md §2)")
    g.add_argument("--mode", dest=DEST + "mode", choices=names, default=schema["default_mode"],
                   help="query mode (default %(default)s): " + "; ".join(f"{m['name']}: {m['help']}" for m in modes))
    for o in schema["options"]:
        _add(g, o, [m["name"] for m in modes if o["name"] in m["options"]], len(modes))


def add_truth_arguments(parser: argparse.ArgumentParser) -> None:
    """The ground-truth flags (the truth options that have a CLI spelling: ``--gt``, ``--include-void``)."""
    g = parser.add_argument_group("ground truth (methods.md §3.1)")
    for o in query_schema()["truth"]:
        if o.get("cli"):
            _add(g, o, [], 0)


def _flags() -> dict[str, str]:
    """Schema name -> flag, to name the flag in an error."""
    s = query_schema()
    return {"mode": "--mode", **{o["name"]: _flag(o) for o in s["options"] + s["truth"]}}


def _values(args: argparse.Namespace) -> dict:
    return {k[len(DEST):]: v for k, v in vars(args).items() if k.startswith(DEST) and v is not None}


def _renamed(e: LSMError) -> LSMError:
    """The error of a schema name re-raised with the flag's name as its field."""
    return LSMError(e.detail, path=e.path, field=_flags().get(e.field, e.field), status=e.status)


def params_from_args(args: argparse.Namespace, text: str | None = None) -> QueryParams:
    """The :class:`QueryParams` of parsed flags (``text``: default ``args.text``)."""
    flat = {k: v for k, v in _values(args).items() if not k.startswith("gt.")}
    try:
        return QueryParams.from_dict({"text": getattr(args, "text", "") if text is None else text, **flat})
    except LSMError as e:
        raise _renamed(e) from None


def truth_from_args(args: argparse.Namespace) -> TruthParams:
    """The :class:`TruthParams` of parsed flags: the given labels, else the query's own label (auto)."""
    flat = {k[len("gt."):]: v for k, v in _values(args).items() if k.startswith("gt.")}
    try:
        if flat.get("labels") is not None:
            labels = TruthParams(labels=flat["labels"]).labels  # checked, comma-separated -> tuple
            if labels:
                flat["mode"] = "labels"
        return TruthParams.from_dict(flat)
    except LSMError as e:
        raise _renamed(e) from None
