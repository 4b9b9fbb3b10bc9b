"""The report, from real (tiny) run folders: its table's numbers against the metrics files, its figures,
the controls verdict, and what it does when pieces are missing."""

from __future__ import annotations

import json
import math
import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from conftest import expert_states_for, tiny_config
from vgaifoso_cli.commands import main as core_main
from vgaifoso_core.demos import load_demo_video
from vgaifoso_reporting.paper_numbers import env_family, paper_number
from vgaifoso_core.phase_times import PHASES_FILE, phase_totals
from vgaifoso_core.run_folder import RunFolder
from vgaifoso_reporting.report import (CURVES_FILE, DEMO_COUNT_FILE, OBSERVER_FILE, RESULTS_FILE, VARIANT_CURVES_FILE, RunRecord,
                                  Series, find_runs, group_runs, make_report, results_markdown, table_row)
from vgaifoso_experiments.run_archive import (ARCHIVE_DIR, ARCHIVED_KEYS, MAX_SLUG, ArchiveError, compact_row, dedupe_runs,
                                       variant_slug)
from vgaifoso_core.trainer import ImitationTrainer

T975 = {1: 12.7062047, 2: 4.3026527, 3: 3.1824463}  # Student t, two-sided 95%, by degrees of freedom


def train(root: Path, name: str, ip_demos: Path, algo: str, seed: int, **changes) -> Path:
    cfg = tiny_config(algo, seed=seed, **changes)
    video = load_demo_video(ip_demos, expect=cfg.env)
    states = expert_states_for(algo, ip_demos, video)
    out = root / name
    ImitationTrainer(cfg, video, states, out, log=lambda _l: None).run()
    return out


@pytest.fixture(scope="module")
def runs(tmp_path_factory, ip_demos) -> Path:
    """Tiny real runs on InvertedPendulum-v5: two algorithms and a control over seeds, one observer run,
    a second demo count, a config variant, and one run still going (no summary, a half-written line)."""
    root = tmp_path_factory.mktemp("runs")
    for seed in (3, 4):
        train(root, f"gaifo-s{seed}", ip_demos, "gaifo", seed)
        train(root, f"constant-s{seed}", ip_demos, "control-constant", seed)
    train(root, "vgaifo-so-s3", ip_demos, "vgaifo-so", 3)
    train(root, "gaifo-1demo-s3", ip_demos, "gaifo", 3, num_demos=1)
    base = tiny_config("gaifo")
    train(root, "gaifo-gp-s3", ip_demos, "gaifo", 3, discriminator=replace(base.discriminator, gradient_penalty=10.0))
    running = train(root, "gaifo-s6", ip_demos, "gaifo", 6)
    (running / "summary.json").unlink()
    with open(running / "metrics.jsonl", "a") as f:
        f.write('{"iteration": 3, "env_st')
    return root


def metrics(run_dir: Path) -> list[dict]:
    return [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()
            if line.strip() and line.rstrip().endswith("}")]


def held_out_final(run_dir: Path) -> dict | None:
    summary = run_dir / "summary.json"
    return json.loads(summary.read_text())["final_eval"] if summary.is_file() else None


def expected(run_dirs: list[Path], target: float) -> dict:
    """The table's numbers for these runs, worked out here from their metrics files."""
    evals = [[r for r in metrics(d) if "normalized_return" in r] for d in run_dirs]
    held_out = [held_out_final(d) for d in run_dirs]  # None: a run still going, which has no summary yet
    finals = np.array([h["normalized_return"] if h else e[-1]["normalized_return"] for h, e in zip(held_out, evals)])
    n = len(finals)
    half = T975[n - 1] * finals.std(ddof=1) / math.sqrt(n) if n > 1 else math.nan
    steps = [next((r["env_steps"] for r in e if r["normalized_return"] >= target), None) for e in evals]
    last5 = np.mean([np.mean([r["normalized_return"] for r in e[-5:]]) for e in evals])
    return {"mean": finals.mean(), "low": finals.mean() - half, "high": finals.mean() + half, "n": n, "steps": steps,
            "last5": last5,
            "return": np.mean([h["mean_return"] if h else e[-1]["eval_mean_return"] for h, e in zip(held_out, evals)]),
            "not_held_out": sum(h is None for h in held_out),
            "env_steps": np.mean([metrics(d)[-1]["env_steps"] for d in run_dirs])}


