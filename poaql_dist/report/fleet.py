"""The report of `poaql experiment fleet` (the jobs: evaluation/fleet_jobs.py): docs/fleet.md's
tables, the throughput and wait-map pictures, and RESULTS.md's "Warehouse fleets" section.

The report reads only the cells' files. `docs/results/fleet/` keeps what it needs: `cells.json`
(every cell's record, without its wait map), `waits.npz` (the wait maps of the cells in the
wait pictures, compressed) and the pictures, so `tests/test_fleet_experiment.py` rebuilds the
tables from committed files and a fresh clone redraws the pictures.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from poaql_dist.errors import UserError
from poaql_dist.evaluation import fleet_jobs
from poaql_dist.report import sections
from poaql_dist.report.markdown import Block

PLACE = sections.Place("fleet", "Warehouse fleets", "## Warehouse fleets")
CELLS_FILE = "cells.json"
THROUGHPUT_PNG = "fleet-throughput.png"
OVER_TIME_PNG = "fleet-over-time.png"
WAITS_FILE = "waits.npz"
ANCHOR_AGENTS = 10000
ANCHORS = {
    # SILLM (Jiang et al., ICRA 2025, arXiv 2410.21415), Table III: 10,000 agents, 3,200
    # steps, "uniform" instances, no rotation. WPPL is the LoRR 2023 winner run without
    # rotation there.
    "warehouse_large": {"WPPL": 42.83, "SILLM": 42.24},
    "sortation_large": {"WPPL": 44.28, "SILLM": 43.98},
}
REFERENCES = (
    "pibt",
    fleet_jobs.GUIDED_PIBT,
    fleet_jobs.TUNED_PIBT,
    fleet_jobs.SHIELD_PIBT,
    "greedy",
)
"""The planners' plays (everything else is a learned policy)."""


OWN_MOVES = ("pibt", fleet_jobs.GUIDED_PIBT, fleet_jobs.TUNED_PIBT)
"""PIBT making its own moves, under no guidance and under each guidance: the base of
`x PIBT`. Not SHIELD_PIBT, PIBT's ranking under another play's conflict rules."""


def _order(play: str) -> tuple[int, str]:
    shipped = (fleet_jobs.LIFELONG_PLAY, *fleet_jobs.FLEET_PLAYS)
    fixed = [*REFERENCES, *(name for name, _, _ in shipped)]
    return (fixed.index(play), "") if play in fixed else (len(fixed), play)


def _map_order(name: str) -> tuple[int, str]:
    """LoRR's maps first, in ANCHORS' order (the issue's), then any other by name."""
    known = list(ANCHORS)
    return (known.index(name), "") if name in known else (len(known), name)


def _by_map(rows: list[dict[str, Any]]) -> dict[str, list[dict[str, Any]]]:
    out: dict[str, list[dict[str, Any]]] = {}
    for r in sorted(rows, key=lambda r: (_map_order(r["map"]), r["agents"], _order(r["play"]))):
        out.setdefault(r["map"], []).append(r)
    return out


def _colours(rows: list[dict[str, Any]]) -> dict[str, str]:
    """One colour per play, the same in every panel and picture."""
    plays = sorted({r["play"] for r in rows}, key=_order)
    if len(plays) <= 10:
        return {play: f"C{k}" for k, play in enumerate(plays)}
    from matplotlib import colormaps
    from matplotlib.colors import to_hex

    # Past matplotlib's ten cycle colours, tab20's twenty (a checkpoint played beside the
    # shipped plays must not take PIBT's colour).
    return {play: to_hex(colormaps["tab20"](k % 20)) for k, play in enumerate(plays)}


def _threads(rows: list[dict[str, Any]]) -> str:
    counts = sorted({int(r.get("threads", 1)) for r in rows})
    return " or ".join(str(n) for n in counts) + (" thread" if counts == [1] else " threads")


def _horizons(rows: list[dict[str, Any]]) -> str:
    return ", ".join(str(h) for h in sorted({int(r["horizon"]) for r in rows}))


