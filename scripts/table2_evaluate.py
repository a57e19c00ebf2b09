"""Table II with the analytic and the physics Evaluate side by side, over grasp slips: a markdown
table and a plot from the JSON files of ``jaxreorient table2 --json``.

    # the runs (one per Evaluate and slip; the same trials and seed):
    jaxreorient table2 --trials 50 --slip-deg S --evaluate analytic|physics --json docs/results/table2_50trials_slip{S}_{analytic,physics}.json
    # then:
    python scripts/table2_evaluate.py docs/results/table2_50trials_slip*_{analytic,physics}.json \
        --plot docs/images/table2_evaluate_slips.png

Every file must hold a Table II run of both cases with the same trials, seed, image size and
Case 2 starts; two files of one (Evaluate, slip) are refused. Prints, per slip, each object's
Case 1 and Case 2 success with either Evaluate, their means, the difference physics makes and
the median planning time per step.
"""

from __future__ import annotations

import argparse
import json
import sys

KEYS = ("trials", "seed", "size_px", "case2_starts", "max_steps")


def load(paths: list[str]) -> dict[tuple[float, str], dict]:
    """{(slip_deg, evaluate): the run's JSON}; SystemExit with one line on a bad file or set."""
    runs, first = {}, None
    for p in paths:
        try:
            with open(p) as f:
                d = json.load(f)
            s = d["settings"]
            key = (float(s["slip_deg"]), str(s["evaluate"]))
            same = {k: s.get(k) for k in KEYS}
            if not ("case1" in d and "case2" in d):
                raise KeyError("case1/case2")
        except (OSError, ValueError, KeyError, TypeError) as exc:
            sys.exit(f"table2_evaluate: {p} is not a Table II JSON of both cases ({exc})")
        if key in runs:
            sys.exit(f"table2_evaluate: two files for slip {key[0]:g} deg and {key[1]} Evaluate ({p})")
        if first is None:
            first = same
        elif same != first:
            sys.exit(f"table2_evaluate: {p} has settings {same}, the others {first}: run them alike")
        runs[key] = d
    return runs


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("json", nargs="+", help="table2 --json outputs")
    ap.add_argument("--plot", default=None, help="write the success by slip as a PNG here")
    args = ap.parse_args()
    runs = load(args.json)
    slips = sorted({s for s, _ in runs})
    objects = list(next(iter(runs.values()))["case1"]["per_object"])
    pct = lambda v: "n/a" if v is None else f"{100 * v:.0f} %"
    lines = ["| slip | object | case 1 analytic | case 1 physics | case 2 analytic | case 2 physics |",
             "|---|---|---|---|---|---|"]
    for slip in slips:
        a, p = runs.get((slip, "analytic")), runs.get((slip, "physics"))
        for obj in objects + ["**mean**"]:
            cells = []
            for case in ("case1", "case2"):
                for d in (a, p):
                    if d is None:
                        cells.append("not run")
                    elif obj == "**mean**":
                        cells.append(f"**{pct(d[case]['success_rate'])}**")
                    else:
                        cells.append(pct(d[case]["per_object"].get(obj)))
            lines.append(f"| {slip:g} deg | {obj.replace('_', ' ')} | " + " | ".join(cells) + " |")
    print("\n".join(lines))
    print()
    print("| slip | Evaluate | case 2 minus analytic (points) | planning per step, median: case 1 / case 2 |")
    print("|---|---|---|---|")
    for slip in slips:
        for ev in ("analytic", "physics"):
            d = runs.get((slip, ev))
            if d is None:
                continue
            a = runs.get((slip, "analytic"))
            diff = ("" if a is None or ev == "analytic"
                    else f"{100 * (d['case2']['success_rate'] - a['case2']['success_rate']):+.1f}")
            print(f"| {slip:g} deg | {ev} | {diff} | {d['case1']['ms_per_step_planning']:.0f} / "
                  f"{d['case2']['ms_per_step_planning']:.0f} ms |")
    if args.plot:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        import numpy as np

        fig, axes = plt.subplots(1, 2, figsize=(9, 3.4), sharey=True)
        width = 0.38
        for ax, case in zip(axes, ("case1", "case2")):
            x = np.arange(len(slips))
            for i, ev in enumerate(("analytic", "physics")):
                vals = [100 * runs[(s, ev)][case]["success_rate"] if (s, ev) in runs else np.nan for s in slips]
                bars = ax.bar(x + (i - 0.5) * width, vals, width, label=f"{ev} Evaluate")
                ax.bar_label(bars, fmt="%.0f", fontsize=8)
            ax.set_xticks(x, [f"{s:g} deg" for s in slips])
            ax.set_xlabel("grasp slip (std)")
            ax.set_title(f"Table II {case.replace('case', 'Case ')}, mean over objects")
            ax.set_ylim(0, 112)
        axes[0].set_ylabel("success, %")
        axes[0].legend(loc="lower left", fontsize=8)
        trials = next(iter(runs.values()))["settings"]["trials"]
        fig.suptitle(f"{trials} trials per object and case", fontsize=9)
        fig.tight_layout()
        import io

        from experiments.files import write_text

        buf = io.BytesIO()
        fig.savefig(buf, dpi=110, format="png")
        print(f"wrote {write_text(args.plot, buf.getvalue())}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
