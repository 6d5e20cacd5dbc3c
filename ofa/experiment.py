"""``ofa experiment``: the paper's experiments in the twin, built end to end, cached and resumable.

    ofa experiment table1|position|background|demos [--tasks T ...] [--methods M ...]
                   [--episodes 20] [--train-steps S] [--threads N] [--root experiments]
                   [--dry-run] [--results-only] [--remeasure]

An experiment is a grid of cells (task, method, demonstrations, split): the grid of the paper's
Table 1, Fig. 4a, Fig. 4b or Table 2 (``EXPERIMENTS``). A cell needs three artifacts, each built
once under the root folder:

    datasets/<task>/                          ofa collect: successful demos, split in, seeds 0…
    checkpoints/<task>-<method>-<demos>/      ofa train on the dataset's first <demos> episodes
    evals/<task>-<method>-<demos>-<split>.json (+ .md)   ofa eval, seeds 1000…

One dataset per task serves every method and demonstration count (the largest count plus the
trainer's validation episodes). Checkpoints and evaluations are shared between experiments that
need the same one: the position and background splits test table1's 30-demonstration
checkpoints, and table1's 30-demonstration evaluations are the demos experiment's 30 column.
A finished artifact is skipped ("cached"); an unfinished one resumes: collection goes on after
its last saved episode, training from its saved state (``--resume``), and an evaluation whose
report is missing (or holds another episode count) runs again. Ctrl-C stops cleanly; a re-run
goes on from there. A cell that fails is reported and the others still run.

After a run, and with ``--results-only``, ``docs/results/<experiment>.md`` and ``.png`` set our
success rates beside the paper's (``ofa/data/paper_results.json``, the one copy of them); what a
page holds below ``HAND_WRITTEN_MARKER`` (the discussion of its results) is kept, and the
README's results summary is rewritten with it (``ofa/readme_summary.py``).
The artifacts are too big to commit, so every measured cell and its checkpoint's provenance is
also kept in ``docs/results/cells.json`` (the ledger, committed): a later run on another
machine or a fresh checkout adds its cells to the ones measured before instead of dropping them,
and does not build again a cell the ledger holds at its episode count (``--remeasure`` does);
a cell measured again replaces its old entry.

The runner takes its three stage functions as parameters (:class:`Stages`), so tests drive it
with cheap stand-ins; :func:`runtime_stages` are the real ones (``ofa.collect``, the trainer,
``ofa.evaluate``).
"""

from __future__ import annotations

import json
import os
import platform
import shlex
import sys
import time
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable

from services.sim.revision import TWIN_REVISION, TWIN_REVISIONS
from shared.exit_codes import EXIT_FAILED, EXIT_INTERRUPTED, EXIT_OK, EXIT_USAGE
from shared.objects.scenes import COLLECT_SEED, EVAL_SEED

PAPER_RESULTS_PATH = Path(__file__).parent / "data" / "paper_results.json"
DEFAULT_ROOT = Path("experiments")
DEFAULT_RESULTS_DIR = Path("docs/results")
LEDGER_NAME = "cells.json"      # in the results folder: every cell measured so far, all experiments
HAND_WRITTEN_MARKER = "<!-- hand-written below: ofa experiment rewrites the page above and keeps what follows -->"
LEDGER_PROVENANCE = ("demos", "steps", "complete", "seed", "device", "torch", "threads", "train_seconds",
                     "samples_per_second", "git_commit", "created", "twin_revision")   # what the ledger keeps of a checkpoint
DEFAULT_EPISODES = 20           # evaluation episodes per cell (the paper ran 10)
COLLECT_SPLIT = "in"            # demonstrations come from the collection area, as in the paper
MISSING = "—"                   # a cell we have not run
UNPUBLISHED = "n/a"             # a cell the paper gives no number for


class ExperimentError(Exception):
    """Bad input (unknown experiment, task, method) or a stage that did not deliver."""


# ------------------------------------------------------------------ the grids


@dataclass(frozen=True)
class Column:
    """One column of a paper table: a method trained on a number of demonstrations, evaluated
    with its own images or with an image ablation (``ofa eval --image-ablation``)."""
    method: str
    demos: int
    ablation: str = "none"


@dataclass(frozen=True)
class Cell:
    task: str
    method: str
    demos: int
    split: str
    ablation: str = "none"      # an ablated cell evaluates the checkpoint of the plain one

    @property
    def checkpoint_name(self) -> str:
        return f"{self.task}-{self.method}-{self.demos}"

    @property
    def name(self) -> str:
        return f"{self.checkpoint_name}-{self.split}" + (f"-{self.ablation}" if self.ablation != "none" else "")


@dataclass(frozen=True)
class Experiment:
    name: str
    title: str
    split: str
    tasks: tuple[str, ...]
    columns: tuple[Column, ...]

    @property
    def cells(self) -> list[Cell]:
        """Task by task, so that each dataset is built once and then used by all its cells."""
        return [Cell(t, c.method, c.demos, self.split, c.ablation) for t in self.tasks for c in self.columns]

    @property
    def methods(self) -> list[str]:
        return list(dict.fromkeys(c.method for c in self.columns))

    @property
    def varies_demos(self) -> bool:
        return len({c.demos for c in self.columns}) > 1


