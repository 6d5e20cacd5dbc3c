"""Object models and catalog: generated files, mesh quality, dimensions, symmetry, lookups."""

from pathlib import Path

import cv2
import numpy as np
import pybullet as p
import pytest
from scipy.spatial import ConvexHull, cKDTree

from shared.objects.catalog import (CATALOG_PATH, Symmetry, UnknownObjectError, load_catalog,
                                    normalize_name)
from shared.objects.generate import OBJECTS_DIR, PYBULLET_HULL_MARGIN, generate
from shared.objects.mesh import (diameter, is_watertight, mass_properties, read_obj_parts,
                                 sample_surface)
from shared.workcell import TABLE

CATALOG = load_catalog()
OBJECTS = [o.name for o in CATALOG]

# (x, y, z) extents in metres with tolerance: the sizes the models were designed to.
EXPECTED_EXTENTS = {
    "cup": ((0.080, 0.080, 0.100), 0.003),
    "mug": ((0.123, 0.082, 0.095), 0.005),
    "scanner": ((0.135, 0.064, 0.172), 0.010),
    "loopy": ((0.175, 0.140, 0.200), 0.015),
    "toy": ((0.050, 0.030, 0.041), 0.005),
    "sanitizer": ((0.076, 0.068, 0.189), 0.005),
    "tray": ((0.280, 0.400, 0.030), 0.003),
    "cube": ((0.060, 0.060, 0.060), 0.001),
    "can": ((0.066, 0.066, 0.122), 0.001),
    "book": ((0.180, 0.130, 0.030), 0.001),
    "bowl": ((0.150, 0.150, 0.060), 0.001),
    "cup_tall": ((0.076, 0.076, 0.115), 0.003),
    "cup_wide": ((0.088, 0.088, 0.090), 0.003),
    "mug_square_handle": ((0.1175, 0.076, 0.100), 0.005),
    "mug_big": ((0.1315, 0.090, 0.105), 0.005),
    "scanner_yellow": ((0.146, 0.070, 0.186), 0.010),
    "scanner_small": ((0.122, 0.058, 0.158), 0.010),
    "plush_bear": ((0.130, 0.134, 0.187), 0.015),
    "plush_bunny": ((0.136, 0.122, 0.211), 0.015),
    "duck_big": ((0.058, 0.0345, 0.047), 0.005),
    "duck_small": ((0.045, 0.026, 0.038), 0.005),
    "bottle_tall": ((0.073, 0.062, 0.206), 0.005),
    "bottle_short": ((0.079, 0.074, 0.171), 0.005),
    "tray_large": ((0.320, 0.400, 0.030), 0.003),
    "tray_small": ((0.240, 0.400, 0.030), 0.003),
    "table": ((TABLE.x_max - TABLE.x_min, TABLE.y_max - TABLE.y_min, TABLE.top_z), 1e-6),
}


