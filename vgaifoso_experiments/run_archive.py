"""The data behind a report, kept beside its figures: a compact copy of each run the report read.

Run folders hold checkpoints and live on the machine that trained them; once that machine is gone,
a report's figures cannot be redrawn, not even to add one more seed. So `vgaifoso report` also writes
`DIR/runs/`: per run its config.toml, its summary.json, its metrics rows cut to `ARCHIVED_KEYS`
(about 70 KB for a 1M-step run) and its seconds per phase (`phase_times.PHASES_FILE`). That folder is a
set of run folders like any other:

    vgaifoso report docs/results/swimmer_1m/runs runs/sweeps/new --out docs/results/swimmer_1m

redraws the report with the new runs added. A run given twice (its copy and its own folder) counts
once: the copy with more rows is kept. A report never drops archived runs it was not given unless
told to (`--drop-archived`), so that redrawing from a subset cannot lose data.
"""

from __future__ import annotations

import hashlib
import json
import re
import shutil
from collections.abc import Mapping, Sequence
from pathlib import Path

from vgaifoso_core import metric_schema
from vgaifoso_core import strict_json
from vgaifoso_core.phase_times import PHASES_FILE, phase_totals
from vgaifoso_core.run_folder import CONFIG_FILE, METRICS_FILE, SUMMARY_FILE

ARCHIVE_DIR = "runs"
# In every archive: what it is. A folder at DIR/runs without it (the user's own run folders, for a
# report written with --out at the repository's root) is never read as an archive, nor replaced.
MARKER_FILE = "report_archive.json"
# What the report reads of a metrics row (the schema's `archived` keys): its counters, the evaluations
# and their spread, the observer's error on the expert's states and D's accuracy (the results notes cite them).
ARCHIVED_KEYS = metric_schema.ARCHIVED_KEYS
MAX_SLUG = 96  # a variant's part of an archived folder's name, well under the file systems' 255
SIGNIFICANT_DIGITS = 6  # the report prints 3 decimals; 6 significant digits keep them and halve the bytes


class ArchiveError(ValueError):
    """A report would drop archived runs it was not given, or replace a folder that is no archive."""


def compact_row(row: dict) -> dict:
    """A metrics row cut to ARCHIVED_KEYS, floats rounded to SIGNIFICANT_DIGITS (integers kept)."""
    return {k: (round_significant(row[k]) if isinstance(row[k], float) else row[k]) for k in ARCHIVED_KEYS if k in row}


def round_significant(value: float) -> float:
    return float(f"{value:.{SIGNIFICANT_DIGITS}g}")


def run_fingerprint(record) -> str | None:
    """Which run a folder holds, the same for its own folder and its archived copy, running or done:
    its config's env, algo, seed and demo count with its first metrics row (wall time included, so
    that two runs of one seed differ). None for a run with no rows yet."""
    if not record.rows:
        return None
    first = json.dumps(compact_row(record.rows[0]), sort_keys=True)
    cfg = record.config
    text = f"{cfg.env.id}|{cfg.algo}|{cfg.seed}|{cfg.num_demos}|{first}"
    return hashlib.sha1(text.encode()).hexdigest()[:10]


def archive_name(record, variant: str = "") -> str:
    """A run's folder in the archive, readable and unique: ENV/ALGO-nDEMOS-sSEED[-VARIANT]-FINGERPRINT,
    VARIANT being the report's label of its config variant (`variant_slug`), so that the folders of a
    default run and of an option's run of one seed tell apart by name, not only by their config.toml."""
    tag = f"-{variant_slug(variant)}" if variant else ""
    return f"{record.env}/{record.algo}-n{record.num_demos}-s{record.seed}{tag}-{run_fingerprint(record)}"


def variant_slug(variant: str) -> str:
    """A variant label as a folder-name part: 'a.b=1, c=x y' -> 'a.b=1+c=x_y', cut to MAX_SLUG characters
    (the fingerprint after it keeps names unique)."""
    joined = "+".join(part.strip() for part in variant.split(","))
    return re.sub(r"[^A-Za-z0-9._=+-]", "_", joined)[:MAX_SLUG]


def _rank(record) -> tuple[bool, int]:
    return record.complete, len(record.rows)


def dedupe_runs(records: Sequence) -> tuple[list, list[str]]:
    """One record per run: where a run was read twice (e.g. from its folder and from an archive), the
    one with more rows; and notes on what was left out."""
    kept: dict[object, object] = {}  # in the order first read; a run without rows is its own (keyed by position)
    pairs = []
    for i, record in enumerate(records):
        key = run_fingerprint(record) or i
        if key in kept:
            if _rank(record) <= _rank(kept[key]):
                pairs.append((record, kept[key]))
                continue
            pairs.append((kept[key], record))
        kept[key] = record
    notes = [f"{len(pairs)} run(s) were read twice (e.g. {pairs[0][0].path} and {pairs[0][1].path}); each counts once, "
             "from the copy with more rows"] if pairs else []
    return list(kept.values()), notes


