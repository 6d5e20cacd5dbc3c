"""Datasets in the LeRobot v3.0 layout: write → read round trip, the layout's fields, crash
safety and resume, and the `ofa dataset` inspection commands."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import av
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from ofa import dataset_cli
from services.policy import dataset as ds
from services.policy.dataset import FRAME_KEYS, IMAGE_KEY, Dataset, DatasetError, DatasetWriter
from shared.robot import description as d

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
META = {"success": True, "seed": 7, "split": "in", "sides": ["right"], "object": "cup"}
LEROBOT_EPISODE_COLUMNS = {
    "episode_index", "tasks", "length", "data/chunk_index", "data/file_index", "dataset_from_index",
    "dataset_to_index", f"videos/{IMAGE_KEY}/chunk_index", f"videos/{IMAGE_KEY}/file_index",
    f"videos/{IMAGE_KEY}/from_timestamp", f"videos/{IMAGE_KEY}/to_timestamp",
    "meta/episodes/chunk_index", "meta/episodes/file_index"}


def make_image(t: int) -> np.ndarray:
    """A camera-like frame: smooth shading and a coloured disc that moves with t."""
    v, u = np.mgrid[0:360, 0:640]
    image = np.stack([90 + 60 * u / 640, 110 + 50 * v / 360, np.full_like(u, 140.0)], axis=-1)
    disc = (u - 200 - 8 * t) ** 2 + (v - 180) ** 2 < 40**2
    image[disc] = (200, 60, 50)
    return image.astype(np.uint8)


def make_frame(rng: np.random.Generator, t: int) -> dict:
    return {
        IMAGE_KEY: make_image(t),
        "observation.state": rng.normal(size=24),
        "observation.palm_pose": rng.normal(size=(2, 7)),
        "observation.camera_intrinsics": d.camera_intrinsics(),
        "observation.camera_pose": np.eye(4) + rng.normal(scale=0.01, size=(4, 4)),
        "action": rng.normal(size=(2, 13)),
        "pre_manipulation_pose": np.tile(np.linspace(0.1, 0.7, 7), (2, 1)),
        "phase": int(t >= 5),
        "object_pose": rng.normal(size=7),
    }


def record(writer: DatasetWriter, rng, length: int, task: str = "grasp the cup", **meta) -> list[dict]:
    frames = [make_frame(rng, t) for t in range(length)]
    for frame in frames:
        writer.add_frame(frame)
    writer.save_episode(task, {**META, **meta})
    return frames


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2)
    return float(10 * np.log10(255.0**2 / mse))


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """Three episodes (two tasks, one of a single frame) and the frames that went in."""
    root = tmp_path_factory.mktemp("dataset")
    rng = np.random.default_rng(0)
    with DatasetWriter(root) as writer:
        sent = [record(writer, rng, 12),
                record(writer, rng, 8, "take the mug", success=False, seed=8, object="mug"),
                record(writer, rng, 1, "grasp the cup", sides=["left", "right"], seed=9)]
        assert writer.num_episodes == 3
    return root, sent


# --------------------------------------------------------------------------- round trip


def test_every_feature_comes_back(recorded):
    root, sent = recorded
    dataset = Dataset(root)
    assert dataset.num_episodes == 3 and dataset.num_frames == 21
    start = 0
    for index, frames in enumerate(sent):
        episode = dataset.episode(index)
        length = len(frames)
        for key in FRAME_KEYS:
            expected = np.stack([np.asarray(f[key]) for f in frames])
            if key == IMAGE_KEY:
                assert episode[key].shape == (length, 360, 640, 3) and episode[key].dtype == np.uint8
                assert psnr(episode[key], expected) > 35.0      # lossy H.264, yuv420p
                assert np.abs(episode[key].astype(int) - expected).mean() < 2.5
            else:
                dtype = ds.FEATURES[key]["dtype"]
                np.testing.assert_array_equal(episode[key], expected.astype(dtype).reshape(episode[key].shape))
        np.testing.assert_array_equal(episode["frame_index"], np.arange(length))
        np.testing.assert_array_equal(episode["index"], np.arange(start, start + length))
        np.testing.assert_array_equal(episode["episode_index"], np.full(length, index))
        np.testing.assert_allclose(episode["timestamp"], np.arange(length) / 15, rtol=0, atol=1e-6)
        task = dataset.episodes[index]["tasks"][0]
        assert {dataset.tasks[i] for i in episode["task_index"]} == {task}
        start += length
    assert "observation.images.head_left" not in dataset.episode(0, images=False)


def test_episode_metadata_comes_back(recorded):
    root, _ = recorded
    episodes = Dataset(root).episodes
    assert [e["length"] for e in episodes] == [12, 8, 1]
    assert [e["success"] for e in episodes] == [True, False, True]
    assert [e["seed"] for e in episodes] == [7, 8, 9]
    assert [e["object"] for e in episodes] == ["cup", "mug", "cup"]
    assert episodes[2]["sides"] == ["left", "right"] and episodes[0]["split"] == "in"
    assert [(e["dataset_from_index"], e["dataset_to_index"]) for e in episodes] == [(0, 12), (12, 20), (20, 21)]


def test_stats_aggregate_every_frame(recorded):
    root, sent = recorded
    stats = Dataset(root).stats
    assert set(stats) == set(ds.FEATURES)
    states = np.stack([np.asarray(f["observation.state"], dtype=np.float32) for frames in sent for f in frames])
    np.testing.assert_allclose(stats["observation.state"]["mean"], states.mean(axis=0), atol=1e-6)
    np.testing.assert_allclose(stats["observation.state"]["std"], states.std(axis=0), atol=1e-6)
    np.testing.assert_allclose(stats["observation.state"]["min"], states.min(axis=0))
    assert stats["observation.state"]["count"] == [21]
    assert np.asarray(stats["action"]["mean"]).shape == (2, 13)
    assert np.asarray(stats["phase"]["mean"]).shape == (1,)
    image = {k: np.asarray(v) for k, v in stats[IMAGE_KEY].items()}
    assert image["mean"].shape == (3, 1, 1) and 0.0 <= image["min"].min() <= image["max"].max() <= 1.0
    red = [make_image(t)[::4, ::4, 0].mean() / 255 for frames in sent for t in range(len(frames))]
    assert image["mean"][0, 0, 0] == pytest.approx(np.mean(red), abs=1e-9)


# --------------------------------------------------------------------------- the LeRobot layout


def test_info_json_has_lerobot_v3_fields(recorded):
    root, _ = recorded
    info = json.loads((root / "meta/info.json").read_text())
    assert set(info) == {"codebase_version", "robot_type", "total_episodes", "total_frames", "total_tasks",
                         "chunks_size", "data_files_size_in_mb", "video_files_size_in_mb", "fps", "splits",
                         "data_path", "video_path", "features"}
    assert info["codebase_version"] == "v3.0" and info["fps"] == 15 and info["chunks_size"] == 1000
    assert (info["total_episodes"], info["total_frames"], info["total_tasks"]) == (3, 21, 2)
    assert info["splits"] == {"train": "0:3"}
    assert info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    assert info["video_path"] == "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
    for key, dtype in [("timestamp", "float32"), ("frame_index", "int64"), ("episode_index", "int64"),
                       ("index", "int64"), ("task_index", "int64")]:
        assert info["features"][key] == {"dtype": dtype, "shape": [1], "names": None}
    video = info["features"][IMAGE_KEY]
    assert video["dtype"] == "video" and video["shape"] == [360, 640, 3]
    assert video["names"] == ["height", "width", "channels"]
    assert video["info"] == {"video.height": 360, "video.width": 640, "video.codec": "h264",
                             "video.pix_fmt": "yuv420p", "video.is_depth_map": False, "video.fps": 15,
                             "video.channels": 3, "has_audio": False}
    for key, feature in ds.FEATURES.items():
        assert info["features"][key]["shape"] == list(feature["shape"])
        assert "/" not in key


def test_data_files_have_lerobots_columns_and_types(recorded):
    root, _ = recorded
    info = json.loads((root / "meta/info.json").read_text())
    for row in Dataset(root).episodes:
        schema = pq.read_schema(root / info["data_path"].format(chunk_index=row["data/chunk_index"],
                                                                file_index=row["data/file_index"]))
        columns = [k for k, f in info["features"].items() if f["dtype"] != "video"]
        assert schema.names == columns
        assert schema.field("observation.state").type == pa.list_(pa.float32(), 24)
        action = schema.field("action").type
        assert pa.types.is_list(action) and pa.types.is_list(action.value_type)
        assert schema.field("phase").type == pa.int64() and schema.field("timestamp").type == pa.float32()
        hf = json.loads(schema.metadata[b"huggingface"])["info"]["features"]
        assert hf["action"] == {"shape": [2, 13], "dtype": "float32", "_type": "Array2D"}
        assert hf["observation.state"]["_type"] == "Sequence" and hf["observation.state"]["length"] == 24
        assert hf["index"] == {"dtype": "int64", "_type": "Value"}


def test_videos_are_mp4_with_one_frame_per_row_at_its_timestamp(recorded):
    root, _ = recorded
    for row in Dataset(root).episodes:
        path = root / ds.VIDEO_PATH.format(video_key=IMAGE_KEY, chunk_index=row[f"videos/{IMAGE_KEY}/chunk_index"],
                                           file_index=row[f"videos/{IMAGE_KEY}/file_index"])
        with av.open(str(path)) as container:
            stream = container.streams.video[0]
            assert (stream.codec_context.name, stream.width, stream.height) == ("h264", 640, 360)
            assert stream.average_rate == 15
            times = [frame.time for frame in container.decode(stream)]
        np.testing.assert_allclose(times, np.arange(row["length"]) / 15, atol=1e-4)   # LeRobot's tolerance_s
        assert row[f"videos/{IMAGE_KEY}/to_timestamp"] == pytest.approx(row["length"] / 15)


def test_episode_and_task_tables_have_lerobots_columns(recorded):
    root, _ = recorded
    episodes = pq.read_table(root / "meta/episodes/chunk-000/file-000.parquet")
    assert LEROBOT_EPISODE_COLUMNS <= set(episodes.schema.names)
    for key in ds.FEATURES:
        for stat in ("min", "max", "mean", "std", "count"):
            assert f"stats/{key}/{stat}" in episodes.schema.names
    assert episodes.schema.field("tasks").type == pa.list_(pa.string())
    assert episodes.schema.field("success").type == pa.bool_()
    pd = pytest.importorskip("pandas")
    tasks = pd.read_parquet(root / "meta/tasks.parquet")       # as LeRobot loads it
    assert tasks.index.name == "task" and list(tasks.columns) == ["task_index"]
    assert int(tasks.loc["take the mug"].task_index) == 1 and tasks.iloc[0].name == "grasp the cup"


# --------------------------------------------------------------------------- writer behaviour


def test_a_discarded_episode_leaves_nothing(tmp_path):
    rng = np.random.default_rng(1)
    with DatasetWriter(tmp_path) as writer:
        record(writer, rng, 4)
        for t in range(6):
            writer.add_frame(make_frame(rng, t))
        assert writer.frames_in_episode == 6
        writer.discard_episode()
        assert writer.frames_in_episode == 0
        assert record(writer, rng, 3) and writer.num_episodes == 2
    files = sorted(p.relative_to(tmp_path).as_posix() for p in tmp_path.rglob("*") if p.is_file())
    assert files == ["data/chunk-000/file-000.parquet", "data/chunk-000/file-001.parquet",
                     "meta/episodes/chunk-000/file-000.parquet", "meta/info.json", "meta/stats.json",
                     "meta/tasks.parquet", f"videos/{IMAGE_KEY}/chunk-000/file-000.mp4",
                     f"videos/{IMAGE_KEY}/chunk-000/file-001.mp4"]
    assert Dataset(tmp_path).episode(1)["index"].tolist() == [4, 5, 6]


def test_bad_frames_and_metadata_are_refused(tmp_path):
    rng = np.random.default_rng(2)
    good = make_frame(rng, 0)
    with DatasetWriter(tmp_path) as writer:
        for change, match in [({"action": np.zeros((2, 12))}, "action: expected shape"),
                              ({"observation.state": np.full(24, np.nan)}, "finite"),
                              ({IMAGE_KEY: np.zeros((360, 640, 3), np.float32)}, "uint8"),
                              ({"phase": 2}, "phase"), ({"extra": 1}, "unknown")]:
            with pytest.raises(ValueError, match=match):
                writer.add_frame({**good, **change})
        with pytest.raises(ValueError, match="missing"):
            writer.add_frame({k: v for k, v in good.items() if k != "object_pose"})
        with pytest.raises(ValueError, match="no frames"):
            writer.save_episode("grasp the cup", META)
        writer.add_frame(good)
        with pytest.raises(ValueError, match="missing"):
            writer.save_episode("grasp the cup", {"success": True})
        with pytest.raises(ValueError, match="sides"):
            writer.save_episode("grasp the cup", {**META, "sides": ["middle"]})
        with pytest.raises(ValueError, match="JSON"):
            writer.save_episode("grasp the cup", {**META, "final": {"height": float("nan")}})
        final = {"success": True, "height": 0.12, "held_for": 1.5}
        assert writer.save_episode("grasp the cup", {**META, "attempt": 2, "final": final}) == 0
        writer.add_frame(good)
        with pytest.raises(ValueError, match="earlier episodes"):
            writer.save_episode("grasp the cup", {**META, "attempt": [1, 2]})
        assert writer.episodes[0]["final"] == final
    episode = Dataset(tmp_path).episodes[0]
    assert episode["attempt"] == 2 and episode["final"] == final


def test_one_writer_at_a_time_and_no_silent_overwrite(tmp_path):
    rng = np.random.default_rng(3)
    with DatasetWriter(tmp_path) as writer:
        with pytest.raises(DatasetError, match="another writer"):
            DatasetWriter(tmp_path)
        record(writer, rng, 2)
    with pytest.raises(DatasetError, match="already holds 1 episodes"):
        DatasetWriter(tmp_path, resume=False)
    with pytest.raises(DatasetError, match="fps"):
        DatasetWriter(tmp_path, fps=30)


_CRASHING_WRITER = """
import sys, time
import numpy as np
from services.policy.dataset import DatasetWriter
from tests.test_dataset import make_frame, record
rng = np.random.default_rng(5)
writer = DatasetWriter(sys.argv[1])
record(writer, rng, 6)
record(writer, rng, 4, "take the mug")
for t in range(5):                         # a third episode, never saved
    writer.add_frame(make_frame(rng, t))
