"""Tasks and scenes: the paper's seven tasks, deterministic scene drawing, splits, placement."""

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from shared.objects.catalog import load_catalog
from shared.objects.scenes import (COLLECT_SEEDS, COLLECT_SPLITS, SPLITS, TABLE_RECT, WORK_RECT, Scene, TableLook,
                                   footprint, make_scene, resolve_instruction, task_for_instruction, task_spec,
                                   tasks)

CATALOG = load_catalog()
TASKS = list(tasks())
SEEDS = range(40)


def test_the_seven_tasks_of_the_paper():
    assert TASKS == ["grasp_cup", "take_mug", "hold_scanner", "catch_loopy", "pinch_toy",
                     "grasp_sanitizer", "lift_tray"]
    canonical = {"grasp_cup": "grasp the cup", "take_mug": "take the mug",
                 "hold_scanner": "hold the barcode scanner", "catch_loopy": "catch loopy",
                 "pinch_toy": "pinch the toy", "grasp_sanitizer": "grasp the sanitizer",
                 "lift_tray": "lift the tray with both hands"}
    for name, spec in tasks().items():
        assert spec.instruction == canonical[name]
        assert CATALOG.get(spec.object).role == "task" and CATALOG.get(spec.object).kind == spec.kind
        assert spec.instances() == [o.name for o in CATALOG.instances(spec.kind)]
        assert spec.hands == (("right", "left") if name == "lift_tray" else ("right",))
        assert spec.success.lift_height > 0 and spec.success.hold_time > 0
    assert task_spec("lift_tray").success.max_tilt_deg == pytest.approx(10.0)


@pytest.mark.parametrize("name", TASKS)
def test_task_rectangles(name):
    spec = task_spec(name)
    for rect in (spec.collection, spec.position_test):
        assert WORK_RECT.encloses(rect)
    assert not spec.collection.overlaps(spec.position_test)
    width, depth = np.ptp(spec.collection.y), np.ptp(spec.collection.x)
    assert 0.14 - 1e-9 <= depth <= 0.16 and 0.19 <= width <= 0.21  # about 15 x 20 cm
    if spec.hands == ("right",):
        assert spec.collection.y[1] <= 0.0      # on the right hand's side
    else:
        assert spec.collection.contains((np.mean(spec.collection.x), 0.0))  # centred


def test_instructions_resolve_to_tasks():
    for spec in tasks().values():
        for phrase in spec.instructions:
            assert task_for_instruction(phrase.upper() + "!") is spec
    assert task_for_instruction("please take the coffee mug").name == "take_mug"
    assert task_for_instruction("could you grab the hand sanitizer").name == "grasp_sanitizer"
    with pytest.raises(ValueError, match="say one of: grasp the cup"):
        task_for_instruction("dance")


@pytest.mark.parametrize("instruction, task, words", [
    ("catch the plush toy", "catch_loopy", "plush toy"),         # a kind's words
    ("grasp the red cup", "grasp_cup", "red cup"),               # looks and a kind
    ("pick up the bottle", "grasp_sanitizer", "bottle"),
    ("please grab loopy", "catch_loopy", "loopy"),               # an instance's alias
    ("catch the teddy bear", "catch_loopy", "teddy bear"),
    ("take the mug with the square handle", "take_mug", "mug with the square handle"),
    ("pinch the small blue duck", "pinch_toy", "small blue duck"),
    ("lift the big tray", "lift_tray", "big tray"),
    ("lift the tray with both hands", "lift_tray", "tray"),      # a task's phrase
    ("pinch the toy", "pinch_toy", "toy"),
])
def test_instructions_name_the_object_words_to_look_for(instruction, task, words):
    spec, found = resolve_instruction(instruction)
    assert (spec.name, found) == (task, words)
    assert task_for_instruction(instruction) is spec
    assert {o.kind for o in CATALOG.resolve(found)} == {spec.kind}   # perception can look for them


def test_scene_is_a_pure_function_of_its_arguments():
    for split in SPLITS:
        assert make_scene("grasp_cup", split, 7) == make_scene("grasp_cup", split, 7)
    seeds = [make_scene("take_mug", "in", s).target for s in range(10)]
    assert len({o.position for o in seeds}) == 10 and len({o.yaw for o in seeds}) == 10
    assert make_scene("grasp_cup", "in", 1).target != \
        make_scene("grasp_cup", "background", 1).target