def tables_markdown(rows: list[dict[str, Any]]) -> str:
    """One table per map: every play at every agent count (throughput, its ratio to PIBT's
    on the same problem, time per step, memory), then the published anchors at 10,000
    agents."""
    lines: list[str] = []
    for name, cells in _by_map(rows).items():
        first = cells[0]
        # PIBT's run of the same problem: the same count, horizon and guidance (cells
        # written before guidance have none), by its own moves.
        pibt = {
            (r["agents"], r["horizon"], r.get("guidance", "none")): r["throughput"]
            for r in cells
            if r["play"] in OWN_MOVES
        }
        lines += [
            f"### {name}",
            "",
            f"{first['free_cells']:,} free cells; one lifelong env, goal rule `stay` (a task "
            f"is done on arrival), horizon {_horizons(cells)} steps, the uniform problem of "
            "each agent count (seed 0). Throughput = tasks completed per step over the "
            "horizon; x PIBT = over PIBT's on the same problem under the same guidance. Time: wall median (95th "
            f"percentile) and CPU median of `act` + `env.step`, torch on {_threads(cells)}.",
            "",
            "| agents | policy | throughput | x PIBT | waiting agents | ms per step (p95) "
            "| CPU ms | reset s | peak RSS MiB |",
            "|---|---|---|---|---|---|---|---|---|",
        ]
        for r in cells:
            base = pibt.get((r["agents"], r["horizon"], r.get("guidance", "none")))
            ratio = f"{r['throughput'] / base:.2f}" if base else "-"
            waiting = r["waits"] / max(r["steps"] * r["agents"], 1)
            lines.append(
                f"| {r['agents']:,} | {r['label']} | {r['throughput']:.2f} | {ratio} "
                f"| {waiting:.2f} | {r['ms_per_step_median']:,.1f} "
                f"({r['ms_per_step_p95']:,.1f}) | {r['cpu_ms_per_step_median']:,.1f} "
                f"| {r['reset_s']:.1f} | {r['rss_mib']:,.0f} |"
            )
        anchors = ANCHORS.get(name)
        if anchors:
            published = "; ".join(f"{k} {v:.2f}" for k, v in anchors.items())
            lines += [
                "",
                f"Published at {ANCHOR_AGENTS:,} agents and 3,200 steps on LoRR's uniform "
                f"instances without rotation (SILLM, arXiv 2410.21415, Table III): "
                f"{published} tasks per step (their instances, not ours: the same map, "
                "count and generator).",
            ]
        lines.append("")
    lines += [
        "Waiting agents: the share of agent-steps that ended on the cell they began on "
        "without completing a task.",
        "",
    ]
    return "\n".join(lines)


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _map_panels(maps: dict[str, Any]) -> tuple[Any, list[tuple[Any, tuple[str, Any]]]]:
    """A figure with one panel per map, side by side, and (panel, (map, cells)) pairs."""
    fig, axes = _pyplot().subplots(1, len(maps), figsize=(5.5 * len(maps), 4), squeeze=False)
    return fig, list(zip(axes[0], maps.items(), strict=True))


def _save(fig: Any, out: Path, dpi: int = 110, **savefig: Any) -> Path:
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=dpi, **savefig)
    _pyplot().close(fig)
    return out


def plot_throughput(rows: list[dict[str, Any]], out: Path) -> Path:
    """Throughput against agents, one panel per map, one line per play."""
    colour = _colours(rows)
    fig, panels = _map_panels(_by_map(rows))
    for ax, (name, cells) in panels:
        for play in sorted({r["play"] for r in cells}, key=_order):
            mine = sorted((r for r in cells if r["play"] == play), key=lambda r: r["agents"])
            ax.plot([r["agents"] for r in mine], [r["throughput"] for r in mine], "o-",
                    color=colour[play], label=play)  # fmt: skip
        for k, (anchor, value) in enumerate(ANCHORS.get(name, {}).items()):
            ax.plot(
                [ANCHOR_AGENTS],
                [value],
                "*^"[k % 2],
                color="k",
                markersize=11,
                label=f"{anchor} (published)",
            )
        ax.set_title(name)
        ax.set_xlabel("agents")
        ax.set_ylabel("tasks per step")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    return _save(fig, out)


def heat_pairs(rows: list[dict[str, Any]]) -> dict[str, list[dict[str, Any]]]:
    """Per map, the cells of the wait pictures (cells with a wait map only): at the largest
    count PIBT and some learned play both played, the cells `pictured` picks there."""
    out: dict[str, list[dict[str, Any]]] = {}
    mapped = [r for r in rows if r.get("heat_file") or r.get("wait_map")]
    for name, cells in _by_map(mapped).items():
        learned = {r["agents"] for r in cells if r["play"] not in REFERENCES}
        both = learned & {r["agents"] for r in cells if r["play"] == "pibt"}
        if both:
            n = max(both)
            out[name] = pictured([r for r in cells if r["agents"] == n])
    return out


