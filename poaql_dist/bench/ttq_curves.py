"""Time to quality: the periodic evaluation of several runs against wall-clock minutes and env
steps, with the paper's Table II row and each run's first crossing marked.

    .venv/bin/python -m poaql_dist.bench.ttq_curves LABEL=METRICS.parquet ... --out docs/scaling-ttq.png

Prints one JSON line per run: the minute, env steps and updates at which its evaluation first
met the target (from the run's own quality_* columns when it has them, else recomputed from its
eval_* columns with the same rule, `config.QualityTarget.met`).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import pyarrow.parquet as pq

from poaql_dist.config import PAPER_TABLE_II, QualityTarget


def first_crossing(rows: list[dict], target: QualityTarget) -> dict | None:
    for r in rows:
        if r.get("quality_minute") is not None:
            return {"minute": r["quality_minute"], "env_steps": r["quality_env_steps"],
                    "updates": r["quality_updates"], "source": "recorded"}  # fmt: skip
        soc, complete = r.get("eval_soc"), r.get("eval_complete_rate")
        success = r.get("eval_success_rate")
        if (
            soc is not None
            and complete is not None
            and success is not None
            and target.met(soc, complete, success)
        ):
            return {"minute": r["wall_s"] / 60, "env_steps": r["env_steps"],
                    "updates": r["updates"], "source": "recomputed from eval_*"}  # fmt: skip
    return None


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", metavar="LABEL=METRICS.parquet")
    parser.add_argument("--out", required=True)
    args = parser.parse_args()
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    target = QualityTarget(*PAPER_TABLE_II["poaql"])
    fig, axes = plt.subplots(2, 3, figsize=(13, 7), sharey="col")
    keys = (("eval_soc", "SoC", target.soc), ("eval_complete_rate", "complete rate",
            target.complete), ("eval_success_rate", "success rate", target.success))  # fmt: skip
    for spec in args.runs:
        label, path = spec.split("=", 1)
        rows = [r for r in pq.read_table(path).to_pylist() if r.get("eval_soc") is not None]
        hit = first_crossing(rows, target)
        print(json.dumps({"run": label, "metrics": path, "time_to_quality": hit}))
        for col, (key, _, _) in enumerate(keys):
            for row_i, x_of in enumerate((lambda r: r["wall_s"] / 60, lambda r: r["env_steps"])):
                ax = axes[row_i][col]
                (line,) = ax.plot(
                    [x_of(r) for r in rows], [r[key] for r in rows], lw=1, label=label
                )
                if hit is not None:
                    x = hit["minute"] if row_i == 0 else hit["env_steps"]
                    ax.axvline(x, color=line.get_color(), ls=":", lw=1)
    for col, (_, name, level) in enumerate(keys):
        for row_i, xlabel in enumerate(("wall-clock minutes", "env steps")):
            ax = axes[row_i][col]
            ax.axhline(level, color="k", ls="--", lw=0.8, label="paper Table II")
            ax.set_xlabel(xlabel)
            ax.set_ylabel(name)
    axes[0][0].set_ylim(100, 250)
    axes[0][0].legend(fontsize=8)
    fig.suptitle("periodic evaluation (100 fixed instances of the training case); dotted: first "
                 "evaluation at or beyond the paper's POAQL row")  # fmt: skip
    fig.tight_layout()
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=100)


if __name__ == "__main__":
    main()