def archived_fingerprints(archive: Path) -> dict[str, Path]:
    """Fingerprint -> folder of the runs an archive holds (its folder names end in the fingerprint)."""
    if not archive.exists():
        return {}
    if not (archive / MARKER_FILE).is_file():
        raise ArchiveError(f"{archive} exists and is not a report's archive (no {MARKER_FILE}); the report keeps its "
                           "runs' data there, so choose another --out")
    return {m.parent.name.rsplit("-", 1)[-1]: m.parent for m in archive.rglob(METRICS_FILE)}


def find_archives(folder: Path) -> list[Path]:
    """The report archives at or under `folder` (a results folder, its `runs/`, or a folder of results
    folders), sorted; ArchiveError if it holds none, so that a mistyped path does not pass for an empty
    archive."""
    folder = Path(folder)
    markers = [folder / MARKER_FILE] if (folder / MARKER_FILE).is_file() else sorted(folder.rglob(MARKER_FILE))
    if not markers:
        raise ArchiveError(f"{folder} " + (f"holds no report archive (no {MARKER_FILE} in it or below it)"
                                           if folder.is_dir() else "is not a folder"))
    return [m.parent for m in markers]


def archived_complete_runs(folder: Path) -> list[Path]:
    """The archived copies of complete runs (summary.json) in the report archives at or under `folder`
    (`find_archives`), sorted."""
    return sorted(s.parent for archive in find_archives(folder) for s in archive.rglob(SUMMARY_FILE)
                  if (s.parent / CONFIG_FILE).is_file())


def check_nothing_dropped(records: Sequence, out_dir: Path, drop_archived: bool) -> list[str]:
    """Raise ArchiveError if writing this report's archive would drop runs archived in out_dir before;
    with drop_archived, notes naming those runs instead."""
    given = {run_fingerprint(r) for r in records}
    dropped = sorted(str(path.relative_to(out_dir)) for key, path in archived_fingerprints(out_dir / ARCHIVE_DIR).items()
                     if key not in given)
    if not dropped:
        return []
    if not drop_archived:
        raise ArchiveError(
            f"{out_dir / ARCHIVE_DIR} holds {len(dropped)} archived run(s) this report was not given (e.g. {dropped[0]}); "
            f"give {out_dir / ARCHIVE_DIR} as a RUN_DIR too to keep them in the report, or pass --drop-archived to let them go")
    return [f"dropped from the archive, as asked: {name}" for name in dropped]


def write_archive(records: Sequence, out_dir: Path, variants: Mapping[int, str]) -> Path:
    """DIR/runs/ holding exactly `records` (runs without rows left out), written beside the old one and
    swapped in whole, so that an archive read as an input is complete until the new one is. `variants`:
    id(record) -> its config variant's label, for the folder names (a default run: absent or '')."""
    archive = Path(out_dir) / ARCHIVE_DIR
    staging = archive.with_name(ARCHIVE_DIR + ".new")
    shutil.rmtree(staging, ignore_errors=True)
    staging.mkdir(parents=True)
    (staging / MARKER_FILE).write_text(json.dumps({"written_by": "vgaifoso report", "runs": sum(bool(r.rows) for r in records),
                                                   "keys": list(ARCHIVED_KEYS)}, indent=1) + "\n")
    for record in records:
        if not record.rows:
            continue
        folder = staging / archive_name(record, variants.get(id(record), ""))
        folder.mkdir(parents=True)
        (folder / CONFIG_FILE).write_bytes((Path(record.path) / CONFIG_FILE).read_bytes())
        if record.summary is not None:
            (folder / SUMMARY_FILE).write_text(strict_json.dumps(record.summary, indent=1, sort_keys=True) + "\n")
        (folder / METRICS_FILE).write_text(
            "".join(strict_json.dumps(compact_row(row), separators=(",", ":")) + "\n" for row in record.rows))
        phases = phase_totals(record.rows)  # from the full rows; an archived input has its totals beside it
        if phases:
            (folder / PHASES_FILE).write_text(strict_json.dumps({k: round_significant(v) for k, v in phases.items()},
                                                               indent=1) + "\n")
        elif (Path(record.path) / PHASES_FILE).is_file():
            (folder / PHASES_FILE).write_bytes((Path(record.path) / PHASES_FILE).read_bytes())
    old = archive.with_name(ARCHIVE_DIR + ".old")
    shutil.rmtree(old, ignore_errors=True)
    if archive.exists():
        archive.rename(old)
    staging.rename(archive)
    shutil.rmtree(old, ignore_errors=True)
    return archive
