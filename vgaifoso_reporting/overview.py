"""The one table of every result: six tasks by four algorithms and the two controls, from the committed
report archives alone.

    vgaifoso report docs/results --overview --out docs/results

Each cell is one report's default config at the poster's demo count (10), from the report whose runs all
ran their budget (none stopped at a target), then with the largest step budget for it, then the most
held-out finals, then the most seeds (runs of different reports are never pooled): its held-out final
(mean, 95% interval), seeds and budget, and the poster's number beside it. Where a smaller budget holds
more seeds, that row follows in the same cell, so a first seed at 1M does not hide five at 300k.
Variants and other demo counts stay in their own reports, linked per row.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from .paper_numbers import PAPER_ENV_STEPS, PAPER_NUM_DEMOS, paper_number
from vgaifoso_core.algorithms import ALGORITHMS, CONTROLS
from .report import RESULTS_FILE, TableRow, find_runs, fmt_interval, group_runs, table_row
from vgaifoso_experiments.run_archive import ARCHIVE_DIR, dedupe_runs

OVERVIEW_FILE = "README.md"
TASKS = ("Swimmer-v5", "HalfCheetah-v5", "Hopper-v5", "Walker2d-v5", "InvertedDoublePendulum-v5", "InvertedPendulum-v5")
"""Rows, in the order that says most first: no termination (only imitation scores), then the tasks whose
episodes end when the robot falls, then the pendulums, where survival alone reaches the expert."""
COLUMNS = (*(a for a in ALGORITHMS if a not in CONTROLS), *CONTROLS)


def archives_under(root: Path) -> list[Path]:
    """The report archives (`DIR/runs/`) below `root`, in a stable order."""
    return sorted(p for p in Path(root).glob(f"*/{ARCHIVE_DIR}") if p.is_dir())


def _budget(steps: int) -> str:
    return f"{steps / 1e6:g}M" if steps >= 1_000_000 else f"{steps / 1e3:g}k"


def _rank(row: TableRow) -> tuple[bool, int, int, int]:
    """No run stopped at a target (a stopped run's final is the first evaluation above the target, a
    maximum by construction), then the largest budget, then the most held-out finals, then the most runs."""
    n = len(row.series.runs)
    return row.stopped == 0, max(row.series.budgets), n - row.not_held_out, n


def _candidates(rows: Sequence[TableRow]) -> dict[tuple[str, str], list[TableRow]]:
    """Per (env, algo): the default-config rows at the poster's demo count that have a final."""
    out: dict[tuple[str, str], list[TableRow]] = {}
    for r in rows:
        s = r.series
        if s.default_config and s.num_demos == PAPER_NUM_DEMOS and r.final is not None:
            out.setdefault((s.env, s.algo), []).append(r)
    return out


def pick_cells(rows: Sequence[TableRow]) -> dict[tuple[str, str], TableRow]:
    """Per (env, algo): the default-config row at the poster's demo count that ranks first (`_rank`).
    Each row is one report's: runs of different reports (other code, other days) are never pooled."""
    return {key: max(rs, key=_rank) for key, rs in _candidates(rows).items()}


def pick_more_seeded(rows: Sequence[TableRow]) -> dict[tuple[str, str], TableRow]:
    """Per (env, algo): the row at a budget smaller than its cell's (`pick_cells`) that holds more seeds,
    where there is one (the most seeds, then the largest budget), so that a cell showing two seeds at 1M
    also shows the five at 300k beside it."""
    out = {}
    for key, rs in _candidates(rows).items():
        lead = max(rs, key=_rank)
        wider = [r for r in rs if r.stopped == 0 and max(r.series.budgets) < max(lead.series.budgets)
                 and len(r.series.runs) > len(lead.series.runs)]
        if wider:
            out[key] = max(wider, key=lambda r: (len(r.series.runs), max(r.series.budgets)))
    return out


def _row_text(row: TableRow, source: str | None) -> str:
    """One row's part of a cell: its final, seeds, budget, marks and report link."""
    s = row.series
    n, seeds = len(s.runs), len({r.seed for r in s.runs})
    runs = f"{n} seed{'s' if n != 1 else ''}" if seeds == n else f"{n} runs of {seeds} seeds"
    parts = [fmt_interval(row.final), runs, _budget(max(s.budgets))]
    if row.not_held_out:
        parts.append(f"‡{row.not_held_out}")
    if row.stopped:
        parts.append(f"stopped at the target {row.stopped}/{len(s.runs)}")
    if source:
        parts.append(f"[{source}]({source}/{RESULTS_FILE})")
    return " · ".join(parts)


