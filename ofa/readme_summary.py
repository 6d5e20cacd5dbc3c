"""The README's results summary: OFA and ACT per task (paper Table 1), from the committed ledger.

The block between ``BEGIN`` and ``END`` in README.md is generated from ``docs/results/cells.json``
(the same ledger the results pages are written from): per task, OFA's and ACT's success with 30
demonstrations in distribution beside the paper's, the twin revision the cells ran on, and a
link to the task's discussion on the results page. ``ofa experiment`` rewrites it whenever it
writes the results pages, and ``tests/test_readme.py`` fails when the README's block is stale.

    python -m ofa.readme_summary          # rewrite the README's block from the committed ledger
"""

from __future__ import annotations

import re
import sys
from pathlib import Path

from ofa.experiment import (DEFAULT_RESULTS_DIR, LEDGER_NAME, MISSING, Cell, Column, CellResult, experiment,
                            ledger_results, load_paper_results, paper_value, read_ledger)

BEGIN, END = "<!-- results:begin -->", "<!-- results:end -->"
SUMMARY_EXPERIMENT = "table1"
SUMMARY_METHODS = ("ofa", "act")
SUMMARY_DEMOS = 30
OTHER_PAGES = ("position", "background", "demos", "instance", "ablation")
README_NAME = "README.md"


class SummaryError(Exception):
    """The README has no (or a broken) pair of summary markers."""


def anchor(title: str) -> str:
    """GitHub's anchor of a markdown heading: lower case, spaces to hyphens, punctuation dropped."""
    return re.sub(r"[^a-z0-9 _-]", "", title.strip().lower()).replace(" ", "-")


def success_text(result: CellResult | None) -> str:
    """``17/20 = 85 %``; ``—`` for a cell not measured."""
    if result is None:
        return MISSING
    return f"{result.successes}/{result.episodes} = {result.percent:.0f} %"


def _revision_text(results: dict[str, CellResult | None], paper: dict) -> str:
    revisions = {m: r.twin_revision or 1 for m, r in results.items() if r is not None}   # unrecorded: 1
    if not revisions:
        return MISSING
    if len(set(revisions.values())) == 1:
        return str(next(iter(revisions.values())))
    return ", ".join(f"{paper['method_names'].get(m, m)} {rev}" for m, rev in revisions.items())


def summary_markdown(ledger: dict, paper: dict | None = None, link_dir: str = "docs/results") -> str:
    """The summary block (without the markers) from a ledger ({"cells": ..., "checkpoints": ...})."""
    paper = paper or load_paper_results()
    exp = experiment(SUMMARY_EXPERIMENT)
    results = ledger_results(exp, ledger)
    names = [paper["method_names"].get(m, m) for m in SUMMARY_METHODS]
    header = ["task"] + [f"{name} {who}" for name in names for who in ("ours", "paper")] + ["twin revision", "discussion"]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    episodes, seeds = set(), set()
    for task in exp.tasks:
        title = paper["task_names"].get(task, task)
        cells = {m: results.get(Cell(task, m, SUMMARY_DEMOS, exp.split)) for m in SUMMARY_METHODS}
        row = [title]
        for method, result in cells.items():
            theirs = paper_value(paper, exp.name, task, Column(method, SUMMARY_DEMOS))
            row += [success_text(result), MISSING if theirs is None else f"{theirs} %"]
            if result is not None:
                episodes.add(result.episodes)
                seeds.update([result.seed] if result.seed is not None else [])
        row += [_revision_text(cells, paper), f"[{title}]({link_dir}/{exp.name}.md#{anchor(title)})"]
        lines.append("| " + " | ".join(row) + " |")
    counts = "/".join(map(str, sorted(episodes))) or MISSING
    seed_text = f", scene seeds from {min(seeds)}" if seeds else ""
    pages = ", ".join(f"[{name}]({link_dir}/{name}.md)" for name in (exp.name,) + OTHER_PAGES)
    lines += ["", f"{SUMMARY_DEMOS} demonstrations, in distribution, {counts} evaluation episodes a cell{seed_text}; "
                  f"the paper's real robot: {paper['trials_per_cell']} trials a cell. Generated from "
                  f"[{LEDGER_NAME}]({link_dir}/{LEDGER_NAME}); every cell, interval and ablation: {pages}."]
    return "\n".join(lines)


def with_summary(readme_text: str, summary: str) -> str:
    """The README text with its block between the markers replaced by ``summary``."""
    if readme_text.count(BEGIN) != 1 or readme_text.count(END) != 1 or readme_text.index(BEGIN) > readme_text.index(END):
        raise SummaryError(f"the README needs one {BEGIN} … {END} pair")
    head, rest = readme_text.split(BEGIN)
    _, tail = rest.split(END)
    return f"{head}{BEGIN}\n{summary}\n{END}{tail}"


def readme_block(readme_text: str) -> str:
    """What the README holds between the markers."""
    return readme_text.split(BEGIN)[1].split(END)[0].strip("\n")


def readme_beside(results_dir: Path) -> Path | None:
    """The project README whose summary a results folder feeds: only ``<project>/docs/results``
    with a README holding the markers (a results folder elsewhere, as in tests, feeds none)."""
    results_dir = Path(results_dir).resolve()
    if results_dir.name != "results" or results_dir.parent.name != "docs":
        return None
    readme = results_dir.parent.parent / README_NAME
    return readme if readme.is_file() and BEGIN in readme.read_text() else None


def update_readme(readme: Path, ledger: dict, paper: dict | None = None, results_dir: Path | None = None) -> bool:
    """Rewrite the README's summary from ``ledger``; True when its text changed."""
    readme = Path(readme)
    results_dir = Path(results_dir) if results_dir is not None else readme.parent / DEFAULT_RESULTS_DIR
    try:
        link_dir = results_dir.resolve().relative_to(readme.parent.resolve()).as_posix()
    except ValueError:
        link_dir = results_dir.resolve().as_posix()
    text = readme.read_text()
    new = with_summary(text, summary_markdown(ledger, paper, link_dir))
    if new != text:
        readme.write_text(new)
    return new != text


def main(argv: list[str] | None = None) -> int:
    root = Path(argv[0]) if argv else Path(".")
    readme, results_dir = root / README_NAME, root / DEFAULT_RESULTS_DIR
    changed = update_readme(readme, read_ledger(results_dir / LEDGER_NAME), results_dir=results_dir)
    print(f"{readme}: {'summary rewritten' if changed else 'summary up to date'}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
