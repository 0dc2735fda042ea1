"""Write one synthetic drive in its own process (``generate_demo`` runs one per drive).

    python -m annotator.synth.worker '{"seed": 0, "route": "part1", "minutes": 3.0}' OUTDIR

Prints ``progress NAME DONE TOTAL`` lines while encoding and a final ``done {json paths}`` line.
"""

from __future__ import annotations

import json
import sys

from .drive import DriveConfig, write_drive


def main(argv: list[str] | None = None) -> int:
    """Entry point; returns the exit status."""
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 2:
        print("usage: python -m annotator.synth.worker CONFIG_JSON OUTDIR", file=sys.stderr)
        return 2
    cfg = DriveConfig(**json.loads(argv[0]))

    def report(name: str, done: int, total: int) -> None:
        print(f"progress {name} {done} {total}", flush=True)

    paths = write_drive(cfg, argv[1], cfg.route, report)
    print("done " + json.dumps({k: str(v) for k, v in paths.items()}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
