"""tools/bench_swarm.py on two versions of the code, side by side in one run.

Exports a git revision (--before; by default where this branch left
``main``, so only this branch's changes are compared) into a temporary
directory, then runs that tree's ``tools/bench_swarm.py --json`` and this
tree's in turns, --runs times each, with the same arguments (everything after
``--``), and prints per figure the median of each side, its spread and the
ratio. Taking turns spreads the machine's other load over both sides; the
spread says how much it moved the figures.

    python tools/bench_compare.py --runs 3 -- --count 250 --duration 30 --no-zenoh
    python tools/bench_compare.py --before v0.1 --runs 3 -- --count 1000 --rate-cap 10 --duration 30 --no-zenoh

bench_swarm binds the ground station ports (14550, ...): run it where nothing
else uses them (on Linux, e.g. in a network namespace of its own).
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tarfile
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
FIGURES = (
    ("cpu_percent_per_vehicle", "CPU per vehicle (% of a core)", "{:.3f}"),
    ("cpu_percent", "CPU of all workers (% of a core)", "{:.0f}"),
    ("stalls", "stalls", "{:.0f}"),
    ("realtime_factor", "real-time factor", "{:.3f}"),
    ("vehicles_heard_on_gcs", "vehicles heard on the GCS port(s)", "{:.0f}"),
)


def export(revision: str, into: Path) -> Path:
    """The tree of ``revision`` (git archive), unpacked under ``into``."""
    archive = into / "tree.tar"
    with open(archive, "wb") as out:
        subprocess.run(["git", "-C", str(REPO), "archive", "--format=tar", revision], stdout=out, check=True)
    tree = into / "tree"
    tree.mkdir()
    with tarfile.open(archive) as tar:
        try:
            tar.extractall(tree, filter="data")
        except TypeError:           # Python before 3.11.4: no extraction filters (our own archive)
            tar.extractall(tree)
    return tree


def run_bench(tree: Path, bench_args: list[str]) -> dict:
    res = subprocess.run([sys.executable, str(tree / "tools" / "bench_swarm.py"), "--json", *bench_args],
                         cwd=tree, capture_output=True, text=True, timeout=3600)
    lines = [line for line in res.stdout.splitlines() if line.startswith("{")]
    if res.returncode != 0 or not lines:
        raise RuntimeError(f"bench_swarm in {tree} failed ({res.returncode}):\n{res.stdout[-2000:]}\n{res.stderr[-2000:]}")
    return json.loads(lines[-1])


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--before", default=None, help="git revision to compare against (default: merge-base with main)")
    p.add_argument("--runs", type=int, default=3)
    p.add_argument("bench_args", nargs=argparse.REMAINDER, help="-- then tools/bench_swarm.py's arguments")
    args = p.parse_args()
    bench_args = args.bench_args[1:] if args.bench_args[:1] == ["--"] else args.bench_args
    if args.before is None:
        args.before = subprocess.run(["git", "-C", str(REPO), "merge-base", "HEAD", "main"], capture_output=True,
                                     text=True, check=True).stdout.strip()
    results: dict[str, list[dict]] = {"before": [], "after": []}
    with tempfile.TemporaryDirectory(prefix="bench-compare-") as tmp:
        trees = {"before": export(args.before, Path(tmp)), "after": REPO}
        for r in range(args.runs):
            for side in ("before", "after"):
                results[side].append(run_bench(trees[side], bench_args))
                got = results[side][-1]
                print(f"run {r + 1}/{args.runs} {side}: {got['cpu_percent_per_vehicle']:.3f} % per vehicle, "
                      f"stalls {got['stalls']}, rtf {got['realtime_factor']:.3f}", file=sys.stderr, flush=True)
    print(f"bench_swarm {' '.join(bench_args)}; before = {args.before}, after = this tree; "
          f"{args.runs} runs each, taking turns (median, min..max)")
    print(f"{'':<36} {'before':>24} {'after':>24} {'after/before':>13}")
    for key, label, fmt in FIGURES:
        cells = []
        medians = []
        for side in ("before", "after"):
            values = [float(x[key]) for x in results[side]]
            medians.append(statistics.median(values))
            cells.append(f"{fmt.format(medians[-1])} ({fmt.format(min(values))}..{fmt.format(max(values))})")
        ratio = f"{medians[1] / medians[0]:.2f}" if medians[0] else "-"
        print(f"{label:<36} {cells[0]:>24} {cells[1]:>24} {ratio:>13}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
