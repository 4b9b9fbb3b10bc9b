"""The experiment report, from run folders alone: three figures and a Markdown table.

    vgaifoso report RUN_DIR_OR_SWEEP_ROOT... --out DIR

- `learning_curves.png` (the paper's Fig. 4): average true return of the deterministic policy vs env
  steps, one panel per env, mean over seeds and a 95% t-interval band; the controls dashed.
- `demo_count.png` (Fig. 3): final normalized return vs demonstration trajectories, bars per algorithm.
- `observer_l2.png` (Fig. 5): the observer's mean L2 error on the expert's held-out states per observer
  update (= iteration).
- `results.md`: per env and algorithm, the final normalized return (mean, 95% interval, IQM over seeds)
  beside the paper's number, whether the survival-bias controls already reach the expert, and the env
  steps to first reach the target (0.95).

A run's "final" value is its held-out final evaluation (summary.json's `final_eval`: episodes on seeds
that neither training nor the periodic evaluations use, `evaluation.held_out_evaluation`); a run that has
none (still running, or made before it was recorded) falls back on its last periodic evaluation, and the
table marks it. A run stopped at a target is marked as such: its steps are no budget it ran. Runs of one (env, algo, demo count) whose configs differ beyond the seed and the
evaluation/checkpoint/stop settings are kept apart as variants, labelled by the keys that differ.
"""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from vgaifoso_core import config as config_mod
from vgaifoso_core.algorithms import ALGORITHMS, CONTROLS
from vgaifoso_core.config import ConfigError, TrainConfig
from vgaifoso_core.evaluation import FINAL_EVAL_KEY, figure_text
from .paper_numbers import PAPER_ENV_STEPS, PAPER_NUM_DEMOS, paper_number
from vgaifoso_experiments.run_archive import ARCHIVE_DIR, check_nothing_dropped, dedupe_runs, write_archive
from vgaifoso_experiments.stats import Curve, Interval, aggregate_curves, first_reaching, iqm, t_interval
from vgaifoso_core.run_folder import CONFIG_FILE, METRICS_FILE, RunFolder
from vgaifoso_experiments.sweep_spec import flatten

CURVES_FILE = "learning_curves.png"
VARIANT_CURVES_FILE = "learning_curves_variants.png"
DEMO_COUNT_FILE = "demo_count.png"
OBSERVER_FILE = "observer_l2.png"
RESULTS_FILE = "results.md"
LAST_EVALS = 5  # the table's steadier score: each run's mean over its last 5 evaluations

# Keys that do not make two runs different experiments: the seed, and how often a run is looked at,
# saved and stopped (a run stopped at the target still says what it reached, and when).
VARIANT_IGNORED_KEYS = ("seed", "eval_every", "eval_episodes", "final_eval_episodes", "checkpoint_every",
                        "stop_at_normalized_return", "device", "torch_threads", "expert_algo")
VARIANT_IGNORED_PREFIXES = ("sac.",)
# A run's step budget. Runs that differ only in it are one experiment: some stopped early at the target,
# some were trained on with `--resume --total-steps`. They share a row unless a seed would be there twice.
BUDGET_KEY = "total_steps"

_COLORS = dict(zip(ALGORITHMS, ("tab:red", "tab:blue", "tab:green", "tab:purple", "tab:grey", "tab:brown")))


# -- reading run folders -------------------------------------------------------------------------


