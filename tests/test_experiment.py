"""``ofa experiment``: the grids are the paper's, finished artifacts are never rebuilt, the
results put the paper's numbers in the right cells. Cheap stand-ins replace collect/train/eval."""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

import pytest

from ofa import experiment as ex
from ofa.evaluate import wilson_interval
from services.policy.config import METHODS
from shared.objects.scenes import tasks as known_tasks


class StandIns:
    """Stage functions that write the files the real ones would, count their calls and can be
    told to fail or to be interrupted at a given call."""

    def __init__(self, successes: int = 7):
        self.calls: Counter = Counter()
        self.trained: list[tuple[str, bool]] = []      # (checkpoint name, resume)
        self.interrupt_train_at: int | None = None
        self.partial_before_interrupt = False
        self.failing_collect: set[str] = set()
        self.successes = successes
        self.ablations: list[str] = []

    def stages(self) -> ex.Stages:
        return ex.Stages(self.collect, self.train, self.evaluate, self.dataset_episodes)

    def collect(self, task, episodes, out: Path, seed):
        self.calls["collect"] += 1
        if task in self.failing_collect:
            raise RuntimeError(f"the expert cannot {task}")
        out.mkdir(parents=True, exist_ok=True)
        (out / "count.json").write_text(json.dumps({"episodes": episodes, "seed": seed}))

    @staticmethod
    def dataset_episodes(path: Path) -> int:
        data = ex.read_json(path / "count.json")
        return data["episodes"] if data else 0

    def train(self, data, method, demos, out: Path, resume):
        self.calls["train"] += 1
        self.trained.append((out.name, resume))
        out.mkdir(parents=True, exist_ok=True)
        if self.calls["train"] == self.interrupt_train_at:
            if self.partial_before_interrupt:    # what the trainer leaves when Ctrl-C stops it
                (out / "train_state").mkdir(exist_ok=True)
                (out / "train_state" / "state.json").write_text(json.dumps({"step": 40}))
                (out / "model.safetensors").write_bytes(b"")
                (out / "config.json").write_text(json.dumps({"provenance": {"complete": False, "steps": 40}}))
            raise KeyboardInterrupt
        (out / "model.safetensors").write_bytes(b"")
        (out / "config.json").write_text(json.dumps({"provenance": {
            "complete": True, "steps": 100, "demos": demos, "device": "cuda:0", "torch": "2.x",
            "threads": 1, "train_seconds": 90.0}}))

    def evaluate(self, checkpoint, task, split, episodes, seed, report: Path, image_ablation="none"):
        self.calls["evaluate"] += 1
        self.ablations.append(image_ablation)
        write_fake_report(report, min(self.successes, episodes), episodes, seed)


def write_fake_report(report: Path, successes: int, episodes: int, seed: int = ex.EVAL_SEED,
                      twin_revision: int | None = ex.TWIN_REVISION) -> None:
    """An evaluation report as ``ofa eval`` writes it (``twin_revision=None``: one from before
    revisions were recorded)."""
    report.parent.mkdir(parents=True, exist_ok=True)
    report.with_suffix(".json").write_text(json.dumps({
        "successes": successes, "episodes": episodes, "ci95": list(wilson_interval(successes, episodes)),
        "seed": seed, "failures_by_stage": {"MANIPULATE": episodes - successes} if episodes > successes else {},
        **({"twin_revision": twin_revision} if twin_revision else {})}))


def quiet() -> ex.Progress:
    return ex.Progress(emit=lambda line: None)


def recording(lines: list[str]) -> ex.Progress:
    return ex.Progress(emit=lines.append)


# ------------------------------------------------------------------ the grids


