"""Tasks and scenes: which kind of object a task handles, which instance of it is on the table,
where it is placed, how the scene looks.

The data lives in tasks.json; `make_scene(task, split, seed, placement)` draws a `Scene` from
it as a pure function of its arguments (its random streams are seeded from digests of
(task, split, seed), never from Python's salted hash()). A task names a `kind` ("cup"); the
scene's target is one instance of it (`scene.target.name`, e.g. "cup_tall"): the splits in,
position and background draw it among the instances not held out, the split instance puts the
held-out one on the table. A Scene crosses the bus as JSON
(`to_json` / `from_json`); the sim loads it with services/sim/scene_loader.py.

Object poses are mesh-frame poses in world (catalog.py): upright on the table top, turned by
`yaw` about z; `quaternion_xyzw` in the JSON is derived from yaw and ignored on input.
"""

from __future__ import annotations

import hashlib
import json
import math
import re
from dataclasses import asdict, dataclass
from functools import cache
from pathlib import Path

import numpy as np

from ..workcell import TABLE, WORK_AREA
from .catalog import Catalog, UnknownObjectError, load_catalog, normalize_name

TASKS_PATH = Path(__file__).with_name("tasks.json")
TEXTURE_DIR = Path(__file__).with_name("textures")
SPLITS = ("in", "position", "background", "instance")
COLLECT_SPLITS = ("in", "position", "background")   # never the held-out instance
# Scene seeds by use: no scene a policy is tested on was demonstrated, and the scene a user is
# shown (`ofa demo`, the sim's start-up scene) was neither demonstrated nor in a published evaluation.
COLLECT_SEEDS = range(0, 1000)                  # demonstrations draw 0, 1, …
EVAL_SEEDS = range(1000, 1_000_000)             # evaluations 1000, 1001, …
SHOWCASE_SEEDS = range(1_000_000, 2_000_000)    # `ofa demo` and the sim's start-up scene
COLLECT_SEED, EVAL_SEED, SHOWCASE_SEED = COLLECT_SEEDS.start, EVAL_SEEDS.start, SHOWCASE_SEEDS.start


def seed_use(seed: int) -> str:
    """What scenes of this seed are for: "collect", "eval" or "showcase"."""
    for name, seeds in (("collect", COLLECT_SEEDS), ("eval", EVAL_SEEDS), ("showcase", SHOWCASE_SEEDS)):
        if seed in seeds:
            return name
    raise ValueError(f"seed {seed} is in no seed range (0 … {SHOWCASE_SEEDS.stop - 1})")
ROLES = ("target", "distractor")
_MAX_TRIES = 200  # rejection sampling of one distractor position


# --- task data --------------------------------------------------------------------------------

@dataclass(frozen=True)
class Rect:
    """An axis-aligned rectangle on the table top (world x, y; metres)."""

    x: tuple[float, float]
    y: tuple[float, float]

    def __post_init__(self):
        if not (self.x[0] < self.x[1] and self.y[0] < self.y[1]):
            raise ValueError(f"empty rectangle {self}")

    def contains(self, xy, margin: float = 0.0) -> bool:
        x, y = xy
        return (self.x[0] + margin <= x <= self.x[1] - margin
                and self.y[0] + margin <= y <= self.y[1] - margin)

    def encloses(self, other: "Rect") -> bool:
        return (self.x[0] <= other.x[0] and other.x[1] <= self.x[1]
                and self.y[0] <= other.y[0] and other.y[1] <= self.y[1])

    def overlaps(self, other: "Rect") -> bool:
        return (self.x[0] < other.x[1] and other.x[0] < self.x[1]
                and self.y[0] < other.y[1] and other.y[0] < self.y[1])

    def sample(self, rng: np.random.Generator) -> np.ndarray:
        return rng.uniform([self.x[0], self.y[0]], [self.x[1], self.y[1]])

    @classmethod
    def from_json(cls, data: dict) -> "Rect":
        return cls(tuple(data["x"]), tuple(data["y"]))