@dataclass(frozen=True)
class RunRecord:
    """What one run folder says: its config, its metrics rows, and its summary when it finished."""

    path: Path
    config: TrainConfig
    rows: tuple[dict, ...]
    summary: dict | None

    @property
    def algo(self) -> str:
        return self.config.algo

    @property
    def env(self) -> str:
        return self.config.env.id

    @property
    def seed(self) -> int:
        return self.config.seed

    @property
    def num_demos(self) -> int:
        return int(self.summary["num_demos"]) if self.summary and "num_demos" in self.summary else self.config.num_demos

    @property
    def complete(self) -> bool:
        return self.summary is not None

    @property
    def evals(self) -> list[dict]:
        """The evaluation rows, in order."""
        return [r for r in self.rows if "normalized_return" in r]

    @property
    def held_out(self) -> dict | None:
        """The held-out final evaluation, where the run recorded one (summary.json's `final_eval`)."""
        return (self.summary or {}).get(FINAL_EVAL_KEY)

    @property
    def stopped_early(self) -> bool:
        """Whether the run ended at a target before its budget (`stop_at_normalized_return`)."""
        return bool((self.summary or {}).get("stopped_early"))

    @property
    def final_normalized(self) -> float | None:
        """The held-out final evaluation's normalized return; without one, the last periodic evaluation's."""
        if self.held_out is not None:
            return float(self.held_out["normalized_return"])
        evals = self.evals
        return float(evals[-1]["normalized_return"]) if evals else None

    def last_mean_normalized(self, k: int) -> float | None:
        """Mean normalized return of the last k evaluations (fewer if the run has fewer): steadier than
        the final one where a policy's score swings from evaluation to evaluation (Hopper). None for a
        run stopped at its target: its last evaluations are the climb, not where it settled."""
        evals = self.evals[-k:]
        if not evals or self.stopped_early:
            return None
        return float(np.mean([r["normalized_return"] for r in evals]))

    @property
    def final_return(self) -> float | None:
        if self.held_out is not None:
            return float(self.held_out["mean_return"])
        evals = self.evals
        return float(evals[-1]["eval_mean_return"]) if evals and "eval_mean_return" in evals[-1] else None

    @property
    def env_steps(self) -> int:
        return int(self.rows[-1]["env_steps"]) if self.rows else 0

    @property
    def wall_time_s(self) -> float:
        if self.summary and "wall_time_s" in self.summary:
            return float(self.summary["wall_time_s"])
        return float(self.rows[-1].get("wall_time_s", math.nan)) if self.rows else math.nan

    def steps_to(self, target: float) -> int | None:
        """Env steps of the first evaluation at or above target (normalized), or None."""
        evals = self.evals
        hit = first_reaching([r["env_steps"] for r in evals], [r["normalized_return"] for r in evals], target)
        return None if hit is None else int(hit)

    def return_curve(self) -> Curve:
        evals = [r for r in self.evals if "eval_mean_return" in r]
        return Curve(tuple(float(r["env_steps"]) for r in evals), tuple(float(r["eval_mean_return"]) for r in evals),
                     hold_last=self.complete)

    def observer_curve(self) -> Curve:
        rows = [r for r in self.rows if "observer_l2_error_expert" in r]
        return Curve(tuple(float(r["iteration"]) for r in rows), tuple(float(r["observer_l2_error_expert"]) for r in rows))


def load_run(run_dir: Path) -> RunRecord:
    """One run folder; raises ValueError with the reason when it cannot be read."""
    run_dir = Path(run_dir)
    folder = RunFolder(run_dir)
    try:
        cfg = config_mod.load_toml(folder.config)
    except ConfigError as exc:
        raise ValueError(f"its {CONFIG_FILE} does not load ({exc})") from None
    try:
        return RunRecord(run_dir, cfg, tuple(folder.metrics_rows()), folder.read_summary())
    except (OSError, ValueError) as exc:
        raise ValueError(str(exc)) from None


def find_runs(paths: Iterable[str | Path]) -> tuple[list[RunRecord], list[str]]:
    """The run folders given, or found below the folders given (any folder holding metrics.jsonl),
    and notes on what was left out and why."""
    records, notes, seen = [], [], set()
    for p in paths:
        p = Path(p)
        if not p.exists():
            raise FileNotFoundError(f"{p} does not exist")
        found = [p] if (p / METRICS_FILE).is_file() else sorted(m.parent for m in p.rglob(METRICS_FILE))
        if not found:
            notes.append(f"{p}: no run folders (no {METRICS_FILE}) found there")
        for run_dir in found:
            key = run_dir.resolve()
            if key in seen:
                continue
            seen.add(key)
            try:
                records.append(load_run(run_dir))
            except ValueError as exc:
                notes.append(f"{run_dir}: left out: {exc}")
    return records, notes