def pictured(cells: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Of one map and count's cells: PIBT; the newest shipped learned play there
    (poaql-lifelong, then the fleet checkpoints in FLEET_PLAYS' order) and every other
    checkpoint's play; and, for each guidance those learned plays play under, PIBT under it.
    Three panels of a 500 x 140 map can be compared by eye, where one for every play could
    not: where plain PIBT jams, what the guidance changes, what the learned policy changes
    on top of it."""
    shipped = [name for name, _, _ in (fleet_jobs.LIFELONG_PLAY, *fleet_jobs.FLEET_PLAYS)]
    learned = [r for r in cells if r["play"] not in REFERENCES]
    newest = max(
        (r for r in learned if r["play"] in shipped),
        key=lambda r: shipped.index(r["play"]),
        default=None,
    )
    chosen = [r for r in learned if r["play"] not in shipped or r is newest]
    guided = {r.get("guidance") for r in chosen} - {None, "none"}
    planners = [
        r
        for r in cells
        if r["play"] == "pibt"
        or (
            r["play"] in (fleet_jobs.GUIDED_PIBT, fleet_jobs.TUNED_PIBT)
            and r.get("guidance") in guided
        )
    ]
    return sorted([*planners, *chosen], key=lambda r: _order(r["play"]))


def wait_key(r: dict[str, Any]) -> str:
    """A cell's name in `WAITS_FILE`."""
    return f"{r['play']}__{r['map']}__{r['agents']}"


def _wait_maps(
    cells: list[dict[str, Any]], archive: dict[str, np.ndarray]
) -> list[np.ndarray] | None:
    """Each cell's wait map, from its `.npy` or else from `archive` (the committed
    `waits.npz`) where the map there sums to the record's waits; None if one is missing."""
    heats = []
    for r in cells:
        kept = archive.get(wait_key(r))
        if r.get("heat_file"):
            heats.append(np.load(r["heat_file"]))
        elif kept is not None and int(kept.sum()) == r["waits"]:
            heats.append(kept)
        else:
            return None
    return heats


def plot_over_time(rows: list[dict[str, Any]], out: Path) -> Path:
    """Tasks per step in each window of `WINDOW` steps, one panel per map at the count of its
    wait pictures (else its largest), one line per play: the warm-up from the uniform start,
    and congestion building up where throughput falls."""
    from poaql_dist.evaluation.fleet_play import WINDOW

    pairs = heat_pairs(rows)
    colour = _colours(rows)
    fig, panels = _map_panels(_by_map(rows))
    for ax, (name, cells) in panels:
        n = pairs[name][0]["agents"] if name in pairs else max(r["agents"] for r in cells)
        for r in (r for r in cells if r["agents"] == n):
            windows = np.asarray(r["tasks_per_window"], dtype=np.float64)
            # The last window may be shorter than WINDOW steps.
            lengths = np.minimum(WINDOW, r["steps"] - WINDOW * np.arange(len(windows)))
            ax.plot(WINDOW * np.arange(len(windows)) + lengths, windows / lengths,
                    color=colour[r["play"]], label=r["play"])  # fmt: skip
        ax.set_title(f"{name}, {n:,} agents")
        ax.set_xlabel("step")
        ax.set_ylabel(f"tasks per step (windows of {WINDOW})")
        ax.set_ylim(bottom=0)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    return _save(fig, out)


def heat_png(name: str) -> str:
    return f"fleet-waits-{name}.png"


def plot_heat(
    cells: list[dict[str, Any]], waits: list[np.ndarray], obstacles: np.ndarray, out: Path
) -> Path:
    """The wait maps `waits` of `cells` (one map and count), one panel each, on one log colour
    scale; obstacles grey."""
    from matplotlib.colors import LogNorm

    plt = _pyplot()

    heats = [w.astype(np.float64) for w in waits]
    top = max(2.0, *(float(h.max()) for h in heats))  # a log scale needs vmax > vmin = 1
    h, w = obstacles.shape
    panel = 11 * h / w + 0.6  # inches: the map's aspect at 11 inches wide, and the title
    fig, axes = plt.subplots(len(cells), 1, figsize=(12.5, panel * len(cells)), squeeze=False)
    image = None
    for ax, r, heat in zip(axes[:, 0], cells, heats, strict=True):
        ax.imshow(np.where(obstacles, 0.5, np.nan), cmap="gray", vmin=0, vmax=1)
        shown = np.where(heat > 0, heat, np.nan)
        image = ax.imshow(shown, cmap="YlOrRd", norm=LogNorm(vmin=1, vmax=top))
        per = r["waits"] / max(r["steps"] * r["agents"], 1)
        ax.set_title(
            f"{r['play']}, {r['agents']:,} agents, {r['steps']} steps: "
            f"{r['throughput']:.2f} tasks per step, {per:.0%} of agent-steps waiting",
            fontsize=9,
        )
        ax.set_xticks([])
        ax.set_yticks([])
    if image is not None:
        fig.colorbar(image, ax=axes[:, 0].tolist(), label="agent-steps waiting on the cell",
                     shrink=0.8)  # fmt: skip
    return _save(fig, out, dpi=80, bbox_inches="tight")  # 880 pixels for LoRR's 500 columns


def write_report(root: Path, report: Path, artifacts: Path) -> Path | None:
    """Every cell under `root` into artifacts/cells.json, the pictures into `artifacts`, and
    the tables (with the pictures) between the markers of `report`; None without cells."""
    import os

    from poaql_dist.env.sources import read_map
    from poaql_dist.evaluation.fleet_jobs import collect

    rows = collect(root)
    if not rows:
        return None
    artifacts.mkdir(parents=True, exist_ok=True)
    # A restored record keeps its `wait_map`: it is in the picture an earlier run drew.
    kept = [
        {
            **{k: v for k, v in r.items() if k != "heat_file"},
            "wait_map": bool(r["heat_file"] or r.get("wait_map")),
        }
        for r in rows
    ]
    (artifacts / CELLS_FILE).write_text(json.dumps(kept, indent=1) + "\n")
    plot_throughput(rows, artifacts / THROUGHPUT_PNG)
    plot_over_time(rows, artifacts / OVER_TIME_PNG)
    archive_file = artifacts / WAITS_FILE
    archive: dict[str, np.ndarray] = {}
    if archive_file.is_file():
        with np.load(archive_file) as npz:
            archive = {k: npz[k] for k in npz.files}
    pairs = heat_pairs(rows)
    shown = {wait_key(r) for cells in pairs.values() for r in cells}
    kept_maps = {k: v for k, v in archive.items() if k in shown}
    for name, cells in pairs.items():
        png = artifacts / heat_png(name)
        waits = _wait_maps(cells, archive)
        if waits is not None:
            plot_heat(cells, waits, read_map(cells[0]["map_file"], "fleet map"), png)
            kept_maps.update(
                {wait_key(r): w.astype(np.int32) for r, w in zip(cells, waits, strict=True)}
            )
        elif not png.is_file():
            lost = ", ".join(f"{r['play']} {r['agents']}" for r in cells if not r["heat_file"])
            raise UserError(f"the wait maps of {name} ({lost}) are not under {root}, "
                             f"nor in {archive_file}, nor is an earlier {png.name}: "
                             "play those cells again")  # fmt: skip
        # Else a wait map is neither beside its record nor in the archive: the earlier run's
        # picture stays as it was drawn.
    if kept_maps:
        import io

        from poaql_dist.storage import write_bytes_atomic

        buffer = io.BytesIO()
        savez: Any = np.savez_compressed  # its stubs type **arrays as its allow_pickle flag
        savez(buffer, **kept_maps)
        write_bytes_atomic(archive_file, buffer.getvalue())
    sections.put_tables(report, PLACE, pictures(rows, os.path.relpath(artifacts, report.parent)))
    return report


def pictures(rows: list[dict[str, Any]], rel: str) -> str:
    """The tables, then the pictures linked from `rel` (the artifacts from the page)."""
    lines = [
        tables_markdown(rows),
        f"![throughput against agents]({rel}/{THROUGHPUT_PNG})",
        "",
        f"![throughput over the episode]({rel}/{OVER_TIME_PNG})",
        "",
    ]
    for name in heat_pairs(rows):
        lines += [f"![where agents wait on {name}]({rel}/{heat_png(name)})", ""]
    return "\n".join(lines)


def read_rows(artifacts: Path) -> list[dict[str, Any]] | None:
    path = artifacts / CELLS_FILE
    if not path.is_file():
        return None
    rows: list[dict[str, Any]] = json.loads(path.read_text())
    return rows or None


def results_block(artifacts: Path, report: Path, results: Path) -> Block:
    """RESULTS.md's fleet section, rebuilt from artifacts/cells.json; [] without it."""
    rows = read_rows(artifacts)
    if rows is None:
        return []
    link, rel = sections.links(report, artifacts, results)
    maps = " and ".join(_by_map(rows))
    made_by = (
        f"Made by `poaql experiment fleet` (issue 32): {maps}, one lifelong env per cell on a "
        "uniform LoRR problem, a task done on arrival (`env.goal_rule: stay`), no rotation; "
        f"the pictures and what falls short: [{report.as_posix()}]({link}); the cells: "
        f"`{rel}/{CELLS_FILE}`."
    )
    tables = tables_markdown(rows) + f"\n![throughput against agents]({rel}/{THROUGHPUT_PNG})\n"
    return sections.results_block(PLACE, made_by, tables)


def write_results_section(artifacts: Path, report: Path, results: Path) -> bool:
    """Replace the fleet section of `results` in place, or add it before the notes."""
    return sections.put_section(results, results_block(artifacts, report, results))


def report_tables(report: Path) -> str:
    return sections.report_tables(report, PLACE)