def test_experiment_grids_are_the_papers():
    sizes = {name: len(e.cells) for name, e in ex.EXPERIMENTS.items()}
    assert sizes == {"table1": 7 * 5, "position": 3 * 2, "background": 3 * 3, "demos": 3 * 6,
                     "instance": 3 * 2, "ablation": 7 * 2}
    assert ex.EXPERIMENTS["table1"].methods == ["act", "ofa-no-rel-no-focus", "ofa-no-rel", "ofa-no-focus", "ofa"]
    assert ex.EXPERIMENTS["position"].tasks == ex.EXPERIMENTS["background"].tasks == (
        "grasp_cup", "hold_scanner", "catch_loopy")
    assert ex.EXPERIMENTS["background"].methods == ["act", "ofa-no-focus", "ofa"]
    assert {c.demos for c in ex.EXPERIMENTS["demos"].columns} == {10, 20, 30}
    assert ex.EXPERIMENTS["demos"].tasks == ("grasp_cup", "hold_scanner", "grasp_sanitizer")
    assert {e.name: e.split for e in ex.EXPERIMENTS.values()} == {
        "table1": "in", "position": "position", "background": "background", "demos": "in",
        "instance": "instance", "ablation": "in"}
    assert ex.EXPERIMENTS["instance"].tasks == ex.EXPERIMENTS["position"].tasks
    assert [c.ablation for c in ex.EXPERIMENTS["ablation"].columns] == ["none", "grey"]
    for e in ex.EXPERIMENTS.values():
        assert len(set(e.cells)) == len(e.cells)
        assert set(e.tasks) <= set(known_tasks()) and set(e.methods) <= set(METHODS)
    # the data set per task covers the largest count and the trainer's validation episodes
    assert ex.dataset_size() == 30 + 3


def test_paper_table_has_exactly_the_grid_of_each_experiment():
    paper = ex.load_paper_results()
    for e in ex.EXPERIMENTS.values():
        if e.name in ("instance", "ablation"):   # ours: the paper has neither
            assert e.name not in paper["experiments"]
            continue
        table = paper["experiments"][e.name]
        assert [ex.Column(c["method"], c["demos"]) for c in table["columns"]] == list(e.columns)
        assert tuple(table["rows"]) == e.tasks
        assert all(len(row) == len(e.columns) for row in table["rows"].values())
        assert table["split"] == e.split and table["source"]


def test_paper_numbers_are_the_published_ones():
    paper = ex.load_paper_results()
    value = lambda e, task, method, demos=30: ex.paper_value(paper, e, task, ex.Column(method, demos))
    assert value("table1", "grasp_cup", "act") == 20
    assert value("table1", "pinch_toy", "ofa-no-rel") == 10
    assert value("table1", "catch_loopy", "ofa-no-focus") == 90
    assert value("table1", "lift_tray", "ofa-no-rel-no-focus") == 90
    assert value("table1", "grasp_sanitizer", "ofa") == 100
    assert value("demos", "hold_scanner", "act", 10) == 10
    assert value("demos", "hold_scanner", "act", 30) == 60     # Table 2 (Table 1 says 30)
    assert value("demos", "grasp_cup", "ofa", 20) == 80
    assert value("position", "catch_loopy", "act") == 0
    assert value("position", "grasp_cup", "ofa") is None       # only a bar in Fig. 4a
    assert value("background", "grasp_cup", "ofa-no-focus") == 10
    assert value("background", "grasp_cup", "ofa") == 60
    assert value("background", "hold_scanner", "act") is None


def test_select_subsets_and_rejects_bad_names():
    table1 = ex.experiment("table1")
    sub = ex.select(table1, ["hold_scanner", "grasp_cup"], ["ofa"])
    assert [c.name for c in sub.cells] == ["grasp_cup-ofa-30-in", "hold_scanner-ofa-30-in"]
    with pytest.raises(ex.ExperimentError, match="unknown experiment 'table3'.*table1, position"):
        ex.experiment("table3")
    with pytest.raises(ex.ExperimentError, match="unknown task 'grasp_cap'"):
        ex.select(table1, ["grasp_cap"])
    with pytest.raises(ex.ExperimentError, match="unknown method 'ofa-plus'"):
        ex.select(table1, None, ["ofa-plus"])
    with pytest.raises(ex.ExperimentError, match="'ofa-no-rel' is not part of experiment position"):
        ex.select(ex.experiment("position"), None, ["ofa-no-rel"])
    with pytest.raises(ex.ExperimentError, match="'lift_tray' is not part of experiment demos"):
        ex.select(ex.experiment("demos"), ["lift_tray"])


# ------------------------------------------------------------------ caching and resuming


