"""docs/RESULTS.md and README.md's results block, generated from the committed run summaries.

Every experiment file with a ``[table] published = { scale, seeds }`` entry is one section of
docs/RESULTS.md: the file, the command, the settings and the code commits its summaries were
made with, then its tables in every evaluation view with their verdicts. No number is typed
by hand: ``fedcdl table FILE --report-only`` rebuilds the file's results and this document
byte for byte from the summaries under results/. The README's block between
``<!-- results:begin -->`` and ``<!-- results:end -->`` is the headline table (HEADLINE's file)
and a link here; the rest of the README is not touched.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

from fedcdl.launch.tables import (VIEWS, Table, TableError, choose, load_table, markdown_sections,
                                  statistics_note, table_rows, tuning_markdown)

HEADLINE = "methods"  # the experiment file whose table heads the README (else the first published one)
BEGIN, END = "<!-- results:begin -->", "<!-- results:end -->"


def published_tables(experiments: Path) -> list[Table]:
    """The experiment files that publish a scale and seeds, by name."""
    tables = []
    for path in sorted(Path(experiments).glob("*.toml")):
        table = load_table(path)
        if table.published:
            tables.append(table)
    return tables


def _settings_line(table: Table, scale: str) -> str:
    shared = {**table.settings, **{k: v for k, v in table.scales[scale].items()}}
    return ", ".join(f"{k} = {v!r}" if isinstance(v, str) else f"{k} = {v}" for k, v in shared.items()
                     if k not in ("deadline_s",))


def _commits(rows: list[dict[str, Any]]) -> str:
    commits = sorted({c for e in rows for c in e.get("commits", [])})
    return ", ".join(f"`{c[:12]}{'+dirty' if c.endswith('+dirty') else ''}`" if c != "unrecorded" else "unrecorded"
                     for c in commits) or "none yet"


def _repo_path(path: Path, root: Path) -> str:
    try:
        return str(Path(path).resolve().relative_to(root.resolve()))
    except ValueError:
        return str(path)


def verdict_lines(table: Table, rows: list[dict[str, Any]]) -> list[str]:
    """Which rows the generated verdicts call better, equivalent, worse or inconclusive, per view."""
    lines = []
    for view, title in VIEWS:
        groups: dict[str, list[str]] = {}
        for e in rows:
            if e.get(f"{view}_verdict"):
                groups.setdefault(e[f"{view}_verdict"], []).append(f"{e['method']} ({e['scheme']})")
        if groups:
            parts = [f"{verdict}: {', '.join(names)}" for verdict, names in sorted(groups.items())]
            lines.append(f"- {title}, against each row's baseline row: " + "; ".join(parts) + ".")
    return lines


def table_section(table: Table, root: Path, out: Path) -> list[str]:
    scale, seeds = table.published["scale"], table.published["seeds"]
    file = _repo_path(table.path, root)
    command = f"fedcdl table {file} --scale {scale} --seeds {','.join(map(str, seeds))}"
    lines = [f"## {table.title}", "", f"- file: [{file}](../{file}); results: "
             f"[results/{table.name}-{scale}.md](../results/{table.name}-{scale}.md)",
             f"- command: `{command}`", f"- settings: {_settings_line(table, scale)}"]
    if table.tunes:
        entries, chosen = choose(table, scale, seeds, out)
        lines += [f"- code: {_commits([{'commits': c} for c in _tuning_commits(table, scale, seeds, out)])}", "",
                  tuning_markdown(table, scale, seeds, out).split("\n", 2)[2].rstrip(), ""]
        return lines
    rows = table_rows(table, scale, seeds, out)
    lines += [f"- code: summaries made at {_commits(rows)}", "", statistics_note(table, seeds), ""]
    if table.note:
        lines += [table.note, ""]
    lines += markdown_sections(table, scale, seeds, rows, level="###")
    verdicts = verdict_lines(table, rows)
    if verdicts:
        lines += ["", "Verdicts:", ""] + verdicts
    return lines + [""]


def _tuning_commits(table: Table, scale: str, seeds: list[int], out: Path) -> list[list[str]]:
    from fedcdl.launch.tables import summaries_of

    return [[s.get("code_commit") or "unrecorded" for s in found]
            for found in summaries_of(table, scale, seeds, out).values()]


def results_markdown(experiments: Path, out: Path, root: Path) -> str:
    tables = published_tables(experiments)
    lines = ["# Results", "",
             "Generated from the committed run summaries (`results/<table>/<scale>/<row>-s<seed>/summary.json`) "
             "by `fedcdl table FILE --report-only`, which rebuilds each results file and this page byte for "
             "byte; no number here is typed by hand. Each section names its experiment file, the command that "
             "ran it, its settings and the commits of the code that made its summaries. Rows not run yet say so.",
             "",
             "Two evaluation views throughout: the **fleet model on pooled test** (the federation's one model on "
             "the shared test set) and the **own model on own test** (each silo's own final model on its own "
             "held-out test frames, drawn from its own distribution), beside the fleet model on each silo's own "
             "test frames and, for CDL, each silo's sub-network.", ""]
    lines += [f"- [{t.title}](#{_anchor(t.title)})" for t in tables] + [""]
    for table in tables:
        lines += table_section(table, root, out)
    return "\n".join(lines).rstrip() + "\n"


def _anchor(title: str) -> str:
    text = re.sub(r"[^\w\- ]", "", title.lower()).strip()
    return text.replace(" ", "-")


def headline_block(experiments: Path, out: Path) -> str:
    """The README's results block: the headline file's table, both views, and a link."""
    path = Path(experiments) / f"{HEADLINE}.toml"
    tables = published_tables(experiments)
    if path.exists():
        table = load_table(path)
    elif tables:
        table = next(t for t in tables if not t.tunes)
    else:
        raise TableError(f"{experiments}: no published experiment file for the headline table")
    scale, seeds = table.published["scale"], table.published["seeds"]
    rows = [e for e in table_rows(table, scale, seeds, out) if e["params_ours"] is not None or e["rmse_mean"]]
    against = next((f"{r.method} ({r.scheme})" for r in table.rows if r.name == table.compare), "each row's baseline")
    lines = [BEGIN, f"{table.title}: RMSE, mean ± sample std over seeds {', '.join(map(str, seeds))} "
             f"(`{scale}` scale); verdicts against {against} on the same seeds, margin ±{table.margin:g} "
             "(generated; every table, its settings and its commit in [docs/RESULTS.md](docs/RESULTS.md)).", "",
             "| method | scheme | seeds | fleet model on pooled test | verdict | own model on own test | verdict |",
             "|---|---|---:|---:|---|---:|---|"]
    from fedcdl.launch.tables import _pm

    for e in rows:
        seeds_found = e["seeds"] if e["params_ours"] is not None else "-"
        lines.append(f"| {e['method']} | {e['scheme']} | {seeds_found} | "
                     f"{_pm(e['rmse_mean'], e['rmse_std'], e['seeds'] if e['params_ours'] is not None else 1)} | "
                     f"{e['fleet_pooled_verdict'] or '-'} | "
                     f"{_pm(e['own_own_rmse_mean'], e['own_own_rmse_std'], e['own_own_seeds'])} | "
                     f"{e['own_own_verdict'] or '-'} |")
    lines.append(END)
    return "\n".join(lines)


def update_readme(readme: Path, block: str) -> bool:
    """Replace the README's results block (between the markers) with ``block``; False when the
    README has no markers (nothing written)."""
    from fedcdl.runtime.storage import atomic_write_text

    text = readme.read_text()
    if BEGIN not in text or END not in text:
        return False
    start, stop = text.index(BEGIN), text.index(END) + len(END)
    new = text[:start] + block + text[stop:]
    if new != text:
        atomic_write_text(readme, new)
    return True


def write_results_doc(root: Path, out: Path | None = None, written_already: frozenset[str] = frozenset()) -> list[Path]:
    """docs/RESULTS.md and README.md's block of the repository at ``root``, from ``out``
    (default ``root/results``), with the results file of every published table it links to
    (but the tables named in ``written_already``, whose files the caller just wrote); returns
    what it wrote."""
    from fedcdl.launch.tables import write_table, write_tuning_table
    from fedcdl.runtime.storage import atomic_write_text

    root = Path(root)
    out = Path(out) if out is not None else root / "results"
    experiments = root / "experiments"
    written: list[Path] = []
    for table in published_tables(experiments):
        if table.name in written_already:
            continue
        scale, seeds = table.published["scale"], list(table.published["seeds"])
        if table.tunes:
            written.append(write_tuning_table(table, scale, seeds, out))
        else:
            written += [p for p in write_table(table, scale, seeds, out, "png").values()]
    written.append(atomic_write_text(root / "docs" / "RESULTS.md", results_markdown(experiments, out, root)))
    if (root / "README.md").exists() and update_readme(root / "README.md", headline_block(experiments, out)):
        written.append(root / "README.md")
    return written


def repository_root(file: Path) -> Path | None:
    """The repository an experiment file belongs to (the folder above experiments/), if it is one."""
    folder = Path(file).resolve().parent
    if folder.name == "experiments" and (folder.parent / "docs").is_dir():
        return folder.parent
    return None


__all__ = ["write_results_doc", "results_markdown", "headline_block", "update_readme",
           "repository_root", "published_tables"]