# -- grouping ------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Series:
    """The runs (seeds) of one algorithm on one env at one demo count, and one config variant."""

    env: str
    algo: str
    num_demos: int
    variant: str
    runs: tuple[RunRecord, ...]
    # The variant less its step budget, where one seed under two budgets split the runs (None: the variant).
    config_variant: str | None = None

    @property
    def label(self) -> str:
        return f"{self.algo} [{self.variant}]" if self.variant else self.algo

    @property
    def default_config(self) -> bool:
        """Whether these runs are their group's baseline: none of the config keys that differ within
        the (env, algo, demo count) group is off its default, the step budget aside."""
        return not (self.variant if self.config_variant is None else self.config_variant)

    @property
    def is_control(self) -> bool:
        return self.algo in CONTROLS

    @property
    def budgets(self) -> list[int]:
        """The runs' step budgets (total_steps): more than one where runs with other budgets share the row."""
        return sorted({r.config.total_steps for r in self.runs})

    def finals(self) -> list[float]:
        return [r.final_normalized for r in self.runs if r.final_normalized is not None]


def _variant_keys(cfg: TrainConfig) -> dict:
    flat = flatten(config_mod.to_dict(cfg))
    return {k: v for k, v in flat.items()
            if k not in VARIANT_IGNORED_KEYS and not k.startswith(VARIANT_IGNORED_PREFIXES)}


Keyed = tuple[dict, RunRecord]  # a run with its variant keys


def _variants(keyed: Sequence[Keyed], ignore: Sequence[str]) -> dict[str, list[Keyed]]:
    """Runs by config variant: labelled by the keys (less `ignore`) that differ among them, where a run is
    off the defaults; the plain runs get the empty label."""
    differing = sorted({key for a, _ in keyed for b, _ in keyed for key in set(a) | set(b)
                        if key not in ignore and a.get(key) != b.get(key)})
    defaults = _variant_keys(TrainConfig())
    variants: dict[str, list[Keyed]] = defaultdict(list)
    for keys, r in keyed:
        variants[", ".join(f"{key}={keys.get(key)}" for key in differing if keys.get(key) != defaults.get(key))].append((keys, r))
    return variants


def _series(env: str, algo: str, num_demos: int, variant: str, keyed: Sequence[Keyed],
            config_variant: str | None = None) -> Series:
    return Series(env, algo, num_demos, variant, tuple(sorted((r for _, r in keyed), key=lambda r: (r.seed, str(r.path)))),
                  config_variant)


def group_runs(records: Sequence[RunRecord]) -> list[Series]:
    """Series by (env, algo, demo count), split into variants where configs differ; envs and algos in
    a stable order (envs as first seen, algos as in algorithms.ALGORITHMS)."""
    groups: dict[tuple[str, str, int], list[RunRecord]] = defaultdict(list)
    env_order: dict[str, None] = {}
    for r in records:
        groups[(r.env, r.algo, r.num_demos)].append(r)
        env_order.setdefault(r.env, None)
    out = []
    for (env, algo, k), runs in groups.items():
        for label, members in _variants([(_variant_keys(r.config), r) for r in runs], ignore=(BUDGET_KEY,)).items():
            if len({r.seed for _, r in members}) < len(members):  # one seed under two budgets: those are apart
                split = _variants(members, ignore=())
                if len(split) > 1:
                    for budget, same in split.items():
                        out.append(_series(env, algo, k, ", ".join(filter(None, (label, budget))), same, label))
                    continue
            out.append(_series(env, algo, k, label, members))
    algo_rank = {a: i for i, a in enumerate(ALGORITHMS)}
    env_rank = {e: i for i, e in enumerate(env_order)}
    out.sort(key=lambda s: (env_rank[s.env], algo_rank.get(s.algo, len(ALGORITHMS)), s.algo, s.num_demos, s.variant))
    return out


def curve_demos(series: Sequence[Series], env: str) -> int:
    """The demo count an env's curves show: the paper's 10 when there are runs with it, else the most
    common one (ties: the largest)."""
    counts: dict[int, int] = defaultdict(int)
    for s in series:
        if s.env == env:
            counts[s.num_demos] += len(s.runs)
    if PAPER_NUM_DEMOS in counts:
        return PAPER_NUM_DEMOS
    return max(counts, key=lambda k: (counts[k], k))


# -- the table -----------------------------------------------------------------------------------