def test_an_interrupted_run_resumes_without_recomputing(tmp_path):
    demos = ex.experiment("demos")                  # 3 datasets, 18 checkpoints, 18 evaluations
    fake = StandIns()
    fake.interrupt_train_at = 9                     # Ctrl-C in the 3rd checkpoint of the 2nd task
    with pytest.raises(KeyboardInterrupt):
        ex.run_experiment(demos, fake.stages(), tmp_path, episodes=4, progress=quiet())
    assert fake.calls == {"collect": 2, "train": 9, "evaluate": 8}

    fake.calls.clear()
    fake.interrupt_train_at = None
    lines: list[str] = []
    summary = ex.run_experiment(demos, fake.stages(), tmp_path, episodes=4, progress=recording(lines))
    assert not summary.failed and len(summary.evaluated) == 18
    # finished artifacts stay; only the interrupted checkpoint and what was never built run
    assert fake.calls == {"collect": 1, "train": 10, "evaluate": 10}
    assert sum("dataset grasp_cup: cached" in line for line in lines) == 6
    assert any("checkpoint hold_scanner-act-20: start" in line for line in lines)
    assert any(line.endswith("done in 0:00:00") for line in lines)

    fake.calls.clear()
    lines.clear()
    ex.run_experiment(demos, fake.stages(), tmp_path, episodes=4, progress=recording(lines))
    assert fake.calls == {}
    assert sum("cached" in line for line in lines) == 3 * 18


def test_a_partly_trained_checkpoint_resumes_from_its_state(tmp_path):
    position = ex.select(ex.experiment("position"), ["grasp_cup"])
    fake = StandIns()
    fake.interrupt_train_at, fake.partial_before_interrupt = 1, True
    with pytest.raises(KeyboardInterrupt):
        ex.run_experiment(position, fake.stages(), tmp_path, episodes=2, progress=quiet())
    fake.interrupt_train_at = None
    status = ex.checkpoint_status(ex.Artifacts(tmp_path).checkpoint(position.cells[0]))
    assert status == ("partial", "resumes at step 40")     # exported weights are not a finished checkpoint
    ex.run_experiment(position, fake.stages(), tmp_path, episodes=2, progress=quiet())
    assert fake.trained == [("grasp_cup-act-30", False), ("grasp_cup-act-30", True), ("grasp_cup-ofa-30", False)]


def test_a_failed_dataset_fails_its_cells_once_and_the_others_go_on(tmp_path):
    position = ex.experiment("position")
    fake = StandIns()
    fake.failing_collect = {"hold_scanner"}
    summary = ex.run_experiment(position, fake.stages(), tmp_path, episodes=2, progress=quiet())
    assert set(summary.failed) == {"hold_scanner-act-30-position", "hold_scanner-ofa-30-position"}
    assert "the expert cannot hold_scanner" in summary.failed["hold_scanner-ofa-30-position"]
    assert len(summary.evaluated) == 4
    assert fake.calls == {"collect": 3, "train": 4, "evaluate": 4}     # not retried for the 2nd cell


def test_a_report_with_another_episode_count_runs_again(tmp_path):
    cell = ex.select(ex.experiment("table1"), ["grasp_cup"], ["ofa"])
    fake = StandIns()
    ex.run_experiment(cell, fake.stages(), tmp_path, episodes=2, progress=quiet())
    ex.run_experiment(cell, fake.stages(), tmp_path, episodes=5, progress=quiet())
    assert fake.calls == {"collect": 1, "train": 1, "evaluate": 2}
    assert ex.read_json(ex.Artifacts(tmp_path).report_json(cell.cells[0]))["episodes"] == 5


def test_dry_run_plan_says_what_is_cached(tmp_path):
    position = ex.select(ex.experiment("position"), ["grasp_cup"])
    fake = StandIns()
    ex.run_experiment(ex.select(position, None, ["act"]), fake.stages(), tmp_path, episodes=3, progress=quiet())
    fake.calls.clear()
    lines = ex.plan(position, tmp_path, episodes=3, dataset_episodes=fake.dataset_episodes)
    assert fake.calls == {}
    act, ofa = lines[1], lines[2]
    assert "grasp_cup-act-30-position" in act and act.count("cached") == 3
    assert "checkpoint missing" in ofa and "eval missing" in ofa and "dataset cached" in ofa


# ------------------------------------------------------------------ results beside the paper's


