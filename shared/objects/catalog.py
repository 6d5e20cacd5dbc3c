"""The object catalog: names, aliases, kind, looks, category, models, symmetry and physical data
per object.

The data lives in catalog.json next to this module; this module loads and validates it and
answers name lookups. Objects are instances of a `kind` (what a person calls them: "cup",
"plush toy"); the instances of a kind share a grasp `category` and differ in `looks` ("red",
"tall", "square handle"). `get` names one instance; `resolve` answers every instance that a
person's words fit ("the red cup", "the plush toy", "loopy"). Every pose of an object is the pose of its mesh frame (origin at the
centre of the bottom face, z up, `front` along its stated axis), never a centre-of-mass frame.

    from shared.objects.catalog import load_catalog
    mug = load_catalog().get("mug")
    cups = load_catalog().resolve("the red cup")   # [cup_tall]
    points = mug.sample_points(2000)              # model points in the mesh frame
    rotations = mug.symmetry.rotations()          # (n, 3, 3), identity first

URDFs reference their meshes as ../meshes/<file>: pinocchio needs package_dirs=[urdf.parent],
PyBullet needs URDF_USE_INERTIA_FROM_FILE (it otherwise recomputes inertia from the hulls).
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass, field
from functools import cache, cached_property
from pathlib import Path

import numpy as np
from scipy.spatial import ConvexHull

from .mesh import Mesh, read_obj, sample_surface

CATALOG_PATH = Path(__file__).with_name("catalog.json")
ROLES = ("task", "distractor", "fixture")
_ARTICLES = ("the ", "a ", "an ")
# words that may stand between look words and the kind: "the mug with the square handle"
_FILLER = frozenset({"the", "a", "an", "one", "with", "that", "has", "which", "is", "of", "and"})


class UnknownObjectError(LookupError):
    """A name that matches no object of the catalog; the message lists the known names."""

    def __str__(self) -> str:
        return str(self.args[0])


def normalize_name(text: str) -> str:
    """Lower case, separators as single spaces, no leading article: "The Barcode_Scanner" ->
    "barcode scanner"."""
    words = re.sub(r"[^a-z0-9]+", " ", text.lower()).strip()
    for article in _ARTICLES:
        if words.startswith(article):
            words = words[len(article):]
    return words


@dataclass(frozen=True)
class Symmetry:
    """Rotations of the mesh frame that map the model onto itself (only those that keep the
    object resting on its bottom face are listed): none, `order` steps or continuous about
    `axis`."""

    type: str                                   # "none" | "discrete" | "continuous"
    axis: tuple[float, float, float] = (0.0, 0.0, 1.0)
    order: int = 1

    def __post_init__(self):
        if self.type not in ("none", "discrete", "continuous"):
            raise ValueError(f"unknown symmetry type {self.type!r}")
        if self.type == "discrete" and self.order < 2:
            raise ValueError("a discrete symmetry needs order >= 2")
        if not math.isclose(float(np.linalg.norm(self.axis)), 1.0, abs_tol=1e-9):
            raise ValueError(f"symmetry axis {self.axis} is not a unit vector")

    def rotations(self, continuous_steps: int = 36) -> np.ndarray:
        """(n, 3, 3) rotation matrices, identity first; a continuous symmetry is discretised
        into `continuous_steps` equal steps (10° by default)."""
        steps = {"none": 1, "discrete": self.order, "continuous": continuous_steps}[self.type]
        angles = 2.0 * np.pi * np.arange(steps) / steps
        k = np.asarray(self.axis, dtype=np.float64)
        K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
        s, c = np.sin(angles)[:, None, None], np.cos(angles)[:, None, None]
        return np.eye(3) + s * K + (1.0 - c) * (K @ K)  # Rodrigues

    @classmethod
    def from_json(cls, data: dict) -> "Symmetry":
        return cls(data["type"], tuple(data.get("axis", (0.0, 0.0, 1.0))), data.get("order", 1))


@dataclass(frozen=True)
class Friction:
    """Contact coefficients written to the URDF (PyBullet multiplies those of the two bodies)."""

    lateral: float
    rolling: float
    spinning: float


@dataclass(frozen=True)
class Compliance:
    """A soft body's contact, written to the URDF: PyBullet then lets the contact sink in
    (spring `stiffness`, N/m; `damping`, N s/m) instead of holding it rigid."""

    stiffness: float
    damping: float


@dataclass(frozen=True)
class CatalogObject:
    name: str
    role: str                      # "task" | "distractor" | "fixture"
    category: str                  # selects the planner's pre-manipulation offsets
    aliases: tuple[str, ...]
    description: str
    mesh_path: Path                # visual model = perception's CAD model
    collision_path: Path           # convex pieces, one OBJ object each
    urdf_path: Path
    front: tuple[float, float, float]
    symmetry: Symmetry
    mass: float                    # kg
    rgba: tuple[float, float, float, float]
    friction: Friction
    compliance: Compliance | None  # None: rigid
    diameter: float                # m, largest distance between two model points
    extents: tuple[float, float, float]  # m, bounding box of the model in its frame
    kind: str = ""                 # what a person calls it ("cup"); instances of a kind share category
    looks: tuple[str, ...] = ()    # words telling it from the other instances of its kind
    held_out: bool = False         # no demonstration uses it (the "instance" split tests it)

    @property
    def look_words(self) -> frozenset[str]:
        return frozenset(word for look in self.looks for word in normalize_name(look).split())

    @cached_property
    def mesh(self) -> Mesh:
        return read_obj(self.mesh_path)

    @cached_property
    def footprint(self) -> np.ndarray:
        """(n, 2) convex outline of the model seen from above, counter-clockwise, mesh frame."""
        xy = self.mesh.vertices[:, :2]
        outline = xy[ConvexHull(xy).vertices]
        outline.flags.writeable = False
        return outline

    @cached_property
    def hull_points(self) -> np.ndarray:
        """(n, 3) vertices of the model's convex hull, mesh frame: its extreme points in any
        direction (the success detector finds the object's lowest point with them)."""
        vertices = self.mesh.vertices
        points = vertices[ConvexHull(vertices).vertices]
        points.flags.writeable = False
        return points

    @property
    def footprint_radius(self) -> float:
        """Radius of the circle about the frame's z axis that encloses the footprint."""
        return float(np.linalg.norm(self.footprint, axis=1).max())

    def sample_points(self, count: int, seed: int = 0) -> np.ndarray:
        """`count` points uniformly on the model surface (mesh frame), reproducible per seed."""
        return sample_surface(self.mesh, count, seed)[0]


@dataclass(frozen=True)
class Catalog:
    objects: tuple[CatalogObject, ...]
    kind_aliases: dict = field(default_factory=dict, compare=False)  # kind -> its other words

    def __post_init__(self):
        self._check_unique_names()
        self._check_kinds()

    def _check_unique_names(self):
        owner: dict[str, str] = {}
        for obj in self.objects:
            for alias in {obj.name, *obj.aliases}:
                key = normalize_name(alias)
                if owner.setdefault(key, obj.name) != obj.name:
                    raise ValueError(f"alias {alias!r} names both {owner[key]!r} and {obj.name!r}")

    def _check_kinds(self):
        words: dict[str, str] = {}
        for kind in self.kinds():
            for word in (kind, *self.kind_aliases.get(kind, ())):
                if words.setdefault(normalize_name(word), kind) != kind:
                    raise ValueError(f"kind word {word!r} names both kinds {words[normalize_name(word)]!r} and {kind!r}")
        for obj in self.objects:
            for alias in obj.aliases:
                if normalize_name(alias) in words:
                    raise ValueError(f"alias {alias!r} of {obj.name!r} is a kind word ({words[normalize_name(alias)]!r}): "
                                     "kind words name every instance of their kind")
            if words.get(normalize_name(obj.name), obj.kind) != obj.kind:
                raise ValueError(f"object name {obj.name!r} is a word of another kind")
        for kind in self.kinds():
            members = self.instances(kind)
            if len({o.category for o in members}) != 1:
                raise ValueError(f"the instances of kind {kind!r} must share one category")
            if any(o.role == "task" for o in members) and len(members) > 1:
                held = [o.name for o in members if o.held_out]
                if len(held) != 1:
                    raise ValueError(f"kind {kind!r} needs exactly one held_out instance, has {held}")
                if members[0].held_out:
                    raise ValueError(f"the first instance of kind {kind!r} (its default) must not be held out")

    @cached_property
    def _by_alias(self) -> dict[str, CatalogObject]:
        return {normalize_name(a): o for o in self.objects for a in (o.name, *o.aliases)}

    @cached_property
    def _kind_words(self) -> dict[str, str]:
        """normalized kind word -> kind"""
        return {normalize_name(w): kind for kind in self.kinds()
                for w in (kind, *self.kind_aliases.get(kind, ()))}

    def names(self, role: str | None = None) -> list[str]:
        return [o.name for o in self.objects if role is None or o.role == role]

    def kinds(self, role: str | None = None) -> list[str]:
        """The kinds, in catalog order (of their first instance)."""
        return list(dict.fromkeys(o.kind for o in self.objects if role is None or o.role == role))

    def instances(self, kind: str, include_held_out: bool = True) -> list[CatalogObject]:
        """The instances of a kind (its name or one of its words), in catalog order; the first is
        the kind's default."""
        kind = self._kind_words.get(normalize_name(kind), kind)
        return [o for o in self.objects if o.kind == kind and (include_held_out or not o.held_out)]

    def get(self, name: str) -> CatalogObject:
        """Tolerant lookup of one instance by name or alias: case, separators, a leading article
        and a plural "s" do not matter ("The coffee-mugs" -> mug). A word of a kind ("bottle")
        that names no instance gives the kind's default (its first) instance; `resolve` gives
        all of them."""
        key = normalize_name(name)
        for candidate in (key, key.removesuffix("s")):
            match = self._by_alias.get(candidate)
            if match is None and candidate in self._kind_words:
                match = self.instances(self._kind_words[candidate])[0]
            if match is not None:
                return match
        raise UnknownObjectError(f"unknown object {name!r}; known objects: {', '.join(self.names())}")

    def resolve(self, words: str) -> list[CatalogObject]:
        """Every instance the words fit, in catalog order: a kind or one of its words ("the plush
        toy", "cups": all its instances), else an instance name or alias ("loopy": that one), else
        look words with a kind ("the red cup", "the mug with the square handle": the instances
        having all those looks). Raises UnknownObjectError, listing the kinds, when none fits."""
        text = normalize_name(words)
        tokens = text.split()
        for key in (text, text.removesuffix("s"), text.removesuffix("es")):
            if key in self._kind_words:
                return self.instances(self._kind_words[key])
        for key in (text, text.removesuffix("s")):
            if key in self._by_alias:
                return [self._by_alias[key]]
        kind, rest = self._find_kind(tokens)
        if kind is not None:
            wanted = {t for t in rest if t not in _FILLER}
            fits = [o for o in self.instances(kind) if wanted <= o.look_words]
            if fits:
                return fits
            looks = "; ".join(f"{o.name}: {', '.join(o.looks)}" for o in self.instances(kind))
            raise UnknownObjectError(f"no {kind} is {' '.join(sorted(wanted))!r}; the {kind}s: {looks}")
        raise UnknownObjectError(f"{words!r} names no known object; known kinds: {', '.join(self.kinds())}")

    def _find_kind(self, tokens: list[str]) -> tuple[str | None, list[str]]:
        """The kind whose longest word is a run of the tokens (a plural allowed on its last
        token), and the tokens left around it."""
        best = None
        for word, kind in self._kind_words.items():
            parts = word.split()
            for i in range(len(tokens) - len(parts) + 1):
                window = tokens[i:i + len(parts)]
                if window[:-1] == parts[:-1] and window[-1] in (parts[-1], parts[-1] + "s", parts[-1] + "es"):
                    if best is None or len(parts) > best[0]:
                        best = (len(parts), kind, tokens[:i] + tokens[i + len(parts):])
        return (None, tokens) if best is None else best[1:]

    def __getitem__(self, name: str) -> CatalogObject:
        return self.get(name)

    def __contains__(self, name: str) -> bool:
        try:
            self.get(name)
        except UnknownObjectError:
            return False
        return True

    def __iter__(self):
        return iter(self.objects)


def _object_from_json(data: dict, defaults: dict, root: Path, check_files: bool) -> CatalogObject:
    name = data["name"]
    obj = CatalogObject(
        name=name, role=data["role"], category=data["category"],
        aliases=tuple(data.get("aliases", ())), description=data.get("description", ""),
        mesh_path=root / data["mesh"], collision_path=root / data["collision"],
        urdf_path=root / data["urdf"], front=tuple(data["front"]),
        symmetry=Symmetry.from_json(data["symmetry"]), mass=float(data["mass"]),
        rgba=tuple(data["rgba"]),
        friction=Friction(**{**defaults["friction"], **data.get("friction", {})}),
        compliance=Compliance(**data["compliance"]) if "compliance" in data else None,
        diameter=float(data["diameter"]), extents=tuple(data["extents"]),
        kind=data.get("kind", name), looks=tuple(data.get("looks", ())),
        held_out=bool(data.get("held_out", False)))
    problems = []
    if obj.role not in ROLES:
        problems.append(f"role must be one of {ROLES}")
    if not obj.category:
        problems.append("category is empty")
    if not obj.mass > 0:
        problems.append("mass must be positive")
    if obj.compliance is not None and not (obj.compliance.stiffness > 0 and obj.compliance.damping > 0):
        problems.append("compliance needs a positive stiffness and damping")
    if len(obj.rgba) != 4 or not all(0.0 <= c <= 1.0 for c in obj.rgba):
        problems.append("rgba needs four values in [0, 1]")
    if not math.isclose(float(np.linalg.norm(obj.front)), 1.0, abs_tol=1e-9):
        problems.append("front must be a unit vector")
    if check_files:
        problems += [f"missing file {p}" for p in (obj.mesh_path, obj.collision_path,
                                                   obj.urdf_path) if not p.is_file()]
    if problems:
        raise ValueError(f"catalog object {name!r}: " + "; ".join(problems))
    return obj


def load_catalog(path: str | Path = CATALOG_PATH, check_files: bool = True) -> Catalog:
    """Load and validate a catalog file (the default one is cached)."""
    if Path(path) == CATALOG_PATH and check_files:
        return _default_catalog()
    return _read_catalog(Path(path), check_files)


def _read_catalog(path: Path, check_files: bool) -> Catalog:
    data = json.loads(path.read_text())
    return Catalog(tuple(_object_from_json(o, data["defaults"], path.parent, check_files)
                         for o in data["objects"]),
                   {kind: tuple(words) for kind, words in data.get("kinds", {}).items()})


@cache
def _default_catalog() -> Catalog:
    return _read_catalog(CATALOG_PATH, check_files=True)