@dataclass(frozen=True)
class TableRow:
    """One line of results.md, as numbers."""

    series: Series
    # Final normalized return over the runs that have an evaluation.
    final: Interval | None
    iqm: float | None
    # Mean over runs of each run's mean normalized return over its last LAST_EVALS evaluations.
    last_evals: float | None
    final_return: float | None
    # Env steps to the target, per run (None: not reached).
    steps_to_target: tuple[int | None, ...]
    env_steps: float
    wall_time_s: float
    incomplete: int
    # Runs whose final is their last periodic evaluation, not a held-out one; runs stopped at a target.
    not_held_out: int = 0
    stopped: int = 0

    @property
    def reached(self) -> list[int]:
        return [s for s in self.steps_to_target if s is not None]


def _mean_of_finite(values: Sequence[float]) -> float:
    finite = [v for v in values if not math.isnan(v)]
    return float(np.mean(finite)) if finite else math.nan


def table_row(s: Series, target: float) -> TableRow:
    finals = s.finals()
    returns = [r.final_return for r in s.runs if r.final_return is not None]
    lasts = [x for x in (r.last_mean_normalized(LAST_EVALS) for r in s.runs) if x is not None]
    return TableRow(
        series=s,
        final=t_interval(finals) if finals else None,
        iqm=iqm(finals) if finals else None,
        last_evals=float(np.mean(lasts)) if lasts else None,
        final_return=float(np.mean(returns)) if returns else None,
        steps_to_target=tuple(r.steps_to(target) for r in s.runs),
        env_steps=float(np.mean([r.env_steps for r in s.runs])),
        wall_time_s=_mean_of_finite([r.wall_time_s for r in s.runs]),
        incomplete=sum(not r.complete for r in s.runs),
        not_held_out=sum(r.held_out is None and r.final_normalized is not None for r in s.runs),
        stopped=sum(r.stopped_early for r in s.runs),
    )


@dataclass(frozen=True)
class ControlScores:
    """What an env's survival-bias controls score: the bar an imitator's number is read against. A
    reward that never looks at the demonstrations scores by staying alive wherever an episode can end,
    so the line states their numbers and leaves the reading to the table."""

    env: str
    # (control label, final normalized over runs, runs reaching the target at some evaluation, runs).
    controls: tuple[tuple[str, Interval | None, int, int], ...]

    def sentence(self, target: float) -> str:
        if not self.controls:
            return ("No control runs on this env: what a reward blind to the demonstrations scores here is unknown "
                    "(run control-constant and control-untrained-d beside it).")
        parts = "; ".join(f"{label}: final {fmt_interval(final)}, {hit}/{n} runs at or above {target:g} at some evaluation"
                          for label, final, hit, n in self.controls)
        return f"Controls (rewards blind to the demonstrations): {parts}."


def control_scores(rows: Sequence[TableRow], env: str) -> ControlScores:
    return ControlScores(env, tuple((f"{r.series.label} ({r.series.num_demos} demos)", r.final, len(r.reached),
                                     len(r.series.runs)) for r in rows if r.series.env == env and r.series.is_control))


def fmt_duration(seconds: float) -> str:
    if math.isnan(seconds):
        return "-"
    if seconds < 120:
        return f"{seconds:.0f} s"
    if seconds < 7200:
        return f"{seconds / 60:.1f} min"
    return f"{seconds / 3600:.1f} h"


def fmt_interval(iv: Interval | None) -> str:
    if iv is None:
        return "- (no evaluation yet)"
    if iv.n < 2:
        return f"{iv.mean:.3f} (n=1, no interval)"
    return f"{iv.mean:.3f} [{iv.low:.3f}, {iv.high:.3f}]"


def fmt_steps(row: TableRow) -> str:
    reached, n = row.reached, len(row.steps_to_target)
    if not reached:
        return f"not reached (0/{n})"
    return f"{np.mean(reached):,.0f} ({len(reached)}/{n})"


def fmt_final(row: TableRow) -> str:
    """The final column: ‡ where some run's final is its last periodic evaluation, not a held-out one."""
    return fmt_interval(row.final) + (f" ‡{row.not_held_out}" if row.not_held_out else "")


def fmt_env_steps(row: TableRow) -> str:
    """Mean env steps, and how many runs stopped at a target (their steps are no budget they ran)."""
    text = f"{row.env_steps:,.0f}"
    return text + (f", stopped at the target: {row.stopped}/{len(row.series.runs)}" if row.stopped else "")