TABLE_RECT = Rect((TABLE.x_min, TABLE.x_max), (TABLE.y_min, TABLE.y_max))
WORK_RECT = Rect((WORK_AREA.x_min, WORK_AREA.x_max), (WORK_AREA.y_min, WORK_AREA.y_max))


@dataclass(frozen=True)
class SuccessCriteria:
    lift_height: float                  # m, the object's frame above where it rested
    hold_time: float                    # s, held at that height without touching the table
    max_tilt_deg: float | None = None   # the object's z axis off vertical (tray: stay level)


@dataclass(frozen=True)
class TaskSpec:
    name: str
    kind: str                           # catalog kind of the target ("cup"): any of its instances
    hands: tuple[str, ...]              # "right", "left"
    instructions: tuple[str, ...]       # the first is the canonical one
    collection: Rect                    # where demonstrations place the object
    position_test: Rect                 # disjoint from `collection`: positional generalisation
    yaw_range: tuple[float, float]      # rad
    success: SuccessCriteria

    @property
    def instruction(self) -> str:
        return self.instructions[0]

    @property
    def object(self) -> str:
        """The kind's default instance (its first in the catalog). The object of one scene is
        `scene.target.name`: ground truth and evaluation use that."""
        return load_catalog().instances(self.kind)[0].name

    def instances(self, split: str | None = None) -> list[str]:
        """Instance names the split draws the target from (None: every instance of the kind)."""
        objects = load_catalog().instances(self.kind)
        if split is None:
            return [o.name for o in objects]
        held = split == "instance"
        return [o.name for o in objects if o.held_out == held]

    def region(self, split: str) -> Rect:
        return self.position_test if split == "position" else self.collection


@dataclass(frozen=True)
class Lighting:
    """Light of PyBullet's TinyRenderer: `direction` points from the scene towards the light."""

    direction: tuple[float, float, float]
    color: tuple[float, float, float]
    distance: float
    ambient: float
    diffuse: float
    specular: float
    shadow: bool

    def to_json(self) -> dict:
        return {**asdict(self), "direction": list(self.direction), "color": list(self.color)}

    @classmethod
    def from_json(cls, data: dict) -> "Lighting":
        return cls(tuple(data["direction"]), tuple(data["color"]), float(data["distance"]),
                   float(data["ambient"]), float(data["diffuse"]), float(data["specular"]),
                   bool(data["shadow"]))


@dataclass(frozen=True)
class SceneRules:
    """Everything in tasks.json besides the tasks: how scenes are drawn."""

    approach_xy: dict[str, tuple[float, float]]   # where each hand comes from, on the table
    gap: float                                     # m between object footprints
    table_margin: float                            # m between a footprint and the table edge
    default_lighting: Lighting
    background: dict                               # ranges of the background split
    lighting_variation: dict                       # small ranges about the default, other splits

    @classmethod
    def from_json(cls, data: dict) -> "SceneRules":
        return cls({hand: tuple(h["approach_xy"]) for hand, h in data["hands"].items()},
                   data["placement"]["gap"], data["placement"]["table_margin"],
                   Lighting.from_json(data["default_lighting"]), data["background"],
                   data["lighting_variation"])


def _task_from_json(name: str, data: dict, catalog: Catalog, hands) -> TaskSpec:
    task = TaskSpec(
        name=name, kind=str(data["kind"]), hands=tuple(data["hands"]),
        instructions=tuple(data["instructions"]), collection=Rect.from_json(data["collection"]),
        position_test=Rect.from_json(data["position_test"]),
        yaw_range=tuple(math.radians(a) for a in data["yaw_deg"]),
        success=SuccessCriteria(**data["success"]))
    problems = []
    instances = catalog.instances(task.kind)
    if not instances or any(o.role != "task" for o in instances):
        problems.append(f"{task.kind!r} is not a kind of task objects")
    elif not ([o for o in instances if o.held_out] and [o for o in instances if not o.held_out]):
        problems.append(f"kind {task.kind!r} needs instances to demonstrate and one held out")
    if not task.hands or not set(task.hands) <= set(hands):
        problems.append(f"hands must be some of {sorted(hands)}")
    if not task.instructions:
        problems.append("needs an instruction")
    for label, rect in (("collection", task.collection), ("position_test", task.position_test)):
        if not WORK_RECT.encloses(rect):
            problems.append(f"{label} rectangle leaves the work area")
    if task.collection.overlaps(task.position_test):
        problems.append("position_test overlaps collection")
    if problems:
        raise ValueError(f"task {name!r}: " + "; ".join(problems))
    return task