def test_scene_is_the_same_in_another_process():
    """No salted hash() anywhere: a fresh interpreter with another hash seed agrees."""
    code = ("import json; from shared.objects.scenes import make_scene; "
            "print(json.dumps(make_scene('hold_scanner', 'background', 11).to_json()))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         env={"PYTHONHASHSEED": "12345", "PATH": ""},
                         cwd=Path(__file__).resolve().parents[1])
    assert json.loads(out.stdout) == make_scene("hold_scanner", "background", 11).to_json()


@pytest.mark.parametrize("name", TASKS)
def test_targets_stay_in_their_split_rectangle(name):
    spec = task_spec(name)
    for seed in SEEDS:
        for split in SPLITS:
            target = make_scene(name, split, seed).target
            assert target.name in spec.instances(split) and target.position[2] == pytest.approx(0.75)
            assert CATALOG.get(target.name).held_out == (split == "instance")
            assert spec.yaw_range[0] <= target.yaw <= spec.yaw_range[1]
            xy = target.position[:2]
            if split == "position":
                assert spec.position_test.contains(xy) and not spec.collection.contains(xy)
            else:
                assert spec.collection.contains(xy)
            assert all(TABLE_RECT.contains(p) for p in footprint(target, CATALOG))


def test_the_plain_splits_have_the_default_table_and_a_little_varied_light():
    default = json.loads((Path(__file__).resolve().parents[1] / "shared/objects/tasks.json").read_text())
    light = default["default_lighting"]
    lights = set()
    for name in TASKS:
        for split in ("in", "position", "instance"):
            scene = make_scene(name, split, 3)
            assert len(scene.objects) == 1 and scene.table.texture is None
            assert scene.table.rgba == CATALOG.get("table").rgba
            lit = scene.lighting
            lights.add(lit)
            # within tasks.json's lighting_variation about the default (15° azimuth, 8° elevation)
            assert math.degrees(math.acos(np.clip(np.dot(lit.direction, light["direction"]), -1, 1))) < 18
            assert abs(lit.ambient - light["ambient"]) <= 0.08 + 1e-9
            assert abs(lit.diffuse - light["diffuse"]) <= 0.06 + 1e-9
            assert min(lit.color) >= 0.92 and lit.shadow is False
    assert len(lights) == 3 * len(TASKS)
    # the light is a side stream: the same pose as before it varied, and another draw per seed
    assert make_scene("grasp_cup", "in", 1).lighting != make_scene("grasp_cup", "in", 2).lighting


@pytest.mark.parametrize("name", TASKS)
def test_the_splits_draw_instances_of_the_kind(name):
    spec = task_spec(name)
    drawn = {split: {make_scene(name, split, seed).target.name for seed in SEEDS} for split in SPLITS}
    kept = [o.name for o in CATALOG.instances(spec.kind) if not o.held_out]
    held = [o.name for o in CATALOG.instances(spec.kind) if o.held_out]
    for split in COLLECT_SPLITS:
        assert drawn[split] == set(kept)          # uniform among the kept ones: all of them in 40 seeds
    assert drawn["instance"] == set(held) and len(held) == 1


def test_no_demonstration_scene_has_a_held_out_instance():
    """Collection (ofa collect, ofa experiment) draws its scenes from the collection splits and
    seeds: not one of them puts a held-out instance on the table."""
    held = {o.name for o in CATALOG if o.held_out}
    for name in TASKS:
        for split in COLLECT_SPLITS:
            for seed in COLLECT_SEEDS:
                scene = make_scene(name, split, seed)
                assert not held & {o.name for o in scene.objects}, (name, split, seed)


def test_a_placement_may_add_objects_the_scene_did_not_draw():
    scene = make_scene("grasp_cup", "in", 0, placement={"cup": {"xy": [0.5, -0.2], "yaw": 0.0},
                                                        "cup_wide": {"xy": [0.5, 0.0]}})
    assert [(o.name, o.role) for o in scene.objects] == [("cup", "target"), ("cup_wide", "distractor")]
    assert scene.object("cup_wide").position == (0.5, 0.0, 0.75)
    assert scene == make_scene("grasp_cup", "in", 0, placement={"cup": {"xy": [0.5, -0.2], "yaw": 0.0},
                                                                "cup_wide": {"xy": [0.5, 0.0]}})
    assert Scene.from_json(json.loads(json.dumps(scene.to_json()))) == scene
    # one placed instance of the kind: it is the target, whichever the seed drew
    for seed in range(6):
        only = make_scene("grasp_cup", "in", seed, placement={"cup_wide": {"xy": [0.5, -0.2]}})
        assert [o.name for o in only.objects] == ["cup_wide"]
    # another task's object is added beside the drawn target
    mixed = make_scene("take_mug", "in", 2, placement={"cup": {"xy": [0.75, 0.3]}})
    assert CATALOG.get(mixed.target.name).kind == "mug"
    assert mixed.object("cup").role == "distractor"
    with pytest.raises(ValueError, match="overlaps"):
        make_scene("grasp_cup", "in", 0, placement={"cup": {"xy": [0.5, -0.2]}, "cup_tall": {"xy": [0.52, -0.2]}})