def cell_text(row: TableRow | None, env: str, algo: str, source: str | None = None,
              also: TableRow | None = None, also_source: str | None = None) -> str:
    """A cell: its row, then `also` (a smaller budget's row with more seeds) after a semicolon, then the
    poster's number."""
    paper = paper_number(env, algo, PAPER_NUM_DEMOS)
    poster = f" (poster {paper.label()})" if paper else ""
    if row is None:
        return f"no archived run{poster}"
    texts = [_row_text(row, source)] + ([_row_text(also, also_source)] if also is not None else [])
    return "; ".join(texts) + poster


def overview_markdown(rows: dict[str, list[TableRow]]) -> str:
    """The table from each report folder's rows (folder name, relative to the table -> its rows)."""
    source = {id(r): name for name, rs in rows.items() for r in rs}
    every = [r for rs in rows.values() for r in rs]
    cells = pick_cells(every)
    more_seeded = pick_more_seeded(every)
    sources = {env: sorted(name for name, rs in rows.items() if any(r.series.env == env for r in rs))
               for env in {r.series.env for r in every}}
    header = ["task", *COLUMNS, "reports"]
    lines = [
        "# All results",
        "",
        "Drawn by `vgaifoso report THIS_FOLDER --overview --out THIS_FOLDER` from the report archives "
        f"(`*/{ARCHIVE_DIR}/`) committed beside this file, and nothing else. Each cell: the default config with "
        f"{PAPER_NUM_DEMOS} video demos, from runs that ran their whole budget where an archive holds such, at the "
        "largest step budget (where a smaller budget holds more seeds, its cell follows after a semicolon), its "
        "held-out final normalized "
        "return (0 = uniform random actions, 1 = the demonstrations; mean and 95% Student-t interval over seeds), the "
        "seeds and the budget. ‡k: k runs predate the held-out final evaluation, and their last periodic evaluation "
        "stands in; *stopped at the target*: runs that ended at their first evaluation at or above 0.95, so short of "
        "their budget. The poster: Karnan, Torabi, Warnell and Stone, *Adversarial Imitation Learning from Video using "
        f"a State Observer* (ICRA 2022) and its poster, read off the plots, `-v2` envs at {PAPER_ENV_STEPS / 1e6:g}M "
        "steps (HalfCheetah as an average return). The controls score without looking at the demonstrations: read "
        "each imitator against them. Variants, other demo counts and the learning curves are in each row's reports.",
        "",
        "| " + " | ".join(header) + " |",
        "|" + "---|" * len(header),
    ]
    for env in TASKS:
        links = ", ".join(f"[{name}]({name}/{RESULTS_FILE})" for name in sources.get(env, [])) or "-"
        texts = []
        for algo in COLUMNS:
            cell, also = cells.get((env, algo)), more_seeded.get((env, algo))
            texts.append(cell_text(cell, env, algo, source.get(id(cell)), also, source.get(id(also))))
        lines.append("| " + " | ".join([env, *texts, links]) + " |")
    others = sorted({r.series.env for r in every} - set(TASKS))
    if others:
        lines += ["", f"Archives also hold runs on {', '.join(others)}, which this table does not show."]
    return "\n".join(lines) + "\n"


def make_overview(root: str | Path, out_dir: str | Path, target: float = 0.95) -> Path:
    """Write `out_dir/README.md` from the archives below `root`; returns its path. Nothing is archived:
    the inputs are archives already."""
    root = Path(root)
    archives = archives_under(root)
    if not archives:
        raise ValueError(f"{root}: no report archives ({ARCHIVE_DIR}/ folders one level down) to draw from")
    rows: dict[str, list[TableRow]] = {}
    for archive in archives:
        records, _notes = find_runs([archive])
        records, _repeated = dedupe_runs(records)
        rows[archive.parent.name] = [table_row(s, target) for s in group_runs(records)]
    out = Path(out_dir) / OVERVIEW_FILE
    out.write_text(overview_markdown(rows))
    return out