@cache
def _load(path: Path = TASKS_PATH) -> tuple[dict[str, TaskSpec], SceneRules]:
    data = json.loads(path.read_text())
    rules = SceneRules.from_json(data)
    catalog = load_catalog()
    tasks = {name: _task_from_json(name, t, catalog, rules.approach_xy)
             for name, t in data["tasks"].items()}
    return tasks, rules


def tasks() -> dict[str, TaskSpec]:
    """All tasks by name, in the paper's order."""
    return dict(_load()[0])


def task_spec(name: str) -> TaskSpec:
    try:
        return _load()[0][name]
    except KeyError:
        raise ValueError(f"unknown task {name!r}; tasks: {', '.join(_load()[0])}") from None


def task_for_instruction(instruction: str) -> TaskSpec:
    """The task an instruction asks for (see `resolve_instruction`, which also says which object
    words to look for)."""
    return resolve_instruction(instruction)[0]


def resolve_instruction(instruction: str) -> tuple[TaskSpec, str]:
    """The task an instruction asks for and the words naming its object, for perception to look
    for: one of the task's phrases, or else the only task whose kind the instruction names, by
    a word of the kind ("catch the plush toy" -> catch_loopy, "plush toy"), by looks and a kind
    ("grasp the red cup" -> grasp_cup, "red cup") or by an instance's name or alias ("please
    grab loopy" -> catch_loopy, "loopy"). The longest naming wins ("plush toy" over "toy")."""
    text = normalize_name(instruction)
    tokens = text.split()
    all_tasks = list(_load()[0].values())
    catalog = load_catalog()
    exact = [task for task in all_tasks if text in map(normalize_name, task.instructions)]
    best: dict[str, tuple[int, str]] = {}        # task -> (words matched, object words)
    for task in exact or all_tasks:
        for length, words in _object_mentions(tokens, task.kind, catalog):
            if task.name not in best or length > best[task.name][0]:
                best[task.name] = (length, words)
    if exact:
        return exact[0], best.get(exact[0].name, (0, exact[0].kind))[1]
    if best:
        longest = max(length for length, _ in best.values())
        named = [t for t in all_tasks if t.name in best and best[t.name][0] == longest]
        if len(named) == 1:
            return named[0], best[named[0].name][1]
    raise ValueError(f"no single task matches {instruction!r}; say one of: "
                     + "; ".join(t.instruction for t in all_tasks))


def _object_mentions(tokens: list[str], kind: str, catalog: Catalog):
    """(words matched, object words) for each run of the tokens naming the kind or one of its
    instances; look words just before a kind word ("red cup") or after it with "with" ("mug with
    the square handle") belong to the object words."""
    instances = catalog.instances(kind)
    looks = set().union(*(o.look_words for o in instances))
    phrases = [(w, True) for w in (kind, *catalog.kind_aliases.get(kind, ()))]
    phrases += [(w, False) for o in instances for w in (o.name, *o.aliases)]
    for phrase, is_kind in phrases:
        parts = normalize_name(phrase).split()
        for i in range(len(tokens) - len(parts) + 1):
            window = tokens[i:i + len(parts)]
            if window[:-1] != parts[:-1] or window[-1] not in (parts[-1], parts[-1] + "s", parts[-1] + "es"):
                continue
            if not is_kind:
                yield len(parts), " ".join(parts)
                continue
            start = i
            while start > 0 and tokens[start - 1] in looks:
                start -= 1
            end = i + len(parts)
            after = end
            if after < len(tokens) and tokens[after] == "with":
                k = after + 1
                while k < len(tokens) and tokens[k] in ("the", "a", "an"):
                    k += 1
                run = k
                while run < len(tokens) and tokens[run] in looks:
                    run += 1
                if run > k:
                    end = run
            yield len(parts), " ".join(tokens[start:i] + parts + tokens[i + len(parts):end])