def fmt_runs(s: Series) -> str:
    seeds = [r.seed for r in s.runs]
    text = f"{len(seeds)} (seed{'s' if len(seeds) > 1 else ''} {', '.join(map(str, seeds))})"
    return text + (" †" if len(set(seeds)) < len(seeds) else "")


def results_markdown(rows: Sequence[TableRow], notes: Sequence[str], figures: dict[str, str | None], target: float,
                     sources: Sequence[str], archived: bool = False) -> str:
    """results.md: a header, the figures, one section per env (controls verdict and the table), notes."""
    n_runs = sum(len(r.series.runs) for r in rows)
    n_incomplete = sum(r.incomplete for r in rows)
    lines = [
        "# Results",
        "",
        f"Made by `vgaifoso report` from {n_runs} run folder{'s' if n_runs != 1 else ''} ({n_runs - n_incomplete} complete, "
        f"{n_incomplete} still running or interrupted) under: {', '.join(f'`{s}`' for s in sources)}.",
        "",
        "Normalized return: 0 = uniform random actions, 1 = the demonstrations' mean return (true env reward, "
        "deterministic policy). *Final* is each run's held-out final evaluation (after its last iteration, on episode "
        "seeds that neither training nor the periodic evaluations use); ‡k: k runs have none (still running, or made "
        "before it was recorded), and their last periodic evaluation stands in, which for a run stopped at a target is "
        "the stopping evaluation, a maximum by construction. Mean with a 95% Student-t interval and the "
        f"IQM (interquartile mean) over runs; n = runs (seeds). *Env steps*: the mean; *stopped at the target* counts the "
        "runs that ended at their first periodic evaluation at or above their stop setting, so that row did not run its "
        f"budget. *Last {LAST_EVALS}*: each run's mean over its last "
        f"{LAST_EVALS} evaluations, averaged over the runs that did not stop early at a target. *Paper*: the authors' poster (docs/background.md, "
        f"`vgaifoso_reporting/paper_numbers.py`; `-v2` envs, {PAPER_ENV_STEPS / 1e6:g}M env steps, {PAPER_NUM_DEMOS} demos, read off plots), so only "
        f"rows with {PAPER_NUM_DEMOS} demos have one. *Steps to {target:g}*: mean env steps to the first evaluation at "
        f"or above {target:g}, over the runs that reached it (reached/runs).",
        "",
    ]
    if archived:
        lines += [f"The data: `{ARCHIVE_DIR}/` beside this file holds each run's config, summary and metrics rows. "
                  f"`vgaifoso report THIS_FOLDER/{ARCHIVE_DIR} [NEW_RUNS...] --out THIS_FOLDER` redraws this report "
                  "(with new runs added).", ""]
    for name, title in ((CURVES_FILE, "Learning curves (Fig. 4), default configs"),
                        (VARIANT_CURVES_FILE, "Learning curves of the config variants, each beside its default"),
                        (DEMO_COUNT_FILE, "Normalized return vs demonstrations (Fig. 3)"),
                        (OBSERVER_FILE, "Observer L2 error on the expert's states (Fig. 5)")):
        why_not = figures.get(name)
        lines.append(f"![{title}]({name})" if why_not is None else f"*{title}: not drawn: {why_not}.*")
        lines.append("")
    envs = list(dict.fromkeys(r.series.env for r in rows))
    for env in envs:
        env_rows = [r for r in rows if r.series.env == env]
        lines += [f"## {env}", "", control_scores(rows, env).sentence(target), "",
                  f"| algo | demos | n | final normalized, mean [95% CI] | IQM | last {LAST_EVALS} | paper | final return | "
                  f"steps to {target:g} | env steps | wall time |",
                  "|---|---|---|---|---|---|---|---|---|---|---|"]
        for r in env_rows:
            s = r.series
            paper = paper_number(s.env, s.algo, s.num_demos) if not s.variant else None
            incomplete = f" ({r.incomplete} not finished)" if r.incomplete else ""
            lines.append(f"| {s.label}{' (control)' if s.is_control else ''} | {s.num_demos} | {fmt_runs(s)}{incomplete} | "
                         f"{fmt_final(r)} | {figure_text(r.iqm)} | {figure_text(r.last_evals)} | {paper.label() if paper else '-'} | "
                         f"{figure_text(r.final_return, 1)} | {fmt_steps(r)} | {fmt_env_steps(r)} | {fmt_duration(r.wall_time_s)} |")
        lines.append("")
    notes = [*notes, *(f"{r.series.label} on {r.series.env}: its runs had step budgets of "
                       f"{' and '.join(f'{b:,}' for b in r.series.budgets)} env steps; each ran to the target or to its "
                       "budget, and *env steps* is their mean." for r in rows if len(r.series.budgets) > 1)]
    if any(len({x.seed for x in r.series.runs}) < len(r.series.runs) for r in rows):
        notes = [*notes, "†: several folders hold the same seed; each counts as a run in n and in the statistics."]
    if notes:
        lines += ["## Notes", ""] + [f"- {n}" for n in notes] + [""]
    return "\n".join(lines)


