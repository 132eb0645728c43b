"""Chart of ``tools.lookdev_cost``'s budget and cutoff variants over several samples (their
``cost.json``): FLIP against the converged Cycles over Cycles-16's (under 1 meets issue 13's
FLIP part; the bars span the same ratio against each converged half alone: the reference's
grain) and Cycles-16's CPU over the
frame's (20x is the goal), against the metaball count (over the file's) and against the cutoff.

    .venv/bin/python -m tools.lookdev_chart RUN_FOLDER_OR_COST_JSON... --out docs/images/lookdev/budget.png
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def series(rows: dict, prefix: str):
    """[(x, FLIP ratio, (low, high) ratio, x Cycles-16)] of the ``as run`` row and the rows named
    ``prefix X``, sorted by x (the budget fraction or the cutoff; the file's is 1 and 1e-3)."""
    c16 = rows["cycles 16"]["flip_vs_converged"]
    c16_halves = rows["cycles 16"].get("flip_vs_halves") or [c16]
    out = []
    for name, row in rows.items():
        if name == "as run":
            x = 1.0 if prefix == "budget" else 1e-3
        elif name.startswith(prefix + " "):
            x = float(name.split()[1])
        else:
            continue
        halves = [a / b for a, b in zip(row.get("flip_vs_halves") or [row["flip_vs_converged"]],
                                        c16_halves, strict=False)]
        out.append((x, row["flip_vs_converged"] / c16, (min(halves), max(halves)),
                    row["x_cycles_16"], row["metaballs"]))
    return sorted(out)


def main(argv=None):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", type=Path)
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args(argv)
    fig, axes = plt.subplots(2, 2, figsize=(10, 7))
    for path in args.runs:
        folder = path.parent if path.is_file() else path  # a folder: its cost.json
        rows = json.loads((path if path.is_file() else path / "cost.json").read_text())
        for r, (prefix, label) in enumerate((("budget", "metaballs over the sample's"),
                                             ("cutoff", "billboard cutoff (optical depth)"))):
            pts = series(rows, prefix)
            if len(pts) < 2:
                continue
            xs = [p[0] for p in pts]
            ys = [p[1] for p in pts]
            line, = axes[r, 0].plot(xs, ys, marker="o", label=folder.name)
            axes[r, 0].vlines(xs, [p[2][0] for p in pts], [p[2][1] for p in pts],
                              color=line.get_color(), alpha=0.5, lw=3)
            axes[r, 1].plot(xs, [p[3] for p in pts], marker="o", label=folder.name)
            for ax in axes[r]:
                ax.set_xlabel(label)
                if prefix == "cutoff":
                    ax.set_xscale("log")
    for r in range(2):
        axes[r, 0].axhline(1.0, color="k", ls="--", lw=0.8)
        axes[r, 0].set_ylabel("FLIP CloudMatrix / FLIP Cycles-16")
        axes[r, 1].axhline(20.0, color="k", ls="--", lw=0.8)
        axes[r, 1].set_ylabel("x Cycles-16 (CPU, fastest)")
        axes[r, 0].legend(fontsize=8)
    fig.tight_layout()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=80)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
