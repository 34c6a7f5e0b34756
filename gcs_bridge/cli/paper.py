"""`mavquad paper`: rerun the paper's simulation offline (no network); CSV and PNG."""

from __future__ import annotations

import argparse
import csv
import sys
from pathlib import Path


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("paper", help="rerun the paper's simulation (Figs. 3-5) offline; write CSV and PNG")
    p.add_argument("--out", type=Path, default=Path("out"), help="directory for paper.csv and paper.png (default: out)")
    p.add_argument("--model", choices=["full", "reduced"], default="full",
                   help="full: Newton-Euler plant with motors (default); reduced: the paper's Eqs. 17-22")
    p.add_argument("--ideal-actuators", action="store_true", help="full plant, rotors reach their commanded speed at once")
    p.add_argument("--duration", type=float, default=6.0, help="simulated seconds (default 6)")
    p.set_defaults(func=run_paper_command)


def run_paper_command(args: argparse.Namespace) -> int:
    from vehicle.paper import CSV_COLUMNS, PaperScenario, run_paper
    from vehicle.plant import PlantModel

    if args.model == "reduced":
        if args.ideal_actuators:
            print("mavquad paper: --ideal-actuators applies to the full model; the reduced model has ideal actuators already",
                  file=sys.stderr)
        model = PlantModel.REDUCED
    else:
        model = PlantModel.IDEAL_ACTUATORS if args.ideal_actuators else PlantModel.FULL
    if not args.duration > 0:
        print(f"mavquad paper: --duration must be positive, got {args.duration}", file=sys.stderr)
        return 2
    scenario = PaperScenario(duration_s=args.duration)
    rows = run_paper(model, scenario=scenario)
    args.out.mkdir(parents=True, exist_ok=True)
    csv_path = args.out / "paper.csv"
    with csv_path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(CSV_COLUMNS)
        w.writerows([f"{x:.9g}" for x in row] for row in rows)
    late = [r for r in rows if r[0] >= 3.0]
    print(f"model: {model.value}; {len(rows)} rows over {rows[-1][0]:.1f} s")
    print(f"max |roll| after 3 s: {max(abs(r[1]) for r in late):.2e} rad; "
          f"max |pitch| after 3 s: {max(abs(r[2]) for r in late):.2e} rad; "
          f"max |z - z_d|: {max(abs(r[6] - scenario.z_ref_m) for r in rows) * 1000:.2f} mm")
    print(f"wrote {csv_path}")
    try:
        from vehicle.paper_plot import plot_paper
    except ImportError:
        print("no PNG: matplotlib is not installed; install the plot extra: pip install -e '.[plot]'")
        return 0
    png_path = args.out / "paper.png"
    plot_paper(rows, png_path, title=f"mavquad: paper scenario ({model.value} model)", z_ref_m=scenario.z_ref_m)
    print(f"wrote {png_path}")
    return 0