@pytest.mark.slow
def test_table_numbers_come_from_the_metrics_files(runs, tmp_path):
    every = [r["normalized_return"] for d in runs.iterdir() for r in metrics(d) if "normalized_return" in r]
    target = float(np.median(every))  # some runs reach it, some do not
    report = make_report([runs], tmp_path, target=target)
    rows = {r.series.label + f"/{r.series.num_demos}": r for r in report.rows}
    assert set(rows) == {"gaifo/3", "gaifo [discriminator.gradient_penalty=10.0]/3", "gaifo/1", "vgaifo-so/3",
                         "control-constant/3"}
    text = (tmp_path / RESULTS_FILE).read_text()
    groups = {"gaifo/3": ["gaifo-s3", "gaifo-s4", "gaifo-s6"], "control-constant/3": ["constant-s3", "constant-s4"],
              "vgaifo-so/3": ["vgaifo-so-s3"], "gaifo/1": ["gaifo-1demo-s3"]}
    for key, names in groups.items():
        row, want = rows[key], expected([runs / n for n in names], target)
        assert row.final.n == want["n"] == len(row.series.runs)
        assert row.final.mean == pytest.approx(want["mean"], abs=1e-12)
        assert row.final_return == pytest.approx(want["return"], abs=1e-9)
        assert row.last_evals == pytest.approx(want["last5"], abs=1e-12) and f"| {want['last5']:.3f} |" in text
        assert row.env_steps == pytest.approx(want["env_steps"])
        assert list(row.steps_to_target) == want["steps"]
        assert row.not_held_out == want["not_held_out"]
        if want["n"] > 1:
            assert row.final.low == pytest.approx(want["low"], abs=1e-6)
            assert row.final.high == pytest.approx(want["high"], abs=1e-6)
            marker = f" ‡{want['not_held_out']}" if want["not_held_out"] else ""
            assert f"{want['mean']:.3f} [{want['low']:.3f}, {want['high']:.3f}]{marker} |" in text
            assert row.iqm == pytest.approx(want["mean"])  # fewer than 4 runs: IQM is the mean
        else:
            assert f"{want['mean']:.3f} (n=1, no interval)" in text
        reached = [s for s in want["steps"] if s is not None]
        assert (f"{np.mean(reached):,.0f} ({len(reached)}/{want['n']})" if reached
                else f"not reached (0/{want['n']})") in text
    assert rows["gaifo/3"].incomplete == 1 and "(1 not finished)" in text
    assert "3 (seeds 3, 4, 6)" in text
    assert "steps to" in text and "## InvertedPendulum-v5" in text
    for name in (CURVES_FILE, VARIANT_CURVES_FILE, DEMO_COUNT_FILE, OBSERVER_FILE):
        assert report.figures[name] is None and f"]({name})" in text
        assert_nontrivial_png(tmp_path / name)


def assert_nontrivial_png(path: Path) -> None:
    import matplotlib.image as mpimg

    assert path.stat().st_size > 10_000, path
    pixels = mpimg.imread(path)[..., :3]
    colors = np.unique((pixels.reshape(-1, 3) * 255).astype(np.uint8), axis=0)
    assert len(colors) > 50, f"{path}: {len(colors)} colors"
    assert (pixels < 0.5).mean() > 0.002, f"{path}: almost blank"