TABLE1_TASKS = ("grasp_cup", "take_mug", "hold_scanner", "catch_loopy", "pinch_toy", "grasp_sanitizer", "lift_tray")
TABLE1_METHODS = ("act", "ofa-no-rel-no-focus", "ofa-no-rel", "ofa-no-focus", "ofa")
FIG4_TASKS = ("grasp_cup", "hold_scanner", "catch_loopy")

EXPERIMENTS: dict[str, Experiment] = {e.name: e for e in (
    Experiment("table1", "7 tasks × 5 methods, 30 demonstrations (paper Table 1)", "in",
               TABLE1_TASKS, tuple(Column(m, 30) for m in TABLE1_METHODS)),
    Experiment("position", "objects outside the collection area, ACT vs OFA (paper Fig. 4a)", "position",
               FIG4_TASKS, (Column("act", 30), Column("ofa", 30))),
    Experiment("background", "changed table, distractors and lighting (paper Fig. 4b)", "background",
               FIG4_TASKS, (Column("act", 30), Column("ofa-no-focus", 30), Column("ofa", 30))),
    Experiment("demos", "10 / 20 / 30 demonstrations, ACT vs OFA (paper Table 2)", "in",
               ("grasp_cup", "hold_scanner", "grasp_sanitizer"),
               tuple(Column(m, n) for n in (10, 20, 30) for m in ("act", "ofa"))),
    # not in the paper: generalisation to an object instance no demonstration showed, and
    # whether the policy uses its image at all (its images replaced by constant grey)
    Experiment("instance", "a held-out object instance in the collection area, ACT vs OFA", "instance",
               FIG4_TASKS, (Column("act", 30), Column("ofa", 30))),
    Experiment("ablation", "OFA with its images and with constant grey images", "in",
               TABLE1_TASKS, (Column("ofa", 30), Column("ofa", 30, "grey"))),
)}


def experiment(name: str) -> Experiment:
    try:
        return EXPERIMENTS[name]
    except KeyError:
        raise ExperimentError(f"unknown experiment {name!r}; experiments: {', '.join(EXPERIMENTS)}") from None


def select(exp: Experiment, tasks: list[str] | None = None, methods: list[str] | None = None) -> Experiment:
    """The experiment restricted to some of its tasks and methods (clear errors for names that
    are unknown or not part of it)."""
    from services.policy.config import METHODS
    from shared.objects.scenes import tasks as known_tasks

    for names, known, own, kind in ((tasks, list(known_tasks()), exp.tasks, "task"),
                                    (methods, list(METHODS), exp.methods, "method")):
        for name in names or []:
            if name not in known:
                raise ExperimentError(f"unknown {kind} {name!r}; {kind}s: {', '.join(known)}")
            if name not in own:
                raise ExperimentError(f"{kind} {name!r} is not part of experiment {exp.name} "
                                      f"({kind}s: {', '.join(own)})")
    return replace(exp, tasks=tuple(t for t in exp.tasks if not tasks or t in tasks),
                   columns=tuple(c for c in exp.columns if not methods or c.method in methods))


def dataset_size() -> int:
    """Demonstrations per task dataset: the largest count any experiment trains on, plus the
    episodes the trainer holds out for its validation loss."""
    from services.policy.config import TrainConfig

    return max(c.demos for e in EXPERIMENTS.values() for c in e.columns) + TrainConfig().val_episodes


# ------------------------------------------------------------------ artifacts on disk


@dataclass(frozen=True)
class Artifacts:
    """Where a cell's artifacts live under the root, and whether they are finished. From
    revision 3 on each twin revision has a folder of its own (``<root>/rev3/…``): a dataset
    recorded on another twin is not this twin's."""
    root: Path
    revision: int = TWIN_REVISION

    @property
    def base(self) -> Path:
        return self.root if self.revision <= 2 else self.root / f"rev{self.revision}"

    def dataset(self, task: str) -> Path:
        return self.base / "datasets" / task

    def checkpoint(self, cell: Cell) -> Path:
        return self.base / "checkpoints" / cell.checkpoint_name

    def report(self, cell: Cell) -> Path:
        """The evaluation report without its suffix (``ofa.evaluate.write_report`` adds .json/.md)."""
        return self.base / "evals" / cell.name

    def report_json(self, cell: Cell) -> Path:
        return self.report(cell).parent / (cell.name + ".json")

    @property
    def runs(self) -> Path:
        return self.base / "runs"