# --- scenes -----------------------------------------------------------------------------------

@dataclass(frozen=True)
class PlacedObject:
    name: str                              # catalog name, unique within a scene
    role: str                              # "target" | "distractor"
    position: tuple[float, float, float]   # mesh frame origin in world (m)
    yaw: float                             # rad about world z

    @property
    def quat_xyzw(self) -> tuple[float, float, float, float]:
        return (0.0, 0.0, math.sin(self.yaw / 2.0), math.cos(self.yaw / 2.0))

    def to_json(self) -> dict:
        return {"name": self.name, "role": self.role, "position": list(self.position),
                "yaw": self.yaw, "quaternion_xyzw": list(self.quat_xyzw)}


@dataclass(frozen=True)
class TableLook:
    texture: str | None                    # a texture name (textures/<name>.png) or none
    rgba: tuple[float, float, float, float]

    @property
    def texture_path(self) -> Path | None:
        return None if self.texture is None else TEXTURE_DIR / f"{self.texture}.png"

    def to_json(self) -> dict:
        return {"texture": self.texture, "rgba": list(self.rgba)}

    @classmethod
    def from_json(cls, data) -> "TableLook":
        """{"texture": name or None, "rgba": [r, g, b, a]}, validated: a texture we ship, colours in 0…1."""
        if not isinstance(data, dict) or set(data) != {"texture", "rgba"}:
            raise ValueError(f"a table look is {{'texture': name or None, 'rgba': [r, g, b, a]}}, got {data!r}")
        texture = data["texture"]
        known = sorted(p.stem for p in TEXTURE_DIR.glob("*.png"))
        if texture is not None and texture not in known:
            raise ValueError(f"unknown table texture {texture!r}; textures: {', '.join(known)}")
        rgba = _finite(data["rgba"], 4, "table rgba")
        if not all(0.0 <= c <= 1.0 for c in rgba):
            raise ValueError(f"table rgba must lie in 0…1, got {list(rgba)}")
        return cls(texture, rgba)


@dataclass(frozen=True)
class Scene:
    task: str
    split: str
    seed: int
    objects: tuple[PlacedObject, ...]
    table: TableLook
    lighting: Lighting

    def __post_init__(self):
        names = [o.name for o in self.objects]
        if len(set(names)) != len(names):
            raise ValueError(f"scene object names must be unique, got {names}")
        if [o.role for o in self.objects].count("target") != 1:
            raise ValueError("a scene has exactly one target object")
        if any(o.role not in ROLES for o in self.objects):
            raise ValueError(f"object roles must be one of {ROLES}")

    @property
    def target(self) -> PlacedObject:
        return next(o for o in self.objects if o.role == "target")

    def object(self, name: str) -> PlacedObject:
        for o in self.objects:
            if o.name == name:
                return o
        raise KeyError(f"no {name!r} in this scene; it has {[o.name for o in self.objects]}")

    def to_json(self) -> dict:
        return {"task": self.task, "split": self.split, "seed": self.seed,
                "objects": [o.to_json() for o in self.objects],
                "table": self.table.to_json(),
                "lighting": self.lighting.to_json()}

    @classmethod
    def from_json(cls, data: dict) -> "Scene":
        """Rebuild a scene from `to_json`'s output, validating names and numbers."""
        try:
            objects = tuple(PlacedObject(str(o["name"]), str(o["role"]),
                                         _finite(o["position"], 3, "position"),
                                         _finite([o["yaw"]], 1, "yaw")[0])
                            for o in data["objects"])
            table = TableLook.from_json(data["table"])
            scene = cls(str(data["task"]), str(data["split"]), int(data["seed"]), objects,
                        table, Lighting.from_json(data["lighting"]))
        except (KeyError, TypeError) as error:
            raise ValueError(f"malformed scene JSON: missing or mistyped {error}") from None
        task_spec(scene.task)
        if scene.split not in SPLITS:
            raise ValueError(f"unknown split {scene.split!r}; splits: {', '.join(SPLITS)}")
        catalog = load_catalog()
        unknown = [o.name for o in scene.objects if o.name not in catalog.names()]
        if unknown:
            raise ValueError(f"unknown objects {unknown}; known: {', '.join(catalog.names())}")
        return scene