def test_results_put_the_papers_numbers_in_their_cells_and_dashes_where_not_run(tmp_path):
    table1, paper = ex.experiment("table1"), ex.load_paper_results()
    artifacts = ex.Artifacts(tmp_path / "experiments")
    write_fake_report(artifacts.report(ex.Cell("take_mug", "ofa", 30, "in")), 17, 20)
    rows = ex.results_rows(table1, ex.read_results(table1, artifacts.root), paper)
    by_task = {row[0]: row[1:] for row in rows}
    assert list(by_task) == ["Grasp Cup", "Take Mug", "Hold Scanner", "Catch Loopy", "Pinch Toy",
                             "Grasp Sanitizer", "Lift Tray"]
    # columns: ACT ours, ACT paper, w/o rel-of ours, paper, w/o rel …, w/o of …, OFA ours, OFA paper
    assert by_task["Take Mug"][1::2] == ["10", "30", "20", "40", "60"]
    assert by_task["Lift Tray"][1::2] == ["10", "90", "60", "60", "100"]
    assert by_task["Take Mug"][8] == "85 % [64–95] n=20"
    assert by_task["Take Mug"][0:8:2] == [ex.MISSING] * 4
    assert all(ours == ex.MISSING for row in rows if row[0] != "Take Mug" for ours in row[1::2])

    background = ex.experiment("background")
    rows = ex.results_rows(background, {}, paper)
    assert rows[0] == ["Grasp Cup", ex.MISSING, ex.UNPUBLISHED, ex.MISSING, "10", ex.MISSING, "60"]