@pytest.fixture(scope="module")
def regenerated(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("objects")
    generate(out)
    return out


def assert_same_convex_pieces(committed: Path, regenerated: Path) -> None:
    """Each collision piece is the convex hull of its points. Qhull's floating point differs
    between CPUs (AMD vs Intel), and with it the order it lists the points in and how it splits a
    flat facet into triangles; the pieces are the same when their points are."""
    ours, theirs = read_obj_parts(committed), read_obj_parts(regenerated)
    assert sorted(ours) == sorted(theirs), f"{committed.name} is stale: its pieces differ"
    for name in ours:
        a, b = ours[name].vertices, theirs[name].vertices
        assert {tuple(v) for v in np.round(a, 6)} == {tuple(v) for v in np.round(b, 6)}, \
            f"{committed.name}: piece {name} is stale: run python -m shared.objects.generate"
        assert len(ours[name].faces) == len(theirs[name].faces)
        assert ConvexHull(a).volume == pytest.approx(ConvexHull(b).volume, rel=1e-9)


def test_generate_reproduces_committed_files(regenerated):
    written = sorted(p.relative_to(regenerated) for p in regenerated.rglob("*") if p.is_file())
    assert written, "generate wrote nothing"
    committed_models = sorted(p.relative_to(OBJECTS_DIR) for folder in {w.parts[0] for w in written}
                              for p in (OBJECTS_DIR / folder).rglob("*") if p.is_file())
    assert committed_models == written, "committed model files that generate.py no longer writes"
    for relative in written:
        committed = OBJECTS_DIR / relative
        assert committed.is_file(), f"{relative} is generated but not committed"
        if relative.suffix == ".png":  # encoders may differ; the pixels must not
            assert np.array_equal(cv2.imread(str(committed)),
                                  cv2.imread(str(regenerated / relative)))
        elif relative.name.endswith("_collision.obj"):
            assert_same_convex_pieces(committed, regenerated / relative)
        else:
            assert committed.read_bytes() == (regenerated / relative).read_bytes(), \
                f"{relative} is stale: run python -m shared.objects.generate"


@pytest.mark.parametrize("name", OBJECTS)
def test_catalog_entry_matches_its_mesh(name):
    obj = CATALOG[name]
    assert obj.category and obj.symmetry and obj.mass > 0
    for path in (obj.mesh_path, obj.collision_path, obj.urdf_path):
        assert path.is_file()
    assert obj.diameter == pytest.approx(diameter(obj.mesh.vertices), abs=2e-6)
    assert np.allclose(obj.extents, obj.mesh.extents, atol=2e-6)


@pytest.mark.parametrize("name", OBJECTS)
def test_mesh_is_watertight_outward_and_sized(name):
    obj = CATALOG[name]
    mesh = obj.mesh
    assert is_watertight(mesh)
    volume, _, _ = mass_properties(mesh, obj.mass)
    assert volume > 0, "faces must wind counter-clockwise seen from outside"
    expected, tolerance = EXPECTED_EXTENTS[name]
    assert np.allclose(mesh.extents, expected, atol=tolerance)
    # sampled normals point away from the solid: a step outwards leaves it (stays off the mesh)
    points, normals = sample_surface(mesh, 500, seed=1)
    assert (normals @ np.array([0, 0, -1]))[points[:, 2] < 1e-9].min(initial=1) > 0.99


@pytest.mark.parametrize("name", OBJECTS)
def test_frame_origin_is_on_the_support_face(name):
    vertices = CATALOG[name].mesh.vertices
    assert vertices[:, 2].min() == pytest.approx(0.0, abs=1e-6)
    support = vertices[vertices[:, 2] < 1e-4, :2]
    hull = ConvexHull(support)
    assert (hull.equations[:, -1] < -1e-3).all(), "origin must lie inside the support polygon"


@pytest.mark.parametrize("name", OBJECTS)
def test_collision_pieces_are_convex_and_cover_the_model(name):
    obj = CATALOG[name]
    pieces = list(read_obj_parts(obj.collision_path).values())
    planes = []
    for piece in pieces:
        assert is_watertight(piece)
        hull = ConvexHull(piece.vertices)
        # convex: as large as its hull (up to the files' 1 µm rounding)
        assert mass_properties(piece, 1.0)[0] == pytest.approx(hull.volume, rel=2e-3)
        planes.append(hull.equations)
    # model vertices lie inside (or within 1.5 mm of) some piece inflated by the margin
    vertices = obj.mesh.vertices[::max(1, len(obj.mesh.vertices) // 2000)]
    outside = np.min([np.max(vertices @ eq[:, :3].T + eq[:, 3], axis=1)
                      for eq in planes], axis=0) - PYBULLET_HULL_MARGIN
    assert outside.max() < 1.5e-3
    lo, hi = obj.mesh.bounds
    for piece in pieces:
        assert (piece.vertices >= lo - 1e-3).all() and (piece.vertices <= hi + 1e-3).all()


@pytest.mark.parametrize("name", [n for n in OBJECTS if CATALOG[n].role == "task"])
def test_symmetry_is_what_the_catalog_says(name):
    """Points turned by each listed symmetry land on the model as closely as other samples do;
    an object listed without symmetry has a part that a half turn moves off the model."""
    obj = CATALOG[name]
    surface = cKDTree(obj.sample_points(100_000, seed=2))
    points = obj.sample_points(2000, seed=3)
    baseline = surface.query(points)[0].mean()  # sampling density alone
    for R in obj.symmetry.rotations(continuous_steps=8)[1:]:
        assert surface.query(points @ R.T)[0].mean() < baseline + 5e-4
    if obj.symmetry.type == "none":
        half_turn = Symmetry("discrete", order=2).rotations()[1]
        assert surface.query(points @ half_turn.T)[0].max() > 0.1 * obj.diameter


def test_symmetry_rotations():
    assert Symmetry("none").rotations().shape == (1, 3, 3)
    tray = CATALOG["tray"].symmetry.rotations()
    assert np.allclose(tray[1], np.diag([-1, -1, 1]))
    cup = CATALOG["cup"].symmetry.rotations(continuous_steps=36)
    assert cup.shape == (36, 3, 3) and np.allclose(cup[0], np.eye(3))
    assert np.allclose(cup @ np.swapaxes(cup, 1, 2), np.eye(3))
    with pytest.raises(ValueError):
        Symmetry("mirror")


def test_front_axes_point_at_the_asymmetric_features():
    mug = CATALOG["mug"].mesh.vertices
    assert mug[:, 0].max() > -mug[:, 0].min() + 0.025          # handle on +x
    tray = CATALOG["tray"].mesh.extents
    assert tray[1] > tray[0]                                     # handles at ±y
    sanitizer = CATALOG["sanitizer"].mesh.vertices
    assert sanitizer[:, 0].max() > -sanitizer[:, 0].min() + 0.005  # nozzle on +x


@pytest.mark.parametrize("query, name", [
    ("cup", "cup"), ("Coffee Mug", "mug"), ("barcode scanner", "scanner"),
    ("the Barcode_Scanner", "scanner"), ("LOOPY", "loopy"), ("plush", "loopy"),
    ("doll", "loopy"), ("toy", "toy"), ("hand sanitizer", "sanitizer"), ("bottle", "sanitizer"),
    ("a tray", "tray"), ("  Trays ", "tray"), ("soda-can", "can"),
])
def test_alias_lookup_is_tolerant(query, name):
    assert CATALOG.get(query).name == name
    assert query in CATALOG


def test_unknown_names_list_the_known_ones():
    with pytest.raises(UnknownObjectError, match="known objects: cup, cup_tall"):
        CATALOG.get("spaceship")
    assert "spaceship" not in CATALOG
    assert normalize_name(" The  Hand-Sanitizer ") == "hand sanitizer"


# (text in catalog.json, what it becomes, the error that names the problem)
BROKEN_CATALOGS = [
    ('"mass": 0.3, "rgba": [0.72', '"mass": -1, "rgba": [0.72', "'mug': mass must be positive"),
    ('"aliases": ["teddy"', '"aliases": ["loopy", "teddy"', "alias 'loopy' names both"),
    ('"aliases": ["teddy"', '"aliases": ["stuffed toy", "teddy"', "alias 'stuffed toy' of 'plush_bear' is a kind word"),
    ('"looks": ["white"], "held_out": true', '"looks": ["white"], "held_out": false',
     "kind 'plush toy' needs exactly one held_out instance"),
    ('"compliance": {"stiffness": ', '"compliance": {"stiffness": -', "'loopy': compliance needs a positive stiffness"),
]


@pytest.mark.parametrize("old, new, message", BROKEN_CATALOGS)
def test_catalog_validation(tmp_path, old, new, message):
    text = CATALOG_PATH.read_text()
    assert old in text
    (tmp_path / "catalog.json").write_text(text.replace(old, new))
    with pytest.raises(ValueError, match=message):
        load_catalog(tmp_path / "catalog.json", check_files=False)


# --- kinds, instances, looks ----------------------------------------------------------------

TASK_KINDS = ["cup", "mug", "barcode scanner", "plush toy", "duck", "bottle", "tray"]


def test_every_task_kind_has_three_instances_one_held_out():
    assert CATALOG.kinds("task") == TASK_KINDS
    for kind in TASK_KINDS:
        instances = CATALOG.instances(kind)
        assert len(instances) >= 3
        assert len({o.category for o in instances}) == 1     # one grasp per kind (Eq. 1 offsets)
        assert [o.held_out for o in instances].count(True) == 1 and not instances[0].held_out
        assert all(o.looks for o in instances)
        # the looks tell the instances apart: each has a look word no other instance has
        for o in instances:
            others = set().union(*(p.look_words for p in instances if p is not o))
            assert o.look_words - others, f"{o.name} looks like the other {kind}s"
        # modest variations of the first, so that its grasp program and offsets still fit
        base = np.array(instances[0].extents)
        for o in instances[1:]:
            ratio = np.array(o.extents) / base
            assert (ratio > 0.7).all() and (ratio < 1.25).all(), (o.name, ratio)
    assert [o.name for o in CATALOG.instances("cup")] == ["cup", "cup_tall", "cup_wide"]
    assert CATALOG.instances("plush") == CATALOG.instances("plush toy")   # a kind word works too
    assert [o.name for o in CATALOG.instances("cup", include_held_out=False)] == ["cup", "cup_tall"]


@pytest.mark.parametrize("words, names", [
    ("cup", ["cup", "cup_tall", "cup_wide"]),                  # a kind: all its instances
    ("the cups", ["cup", "cup_tall", "cup_wide"]),
    ("the plush toy", ["loopy", "plush_bear", "plush_bunny"]),
    ("bottle", ["sanitizer", "bottle_tall", "bottle_short"]),
    ("the hand sanitizer", ["sanitizer", "bottle_tall", "bottle_short"]),
    ("loopy", ["loopy"]),                                      # an instance's alias: that one
    ("Teddy Bear", ["plush_bear"]),
    ("cup_tall", ["cup_tall"]),
    ("the red cup", ["cup_tall"]),                             # looks and a kind
    ("the tall mug", ["mug_square_handle"]),
    ("the mug with the square handle", ["mug_square_handle"]),
    ("a small blue duck", ["duck_small"]),
    ("the big tray", ["tray_large"]),
    ("the short bottle", ["bottle_short"]),
    ("the yellow scanner", ["scanner_yellow"]),
])
def test_resolve_finds_every_instance_the_words_fit(words, names):
    assert [o.name for o in CATALOG.resolve(words)] == names


def test_resolve_refuses_words_that_fit_nothing():
    with pytest.raises(UnknownObjectError, match="known kinds: cup, mug, barcode scanner"):
        CATALOG.resolve("the spaceship")
    with pytest.raises(UnknownObjectError, match="no cup is 'purple'.*cup_tall: red, tall"):
        CATALOG.resolve("the purple cup")


def test_get_keeps_naming_one_instance():
    assert CATALOG.get("cup").name == "cup" and CATALOG.get("cup_tall").name == "cup_tall"
    assert CATALOG.get("bottle").name == "sanitizer"        # a kind word: its default instance
    for o in CATALOG:  # kind words are not aliases
        kind_words = {normalize_name(w) for k in CATALOG.kinds() for w in (k, *CATALOG.kind_aliases.get(k, ()))}
        assert not kind_words & {normalize_name(a) for a in o.aliases}


def test_sample_points_are_on_the_surface_and_reproducible():
    cup = CATALOG["cup"]
    a, b = cup.sample_points(1000, seed=3), cup.sample_points(1000, seed=3)
    assert np.array_equal(a, b) and not np.array_equal(a, cup.sample_points(1000, seed=4))
    radius = np.linalg.norm(a[:, :2], axis=1)
    assert radius.max() <= 0.040 + 1e-9 and a[:, 2].min() >= 0.0


# --- the physics models collide as their shape ------------------------------------------------

@pytest.fixture()
def client():
    cid = p.connect(p.DIRECT)
    p.setGravity(0, 0, -9.81, physicsClientId=cid)
    yield cid
    p.disconnect(cid)


def _load(client, name, position=(0, 0, 0)):
    return p.loadURDF(str(CATALOG[name].urdf_path), position, useFixedBase=True,
                      flags=p.URDF_USE_INERTIA_FROM_FILE, physicsClientId=client)


def _ray_hit_z(client, x, y, z_from=1.0, z_to=-1.0):
    hit = p.rayTest((x, y, z_from), (x, y, z_to), physicsClientId=client)[0]
    return None if hit[0] < 0 else hit[3][2]


def test_cup_is_open(client):
    _load(client, "cup")
    assert _ray_hit_z(client, 0.0, 0.0) == pytest.approx(0.006, abs=2e-4)  # the inner floor


def test_mug_handle_has_a_hole(client):
    _load(client, "mug")
    # straight down between the wall (x 0.041) and the handle bar (x 0.0715..0.0825), through
    # the 3 cm gap the fingers wrap into, onto the lower bar (its top 2.15 cm up)
    assert _ray_hit_z(client, 0.056, 0.0, 0.06, 0.0) == pytest.approx(0.0215, abs=5e-4)
    outside = p.rayTest((0.2, 0, 0.05), (0, 0, 0.05), physicsClientId=client)[0]
    assert outside[3][0] == pytest.approx(0.0825, abs=5e-4)  # the bar's outer face
    through = p.rayTest((0.066, 0, 0.05), (0, 0, 0.05), physicsClientId=client)[0]
    assert through[3][0] == pytest.approx(0.041, abs=5e-4)  # the wall, seen through the hole


def _pressed_in(client, name: str, force: float) -> float:
    """How deep (m) a fingertip-sized sphere pushed with `force` (N) sinks into the object's side."""
    body = _load(client, name)
    surface_y = p.rayTest((0, 0.3, 0.06), (0, 0, 0.06), physicsClientId=client)[0][3][1]
    tip = p.createMultiBody(0.02, p.createCollisionShape(p.GEOM_SPHERE, radius=0.008, physicsClientId=client),
                            basePosition=(0, surface_y + 0.0085, 0.06), physicsClientId=client)
    p.setGravity(0, 0, 0, physicsClientId=client)
    for _ in range(240):
        p.applyExternalForce(tip, -1, (0, -force, 0), p.getBasePositionAndOrientation(tip, physicsClientId=client)[0],
                             p.WORLD_FRAME, physicsClientId=client)
        p.stepSimulation(physicsClientId=client)
        # along y only, as a finger closes: on the curved side it would slide off
        y = p.getBasePositionAndOrientation(tip, physicsClientId=client)[0][1]
        vy = p.getBaseVelocity(tip, physicsClientId=client)[0][1]
        p.resetBasePositionAndOrientation(tip, (0, y, 0.06), (0, 0, 0, 1), physicsClientId=client)
        p.resetBaseVelocity(tip, (0, vy, 0), (0, 0, 0), physicsClientId=client)
    return -min(c[8] for c in p.getContactPoints(tip, body, physicsClientId=client))


def test_the_plush_gives_under_a_fingertip_where_rigid_objects_do_not(client):
    """A plush toy's contact is soft (its catalog compliance, written to its URDF): a fingertip
    pressing with the RH56's 4 N sinks into its fleece by about force / stiffness, and not into
    the cup."""
    loopy = CATALOG["loopy"]
    assert loopy.compliance is not None and CATALOG["cup"].compliance is None
    sink = _pressed_in(client, "loopy", 4.0)
    assert sink == pytest.approx(4.0 / loopy.compliance.stiffness, rel=0.2)
    p.resetSimulation(physicsClientId=client)
    assert _pressed_in(client, "cup", 4.0) < 0.001


def test_tray_handle_lip_overhangs(client):
    _load(client, "tray")
    # from below, outside the end wall (y 0.170..0.176), under the 24 mm lip (to y 0.200)
    assert _ray_hit_z(client, 0.0, 0.19, -0.5, 0.5) == pytest.approx(0.026, abs=5e-4)
