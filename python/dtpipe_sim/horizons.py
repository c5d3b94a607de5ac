"""Two `dtpipe eval` reports of one policy on the same starts at two horizons, compared.

    python -m dtpipe_sim.horizons SHORT.json LONG.json

Prints each report's successes, whether the two agree episode by episode up to the shorter
horizon (they must, when only `--horizon` differs: episode i's env and sampling seeds follow i
alone), how many of the short run's timeouts the long run turns into successes by each
hundred steps, and how many of the short run's successes came late (after 75% and 90% of its
horizon). What `results/can-*-horizon/results.md` quote.

Not a statistics tool: the intervals are in the reports (`dtpipe eval` prints them).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def load(path: Path) -> tuple[int, dict[int, dict]]:
    """The report's horizon and its first target's episodes by index."""
    report = json.loads(path.read_text())
    if not report.get("complete", False):
        raise SystemExit(f"{path}: a partial report (\"complete\": false)")
    results = report["results"]
    if len(results) != 1:
        raise SystemExit(f"{path}: {len(results)} targets; compare single-target reports")
    return report["horizon"], {e["episode"]: e for e in results[0]["episodes"]}


def compare(short_path: Path, long_path: Path) -> list[str]:
    short_h, short = load(short_path)
    long_h, long = load(long_path)
    if short_h >= long_h:
        raise SystemExit(
            f"{short_path} (horizon {short_h}) is not shorter than {long_path} ({long_h})"
        )
    if short.keys() != long.keys():
        raise SystemExit(f"{short_path} and {long_path} hold different episodes")

    def within(e: dict, horizon: int) -> bool:
        return e["success"] and e["steps"] <= horizon

    lines = [
        f"horizon {h}: {sum(e['success'] for e in eps.values())}/{len(eps)} succeed"
        for h, eps in ((short_h, short), (long_h, long))
    ]
    differ = [
        i
        for i in short
        if short[i]["seed"] != long[i]["seed"]
        or within(short[i], short_h) != within(long[i], short_h)
        or (short[i]["success"] and short[i]["steps"] != long[i]["steps"])
    ]
    lines.append(
        f"episode by episode up to step {short_h}: "
        + ("the same" if not differ else f"{len(differ)} differ (episodes {differ[:10]})")
    )
    timeouts = [i for i in short if not short[i]["success"]]
    marks = list(range(short_h + 100, long_h, 100)) + [long_h]
    by = ", ".join(f"{sum(within(long[i], m) for i in timeouts)} by step {m}" for m in marks)
    lines.append(f"of the {len(timeouts)} that fail at {short_h}: {by}")
    steps = [e["steps"] for e in short.values() if e["success"]]
    late = ", ".join(
        f"{sum(s > short_h * f for s in steps)} after step {int(short_h * f)}" for f in (0.75, 0.9)
    )
    lines.append(f"of the {len(steps)} successes at {short_h}: {late}")
    return lines


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("short", type=Path, help="the report at the shorter horizon")
    parser.add_argument("long", type=Path, help="the same policy and starts at a longer one")
    args = parser.parse_args(argv)
    print("\n".join(compare(args.short, args.long)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