print("ready", flush=True)
time.sleep(60)
"""


def test_a_killed_writer_keeps_finished_episodes_and_resume_continues(tmp_path):
    env = {**os.environ, "PYTHONPATH": ROOT + os.pathsep + os.environ.get("PYTHONPATH", "")}
    proc = subprocess.Popen([sys.executable, "-c", _CRASHING_WRITER, str(tmp_path)], cwd=ROOT, env=env,
                            stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "ready"
    finally:
        proc.kill()        # SIGKILL mid-episode: no handler, no cleanup
        proc.wait(timeout=10)
    assert list(tmp_path.rglob(f"*{ds.PARTIAL_SUFFIX}"))         # the unfinished video
    survivor = Dataset(tmp_path)
    assert survivor.num_episodes == 2
    assert [len(survivor.episode(i)[IMAGE_KEY]) for i in range(2)] == [6, 4]
    rng = np.random.default_rng(6)
    with DatasetWriter(tmp_path, resume=True) as writer:
        assert writer.num_episodes == 2 and not list(tmp_path.rglob(f"*{ds.PARTIAL_SUFFIX}"))
        record(writer, rng, 3)
    resumed = Dataset(tmp_path)
    assert resumed.num_episodes == 3 and resumed.episode(2)["index"].tolist() == [10, 11, 12]
    assert json.loads((tmp_path / "meta/info.json").read_text())["total_frames"] == 13


def test_a_crash_before_the_commit_point_loses_only_that_episode(tmp_path, monkeypatch):
    """Files written, episodes table not yet replaced: the episode never happened."""
    rng = np.random.default_rng(7)
    writer = DatasetWriter(tmp_path)
    record(writer, rng, 3)
    real_write = ds._write_atomic_table

    def fail_on_the_episodes_table(path, table):
        if "episodes" in path.parts:
            raise OSError("disk gone")
        real_write(path, table)

    monkeypatch.setattr(ds, "_write_atomic_table", fail_on_the_episodes_table)
    with pytest.raises(OSError, match="disk gone"):
        record(writer, rng, 4, "take the mug")
    writer.close()
    monkeypatch.undo()
    assert (tmp_path / "data/chunk-000/file-001.parquet").exists()      # the orphan
    with DatasetWriter(tmp_path) as writer:
        assert writer.num_episodes == 1
        assert not (tmp_path / "data/chunk-000/file-001.parquet").exists()
        record(writer, rng, 2, "take the mug")
    dataset = Dataset(tmp_path)
    assert [e["length"] for e in dataset.episodes] == [3, 2] and dataset.tasks == ["grasp the cup", "take the mug"]


# --------------------------------------------------------------------------- ofa dataset info / view


def test_info_summarises_the_dataset(recorded, capsys):
    root, _ = recorded
    summary = ds.info(root)
    assert (summary["episodes"], summary["frames"], summary["successes"]) == (3, 21, 2)
    assert summary["tasks"] == {"grasp the cup": {"episodes": 2, "successes": 2, "frames": 13},
                                "take the mug": {"episodes": 1, "successes": 0, "frames": 8}}
    assert summary["size_bytes"] > 10_000
    assert dataset_cli.info(root) == 0
    out = capsys.readouterr().out
    assert "episodes  3" in out and "success 2/3" in out and "take the mug" in out
    assert dataset_cli.info(root / "nothing") == 1
    assert "is not a dataset" in capsys.readouterr().err


def test_view_replays_an_episode_into_rerun(recorded, tmp_path, monkeypatch):
    import rerun as rr

    root, _ = recorded
    monkeypatch.delenv("RERUN", raising=False)
    rrd = tmp_path / "view.rrd"
    assert dataset_cli.view(root, 0, save=rrd) == 0
    entities = {chunk.entity_path for chunk in rr.chunk.RrdReader(rrd).stream().to_chunks()}
    for entity in ("/world/head/left/rgb", "/world/head/left/rgb/focus", "/focus/right",
                   "/world/palm/right/measured", "/world/pre_manipulation/right", "/action/right/x",
                   "/transforms/right_joint_1"):   # the robot model, posed from the recorded joints
        assert entity in entities
    assert dataset_cli.view(root, 9, save=rrd) == 1