def _segment_distance(p, a, b):
    p, a, b = map(np.asarray, (p, a, b))
    t = np.clip((p - a) @ (b - a) / ((b - a) @ (b - a)), 0, 1)
    return np.linalg.norm(p - a - t * (b - a))


@pytest.mark.parametrize("name", TASKS)
def test_background_split_varies_texture_light_and_distractors(name):
    default = make_scene(name, "in", 0)
    textures, lights, counts = set(), set(), set()
    for seed in SEEDS:
        scene = make_scene(name, "background", seed)
        distractors = [o for o in scene.objects if o.role == "distractor"]
        counts.add(len(distractors))
        textures.add(scene.table.texture)
        lights.add(scene.lighting)
        assert scene.table.texture_path.is_file()
        assert scene.lighting != default.lighting
        assert math.isclose(np.linalg.norm(scene.lighting.direction), 1.0)
        for i, a in enumerate(scene.objects):
            assert all(TABLE_RECT.contains(p, 0.02) for p in footprint(a, CATALOG))
            for b in scene.objects[i + 1:]:
                clearance = (math.dist(a.position[:2], b.position[:2])
                             - CATALOG[a.name].footprint_radius - CATALOG[b.name].footprint_radius)
                assert clearance >= 0.02, f"{a.name} and {b.name} overlap"
        for d in distractors:  # out of the way of each hand coming to the target
            for hand in task_spec(name).hands:
                start = (0.25, -0.40) if hand == "right" else (0.25, 0.40)
                assert _segment_distance(d.position[:2], start, scene.target.position[:2]) \
                    >= CATALOG[d.name].footprint_radius + 0.08
    assert counts == {1, 2, 3}
    assert len(textures) >= 3 and len(lights) == len(SEEDS)


def test_json_round_trip():
    for split in SPLITS:
        scene = make_scene("lift_tray", split, 5)
        wire = json.loads(json.dumps(scene.to_json()))
        assert Scene.from_json(wire) == scene
        target = wire["objects"][0]
        assert np.allclose(target["quaternion_xyzw"],
                           [0, 0, math.sin(target["yaw"] / 2), math.cos(target["yaw"] / 2)])


def test_from_json_rejects_bad_input():
    wire = make_scene("grasp_cup", "in", 0).to_json()
    with pytest.raises(ValueError, match="unknown objects"):
        Scene.from_json({**wire, "objects": [{**wire["objects"][0], "name": "spaceship"}]})
    with pytest.raises(ValueError, match="position must be 3 finite numbers"):
        Scene.from_json({**wire, "objects": [{**wire["objects"][0], "position": [0, "nan", 1]}]})
    with pytest.raises(ValueError, match="malformed scene JSON"):
        Scene.from_json({k: v for k, v in wire.items() if k != "lighting"})
    with pytest.raises(ValueError, match="unknown split"):
        Scene.from_json({**wire, "split": "mars"})


def test_explicit_placement_overrides_the_draw():
    scene = make_scene("take_mug", "in", 4,
                       placement={"Coffee Mug": {"xy": [0.5, -0.2], "yaw": 1.0}})
    assert scene.target.position == (0.5, -0.2, 0.75) and scene.target.yaw == 1.0
    free_yaw = make_scene("take_mug", "in", 4, placement={"mug": {"xy": [0.5, -0.2]}}).target
    assert task_spec("take_mug").yaw_range[0] <= free_yaw.yaw <= task_spec("take_mug").yaw_range[1]
    drawn = make_scene("grasp_cup", "background", 8)
    placed = make_scene("grasp_cup", "background", 8, placement={drawn.target.name: {"xy": [0.45, -0.25]}})
    assert (placed.table, placed.lighting) == (drawn.table, drawn.lighting)
    assert [o.name for o in placed.objects] == [o.name for o in drawn.objects]
    distractor = drawn.objects[1].name
    moved = make_scene("grasp_cup", "background", 8,
                       placement={distractor: {"xy": [0.8, 0.4], "yaw": 0.0}})
    assert moved.object(distractor).position[:2] == (0.8, 0.4)