# -- figures -------------------------------------------------------------------------------------


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _panels(plt, n: int, width: float = 5.0, height: float = 3.6):
    cols = min(3, n)
    rows = -(-n // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(max(8.5, width * cols), height * rows + 0.4), squeeze=False)
    flat = list(axes.ravel())
    for ax in flat[n:]:
        ax.axis("off")
    return fig, flat[:n]


_VARIANT_COLORS = ("tab:orange", "tab:olive", "tab:cyan", "tab:pink", "gold", "navy", "lime", "maroon")


def palette(series: Sequence[Series]) -> dict[str, str]:
    """Color per series label, for every figure of one report: each algorithm its fixed color, and
    the config variants the variant colors in label order, so that no two share one (up to 8)."""
    colors = {s.label: _COLORS.get(s.algo, "black") for s in series if not s.variant}
    variants = sorted({s.label for s in series if s.variant})
    colors.update({label: _VARIANT_COLORS[i % len(_VARIANT_COLORS)] for i, label in enumerate(variants)})
    return colors


def _style(s: Series, colors: dict[str, str]) -> dict:
    return {"color": colors[s.label], "ls": "--" if s.is_control else "-"}


def _draw_band(ax, band, style: dict, label: str) -> tuple[float, float]:
    """The mean line and, where n >= 2, the interval; returns the range of the mean (for the y limits:
    an interval over 2 seeds is 12.7 standard errors wide and would flatten every line otherwise)."""
    ax.plot(band.x, band.mean, label=label, lw=1.6, **style)
    ok = band.n >= 2
    if ok.any():
        ax.fill_between(band.x, np.where(ok, band.low, np.nan), np.where(ok, band.high, np.nan),
                        color=style["color"], alpha=0.18, lw=0)
    return float(np.min(band.mean)), float(np.max(band.mean))


def _set_ylim(ax, ranges: list[tuple[float, float]], log: bool = False) -> None:
    if not ranges:
        return
    lo, hi = min(r[0] for r in ranges), max(r[1] for r in ranges)
    if log:
        ax.set_ylim(lo / 1.5, hi * 1.5)
    else:
        pad = 0.08 * (hi - lo) if hi > lo else max(1.0, abs(hi)) * 0.1
        ax.set_ylim(lo - pad, hi + pad)


def _label_n(s: Series, n_max: int) -> str:
    return f"{s.label} (n={n_max})"


@dataclass(frozen=True)
class CurvePanel:
    """One panel of learning curves: its title and the series it draws."""

    title: str
    series: tuple[Series, ...]


def curve_panels(series: Sequence[Series]) -> tuple[list[CurvePanel], list[CurvePanel]]:
    """The panels of the two learning-curve figures, at each env's curve demo count.

    Fig. 4 gets one panel per env with the default-config series (a series per budget where one seed ran
    under two; every series where an env has no default one), so that a report of many variants still
    shows the paper's comparison. The variants figure gets one panel per (env, algo) with config
    variants: the algo's default, its variants, and the env's default controls as the survival
    reference."""
    main, variants = [], []
    for env in dict.fromkeys(s.env for s in series):
        k = curve_demos(series, env)
        at_k = [s for s in series if s.env == env and s.num_demos == k]
        plain = [s for s in at_k if s.default_config]
        main.append(CurvePanel(f"{env} ({k} demos)", tuple(plain or at_k)))
        controls = [s for s in plain if s.is_control]
        for algo in dict.fromkeys(s.algo for s in at_k if not s.default_config):
            mine = [s for s in at_k if s.algo == algo]
            others = [c for c in controls if c.algo != algo]
            variants.append(CurvePanel(f"{env}: {algo} ({k} demos)", tuple(mine + others)))
    return main, variants


def _draw_curve_panel(ax, panel: CurvePanel, colors: dict[str, str], legend_below: bool) -> None:
    ranges = []
    for s in panel.series:
        curves = [c for c in (r.return_curve() for r in s.runs) if c.x]
        if curves:
            ranges.append(_draw_band(ax, aggregate_curves(curves), _style(s, colors), _label_n(s, len(curves))))
    drawn = len(ranges)
    for key, style, label in (("demonstrator_return", dict(color="green", ls=":", lw=1.0), "demonstrations"),
                              ("random_return", dict(color="black", ls=":", lw=0.8), "random")):
        values = [r.summary[key] for s in panel.series for r in s.runs if r.summary and key in r.summary]
        if values:
            ax.axhline(float(np.mean(values)), label=label, **style)
            ranges.append((float(np.mean(values)),) * 2)
    _set_ylim(ax, ranges)
    if not drawn:
        ax.text(0.5, 0.5, "no evaluations yet", ha="center", va="center", transform=ax.transAxes)
    _dress(ax, panel.title, "env steps", "average return (true reward)", legend_below=legend_below)


_CURVES_TITLE = "mean over seeds, band = 95% t-interval; controls dashed"


def plot_curves(panels: Sequence[CurvePanel], out: Path, colors: dict[str, str], title: str, empty: str,
                legend_below: bool = False) -> str | None:
    """One learning-curve figure (average true return vs env steps), a panel each; returns why it was not
    drawn (`empty`, where there are no panels), or None. legend_below: for panels of many long variant
    labels, which would cover the curves inside."""
    if not panels:
        return empty
    plt = _pyplot()
    fig, axes = _panels(plt, len(panels), height=6.0 if legend_below else 3.6)
    for ax, panel in zip(axes, panels):
        _draw_curve_panel(ax, panel, colors, legend_below)
    _save(fig, out, title)
    return None


def _dress(ax, title: str, xlabel: str, ylabel: str, grid_axis: str = "both", legend_below: bool = False) -> None:
    """Title, axis labels, a light grid and a small legend: the same on every panel."""
    ax.set_title(title, fontsize=10)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.grid(axis=grid_axis, alpha=0.3)
    if legend_below:
        ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.16))
    else:
        ax.legend(fontsize=7, loc="best")