def test_results_markdown_and_plot_are_written(tmp_path):
    demos = ex.select(ex.experiment("demos"), ["hold_scanner"], ["ofa"])
    root, out = tmp_path / "experiments", tmp_path / "docs" / "results"
    fake = StandIns(successes=3)
    ex.run_experiment(demos, fake.stages(), root, episodes=4, progress=quiet())
    options = ex.RunOptions(episodes=4, train_steps=100, root=root)
    md, png = ex.write_results(ex.experiment("demos"), root, out, options)
    assert (md, png) == (out / "demos.md", out / "demos.png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    text = md.read_text()
    header = next(line for line in text.splitlines() if line.startswith("| task"))
    assert "ACT 10 demos ours | ACT 10 demos paper | OFA 10 demos ours" in header
    hold = next(line for line in text.splitlines() if line.startswith("| Hold Scanner"))
    assert hold.split(" | ")[1:4] == [ex.MISSING, "10", "75 % [30–95] n=4"]
    assert "3 of 18 cells measured" in text
    assert f"ofa experiment demos --episodes 4 --train-steps 100 --root {root}" in text
    assert "--seed 1000" in text and "--steps 100" in text and "Machine" in text
    assert "| hold_scanner-ofa-20 | 20 | 100 | yes | cuda:0 (torch 2.x) | 1 | 1.5 min |" in text
    assert "3 of 18 checkpoints built" in text and "grasp_cup-act-10 |" not in text
    assert "MANIPULATE: 1" in text
    assert "demos.png" in text and "Table 2" in text


@pytest.mark.parametrize("successes", [0, 4])
def test_a_single_cell_at_0_or_100_percent_writes_its_results_in_a_fresh_folder(tmp_path, successes):
    """A 100 % cell's Wilson bound once came out a hair under its rate and the plot refused the
    negative error bar, so a whole experiment ended with no results page."""
    low, high = wilson_interval(successes, 4)
    assert low <= successes / 4 <= high
    table1 = ex.select(ex.experiment("table1"), ["grasp_cup"], ["ofa"])
    root, out = tmp_path / "experiments", tmp_path / "fresh" / "results"
    ex.run_experiment(table1, StandIns(successes=successes).stages(), root, episodes=4, progress=quiet())
    # the ledger of an older run holds bounds with that rounding error: they must plot too
    report = ex.Artifacts(root).report(ex.Cell("grasp_cup", "ofa", 30, "in")).with_suffix(".json")
    data = json.loads(report.read_text())
    data["ci95"] = [data["ci95"][0] + (1e-12 if successes == 0 else 0), data["ci95"][1] - (1e-12 if successes else 0)]
    report.write_text(json.dumps(data))
    md, png = ex.write_results(ex.experiment("table1"), root, out, ex.RunOptions(episodes=4, root=root))
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    cup = next(line for line in md.read_text().splitlines() if line.startswith("| Grasp Cup"))
    assert f"{25 * successes} % [" in cup
    assert ex.ledger_key("grasp_cup-ofa-30-in", ex.TWIN_REVISION) in ex.read_ledger(out / ex.LEDGER_NAME)["cells"]


def test_cells_measured_on_another_machine_stay_in_the_results_and_a_new_measurement_replaces_its_own(tmp_path):
    """The artifacts do not travel (experiments/ is not committed); the ledger does. A run in a
    fresh checkout adds its cells to the earlier ones instead of writing a table of its own."""
    table1, out = ex.experiment("table1"), tmp_path / "docs" / "results"
    earlier, fresh = tmp_path / "machine-a", tmp_path / "machine-b"
    fake = StandIns(successes=3)
    ex.run_experiment(ex.select(table1, ["grasp_cup", "take_mug"], ["ofa"]), fake.stages(), earlier,
                      episodes=4, progress=quiet())
    ex.write_results(table1, earlier, out)

    write_fake_report(ex.Artifacts(fresh).report(ex.Cell("take_mug", "ofa", 30, "in")), 1, 4)
    write_fake_report(ex.Artifacts(fresh).report(ex.Cell("lift_tray", "act", 30, "in")), 2, 4)
    md, _ = ex.write_results(table1, fresh, out)

    rows = {row.split(" | ")[0]: row.split(" | ") for row in md.read_text().splitlines() if row.startswith("| ")}
    assert rows["| Grasp Cup"][9] == "75 % [30–95] n=4"          # machine a's, kept
    assert rows["| Take Mug"][9] == "25 % [5–70] n=4"             # measured again on b: b's
    assert rows["| Lift Tray"][1] == "50 % [15–85] n=4"           # b's new cell
    assert "3 of 35 cells measured" in md.read_text()
    assert "| grasp_cup-ofa-30 | 30 |" in md.read_text()         # a's checkpoint provenance, kept
    ledger = ex.read_ledger(out / ex.LEDGER_NAME)
    assert ledger["cells"][ex.ledger_key("take_mug-ofa-30-in", ex.TWIN_REVISION)]["successes"] == 1
    assert set(ledger["checkpoints"]) == {"grasp_cup-ofa-30", "take_mug-ofa-30"}


def test_the_results_say_which_revision_of_the_twin_each_cell_ran_on(tmp_path):
    """Cells of different twin revisions are not comparable: a reader must see which is which,
    and the ones measured before revisions were recorded count as revision 1."""
    root, out = tmp_path / "experiments", tmp_path / "docs" / "results"
    write_fake_report(ex.Artifacts(root).report(ex.Cell("catch_loopy", "ofa", 30, "in")), 3, 4, twin_revision=2)
    write_fake_report(ex.Artifacts(root).report(ex.Cell("grasp_cup", "ofa", 30, "in")), 2, 4, twin_revision=None)
    md, _ = ex.write_results(ex.experiment("table1"), root, out)
    line = next(line for line in md.read_text().splitlines() if "twin's revision" in line)
    assert "revision 1: Grasp Cup OFA 30 demos; revision 2: Catch Loopy OFA 30 demos." in line
    assert ex.read_ledger(out / ex.LEDGER_NAME)["cells"]["catch_loopy-ofa-30-in"]["twin_revision"] == 2


def test_a_cell_the_ledger_holds_is_not_built_again_unless_remeasured(tmp_path):
    cells = ex.select(ex.experiment("table1"), ["grasp_cup"], ["act", "ofa"])
    ledger = {"cells": {ex.ledger_key("grasp_cup-ofa-30-in", ex.TWIN_REVISION): {
        "successes": 17, "episodes": 20, "ci95": [0.64, 0.95], "seed": 1000, "failures_by_stage": {"VERIFY": 3},
        "twin_revision": ex.TWIN_REVISION}}, "checkpoints": {}}
    fake, lines = StandIns(), []
    summary = ex.run_experiment(cells, fake.stages(), tmp_path, episodes=20, progress=recording(lines), ledger=ledger)
    assert summary.recorded == [ex.Cell("grasp_cup", "ofa", 30, "in")]
    assert fake.calls == {"collect": 1, "train": 1, "evaluate": 1}              # act only
    assert any("grasp_cup-ofa-30-in: measured earlier (17/20" in line for line in lines)
    assert "measured earlier" in ex.plan(cells, tmp_path, 20, fake.dataset_episodes, ledger)[2]
    # another episode count is another measurement; no ledger (--remeasure) builds everything
    ex.run_experiment(cells, fake.stages(), tmp_path, episodes=5, progress=quiet(), ledger=ledger)
    assert fake.calls["train"] == 2 and fake.calls["evaluate"] == 3
    fake.calls.clear()
    assert ex.run_experiment(cells, fake.stages(), tmp_path, episodes=20, progress=quiet()).recorded == []
    assert fake.calls == {"evaluate": 2}      # both checkpoints are cached; their reports hold 5 episodes


def test_cli_dry_run_and_bad_names(tmp_path, capsys):
    from ofa.cli import main

    assert main(["experiment", "position", "--tasks", "grasp_cup", "--dry-run", "--root", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "grasp_cup-act-30-position" in out and "grasp_cup-ofa-30-position" in out
    assert not any(tmp_path.iterdir())                                # a dry run builds nothing
    assert main(["experiment", "table9", "--dry-run"]) == 2
    assert main(["experiment", "demos", "--methods", "ofa,ofa-no-rel", "--dry-run"]) == 2
    assert "is not part of experiment demos" in capsys.readouterr().err


def test_cli_results_only_writes_the_results_from_existing_reports(tmp_path, capsys):
    from ofa.cli import main

    root, out = tmp_path / "experiments", tmp_path / "results"
    write_fake_report(ex.Artifacts(root).report(ex.Cell("catch_loopy", "act", 30, "position")), 0, 20)
    assert main(["experiment", "position", "--results-only", "--root", str(root), "--results-dir", str(out)]) == 0
    text = (out / "position.md").read_text()
    assert "| Catch Loopy | 0 % [0–16] n=20 | 0 | — | n/a |" in text
    assert (out / "position.png").is_file()


def test_an_ablated_cell_evaluates_the_plain_cells_checkpoint_with_its_images_replaced(tmp_path):
    stand_ins = StandIns()
    exp = ex.select(ex.experiment("ablation"), tasks=["grasp_cup"])
    summary = ex.run_experiment(exp, stand_ins.stages(), tmp_path, episodes=4, progress=quiet())
    assert [c.name for c in summary.evaluated] == ["grasp_cup-ofa-30-in", "grasp_cup-ofa-30-in-grey"]
    assert stand_ins.calls["train"] == 1 and stand_ins.ablations == ["none", "grey"]
    md, _ = ex.write_results(ex.experiment("ablation"), tmp_path, tmp_path / "results")
    assert "OFA (grey images)" in md.read_text() and "The paper has no such experiment" in md.read_text()


def test_a_cell_measured_again_on_a_newer_twin_stands_beside_its_older_measurement(tmp_path):
    """The ledger keeps each revision's measurement of a cell; the page shows the newest with the
    one before it, and a cell measured on an older twin only says so."""
    assert ex.TWIN_REVISION >= 3
    root, out = tmp_path / "experiments", tmp_path / "docs" / "results"
    older = ex.TWIN_REVISION - 1
    out.mkdir(parents=True)
    (out / ex.LEDGER_NAME).write_text(json.dumps({"cells": {
        ex.ledger_key("grasp_cup-ofa-30-in", older): {"successes": 19, "episodes": 20, "ci95": [0.76, 0.99],
                                                      "seed": 1000, "failures_by_stage": {}, "twin_revision": older},
        ex.ledger_key("take_mug-ofa-30-in", older): {"successes": 10, "episodes": 20, "ci95": [0.3, 0.7],
                                                     "seed": 1000, "failures_by_stage": {}, "twin_revision": older}},
        "checkpoints": {}}))
    artifacts = ex.Artifacts(root)
    assert artifacts.base == root / f"rev{ex.TWIN_REVISION}"          # a new twin's artifacts of its own
    write_fake_report(artifacts.report(ex.Cell("grasp_cup", "ofa", 30, "in")), 17, 20)
    md, _ = ex.write_results(ex.experiment("table1"), root, out)
    ledger = ex.read_ledger(out / ex.LEDGER_NAME)
    assert ledger["cells"][ex.ledger_key("grasp_cup-ofa-30-in", older)]["successes"] == 19   # kept
    assert ledger["cells"][f"grasp_cup-ofa-30-in@rev{ex.TWIN_REVISION}"]["successes"] == 17
    rows = {row[0]: row[1:] for row in ex.results_rows(ex.experiment("table1"), ex.ledger_results(
        ex.experiment("table1"), ledger), ex.load_paper_results())}
    assert rows["Grasp Cup"][8] == f"85 % [64–95] n=20; rev {older}: 95 %"
    assert rows["Take Mug"][8] == f"50 % [30–70] n=20 (rev {older})"
