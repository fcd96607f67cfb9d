"""Child process of the dashboard's background evaluation (see app/services/eval_panels.py).

    python -m app.services.evalworker --out DIR --options JSON MAP...

Runs ``backend.evaluation.evaluate`` on the maps, writes the `lsm eval` files into DIR (staged,
atomic) and prints ``PROGRESS <fraction> <message>`` lines, then ``DONE``; an error is one line
``ERROR <message>`` and exit code 2. Started with one compute thread and a lower priority, so the
interactive dashboard keeps the other core.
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
    ap.add_argument("maps", nargs="+")
    args = ap.parse_args(argv)
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    try:
        os.nice(10)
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

        res = evaluate(maps, encoder=args.encoder, force_encoder=args.force_encoder, jobs=1, progress=tick, **opts)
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