def target_name(ground_truth: dict, default: str | None = None) -> str:
    """The target instance of the scene in a ``sim/ground_truth`` reply (its "scene"); a reply
    without the scene gives `default`."""
    scene = ground_truth.get("scene")
    if not scene:
        if default is None:
            raise ValueError("the ground truth does not say which scene is loaded")
        return default
    return next(o["name"] for o in scene["objects"] if o["role"] == "target")


def _finite(values, count: int, what: str) -> tuple[float, ...]:
    try:
        out = tuple(float(v) for v in values)
    except (TypeError, ValueError):
        raise ValueError(f"{what} must be {count} numbers, got {values!r}") from None
    if len(out) != count or not all(math.isfinite(v) for v in out):
        raise ValueError(f"{what} must be {count} finite numbers, got {values!r}")
    return out


def scene_rng(task: str, split: str, seed: int, stream: str = "") -> np.random.Generator:
    """The random stream of one scene: stable across processes and platforms. `stream` names a
    side stream (the instance drawn, the light of the plain splits), so that adding one leaves
    the poses the main stream draws as they were."""
    suffix = f"/{stream}" if stream else ""
    digest = hashlib.sha256(f"ofa-scene/{task}/{split}/{seed}{suffix}".encode()).digest()
    return np.random.default_rng(int.from_bytes(digest[:16], "little"))