def _save(fig, out: Path, title: str) -> None:
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    _pyplot().close(fig)


def plot_demo_count(rows: Sequence[TableRow], out: Path, colors: dict[str, str]) -> str | None:
    """Final normalized return vs number of demos, bars per algorithm, per env."""
    envs = list(dict.fromkeys(r.series.env for r in rows if r.final is not None))
    if not envs:
        return "no run has an evaluation yet"
    plt = _pyplot()
    fig, axes = _panels(plt, len(envs))
    for ax, env in zip(axes, envs):
        env_rows = [r for r in rows if r.series.env == env and r.final is not None]
        counts = sorted({r.series.num_demos for r in env_rows})
        labels = list(dict.fromkeys(r.series.label for r in env_rows))
        width = 0.8 / len(labels)
        for j, label in enumerate(labels):
            mine = {r.series.num_demos: r for r in env_rows if r.series.label == label}
            xs = [i - 0.4 + width * (j + 0.5) for i, k in enumerate(counts) if k in mine]
            means = [mine[k].final.mean for k in counts if k in mine]
            errs = [mine[k].final.half_width if mine[k].final.n >= 2 else 0.0 for k in counts if k in mine]
            s = next(iter(mine.values())).series
            ns = sorted({mine[k].final.n for k in mine})
            ax.bar(xs, means, width, yerr=errs, capsize=3, color=colors[label],
                   hatch="//" if s.is_control else None, alpha=0.6 if s.is_control else 0.9,
                   label=f"{label} (n={'/'.join(map(str, ns))})")
        ax.axhline(1.0, color="green", ls=":", lw=1.0)
        ax.axhline(0.0, color="black", lw=0.6)
        ax.set_xticks(range(len(counts)), [str(k) for k in counts])
        _dress(ax, env, "demonstration trajectories", "final normalized return", grid_axis="y")
    _save(fig, out, "Final normalized return vs demonstrations: mean over seeds, bars = 95% t-interval; "
                    "controls hatched")
    return None


