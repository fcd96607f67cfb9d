"""Child process of the dashboard's background evaluation (see app/services/eval_panels.py).

    python -m app.services.evalworker --out DIR --options JSON [--partial PDIR] MAP...

Runs ``backend.evaluation.evaluate`` on the maps, writes the `lsm eval` files into DIR (staged,
atomic) and prints ``PROGRESS <fraction> <message>`` lines (the fraction only grows; the message
ends with the time left), then ``DONE``; an error is one line ``ERROR <message>`` and exit code 2.
With ``--partial PDIR`` the distinctness tables that are ready before the end (the intra rows, then
the W2 pairs as blocks finish: ``evaluate``'s ``partial``) are written to ``PDIR/partial-<n>.json``
(atomically) and announced by a line ``PARTIAL <path>``. The maps are read memory-mapped, so their
pages are the server's (one copy in memory). Runs ``--jobs`` compute threads (default 2: one per
core of a 2-core machine) at a lower priority (nice 10): the interactive server's threads, at the
normal priority, take a core whenever they need one (the scheduler weighs nice 0 about 9x nice 10),
so the dashboard stays responsive while the evaluation uses what is idle.
"""

from __future__ import annotations

import argparse
import json
import os
import sys


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", required=True)
    ap.add_argument("--options", default="{}")
    ap.add_argument("--encoder", default=None)
    ap.add_argument("--force-encoder", action="store_true")
    ap.add_argument("--partial", default=None, help="folder for the partial tables (PARTIAL lines)")
    ap.add_argument("--jobs", type=int, default=min(2, os.cpu_count() or 1),
                    help="compute threads (default: 2, or 1 on one core); niced, so the server's threads come first")
    ap.add_argument("--nice", type=int, default=10, help="niceness added to the process (default 10)")
    ap.add_argument("maps", nargs="+")
    args = ap.parse_args(argv)
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    try:
        os.nice(args.nice)
    except (AttributeError, OSError):
        pass
    from backend.errors import LSMError

    def say(line: str) -> None:
        sys.stdout.write(line.replace("\n", " ") + "\n")
        sys.stdout.flush()

    try:
        import torch

        torch.set_num_threads(1)
        from backend.evaluation import evaluate, staged_output, summary_dict, write_results
        from backend.io import read_map
        from backend.io.atomic import write_text_atomic
        from backend.jsonsafe import clean

        from app.report import write_report

        opts = json.loads(args.options)
        for k in ("modes", "resolutions"):
            if k in opts and opts[k] is not None:
                opts[k] = tuple(opts[k])
        maps = []
        for k, p in enumerate(args.maps):
            say(f"PROGRESS {0.02 * k / len(args.maps):.4f} reading {os.path.basename(p)}")
            maps.append(read_map(p, mmap=True))

        def tick(frac: float, msg: str):
            say(f"PROGRESS {0.02 + 0.93 * frac:.4f} {msg}")
            return True

        n_partial = [0]

        def partial(tables: dict) -> None:
            n_partial[0] += 1
            path = os.path.join(args.partial, f"partial-{n_partial[0]}.json")
            write_text_atomic(path, json.dumps(clean(tables), allow_nan=False))
            say(f"PARTIAL {path}")

        res = evaluate(maps, encoder=args.encoder, force_encoder=args.force_encoder, jobs=args.jobs, progress=tick,
                       partial=partial if args.partial else None, **opts)
        say("PROGRESS 0.96 writing the results")
        tables = summary_dict(res)
        with staged_output(args.out) as tmp:
            write_results(res, tmp)
            write_report(tables, tmp, simulated=res.simulated, images=False)
        say("DONE")
        return 0
    except LSMError as e:
        say(f"ERROR {e}")
        return 2
    except KeyboardInterrupt:
        say("ERROR interrupted")
        return 130


if __name__ == "__main__":
    sys.exit(main())