def make_scene(task: str, split: str = "in", seed: int = 0,
               placement: dict | None = None, table: TableLook | None = None) -> Scene:
    """Draw the scene of `task` for `split` and `seed`.

    The target is an instance of the task's kind: drawn uniformly among those not held out (in,
    position, background) or the held-out one (instance). `placement` fixes objects instead of
    drawing them: {"cup": {"xy": [x, y], "yaw": a}} (yaw in rad, optional: drawn if absent);
    names may be aliases. Placing an instance of the task's kind while the drawn one is not
    placed makes the first placed one the target; every other placed object that the scene
    did not draw is added as a distractor at its pose (two cups on the table: place both).
    `table` fixes the table's look and leaves the rest of the scene as the seed draws it: the
    same scene on another table. Raises ValueError for an unknown task, split or object, a
    non-finite or off-table pose, or objects that overlap.
    """
    spec = task_spec(task)
    if split not in SPLITS:
        raise ValueError(f"unknown split {split!r}; splits: {', '.join(SPLITS)}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    _, rules = _load()
    catalog = load_catalog()
    rng = scene_rng(task, split, int(seed))
    fixed = _parse_placement(placement or {}, catalog)
    drawn_table, lighting = _draw_look(split, rules, catalog, rng)  # first: placements keep the look
    if split != "background":
        lighting = _vary_light(rules, scene_rng(task, split, int(seed), "light"))
    table = drawn_table if table is None else table
    candidates = spec.instances(split)
    target = candidates[int(scene_rng(task, split, int(seed), "instance").integers(len(candidates)))]
    placed_kind = [name for name in fixed if catalog.get(name).kind == spec.kind]
    if placed_kind and target not in fixed:
        target = placed_kind[0]

    distractors = []
    if split == "background":
        count_range = rules.background["distractors"]["count"]
        count = int(rng.integers(count_range[0], count_range[1] + 1))
        distractors = [str(name) for name in
                       rng.choice(catalog.names("distractor"), count, replace=False)]
    added = [name for name in fixed if name not in {target, *distractors}]
    fixtures = [name for name in added if catalog.get(name).role == "fixture"]
    if fixtures:
        raise ValueError(f"placement names {fixtures}, which cannot be placed on the table")

    placed: list[PlacedObject] = []
    for name, role in [(target, "target"), *((n, "distractor") for n in distractors)]:
        if name in fixed:
            xy, yaw = fixed[name]
            yaw = rng.uniform(*spec.yaw_range) if yaw is None and role == "target" else yaw
            yaw = rng.uniform(-math.pi, math.pi) if yaw is None else yaw
            obj = PlacedObject(name, role, (xy[0], xy[1], TABLE.top_z), yaw)
            _check_fits(obj, placed, rules, catalog)
        elif role == "target":
            xy = spec.region(split).sample(rng)
            obj = PlacedObject(name, role, (float(xy[0]), float(xy[1]), TABLE.top_z),
                               float(rng.uniform(*spec.yaw_range)))
        else:
            obj = _draw_distractor(name, spec, placed + _added(added, fixed, task, split, seed),
                                   rules, catalog, rng)
        placed.append(obj)
    for obj in _added(added, fixed, task, split, seed):
        _check_fits(obj, placed, rules, catalog)
        placed.append(obj)
    return Scene(task, split, int(seed), tuple(placed), table, lighting)


def _added(names, fixed, task: str, split: str, seed: int) -> list[PlacedObject]:
    """The placed objects the scene did not draw, as distractors (a yaw left out is drawn from
    a side stream, the same however many of them there are)."""
    out = []
    for name in names:
        xy, yaw = fixed[name]
        if yaw is None:
            yaw = float(scene_rng(task, split, int(seed), f"added/{name}").uniform(-math.pi, math.pi))
        out.append(PlacedObject(name, "distractor", (xy[0], xy[1], TABLE.top_z), yaw))
    return out


def _vary_light(rules: SceneRules, rng: np.random.Generator) -> Lighting:
    """The default light varied by tasks.json's small `lighting_variation` ranges."""
    base, v = rules.default_lighting, rules.lighting_variation
    x, y, z = base.direction
    azimuth = math.atan2(y, x) + math.radians(rng.uniform(*v["azimuth_deg"]))
    elevation = math.asin(z / math.sqrt(x * x + y * y + z * z)) + math.radians(rng.uniform(*v["elevation_deg"]))
    direction = (math.cos(elevation) * math.cos(azimuth), math.cos(elevation) * math.sin(azimuth),
                 math.sin(elevation))
    colour = tuple(float(c) for c in rng.uniform(*v["color"], size=3))
    return Lighting(direction, colour, base.distance,
                    float(np.clip(base.ambient + rng.uniform(*v["ambient"]), 0.0, 1.0)),
                    float(np.clip(base.diffuse + rng.uniform(*v["diffuse"]), 0.0, 1.0)),
                    float(np.clip(base.specular + rng.uniform(*v["specular"]), 0.0, 1.0)),
                    base.shadow)


def _parse_placement(placement: dict, catalog: Catalog) -> dict[str, tuple]:
    """{catalog name: (xy, yaw or None)} from a user's placement, validated."""
    if not isinstance(placement, dict):
        raise ValueError(f"placement must be a mapping of object name to pose, got {placement!r}")
    fixed = {}
    for key, pose in placement.items():
        try:
            name = catalog.get(str(key)).name
        except UnknownObjectError as error:
            raise ValueError(str(error)) from None
        if not isinstance(pose, dict) or "xy" not in pose or set(pose) - {"xy", "yaw"}:
            raise ValueError(f"placement of {key!r} must be {{'xy': [x, y], 'yaw': a}}, "
                             f"got {pose!r}")
        xy = _finite(pose["xy"], 2, f"placement xy of {key!r}")
        yaw = None if pose.get("yaw") is None else _finite([pose["yaw"]], 1, f"yaw of {key!r}")[0]
        fixed[name] = (xy, yaw)
    return fixed


def _draw_look(split: str, rules: SceneRules, catalog: Catalog,
               rng: np.random.Generator) -> tuple[TableLook, Lighting]:
    if split != "background":
        return TableLook(None, catalog.get("table").rgba), rules.default_lighting
    table_rules, light = rules.background["table"], rules.background["lighting"]
    texture = str(rng.choice(table_rules["textures"]))
    tint = rng.uniform(*table_rules["tint"], size=3)
    azimuth = math.radians(rng.uniform(*light["azimuth_deg"]))
    elevation = math.radians(rng.uniform(*light["elevation_deg"]))
    direction = (math.cos(elevation) * math.cos(azimuth), math.cos(elevation) * math.sin(azimuth),
                 math.sin(elevation))
    lighting = Lighting(
        direction=direction, color=tuple(float(c) for c in rng.uniform(*light["color"], size=3)),
        distance=rules.default_lighting.distance, ambient=float(rng.uniform(*light["ambient"])),
        diffuse=float(rng.uniform(*light["diffuse"])),
        specular=float(rng.uniform(*light["specular"])),
        shadow=bool(rng.random() < light["shadow_probability"]))
    return TableLook(texture, (*(float(c) for c in tint), 1.0)), lighting


def footprint(obj: PlacedObject, catalog: Catalog) -> np.ndarray:
    """(n, 2) convex outline of the object on the table, in world."""
    outline = catalog.get(obj.name).footprint
    c, s = math.cos(obj.yaw), math.sin(obj.yaw)
    return outline @ np.array([[c, s], [-s, c]]) + obj.position[:2]


def _problem(obj: PlacedObject, placed, rules: SceneRules, catalog: Catalog) -> str | None:
    """Why `obj` cannot stand there (off the table, or too close to another), or None."""
    if not all(TABLE_RECT.contains(p, rules.table_margin) for p in footprint(obj, catalog)):
        return "is off the table"
    radius = catalog.get(obj.name).footprint_radius
    for other in placed:
        distance = math.dist(obj.position[:2], other.position[:2])
        if distance < radius + catalog.get(other.name).footprint_radius + rules.gap:
            return f"overlaps {other.name!r}"
    return None


def _check_fits(obj: PlacedObject, placed, rules: SceneRules, catalog: Catalog):
    problem = _problem(obj, placed, rules, catalog)
    if problem:
        raise ValueError(f"placement of {obj.name!r} at {list(obj.position[:2])} {problem}")


def _segment_distance(point, start, end) -> float:
    p, a, b = (np.asarray(v, dtype=np.float64) for v in (point, start, end))
    t = np.clip((p - a) @ (b - a) / ((b - a) @ (b - a)), 0.0, 1.0)
    return float(np.linalg.norm(p - (a + t * (b - a))))


def _draw_distractor(name: str, spec: TaskSpec, placed, rules: SceneRules, catalog: Catalog,
                     rng: np.random.Generator) -> PlacedObject:
    """A distractor clear of the other objects and of each hand's way to the target."""
    distractor_rules = rules.background["distractors"]
    area = Rect.from_json(distractor_rules["area"])
    target = placed[0].position[:2]
    keep_out = catalog.get(name).footprint_radius + distractor_rules["approach_clearance"]
    for _ in range(_MAX_TRIES):
        xy = area.sample(rng)
        obj = PlacedObject(name, "distractor", (float(xy[0]), float(xy[1]), TABLE.top_z),
                           float(rng.uniform(-math.pi, math.pi)))
        in_the_way = any(_segment_distance(xy, rules.approach_xy[hand], target) < keep_out
                         for hand in spec.hands)
        if not in_the_way and _problem(obj, placed, rules, catalog) is None:
            return obj
    raise RuntimeError(f"found no free place for distractor {name!r} in {_MAX_TRIES} tries")