def read_json(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None


def checkpoint_status(path: Path) -> tuple[str, str]:
    """("cached" | "partial" | "missing", detail). The trainer exports a loadable checkpoint every
    few hundred steps, so config.json + model.safetensors alone do not mean finished: its
    provenance says ``complete`` once the last step is done."""
    config = read_json(path / "config.json") if (path / "model.safetensors").is_file() else None
    if config is not None and config.get("provenance", {}).get("complete", True):
        return "cached", f"{config['provenance'].get('steps', '?')} steps"
    state = read_json(path / "train_state" / "state.json")
    if state is not None:
        return "partial", f"resumes at step {state.get('step', '?')}"
    return ("partial", "unfinished files, starts over") if path.exists() else ("missing", "")


def report_status(path: Path, episodes: int) -> tuple[str, str]:
    """A report counts as done when it holds the episode count asked for."""
    report = read_json(path)
    if report is None or not isinstance(report.get("successes"), int):
        return "missing", ""
    if report.get("episodes") != episodes:
        return "stale", f"holds {report.get('episodes')} episodes, {episodes} wanted: runs again"
    return "cached", f"{report['successes']}/{report['episodes']}"


def successful_episodes(path: Path) -> int:
    """Successful episodes saved in a dataset folder (0 when there is none yet)."""
    from services.policy.dataset import INFO_PATH, Dataset

    if not (path / INFO_PATH).is_file():
        return 0
    return sum(1 for e in Dataset(path).episodes if e.get("success"))


# ------------------------------------------------------------------ the stages


@dataclass(frozen=True)
class Stages:
    """What builds each artifact. Every function writes its output where it is told and may be
    interrupted; the runner decides from the files whether it has to run at all."""
    collect: Callable[[str, int, Path, int], None]          # (task, episodes, out, first seed)
    train: Callable[[Path, str, int, Path, bool], None]     # (dataset, method, demos, out, resume)
    evaluate: Callable[..., None]   # (checkpoint, task, split, episodes, seed, report, image_ablation)
    dataset_episodes: Callable[[Path], int] = successful_episodes


def train_argv(data: Path, method: str, demos: int, out: Path, steps: int | None = None,
               threads: int | None = None) -> list[str]:
    """The ``ofa train`` arguments of one checkpoint (also printed in the results)."""
    argv = ["--data", str(data), "--method", method, "--demos", str(demos), "--out", str(out)]
    argv += ["--steps", str(steps)] if steps else []
    argv += ["--threads", str(threads)] if threads else []
    return argv


def runtime_stages(runs_root: Path, train_steps: int | None = None, threads: int | None = None) -> Stages:
    """The real stages: collection and evaluation through the runtime, training with the trainer
    (in this process; it uses CUDA when present)."""

    def collect_stage(task: str, episodes: int, out: Path, seed: int) -> None:
        from ofa.collect import collect

        collect(task, episodes, out, seed=seed, split=COLLECT_SPLIT, runs_root=runs_root)

    def train_stage(data: Path, method: str, demos: int, out: Path, resume: bool) -> None:
        import argparse

        from services.policy.train import add_train_arguments, train_main

        argv = train_argv(data, method, demos, out, train_steps, threads)
        argv += ["--resume"] if resume else (["--force"] if out.exists() else [])
        rc = train_main(add_train_arguments(argparse.ArgumentParser(prog="ofa train")).parse_args(argv))
        if rc == EXIT_INTERRUPTED:
            raise KeyboardInterrupt   # the trainer saved its state; a re-run resumes it
        if rc != EXIT_OK:
            raise ExperimentError(f"ofa train {shlex.join(argv)} failed (exit {rc})")

    def evaluate_stage(checkpoint: Path, task: str, split: str, episodes: int, seed: int, report: Path,
                       image_ablation: str = "none") -> None:
        from ofa.evaluate import evaluate, recordings_dir, write_report

        write_report(evaluate(checkpoint, task, split, episodes, seed, runs_root, recordings=recordings_dir(report),
                              image_ablation=image_ablation), report)

    return Stages(collect_stage, train_stage, evaluate_stage)


# ------------------------------------------------------------------ the runner


class Progress:
    """One line per stage start and finish, stamped with the time since the experiment began."""

    def __init__(self, emit: Callable[[str], None] = lambda line: print(line, flush=True)):
        self.emit, self.t0 = emit, time.monotonic()

    def line(self, text: str) -> None:
        self.emit(f"[{_clock(time.monotonic() - self.t0)}] {text}")

    @contextmanager
    def stage(self, what: str, detail: str = ""):
        self.line(f"{what}: start{' (' + detail + ')' if detail else ''}")
        started = time.monotonic()
        try:
            yield
        except BaseException as exc:
            self.line(f"{what}: stopped after {_clock(time.monotonic() - started)} ({type(exc).__name__})")
            raise
        self.line(f"{what}: done in {_clock(time.monotonic() - started)}")


def _clock(seconds: float) -> str:
    minutes, s = divmod(int(seconds), 60)
    return f"{minutes // 60:d}:{minutes % 60:02d}:{s:02d}"


@dataclass
class RunSummary:
    evaluated: list[Cell] = field(default_factory=list)     # this run or cached
    failed: dict[str, str] = field(default_factory=dict)    # cell name -> why
    recorded: list[Cell] = field(default_factory=list)      # measured by an earlier run (the ledger)


def run_experiment(exp: Experiment, stages: Stages, root: Path = DEFAULT_ROOT, episodes: int = DEFAULT_EPISODES,
                   progress: Progress | None = None, ledger: dict | None = None) -> RunSummary:
    """Build every cell's dataset, checkpoint and evaluation, skipping finished ones. A cell the
    ``ledger`` holds at this episode count was measured by an earlier run (on another machine
    perhaps, whose artifacts are gone) and is not built again. A cell that fails is recorded and
    the others go on (the cells needing a failed dataset are skipped); KeyboardInterrupt stops
    the run."""
    if episodes < 1:
        raise ExperimentError("--episodes must be at least 1")
    progress = progress or Progress()
    artifacts, summary = Artifacts(Path(root)), RunSummary()
    broken: dict[Path, str] = {}    # artifacts that failed in this run: not retried for each cell
    progress.line(f"experiment {exp.name}: {len(exp.cells)} cells, {episodes} evaluation episodes each, root {root}")
    for cell in exp.cells:
        earlier = measured_earlier(cell, artifacts, episodes, ledger)
        if earlier:
            progress.line(f"eval {cell.name}: measured earlier ({earlier['successes']}/{episodes}, in the "
                          f"results ledger; --remeasure builds it again)")
            summary.recorded.append(cell)
            continue
        try:
            data = _ensure_dataset(cell.task, stages, artifacts, broken, progress)
            checkpoint = _ensure_checkpoint(cell, data, stages, artifacts, broken, progress)
            _ensure_report(cell, checkpoint, episodes, stages, artifacts, progress)
            summary.evaluated.append(cell)
        except Exception as exc:    # noqa: BLE001 — one cell's failure must not end a day-long run
            summary.failed[cell.name] = str(exc) or type(exc).__name__
            progress.line(f"cell {cell.name}: FAILED: {summary.failed[cell.name]}")
    progress.line(f"experiment {exp.name}: {len(summary.evaluated)} cells evaluated, {len(summary.recorded)} "
                  f"measured earlier, {len(summary.failed)} failed")
    return summary


def measured_earlier(cell: Cell, artifacts: Artifacts, episodes: int, ledger: dict | None) -> dict | None:
    """The ledger's entry of a cell measured at this episode count by an earlier run, where this
    root has no report of its own (a report here is the newer measurement)."""
    entry = (ledger or {}).get("cells", {}).get(ledger_key(cell.name, artifacts.revision))
    if not entry or entry.get("episodes") != episodes:
        return None
    return None if report_status(artifacts.report_json(cell), episodes)[0] == "cached" else entry


def _built_once(path: Path, broken: dict[Path, str]) -> None:
    if path in broken:
        raise ExperimentError(f"{path} failed earlier in this run: {broken[path]}")


def _ensure_dataset(task: str, stages: Stages, artifacts: Artifacts, broken: dict, progress: Progress) -> Path:
    path, wanted = artifacts.dataset(task), dataset_size()
    _built_once(path, broken)
    have = stages.dataset_episodes(path)
    if have >= wanted:
        progress.line(f"dataset {task}: cached ({have} episodes)")
        return path
    try:
        with progress.stage(f"dataset {task}", f"{wanted} episodes, {have} saved"):
            stages.collect(task, wanted, path, COLLECT_SEED)
        have = stages.dataset_episodes(path)
        if have < wanted:
            raise ExperimentError(f"dataset {task} holds {have} of {wanted} successful episodes after this "
                                  f"collection (the demonstrator failed too often); a re-run collects more")
    except Exception as exc:
        broken[path] = str(exc)
        raise
    return path


def _ensure_checkpoint(cell: Cell, data: Path, stages: Stages, artifacts: Artifacts, broken: dict,
                       progress: Progress) -> Path:
    path = artifacts.checkpoint(cell)
    _built_once(path, broken)
    status, detail = checkpoint_status(path)
    if status == "cached":
        progress.line(f"checkpoint {cell.checkpoint_name}: cached ({detail})")
        return path
    try:
        with progress.stage(f"checkpoint {cell.checkpoint_name}", detail or "new"):
            stages.train(data, cell.method, cell.demos, path, (path / "train_state" / "state.json").is_file())
        if checkpoint_status(path)[0] != "cached":
            raise ExperimentError(f"training left no complete checkpoint in {path}")
    except Exception as exc:
        broken[path] = str(exc)
        raise
    return path


def _ensure_report(cell: Cell, checkpoint: Path, episodes: int, stages: Stages, artifacts: Artifacts,
                   progress: Progress) -> None:
    status, detail = report_status(artifacts.report_json(cell), episodes)
    if status == "cached":
        progress.line(f"eval {cell.name}: cached ({detail})")
        return
    with progress.stage(f"eval {cell.name}", detail or f"{episodes} episodes from seed {EVAL_SEED}"):
        stages.evaluate(checkpoint, cell.task, cell.split, episodes, EVAL_SEED, artifacts.report(cell), cell.ablation)
    if report_status(artifacts.report_json(cell), episodes)[0] != "cached":
        raise ExperimentError(f"the evaluation wrote no report at {artifacts.report_json(cell)}")


def plan(exp: Experiment, root: Path = DEFAULT_ROOT, episodes: int = DEFAULT_EPISODES,
         dataset_episodes: Callable[[Path], int] = successful_episodes, ledger: dict | None = None) -> list[str]:
    """What a run would do, cell by cell, without doing any of it (``--dry-run``)."""
    artifacts, wanted = Artifacts(Path(root)), dataset_size()
    lines = [f"experiment {exp.name}: {exp.title}; {len(exp.cells)} cells, {episodes} evaluation episodes each, "
             f"root {root}"]
    for cell in exp.cells:
        earlier = measured_earlier(cell, artifacts, episodes, ledger)
        if earlier:
            lines.append(f"  {cell.name:<40} measured earlier ({earlier['successes']}/{episodes}, results ledger)")
            continue
        have = dataset_episodes(artifacts.dataset(cell.task))
        data = "cached" if have >= wanted else f"collect ({have}/{wanted} episodes saved)"
        ckpt, ckpt_detail = checkpoint_status(artifacts.checkpoint(cell))
        report, report_detail = report_status(artifacts.report_json(cell), episodes)
        lines.append(f"  {cell.name:<40} dataset {data:<32} checkpoint {_with(ckpt, ckpt_detail):<34} "
                     f"eval {_with(report, report_detail)}")
    return lines


def _with(status: str, detail: str) -> str:
    return f"{status} ({detail})" if detail else status


# ------------------------------------------------------------------ results beside the paper's


def load_paper_results(path: Path = PAPER_RESULTS_PATH) -> dict:
    return json.loads(Path(path).read_text())


def paper_value(paper: dict, experiment_name: str, task: str, column: Column) -> int | None:
    """The paper's success % for one cell of one experiment (None where it gives none)."""
    table = paper["experiments"].get(experiment_name)
    if table is None:   # an experiment of ours, not the paper's
        return None
    columns = [Column(c["method"], c["demos"]) for c in table["columns"]]
    row = table["rows"].get(task)
    return row[columns.index(column)] if row is not None and column in columns else None


@dataclass(frozen=True)
class CellResult:
    """Our measurement of one cell, as its evaluation report gives it."""
    successes: int
    episodes: int
    ci95: tuple[float, float]
    seed: int | None
    failures_by_stage: dict
    twin_revision: int | None = None   # the sim's TWIN_REVISION; None: not recorded (revision 1)
    earlier: "CellResult | None" = None  # the newest measurement on an older twin, beside this one

    @property
    def percent(self) -> float:
        return 100.0 * self.successes / self.episodes

    @property
    def revision(self) -> int:
        return self.twin_revision or 1

    def text(self) -> str:
        """E.g. ``85 % [64–95] n=20; rev 2: 95 %``, or ``95 % [76–99] n=20 (rev 2)`` for a cell
        measured on an older twin only."""
        low, high = self.ci95
        text = f"{self.percent:.0f} % [{100 * low:.0f}–{100 * high:.0f}] n={self.episodes}"
        if self.revision < TWIN_REVISION:
            return f"{text} (rev {self.revision})"
        if self.earlier is not None:
            text += f"; rev {self.earlier.revision}: {self.earlier.percent:.0f} %"
        return text


def ledger_key(name: str, revision: int | None) -> str:
    """A cell's or checkpoint's key in the ledger. From revision 3 on the key carries the twin's
    revision, so that a measurement on a newer twin stands beside the older one, not over it."""
    return name if (revision or 1) <= 2 else f"{name}@rev{revision}"


def _ledger_entries(ledger_part: dict, name: str) -> dict[int, dict]:
    """{revision: entry} of one cell or checkpoint in the ledger."""
    out = {}
    for key, entry in ledger_part.items():
        base, _, rev = key.partition("@rev")
        if base == name:
            out[int(rev) if rev else (entry.get("twin_revision") or 1)] = entry
    return out


def read_results(exp: Experiment, root: Path = DEFAULT_ROOT, ledger: dict | None = None) -> dict[Cell, CellResult]:
    """Every cell of the experiment that has an evaluation report under ``root``, whatever its
    episode count, or else an entry in the ledger (a measurement of an earlier run)."""
    return ledger_results(exp, record_measurements(exp, root, ledger or read_ledger(None)))


def ledger_results(exp: Experiment, ledger: dict) -> dict[Cell, CellResult]:
    """The experiment's cells that the ledger holds a measurement of."""
    results = {}
    for cell in exp.cells:
        measured = [(rev, _cell_result(entry)) for rev, entry in sorted(_ledger_entries(ledger["cells"], cell.name).items())
                    if entry.get("episodes")]
        if measured:   # the newest twin's measurement, with the one before it beside it
            newest = measured[-1][1]
            results[cell] = replace(newest, earlier=measured[-2][1] if len(measured) > 1 else None)
    return results


def _cell_result(entry: dict) -> CellResult:
    return CellResult(entry["successes"], entry["episodes"], tuple(entry["ci95"]), entry.get("seed"),
                      entry.get("failures_by_stage") or {}, entry.get("twin_revision"))


def read_ledger(path: Path | None) -> dict:
    """The committed record of measured cells and checkpoints ({"cells": {}, "checkpoints": {}});
    empty when there is none yet."""
    ledger = (read_json(path) if path else None) or {}
    return {"cells": dict(ledger.get("cells", {})), "checkpoints": dict(ledger.get("checkpoints", {}))}


def record_measurements(exp: Experiment, root: Path, ledger: dict) -> dict:
    """The ledger with this root's evaluation reports and checkpoint provenance of ``exp`` put in
    (they replace older entries of the same cell; entries this root lacks stay)."""
    artifacts = Artifacts(Path(root))
    cells, checkpoints = dict(ledger["cells"]), dict(ledger["checkpoints"])
    for cell in exp.cells:
        report = read_json(artifacts.report_json(cell))
        if report and report.get("episodes"):
            cells[ledger_key(cell.name, report.get("twin_revision"))] = {
                key: report.get(key) for key in ("successes", "episodes", "ci95", "seed", "failures_by_stage",
                                                 "twin_revision", "sensor", "calibration") if key in report}
        config = read_json(artifacts.checkpoint(cell) / "config.json")
        provenance = (config or {}).get("provenance", {})
        if config is not None and provenance.get("complete", True):   # a partial one is work, not a result
            # trained here: the root's artifacts do not travel between machines
            key = ledger_key(cell.checkpoint_name, provenance.get("twin_revision"))
            checkpoints[key] = {"machine": cpu_name(), **{
                key: provenance[key] for key in LEDGER_PROVENANCE if key in provenance}}
    return {"cells": dict(sorted(cells.items())), "checkpoints": dict(sorted(checkpoints.items()))}


def column_label(paper: dict, column: Column, with_demos: bool) -> str:
    name = paper["method_names"].get(column.method, column.method)
    name += f" ({column.ablation} images)" if column.ablation != "none" else ""
    return f"{name} {column.demos} demos" if with_demos else name


def results_rows(exp: Experiment, results: dict[Cell, CellResult], paper: dict) -> list[list[str]]:
    """The comparison table as text: a task column, then ours | paper for each column."""
    rows = []
    for task in exp.tasks:
        row = [paper["task_names"].get(task, task)]
        for column in exp.columns:
            ours = results.get(Cell(task, column.method, column.demos, exp.split, column.ablation))
            theirs = paper_value(paper, exp.name, task, column)
            row += [ours.text() if ours else MISSING, UNPUBLISHED if theirs is None else str(theirs)]
        rows.append(row)
    return rows


@dataclass(frozen=True)
class RunOptions:
    """How the numbers were (or are to be) made, for the results' commands section."""
    episodes: int = DEFAULT_EPISODES
    train_steps: int | None = None
    threads: int | None = None
    root: Path = DEFAULT_ROOT

    def command(self, exp: Experiment) -> str:
        argv = ["ofa", "experiment", exp.name, "--episodes", str(self.episodes)]
        argv += ["--train-steps", str(self.train_steps)] if self.train_steps else []
        argv += ["--threads", str(self.threads)] if self.threads else []
        argv += ["--root", str(self.root)] if Path(self.root) != DEFAULT_ROOT else []
        return shlex.join(argv)


def stage_commands(exp: Experiment, options: RunOptions) -> list[str]:
    """The three commands a cell amounts to, with placeholders for task, method and demos."""
    root = Path(options.root)
    data, ckpt = root / "datasets" / "TASK", root / "checkpoints" / "TASK-METHOD-DEMOS"
    train = train_argv(data, "METHOD", 0, ckpt, options.train_steps, options.threads)
    train[train.index("--demos") + 1] = "DEMOS"
    return [f"ofa collect TASK --episodes {dataset_size()} --seed {COLLECT_SEED} --split {COLLECT_SPLIT} --out {data}",
            "ofa train " + " ".join(train),
            f"ofa eval --policy {ckpt} --task TASK --split {exp.split} --episodes {options.episodes} "
            f"--seed {EVAL_SEED} --out {root / 'evals' / f'TASK-METHOD-DEMOS-{exp.split}'}"]


def cpu_name() -> str:
    """CPU model and cores of this machine."""
    model = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{model}, {os.cpu_count()} cores"


def machine() -> str:
    """The machine writing the results."""
    return f"{cpu_name()}, {platform.system()} {platform.release()}, Python {platform.python_version()}"


def checkpoint_rows(exp: Experiment, ledger: dict) -> list[list[str]]:
    """Per built checkpoint: what trained it and how long (from its recorded provenance)."""
    rows = []
    for cell in {c.checkpoint_name: c for c in exp.cells}.values():
        for revision, p in sorted(_ledger_entries(ledger["checkpoints"], cell.checkpoint_name).items()):
            rows.append(_checkpoint_row(cell, revision, p))
    return rows


def _checkpoint_row(cell: Cell, revision: int, p: dict) -> list[str]:
    seconds = p.get("train_seconds")
    return [cell.checkpoint_name + (f" (rev {revision})" if revision > 2 else ""),
            str(p.get("demos", cell.demos)), str(p.get("steps", "?")),
            "yes" if p.get("complete", True) else "no (partial)", _training_device(p),
            str(p.get("threads", "?")), f"{seconds / 60:.1f} min" if seconds is not None else "?",
            p.get("machine", "?")]


def _training_device(provenance: dict) -> str:
    if provenance.get("device"):
        return f"{provenance['device']} (torch {provenance.get('torch', '?')})"
    import torch   # not recorded: say what this machine's torch would have used

    return f"{'cuda' if torch.cuda.is_available() else 'cpu'} (not recorded; this machine's torch)"


def _markdown_table(header: list[str], rows: list[list[str]]) -> list[str]:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    return lines + ["| " + " | ".join(row) + " |" for row in rows]


def twin_revisions_line(results: dict[Cell, CellResult], paper: dict) -> str:
    """Which cells ran on which revision of the twin (unrecorded: 1)."""
    by_revision: dict[int, list[str]] = {}
    for cell, result in results.items():
        name = f"{paper['task_names'].get(cell.task, cell.task)} {paper['method_names'].get(cell.method, cell.method)}"
        by_revision.setdefault(result.twin_revision or 1, []).append(f"{name} {cell.demos} demos")
    parts = [f"revision {rev}: " + (", ".join(sorted(names)) if len(names) <= 8 else f"{len(names)} cells")
             for rev, names in sorted(by_revision.items())]
    meanings = "; ".join(f"{rev}: {about}" for rev, about in TWIN_REVISIONS.items())
    return (f"- The twin's revision (`TWIN_REVISION` in services/sim/revision.py; {meanings}), per cell: "
            + ("; ".join(parts) or MISSING) + ".")


def results_markdown(exp: Experiment, ledger: dict, paper: dict, options: RunOptions, plot_name: str) -> str:
    """The results page of ``exp`` from the ledger (:func:`record_measurements` has put the run's
    own measurements in it)."""
    results = ledger_results(exp, ledger)
    table = paper["experiments"].get(exp.name)
    source = (f"Paper source: {table['source'].rstrip('.')}." if table else
              "The paper has no such experiment: every paper column is n/a.")
    header = ["task"] + [f"{column_label(paper, c, exp.varies_demos)} {who}"
                         for c in exp.columns for who in ("ours", "paper")]
    eval_ns = sorted({r.episodes for r in results.values()})
    eval_seeds = sorted({r.seed for r in results.values() if r.seed is not None})
    lines = [f"# `ofa experiment {exp.name}`: {exp.title}", "",
             f"Success rate in the twin (ours: % with the 95 % Wilson interval and n, the evaluation episodes) "
             f"beside the paper's real-robot rate ({paper['trials_per_cell']} trials a cell). Split `{exp.split}`. "
             f"`{MISSING}`: not run yet; `{UNPUBLISHED}`: the paper gives no number. "
             f"{len(results)} of {len(exp.cells)} cells measured.", ""]
    lines += _markdown_table(header, results_rows(exp, results, paper))
    lines += ["", f"![ours vs paper]({plot_name})", "",
              source] + [f"Note: {n}" for n in paper.get("notes", [])]
    lines += ["", "## How these numbers were made", "",
              f"- Command: `{options.command(exp)}` (re-running it skips what is built and resumes the rest).",
              "- Per cell it runs " + ", ".join(f"`{c}`" for c in stage_commands(exp, options)) + ".",
              f"- Seeds: demonstrations from scene seed {COLLECT_SEED} (split `{COLLECT_SPLIT}`, failed attempts "
              f"discarded); evaluation scene seeds from {', '.join(map(str, eval_seeds)) or EVAL_SEED} on; "
              f"training seed as recorded below.",
              f"- Episode counts: {dataset_size()} demonstrations per task collected (training takes the first "
              f"DEMOS, the next ones are its validation episodes); evaluation episodes per cell: "
              f"{', '.join(map(str, eval_ns)) or MISSING} (the paper: {paper['trials_per_cell']}).",
              f"- Machine (the one writing this file; each checkpoint's training machine and device is below): {machine()}.",
              f"- Cells accumulate in `{LEDGER_NAME}` beside this file, from every machine that ran some: each "
              f"cell's dataset was collected there by the demonstrator of that day, so cells of different "
              f"dates rest on demonstrations of different demonstrator versions.",
              twin_revisions_line(results, paper),
              f"- Written: {time.strftime('%Y-%m-%d %H:%M %Z')}.", "",
              "## Checkpoints", ""]
    built, needed = checkpoint_rows(exp, ledger), len({c.checkpoint_name for c in exp.cells})
    lines += [f"{len(built)} of {needed} checkpoints built.", ""]
    if built:
        lines += _markdown_table(["checkpoint", "demos", "steps", "complete", "trained on", "threads",
                                  "training time", "machine"], built)
    lines += ["", "## Failures by stage", ""]
    failures = [[cell.name, f"{r.successes}/{r.episodes}",
                 ", ".join(f"{s}: {k}" for s, k in sorted(r.failures_by_stage.items())) or "none"]
                for cell, r in results.items()]
    lines += _markdown_table(["cell", "success", "failed episodes by stage"], failures) if failures else [MISSING]
    return "\n".join(lines) + "\n"


def plot_results(exp: Experiment, results: dict[Cell, CellResult], paper: dict, path: Path) -> None:
    """Grouped bars per task: ours (solid, with the 95 % interval) beside the paper's (hatched)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Patch

    n = len(exp.columns)
    width = 0.8 / (2 * n)
    bars = 2 * n * len(exp.tasks)
    fig, ax = plt.subplots(figsize=(min(16.0, max(9.0, 3.0 + 0.2 * bars)), 4.5))
    colors = plt.get_cmap("tab10").colors
    for i, column in enumerate(exp.columns):
        color = colors[i % len(colors)]
        for t, task in enumerate(exp.tasks):
            x = t + (2 * i + 0.5) * width - 0.4
            ours = results.get(Cell(task, column.method, column.demos, exp.split, column.ablation))
            if ours is None:
                ax.text(x, 1.0, MISSING, ha="center", va="bottom", fontsize=7, color=color)
            else:
                low, high = (100 * v for v in ours.ci95)
                # the Wilson bounds of 0 % and 100 % land a rounding error past the rate
                yerr = [[max(0.0, ours.percent - low)], [max(0.0, high - ours.percent)]]
                ax.bar(x, ours.percent, width, color=color, yerr=yerr, capsize=2, ecolor="black")
            theirs = paper_value(paper, exp.name, task, column)
            if theirs is not None:
                ax.bar(x + width, theirs, width, color=color, alpha=0.35, hatch="//", edgecolor=color)
            if theirs == 0:     # a zero-height bar is invisible: say it
                ax.text(x + width, 1.0, "0", ha="center", va="bottom", fontsize=7, color=color)
    legend = [Patch(color=colors[i % len(colors)], label=column_label(paper, c, exp.varies_demos))
              for i, c in enumerate(exp.columns)]
    legend += [Patch(facecolor="grey", label="ours (95 % CI)"),
               Patch(facecolor="grey", alpha=0.35, hatch="//", label=f"paper (real robot, {paper['trials_per_cell']} trials)")]
    ax.set_xticks(range(len(exp.tasks)), [paper["task_names"].get(t, t) for t in exp.tasks])
    ax.set_ylim(0, 105)
    ax.set_ylabel("success %")
    ax.set_title(f"ofa experiment {exp.name}: ours (solid) vs paper (hatched); {MISSING} = not run yet", fontsize=10)
    ax.legend(handles=legend, fontsize=8, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_results(exp: Experiment, root: Path = DEFAULT_ROOT, out_dir: Path = DEFAULT_RESULTS_DIR,
                  options: RunOptions | None = None, paper: dict | None = None) -> tuple[Path, Path]:
    """docs/results/<experiment>.md and .png from the root's evaluation reports and the ledger's
    earlier ones, and the ledger brought up to date. ``exp`` is the whole experiment (not a
    --tasks/--methods subset), so earlier runs' cells stay in it."""
    paper = paper or load_paper_results()
    options = options or RunOptions(root=Path(root))
    out_dir = Path(out_dir)
    md, png, ledger_path = out_dir / f"{exp.name}.md", out_dir / f"{exp.name}.png", out_dir / LEDGER_NAME
    ledger = record_measurements(exp, root, read_ledger(ledger_path))
    out_dir.mkdir(parents=True, exist_ok=True)
    plot_results(exp, ledger_results(exp, ledger), paper, png)
    md.write_text(results_markdown(exp, ledger, paper, options, png.name) + hand_written_part(md))
    ledger_path.write_text(json.dumps(ledger, indent=1) + "\n")
    from ofa import readme_summary   # it imports this module

    readme = readme_summary.readme_beside(out_dir)
    if readme is not None:           # the project's own docs/results: keep the README's summary in step
        readme_summary.update_readme(readme, ledger, paper, out_dir)
    return md, png


def hand_written_part(md: Path) -> str:
    """The discussion written by hand below :data:`HAND_WRITTEN_MARKER` on a results page, marker
    included ("" when the page has none), so that rewriting the page keeps it."""
    text = md.read_text() if md.is_file() else ""
    return "\n" + HAND_WRITTEN_MARKER + text.split(HAND_WRITTEN_MARKER, 1)[1] if HAND_WRITTEN_MARKER in text else ""


# ------------------------------------------------------------------ command line


def main(args) -> int:
    """``ofa experiment`` (the arguments are parsed in ofa/cli.py)."""
    try:
        full = experiment(args.name)
        chosen = select(full, _names(args.tasks), _names(args.methods))
    except ExperimentError as exc:
        print(f"ofa experiment: {exc}", file=sys.stderr, flush=True)
        return EXIT_USAGE
    root, options = Path(args.root), RunOptions(args.episodes, args.train_steps, args.threads, Path(args.root))
    ledger = None if args.remeasure else read_ledger(Path(args.results_dir) / LEDGER_NAME)
    if args.dry_run:
        print("\n".join(plan(chosen, root, args.episodes, ledger=ledger)))
        return EXIT_OK
    code = EXIT_OK
    if not args.results_only:
        stages = runtime_stages(root / "runs", args.train_steps, args.threads)
        try:
            summary = run_experiment(chosen, stages, root, args.episodes, ledger=ledger)
            code = EXIT_FAILED if summary.failed else EXIT_OK
        except ExperimentError as exc:
            print(f"ofa experiment: {exc}", file=sys.stderr, flush=True)
            return EXIT_USAGE
        except KeyboardInterrupt:
            print("ofa experiment: interrupted; run the same command again to resume", file=sys.stderr, flush=True)
            code = EXIT_INTERRUPTED
    md, png = write_results(full, root, Path(args.results_dir), options)
    print(f"results: {md} and {png}", flush=True)
    return code


def _names(values: list[str] | None) -> list[str] | None:
    """--tasks a b, --tasks a,b and repeated --tasks all mean the same."""
    if not values:
        return None
    return [name for value in values for name in value.split(",") if name]