@pytest.mark.slow
def test_the_controls_line_says_what_they_score(runs, tmp_path):
    records, _ = find_runs([runs])
    finals = [held_out_final(runs / f"constant-s{seed}")["normalized_return"] for seed in (3, 4)]
    half = T975[1] * np.std(finals, ddof=1) / math.sqrt(2)
    score = f"final {np.mean(finals):.3f} [{np.mean(finals) - half:.3f}, {np.mean(finals) + half:.3f}]"
    rows = [table_row(s, target=-1e9) for s in group_runs(records)]  # every evaluation reaches this target
    text = results_markdown(rows, [], {}, -1e9, [str(runs)])
    assert f"Controls (rewards blind to the demonstrations): control-constant (3 demos): {score}, 2/2 runs" in text
    rows = [table_row(s, target=5.0) for s in group_runs(records)]  # none does
    text = results_markdown(rows, [], {}, 5.0, [str(runs)])
    assert f"control-constant (3 demos): {score}, 0/2 runs at or above 5 at some evaluation." in text
    assert "imitation" not in text.split("## InvertedPendulum-v5")[1].split("|")[0]  # numbers, no verdict


@pytest.mark.slow
def test_missing_pieces_are_skipped_with_a_note(runs, tmp_path):
    broken = tmp_path / "in" / "broken"
    shutil.copytree(runs / "constant-s3", broken)
    (broken / "config.toml").write_text("algo = 5\n")
    shutil.copytree(runs / "gaifo-s3", tmp_path / "in" / "gaifo-s3")
    out = tmp_path / "out"
    out.mkdir()
    (out / OBSERVER_FILE).write_bytes(b"a figure of some earlier report")
    assert core_main(["report", str(tmp_path / "in"), "--out", str(out)]) == 0
    text = (out / RESULTS_FILE).read_text()
    assert not (out / OBSERVER_FILE).exists()  # no observer runs here: no figure, and no stale one either
    assert "Observer L2 error on the expert's states (Fig. 5): not drawn: no run logged observer_l2_error_expert" in text
    assert "each beside its default: not drawn: no config variants among these runs" in text
    assert not (out / VARIANT_CURVES_FILE).exists()
    assert "(n=1, no interval)" in text and "1 (seed 3)" in text
    assert "No control runs on this env" in text
    assert f"{broken}: left out: its config.toml does not load" in text
    assert_nontrivial_png(out / CURVES_FILE)
    assert core_main(["report", str(tmp_path / "nowhere"), "--out", str(out)]) == 2
    assert core_main(["report", str(broken), "--out", str(out)]) == 2  # nothing readable at all


def table(report) -> dict[str, tuple]:
    """A report's numbers by row: what a redrawn report must give again."""
    return {f"{r.series.label}/{r.series.num_demos}": (r.final.n, r.final.mean, r.final.low, r.final.high, r.iqm,
                                                        r.last_evals, r.final_return, r.env_steps, r.wall_time_s,
                                                        tuple(r.steps_to_target), r.incomplete)
            for r in report.rows}