def plot_observer(series: Sequence[Series], out: Path, colors: dict[str, str]) -> str | None:
    """The observer's L2 error on the expert's states vs observer update (iteration), per env."""
    with_data = [s for s in series if any(r.observer_curve().x for r in s.runs)]
    envs = list(dict.fromkeys(s.env for s in with_data))
    if not envs:
        return "no run logged observer_l2_error_expert (only vgaifo-so and control-untrained-d have an observer, and only with the expert-states file)"
    plt = _pyplot()
    fig, axes = _panels(plt, len(envs))
    for ax, env in zip(axes, envs):
        candidates = [s for s in with_data if s.env == env]
        k = curve_demos(candidates, env)
        ranges = []
        for s in (s for s in candidates if s.num_demos == k):
            curves = [c for c in (r.observer_curve() for r in s.runs) if c.x]
            ranges.append(_draw_band(ax, aggregate_curves(curves), _style(s, colors), _label_n(s, len(curves))))
        _set_ylim(ax, ranges, log=True)
        ax.set_yscale("log")
        _dress(ax, f"{env} ({k} demos)", "observer update (iteration)", "mean L2 error on expert states")
    _save(fig, out, "State observer on the expert's held-out states: mean over seeds, band = 95% t-interval")
    return None


# -- all of it -----------------------------------------------------------------------------------


@dataclass(frozen=True)
class Report:
    """What `make_report` wrote and the numbers behind the table."""

    out_dir: Path
    rows: tuple[TableRow, ...]
    archive: Path
    # Figure file name -> why it was not drawn (None: drawn).
    figures: dict[str, str | None] = field(default_factory=dict)
    notes: tuple[str, ...] = ()

    @property
    def results(self) -> Path:
        return self.out_dir / RESULTS_FILE


def make_report(paths: Sequence[str | Path], out_dir: Path, target: float = 0.95, drop_archived: bool = False) -> Report:
    """Read the run folders under `paths` and write the figures, results.md and the runs' archive
    (`run_archive`) to `out_dir`. Refuses (ArchiveError) to drop runs archived there before that
    `paths` do not hold, unless `drop_archived`."""
    records, notes = find_runs(paths)
    if not records:
        raise ValueError(f"no readable run folders under {', '.join(map(str, paths))}"
                         + (f" ({'; '.join(notes)})" if notes else ""))
    records, repeated = dedupe_runs(records)
    out_dir = Path(out_dir)
    notes = [*notes, *repeated, *check_nothing_dropped(records, out_dir, drop_archived)]
    out_dir.mkdir(parents=True, exist_ok=True)
    series = group_runs(records)
    rows = tuple(table_row(s, target) for s in series)
    colors = palette(series)  # one for all figures: a series has the same color in each
    main, variants = curve_panels(series)
    figures = {CURVES_FILE: plot_curves(main, out_dir / CURVES_FILE, colors, f"Learning curves: {_CURVES_TITLE}", "no runs"),
               VARIANT_CURVES_FILE: plot_curves(variants, out_dir / VARIANT_CURVES_FILE, colors,
                                                f"Config variants against the default: {_CURVES_TITLE}",
                                                "no config variants among these runs", legend_below=True),
               DEMO_COUNT_FILE: plot_demo_count(rows, out_dir / DEMO_COUNT_FILE, colors),
               OBSERVER_FILE: plot_observer(series, out_dir / OBSERVER_FILE, colors)}
    for name, why in figures.items():
        if why is not None and (out_dir / name).exists():
            (out_dir / name).unlink()  # a figure from an earlier report of other runs would mislead
    archive = write_archive(records, out_dir, {id(r): s.variant for s in series for r in s.runs})
    # Every run read is in the archive now, so the table names it alone as its source: the same file
    # as a redraw from the archive, not the run folders the runs were first read from.
    text = results_markdown(rows, notes, figures, target, [str(archive)], archived=True)
    (out_dir / RESULTS_FILE).write_text(text)
    return Report(out_dir, rows, archive, figures, tuple(notes))