def test_a_fixed_table_look_changes_nothing_else_of_the_scene():
    drawn = make_scene("grasp_cup", "background", 1001)
    demo_table = make_scene("grasp_cup", "in", 0).table
    same_scene = make_scene("grasp_cup", "background", 1001, table=demo_table)
    assert same_scene.table == demo_table != drawn.table
    assert (same_scene.objects, same_scene.lighting) == (drawn.objects, drawn.lighting)
    striped = make_scene("grasp_cup", "in", 3, table=TableLook("stripes", (0.2, 0.5, 0.9, 1.0)))
    assert striped.table.texture_path.is_file() and Scene.from_json(striped.to_json()) == striped


@pytest.mark.parametrize("table, message", [
    ({"texture": "marble", "rgba": [1, 1, 1, 1]}, "unknown table texture 'marble'; textures: checker"),
    ({"texture": None, "rgba": [1, 1, 1]}, "table rgba must be 4 finite numbers"),
    ({"texture": None, "rgba": [1, float("nan"), 1, 1]}, "table rgba must be 4 finite numbers"),
    ({"texture": None, "rgba": [1.5, 1, 1, 1]}, "must lie in 0…1"),
    ({"rgba": [1, 1, 1, 1]}, "a table look is"),
    ("wood", "a table look is"),
])
def test_table_look_validation(table, message):
    with pytest.raises(ValueError, match=message):
        TableLook.from_json(table)


@pytest.mark.parametrize("placement, message", [
    ({"spaceship": {"xy": [0.5, -0.2]}}, "unknown object 'spaceship'; known objects: cup"),
    ({"table": {"xy": [0.5, -0.2]}}, r"placement names \['table'\], which cannot be placed"),
    ({"cup": {"xy": [2.0, 0.0]}}, "is off the table"),
    ({"cup": {"xy": [1.04, 0.0]}}, "is off the table"),
    ({"cup": {"xy": [float("nan"), 0.0]}}, "must be 2 finite numbers"),
    ({"cup": {"xy": [0.5, -0.2], "yaw": float("inf")}}, "must be 1 finite numbers"),
    ({"cup": {"xy": [0.5, -0.2, 0.0]}}, "must be 2 finite numbers"),
    ({"cup": {"xy": "here"}}, "must be 2"),
    ({"cup": {"yaw": 0.0}}, "must be {'xy': \\[x, y\\], 'yaw': a}"),
    ({"cup": {"xy": [0.5, -0.2], "z": 1.0}}, "must be {'xy'"),
    ({"cup": [0.5, -0.2]}, "must be {'xy'"),
    ([("cup", [0.5, -0.2])], "must be a mapping"),
])
def test_placement_validation(placement, message):
    with pytest.raises(ValueError, match=message):
        make_scene("grasp_cup", "in", 0, placement=placement)


def test_overlapping_placement_is_rejected():
    drawn = make_scene("grasp_cup", "background", 8)
    distractor = drawn.objects[1].name
    with pytest.raises(ValueError, match="overlaps 'cup'"):
        make_scene("grasp_cup", "background", 8, placement={
            "cup": {"xy": [0.5, -0.2]}, distractor: {"xy": [0.52, -0.2]}})


@pytest.mark.parametrize("args, message", [
    (("fly", "in", 0), "unknown task 'fly'; tasks: grasp_cup"),
    (("grasp_cup", "outdoor", 0), "unknown split 'outdoor'"),
    (("grasp_cup", "in", -1), "non-negative integer"),
    (("grasp_cup", "in", 1.5), "non-negative integer"),
])
def test_bad_arguments(args, message):
    with pytest.raises(ValueError, match=message):
        make_scene(*args)


def test_scene_seeds_by_use_never_overlap_and_the_user_is_shown_a_scene_no_policy_saw():
    from ofa.demo import DEMO_SEED
    from ofa.experiment import dataset_size
    from services.sim.node import SimConfig
    from shared.objects.scenes import (COLLECT_SEED, COLLECT_SEEDS, EVAL_SEED, EVAL_SEEDS, SHOWCASE_SEEDS,
                                       seed_use)

    assert COLLECT_SEEDS.stop <= EVAL_SEEDS.start and EVAL_SEEDS.stop <= SHOWCASE_SEEDS.start
    # the experiments' demonstrations (failed attempts add a few) and evaluations stay in their ranges
    assert seed_use(COLLECT_SEED + 3 * max(dataset_size(), 100)) == "collect"
    assert seed_use(EVAL_SEED) == "eval" and seed_use(EVAL_SEED + 10_000) == "eval"
    # what `ofa demo` and a freshly started sim show is a showcase scene
    assert seed_use(DEMO_SEED) == "showcase" and seed_use(SimConfig().seed) == "showcase"
    with pytest.raises(ValueError, match="no seed range"):
        seed_use(SHOWCASE_SEEDS.stop)