def assert_same_table(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for key in a:
        for x, y in zip(a[key], b[key]):
            if isinstance(x, tuple):
                assert x == y, key
            elif not (isinstance(x, float) and math.isnan(x) and math.isnan(y)):
                assert y == pytest.approx(x, rel=1e-5, abs=1e-6), key  # the archive keeps 6 significant digits


@pytest.mark.slow
def test_a_report_redrawn_from_its_archive_alone_gives_the_same_numbers(runs, tmp_path):
    first = make_report([runs], tmp_path / "first")
    archive = tmp_path / "first" / ARCHIVE_DIR
    assert first.archive == archive
    copies = sorted(m.parent for m in archive.rglob("metrics.jsonl"))
    assert len(copies) == len(list(runs.iterdir())) == 8
    assert all(c.relative_to(archive).parts[0] == "InvertedPendulum-v5" for c in copies)
    for copy in copies:
        rows = metrics(copy)
        assert rows and all(set(r) <= set(ARCHIVED_KEYS) for r in rows)
    # the running run: its complete rows only, and no summary, as in its folder
    running = [c for c in copies if c.name.startswith("gaifo-n3-s6-")]
    assert len(running) == 1 and not (running[0] / "summary.json").exists()
    assert len(metrics(running[0])) == len(metrics(runs / "gaifo-s6"))
    # the config variant's copy says its variant in its name; the default run of the same seed does not
    seed3 = sorted(c.name.rsplit("-", 1)[0] for c in copies if c.name.startswith("gaifo-n3-s3"))
    assert seed3 == ["gaifo-n3-s3", "gaifo-n3-s3-discriminator.gradient_penalty=10.0"]
    assert "`runs/` beside this file" in (tmp_path / "first" / RESULTS_FILE).read_text()
    assert sorted(p.name for p in (tmp_path / "first").iterdir() if p.is_dir()) == [ARCHIVE_DIR]  # no staging left
    moved = shutil.copytree(archive, tmp_path / "elsewhere" / ARCHIVE_DIR)  # the archive alone, away from the runs
    redrawn = make_report([moved], tmp_path / "redrawn")
    assert_same_table(table(first), table(redrawn))
    # where the time went: the rows' phase times are cut, their totals kept beside them, and kept again
    vgaifo_so = next(c for c in copies if c.name.startswith("vgaifo-so-n3-s3-"))
    totals = phase_totals(metrics(runs / "vgaifo-so-s3"))
    assert totals["observer_train"] > 0 and totals["ppo"] > 0 and totals["rendering"] > 0
    kept = json.loads((vgaifo_so / PHASES_FILE).read_text())
    assert kept == pytest.approx(totals, rel=1e-5)
    again = next((tmp_path / "redrawn" / ARCHIVE_DIR).rglob(f"{vgaifo_so.name}/{PHASES_FILE}"))
    assert json.loads(again.read_text()) == kept
    for name in (CURVES_FILE, VARIANT_CURVES_FILE, DEMO_COUNT_FILE, OBSERVER_FILE):
        assert redrawn.figures[name] is None
        assert_nontrivial_png(tmp_path / "redrawn" / name)


@pytest.mark.slow
def test_a_run_read_twice_counts_once_and_a_new_run_joins_the_archive(runs, tmp_path, ip_demos):
    out = tmp_path / "report"
    first = make_report([runs], out)
    extra = train(tmp_path / "new", "gaifo-s7", ip_demos, "gaifo", 7)
    again = make_report([out / ARCHIVE_DIR, runs, extra], out)  # every earlier run twice, one new one
    assert sum(r.final.n for r in again.rows) == sum(r.final.n for r in first.rows) + 1
    assert table(again)["gaifo/3"][0] == table(first)["gaifo/3"][0] + 1
    assert [n for n in again.notes if "read twice" in n][0].startswith("8 run(s) were read twice")
    assert len(list((out / ARCHIVE_DIR).rglob("metrics.jsonl"))) == 9
    # the table names the archive, where the new run now is, as its one source: not the folder it came from
    made_by = _made_by_line(again.results)
    assert made_by.endswith(f"under: `{out / ARCHIVE_DIR}`.") and str(extra) not in made_by
    # a run's copy and its folder: the one with more rows is kept, here the folder of the longer run
    longer = tmp_path / "longer"
    shutil.copytree(runs / "gaifo-s6", longer)
    RunFolder(longer).keep_metrics_through(99)  # as a resume does: the half-written line goes, then rows follow
    with open(longer / "metrics.jsonl", "a") as f:
        f.write('{"iteration": 99, "env_steps": 99999, "wall_time_s": 1.0}\n')
    records, notes = find_runs([out / ARCHIVE_DIR, longer])
    kept, repeated = dedupe_runs(records)
    assert len(kept) == 9 and len(repeated) == 1
    assert [r.path for r in kept if r.seed == 6] == [longer]


@pytest.mark.slow
def test_redrawing_from_fewer_runs_refuses_to_drop_archived_ones_unless_told(runs, tmp_path):
    out = tmp_path / "report"
    make_report([runs], out)
    before = sorted(p.relative_to(out) for p in (out / ARCHIVE_DIR).rglob("*"))
    with pytest.raises(ArchiveError, match=r"holds 7 archived run\(s\) this report was not given.*--drop-archived"):
        make_report([runs / "gaifo-s3"], out)
    assert sorted(p.relative_to(out) for p in (out / ARCHIVE_DIR).rglob("*")) == before  # untouched
    assert core_main(["report", str(runs / "gaifo-s3"), "--out", str(out)]) == 2
    assert core_main(["report", str(runs / "gaifo-s3"), "--out", str(out), "--drop-archived"]) == 0
    kept = [m.parent.name for m in (out / ARCHIVE_DIR).rglob("metrics.jsonl")]
    assert len(kept) == 1 and kept[0].startswith("gaifo-n3-s3-")
    assert sum("dropped from the archive, as asked" in line for line in (out / RESULTS_FILE).read_text().splitlines()) == 7
    # a report written where DIR/runs is the user's own run folders neither reads nor replaces them
    mine = tmp_path / "project" / ARCHIVE_DIR
    shutil.copytree(runs / "gaifo-s4", mine / "gaifo-s4")
    for drop in (False, True):
        with pytest.raises(ArchiveError, match="is not a report's archive"):
            make_report([runs / "gaifo-s3"], mine.parent, drop_archived=drop)
    assert sorted(p.name for p in mine.iterdir()) == ["gaifo-s4"] and (mine / "gaifo-s4" / "checkpoint.pt").exists()


def test_variant_slugs_are_folder_name_safe_and_bounded():
    assert variant_slug("discriminator.gradient_penalty=10.0") == "discriminator.gradient_penalty=10.0"
    assert variant_slug("a.b=1, c=x y/z") == "a.b=1+c=x_y_z"
    assert len(variant_slug(", ".join(f"key{i}=value" for i in range(40)))) == MAX_SLUG


def test_compact_rows_keep_the_reports_keys_to_six_significant_digits():
    row = {"iteration": 3, "env_steps": 6144, "normalized_return": 0.123456789, "wall_time_s": 12345.6789,
           "ppo_entropy": 2.8, "observer_l2_error_expert": 4.0584961821}
    assert compact_row(row) == {"iteration": 3, "env_steps": 6144, "normalized_return": 0.123457, "wall_time_s": 12345.7,
                                "observer_l2_error_expert": 4.0585}
    assert compact_row(compact_row(row)) == compact_row(row)  # a copy's copy is the copy: fingerprints agree


def test_paper_numbers_appear_only_beside_the_papers_demo_count(runs):
    assert env_family("Hopper-v5") == "Hopper" and env_family("MyEnv") == "MyEnv"
    assert paper_number("Hopper-v5", "vgaifo-so", 10).label() == "0.96"
    assert paper_number("Swimmer-v5", "tcn", 10).label() == "~0.20"
    assert paper_number("HalfCheetah-v5", "gaifo", 10).label() == "return ~4050"
    assert paper_number("Hopper-v5", "vgaifo-so", 5) is None
    assert paper_number("Hopper-v5", "control-constant", 10) is None
    records, _ = find_runs([runs / "gaifo-s3"])
    as_ten = replace(records[0], config=replace(records[0].config, num_demos=10), summary=None)
    row = table_row(Series("InvertedPendulum-v5", "gaifo", 10, "", (as_ten,)), 0.95)
    text = results_markdown([row], [], {}, 0.95, ["x"])
    assert "| gaifo | 10 | 1 (seed 3) (1 not finished) |" in text and "| ~1.00 |" in text


def test_palette_gives_each_variant_its_own_color_and_algorithms_theirs():
    """Variant colors by label order, no two alike while the palette lasts (a hash of the label, as
    before, can give two variants one color); an algorithm keeps its color beside its variants."""
    from vgaifoso_reporting.report import _COLORS, _VARIANT_COLORS, palette

    plain = [Series("E", algo, 10, "", ()) for algo in ("gaifo", "vgaifo-so")]
    variants = [Series("E", "vgaifo-so", 10, f"observer.option={i}", ()) for i in range(len(_VARIANT_COLORS))]
    colors = palette(plain + variants[::-1])
    assert colors["gaifo"] == _COLORS["gaifo"] and colors["vgaifo-so"] == _COLORS["vgaifo-so"]
    assert [colors[s.label] for s in variants] == list(_VARIANT_COLORS)
    assert palette(variants[:2]) == {s.label: c for s, c in zip(variants[:2], _VARIANT_COLORS)}


def test_last_evaluations_mean_by_hand():
    scores = [0.1, 0.9, 0.2, 1.0, 0.3, 0.6, 0.4]  # a swinging policy: the final score alone says 0.4
    rows = tuple(row for i, x in enumerate(scores)  # an evaluation every other iteration
                 for row in ({"iteration": 2 * i + 1, "env_steps": 512 * i + 256, "normalized_return": x},
                             {"iteration": 2 * i + 2, "env_steps": 512 * i + 512}))
    run = RunRecord(Path("r"), tiny_config("gaifo"), rows, None)
    assert run.final_normalized == 0.4
    assert run.last_mean_normalized(5) == pytest.approx((0.2 + 1.0 + 0.3 + 0.6 + 0.4) / 5)
    assert run.last_mean_normalized(50) == pytest.approx(sum(scores) / 7)
    assert RunRecord(Path("r"), tiny_config("gaifo"), ({"iteration": 1, "env_steps": 256},), None).last_mean_normalized(5) is None
    stopped = RunRecord(Path("r"), tiny_config("gaifo"), rows, {"stopped_early": True})  # stopped at its target
    assert stopped.final_normalized == 0.4 and stopped.last_mean_normalized(5) is None
    held_out = {"stopped_early": True, "final_eval": {"normalized_return": 0.25, "mean_return": 40.0, "episodes": 10}}
    scored = RunRecord(Path("r"), tiny_config("gaifo"), rows, held_out)  # the held-out evaluation is the final
    assert (scored.final_normalized, scored.final_return, scored.stopped_early) == (0.25, 40.0, True)
    row = table_row(Series("E", "gaifo", 10, "", (run, scored)), target=0.95)
    assert (row.not_held_out, row.stopped) == (1, 1) and row.final.mean == pytest.approx((0.4 + 0.25) / 2)


def test_runs_that_differ_only_in_their_step_budget_share_a_row_unless_a_seed_repeats():
    """A run stopped at its target and one trained on to a larger budget are one experiment over seeds; the
    same seed under two budgets is two experiments, and stays in two rows labelled by the budget."""
    base = tiny_config("gaifo")
    run = lambda name, seed, steps, **kw: RunRecord(Path(name), replace(base, seed=seed, total_steps=steps, **kw), (),  # noqa: E731
                                                 {"wall_time_s": 60.0})
    shared = group_runs([run("a", 0, 300_000), run("b", 1, 1_000_000), run("c", 2, 300_000)])
    assert [(s.label, [r.seed for r in s.runs], s.budgets) for s in shared] == [("gaifo", [0, 1, 2], [300_000, 1_000_000])]
    apart = group_runs([run("a", 0, 300_000), run("a-1M", 0, 1_000_000), run("b", 1, 300_000)])
    assert sorted((s.label, [r.seed for r in s.runs]) for s in apart) == [
        ("gaifo [total_steps=1000000]", [0]), ("gaifo [total_steps=300000]", [0, 1])]
    assert all(s.default_config for s in apart)  # a budget is no config variant: both stay in Fig. 4
    gp = replace(base.discriminator, gradient_penalty=10.0)  # another variant still gets its own row
    mixed = group_runs([run("a", 0, 300_000), run("gp", 1, 1_000_000, discriminator=gp)])
    assert sorted(s.label for s in mixed) == ["gaifo", "gaifo [discriminator.gradient_penalty=10.0]"]
    text = results_markdown([table_row(s, 0.95) for s in shared], [], {}, 0.95, ["runs"])
    assert "gaifo on InvertedPendulum-v5: its runs had step budgets of 300,000 and 1,000,000 env steps" in text


def test_curve_panels_keep_the_papers_figure_to_defaults_and_put_each_algos_variants_beside_its_default():
    """Sixteen series in one panel hide the comparison (the IDP report had them): Fig. 4 draws the
    defaults, and each algorithm with variants gets a panel of its own, with the controls to compare."""
    from vgaifoso_reporting.report import curve_panels

    def s(algo, variant="", env="E", k=10):
        return Series(env, algo, k, variant, ())

    gaifo, gp, absorbing = s("gaifo"), s("gaifo", "gradient_penalty=10"), s("gaifo", "absorbing_state=True")
    short = Series("E", "vgaifo-so", 10, "total_steps=300000", (), config_variant="")  # seed 0 under two budgets
    long = Series("E", "vgaifo-so", 10, "total_steps=1000000", (), config_variant="")
    long_gp = Series("E", "vgaifo-so", 10, "gradient_penalty=10, total_steps=1000000", (), config_variant="gradient_penalty=10")
    constant, horizon = s("control-constant"), s("control-constant", "fixed_horizon=True")
    untrained, five = s("control-untrained-d"), s("gaifo", k=5)  # another demo count: not in the curves
    other_env = s("tcn", env="F")
    main, variants = curve_panels([gaifo, gp, absorbing, short, long, long_gp, constant, horizon, untrained, five, other_env])
    assert [(p.title, p.series) for p in main] == [
        ("E (10 demos)", (gaifo, short, long, constant, untrained)), ("F (10 demos)", (other_env,))]
    assert [(p.title, p.series) for p in variants] == [
        ("E: gaifo (10 demos)", (gaifo, gp, absorbing, constant, untrained)),
        ("E: vgaifo-so (10 demos)", (short, long, long_gp, constant, untrained)),
        ("E: control-constant (10 demos)", (constant, horizon, untrained))]
    assert curve_panels([gaifo, constant])[1] == []
    assert [p.series for p in curve_panels([gp, absorbing])[0]] == [(gp, absorbing)]  # no defaults: all of them


def test_a_reports_archive_under_docs_is_not_ignored_by_git():
    """The archive is the data a committed report is redrawn from: .gitignore's run folders are the
    repository's own runs/, not every folder named runs."""
    import subprocess

    repo = Path(__file__).resolve().parents[1]
    if subprocess.run(["git", "-C", str(repo), "rev-parse"], capture_output=True).returncode != 0:
        pytest.skip("not a git checkout")
    archived = f"docs/results/swimmer_1m/{ARCHIVE_DIR}/Swimmer-v5/gaifo-n10-s0-0123456789/metrics.jsonl"
    check = subprocess.run(["git", "-C", str(repo), "check-ignore", archived, "runs/sweeps/x/metrics.jsonl"],
                           capture_output=True, text=True)
    assert check.stdout.split() == ["runs/sweeps/x/metrics.jsonl"], check.stderr  # the archive is not ignored


REPO = Path(__file__).resolve().parent.parent


def test_the_overview_redraws_the_committed_table_from_the_archives(tmp_path):
    """docs/results/README.md is what the committed archives say, and nothing else."""
    from vgaifoso_reporting.overview import OVERVIEW_FILE, make_overview

    out = make_overview(REPO / "docs" / "results", tmp_path)
    assert out.read_text() == (REPO / "docs" / "results" / OVERVIEW_FILE).read_text()


def _made_by_line(results: Path) -> str:
    """The line of a results.md that names the runs it was drawn from."""
    return next(line for line in results.read_text().splitlines() if line.startswith("Made by"))


def test_every_committed_report_names_its_own_archive_as_its_one_source():
    """A committed results.md is drawn from the archive beside it: a header naming a run folder of the
    machine that drew it would point a reader at data the repository does not hold."""
    reports = sorted((REPO / "docs" / "results").glob(f"*/{RESULTS_FILE}"))
    assert len(reports) >= 7
    for report in reports:
        made_by = _made_by_line(report)
        assert made_by.endswith(f"under: `docs/results/{report.parent.name}/{ARCHIVE_DIR}`."), report


def test_an_overview_cell_is_the_default_at_ten_demos_with_the_largest_budget():
    """The largest budget leads the cell; a smaller budget with more seeds follows it, not hidden."""
    from vgaifoso_reporting.overview import cell_text, pick_cells, pick_more_seeded

    base = tiny_config("gaifo", env=replace(tiny_config("gaifo").env, id="Swimmer-v5"))

    def run(seed, steps, score, demos=10, **kw):
        summary = {"num_demos": demos, "final_eval": {"normalized_return": score, "mean_return": score}}
        return RunRecord(Path(f"r{seed}-{steps}"), replace(base, seed=seed, total_steps=steps, **kw), (), summary)

    short = [run(0, 300_000, 0.2), run(1, 300_000, 0.4), run(2, 300_000, 0.6)]
    long = [run(0, 1_000_000, 0.9), run(1, 1_000_000, 0.7)]
    variant = [run(0, 2_000_000, 0.1, eval_episodes=3, discriminator=replace(base.discriminator, gradient_penalty=10.0))]
    few_demos = [run(0, 2_000_000, 0.3, demos=5)]
    rows = [table_row(s, 0.95) for s in group_runs(short + long + variant + few_demos)]
    cell = pick_cells(rows)[("Swimmer-v5", "gaifo")]
    assert [r.config.total_steps for r in cell.series.runs] == [1_000_000, 1_000_000]
    # Runs stopped at the target, at a larger budget and with more seeds, do not displace runs that ran
    # their budget: a stopped run's final is its first evaluation above the target.
    stopped = [run(s, 3_000_000, 1.0) for s in range(4)]
    for r in stopped:
        r.summary["stopped_early"] = True
    rows = [table_row(s, 0.95) for s in group_runs(short + long + stopped)]
    assert [r.config.total_steps for r in pick_cells(rows)[("Swimmer-v5", "gaifo")].series.runs] == [1_000_000] * 2
    alone = pick_cells([table_row(s, 0.95) for s in group_runs(stopped)])[("Swimmer-v5", "gaifo")]
    assert "stopped at the target 4/4" in cell_text(alone, "Swimmer-v5", "gaifo")
    half = T975[1] * np.std([0.9, 0.7], ddof=1) / math.sqrt(2)
    assert cell_text(cell, "Swimmer-v5", "gaifo") == f"0.800 [{0.8 - half:.3f}, {0.8 + half:.3f}] · 2 seeds · 1M (poster 0.97)"
    rows = [table_row(s, 0.95) for s in group_runs(short + long + variant + few_demos)]
    also = pick_more_seeded(rows)[("Swimmer-v5", "gaifo")]
    assert [r.config.total_steps for r in also.series.runs] == [300_000] * 3
    half3 = T975[2] * np.std([0.2, 0.4, 0.6], ddof=1) / math.sqrt(3)
    assert cell_text(cell, "Swimmer-v5", "gaifo", "a", also, "b") == (
        f"0.800 [{0.8 - half:.3f}, {0.8 + half:.3f}] · 2 seeds · 1M · [a](a/results.md); "
        f"0.400 [{0.4 - half3:.3f}, {0.4 + half3:.3f}] · 3 seeds · 300k · [b](b/results.md) (poster 0.97)")
    # with as many seeds at the larger budget, nothing follows
    even = [table_row(s, 0.95) for s in group_runs(short[:2] + long)]
    assert pick_more_seeded(even) == {}
    assert cell_text(None, "Swimmer-v5", "control-constant") == "no archived run"


def _refuse_constant(name: str) -> float:
    raise ValueError(f"{name} is not JSON")


def test_json_written_holds_no_nan_and_reads_back_as_nan(tmp_path):
    """What the trainer and the archive write (strict_json.dumps) parses under a strict reader, with
    non-finite numbers as null, and the report's reader turns those nulls back into nan."""
    from vgaifoso_core import strict_json

    row = {"iteration": 2, "loss": math.nan, "kl": np.float32("inf"), "returns": [1.5, -math.inf], "ok": 0.25}
    assert json.dumps({"loss": math.nan}) == "{\"loss\": NaN}"  # the default writer: what strict readers refuse
    text = strict_json.dumps(row)
    parsed = json.loads(text, parse_constant=_refuse_constant)
    assert parsed == {"iteration": 2, "loss": None, "kl": None, "returns": [1.5, None], "ok": 0.25}
    (tmp_path / "metrics.jsonl").write_text(text + "\n")
    (back,) = RunFolder(tmp_path).metrics_rows()
    assert math.isnan(back["loss"]) and math.isnan(back["kl"]) and back["ok"] == 0.25 and back["iteration"] == 2
    with pytest.raises(TypeError):
        strict_json.dumps({"not json": object()})  # anything else JSON cannot hold still fails loudly
