"""Policy training (services/policy/train.py) and checkpoints: episode selection, the feature
cache, phases per method, the loss going down, determinism, resume, checkpoint round trip and
every way a checkpoint can be refused; the ``ofa train`` entry point on a real dataset."""

from __future__ import annotations

import argparse
import json

import numpy as np
import pytest
import torch

from services.policy import train as training
from services.policy.checkpoint import CheckpointError, LayoutMismatch, read_checkpoint
from services.policy.dataset import FRAME_KEYS, IMAGE_KEY, DatasetWriter
from services.policy.inference import Policy
from services.policy.train import (ChunkData, EpisodeFeatures, TrainingError, fit, prepare_data,
                                   select_episodes)
from shared.observation import pose_vectors
from shared.robot import description as d
from shared.robot.kinematics import RobotKinematics
from tests.test_policy_model import tiny_config

ARRIVAL_FRAMES, LENGTH = 6, 18


# ------------------------------------------------------------------ synthetic data


def synthetic_features(episodes: int = 3, length: int = 24, seed: int = 0) -> list[EpisodeFeatures]:
    """Learnable episodes: the action chunk is a smooth function of the proprioception, and the
    image carries a bright square where the state says the hand is."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(episodes):
        phase = np.linspace(0, 1, length)[:, None]
        offset = rng.normal(0, 0.2, 12)
        state = (np.sin(3 * phase + offset) + rng.normal(0, 0.01, (length, 12))).astype(np.float32)
        action = np.sin(3 * (phase + 1 / length) + offset).astype(np.float32)
        images = np.full((length, 1, 32, 32, 3), 40, np.uint8)
        for t in range(length):
            x = int(4 + 20 * phase[t, 0])
            images[t, 0, 10:18, x:x + 8] = 220
        out.append(EpisodeFeatures(np.arange(length), images, state, action))
    return out


def weights_of(path) -> dict[str, torch.Tensor]:
    return read_checkpoint(path).weights


def _palm_poses(kinematics, q) -> np.ndarray:
    return np.stack([pose_vectors(kinematics.frame_pose(q, d.palm_frame(side))) for side in d.SIDES])


def write_dataset(root, successes=(True, True, False, True, True, True)) -> None:
    """Episodes that follow the data contract: the arms move from the initial pose, T_m is the
    palm pose where phase 1 starts, actions are the next frame's palm pose + finger targets."""
    kinematics = RobotKinematics()
    K = d.camera_intrinsics()
    v, u = np.mgrid[0:360, 0:640]
    with DatasetWriter(root) as writer:
        for episode, success in enumerate(successes):
            rng = np.random.default_rng(episode)
            q = np.tile(d.initial_configuration(), (LENGTH + 1, 1))
            ramp = np.linspace(0, 1, LENGTH + 1)[:, None]
            q[:, d.arm_slice("right")] += ramp * rng.normal(0, 0.1, 6)
            q[:, d.hand_slice("right")] = ramp * 0.8
            palms = np.stack([_palm_poses(kinematics, qt) for qt in q])
            camera = kinematics.frame_pose(q[0], d.HEAD_CAMERA_LEFT)
            pre_manipulation = palms[ARRIVAL_FRAMES]
            for t in range(LENGTH):
                image = np.stack([80 + 0 * u, 100 + 40 * v / 360, 120 + 0 * u], -1).astype(np.uint8)
                image[(u - 300 - 10 * episode) ** 2 + (v - 250) ** 2 < 30 ** 2] = (220, 60, 40)
                action = np.zeros((2, 13))
                action[:, :7] = palms[t + 1]
                action[1, 7:] = q[t + 1, d.hand_slice("right")]
                frame = {IMAGE_KEY: image, "observation.state": q[t], "observation.palm_pose": palms[t],
                         "observation.camera_intrinsics": K, "observation.camera_pose": camera,
                         "action": action, "pre_manipulation_pose": pre_manipulation,
                         "phase": int(t >= ARRIVAL_FRAMES), "object_pose": np.array([0.5, 0, 0.8, 0, 0, 0, 1])}
                assert set(frame) == set(FRAME_KEYS)
                writer.add_frame(frame)
            writer.save_episode("grasp the cup", {"success": success, "seed": episode, "split": "in",
                                                  "sides": ["right"], "object": "cup"})


@pytest.fixture(scope="module")
def dataset_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("policy_dataset")
    write_dataset(root)
    return root


# ------------------------------------------------------------------ episodes and features


def test_demos_are_the_first_successful_episodes_and_validation_comes_after():
    episodes = [{"success": s} for s in (True, False, True, True, True, True, True)]
    assert select_episodes(episodes, demos=3, val_episodes=2) == ([0, 2, 3], [4, 5])
    assert select_episodes(episodes, demos=6, val_episodes=2) == ([0, 2, 3, 4, 5, 6], [])
    assert select_episodes(episodes, demos=None, val_episodes=2) == ([0, 2, 3, 4], [5, 6])
    with pytest.raises(TrainingError, match="6 successful"):
        select_episodes(episodes, demos=7, val_episodes=2)
    with pytest.raises(TrainingError, match="no successful"):
        select_episodes([{"success": False}], demos=None, val_episodes=1)


@pytest.mark.parametrize("method, frames_per_episode", [("ofa", LENGTH - ARRIVAL_FRAMES), ("act", LENGTH)])
def test_ofa_learns_the_manipulation_phase_and_act_the_whole_trajectory(dataset_dir, tmp_path, method,
                                                                        frames_per_episode):
    config = tiny_config(method, sides=None, val_episodes=1)
    config, train, val, fps, provenance = prepare_data(config, dataset_dir, demos=3, cache_dir=tmp_path,
                                                       progress=False)
    assert config.observation.sides == ("right",)                  # from the episodes' metadata
    assert provenance["episodes"] == {"train": [0, 1, 3], "val": [4]} and fps == 15
    assert len(train) == 3 * frames_per_episode and len(val) == frames_per_episode
    obs = config.observation.to_observation_config()
    assert train.images.shape[1:] == obs.image_shape and train.state.shape[1] == obs.state_dim
    if method == "ofa":     # relative to T_m: zero where the manipulation phase starts
        np.testing.assert_allclose(train.state[0, :6], 0.0, atol=1e-5)
        assert train.images.shape[1:] == (1, 32, 32, 3)
    else:                   # absolute: the palm's world position; the full image
        assert train.state[0, 2] > 0.5
        assert train.images.shape[1:] == (1, 27, 48, 3)
    # chunk targets are the episode's next actions, padded at its end
    assert not train.chunk_pad[0].any() and train.chunk_pad[frames_per_episode - 1, 1:].all()


def test_features_are_cached_and_reused(dataset_dir, tmp_path, monkeypatch):
    config = tiny_config("ofa", val_episodes=0)
    first = prepare_data(config, dataset_dir, demos=2, cache_dir=tmp_path, progress=False)[1]
    files = sorted(tmp_path.rglob("episode_*.npz"))
    assert len(files) == 2

    def no_recompute(*args, **kwargs):
        raise AssertionError("the cache should have been used")

    monkeypatch.setattr(training.FeatureCache, "_compute", no_recompute)
    again = prepare_data(config, dataset_dir, demos=2, cache_dir=tmp_path, progress=False)[1]
    np.testing.assert_array_equal(first.images, again.images)
    np.testing.assert_array_equal(first.action, again.action)
    # another observation layout is another cache entry
    monkeypatch.undo()
    prepare_data(tiny_config("ofa-no-focus", val_episodes=0), dataset_dir, demos=2, cache_dir=tmp_path,
                 progress=False)
    assert len({f.parent for f in tmp_path.rglob("episode_*.npz")}) == 2


# ------------------------------------------------------------------ optimisation


def test_the_loss_decreases_on_a_small_dataset(tmp_path):
    config = tiny_config(steps=150, lr=2e-3, val_every=150)
    data = ChunkData.from_episodes(synthetic_features(4), config.chunk_size)
    val = ChunkData.from_episodes(synthetic_features(1, seed=1), config.chunk_size)
    result = fit(config, data, val, tmp_path / "ckpt", fps=15, progress=False, device="cpu")
    train = result.history["train"]
    assert train[-1]["recon"] < 0.3 * train[0]["recon"]
    assert result.history["val"][-1]["val_mse_prior"] < 0.5
    assert (tmp_path / "ckpt" / "training_curve.png").stat().st_size > 1000
    print(f"\nrecon {train[0]['recon']:.3f} → {train[-1]['recon']:.3f}, "
          f"val mse (z=0) {result.history['val'][-1]['val_mse_prior']:.3f}, "
          f"{150 * config.train.batch_size / result.seconds:.0f} samples/s (tiny model)")


def test_the_same_seed_gives_the_same_weights(tmp_path):
    data = ChunkData.from_episodes(synthetic_features(2), 8)
    runs = {}
    for name, seed in (("a", 3), ("b", 3), ("c", 4)):
        fit(tiny_config(steps=6, seed=seed), data, None, tmp_path / name, fps=15, progress=False, device="cpu")
        runs[name] = weights_of(tmp_path / name)
    for key in runs["a"]:
        torch.testing.assert_close(runs["a"][key], runs["b"][key], rtol=0, atol=0)
    assert any(not torch.equal(runs["a"][k], runs["c"][k]) for k in runs["a"])


def test_an_interrupted_run_resumes_to_the_same_weights(tmp_path, monkeypatch):
    config = tiny_config(steps=12, log_every=3)
    data = ChunkData.from_episodes(synthetic_features(2), config.chunk_size)
    fit(config, data, None, tmp_path / "straight", fps=15, progress=False, device="cpu")

    real_loss, calls = training.training_loss, {"n": 0}

    def interrupt_at_step_7(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 8:
            raise KeyboardInterrupt
        return real_loss(*args, **kwargs)

    monkeypatch.setattr(training, "training_loss", interrupt_at_step_7)
    stopped = fit(config, data, None, tmp_path / "resumed", fps=15, progress=False, device="cpu")
    assert stopped.interrupted and stopped.step == 7
    assert not read_checkpoint(tmp_path / "resumed").provenance["complete"]
    monkeypatch.undo()
    done = fit(config, data, None, tmp_path / "resumed", fps=15, progress=False, device="cpu", resume=True)
    assert done.step == 12 and not done.interrupted
    straight, resumed = weights_of(tmp_path / "straight"), weights_of(tmp_path / "resumed")
    for key in straight:
        torch.testing.assert_close(resumed[key], straight[key], rtol=0, atol=0)
    with pytest.raises(TrainingError, match="other config"):
        fit(tiny_config(steps=14, lr=1e-3), data, None, tmp_path / "resumed", fps=15, progress=False,
            device="cpu", resume=True)


def test_a_diverging_run_stops_with_a_clear_error(tmp_path, monkeypatch):
    data = ChunkData.from_episodes(synthetic_features(1), 8)
    real_loss = training.training_loss

    def nan_loss(*args, **kwargs):
        losses = real_loss(*args, **kwargs)
        return {**losses, "loss": losses["loss"] * float("nan")}

    monkeypatch.setattr(training, "training_loss", nan_loss)
    with pytest.raises(TrainingError, match="diverged"):
        fit(tiny_config(steps=3), data, None, tmp_path / "ckpt", fps=15, progress=False, device="cpu")
    assert not (tmp_path / "ckpt" / "model.safetensors").exists()


# ------------------------------------------------------------------ checkpoints


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    out = tmp_path_factory.mktemp("trained") / "ckpt"
    config = tiny_config(steps=3)
    data = ChunkData.from_episodes(synthetic_features(2), config.chunk_size)
    fit(config, data, None, out, fps=15, progress=False, device="cpu")
    return out, data


def test_checkpoint_save_load_gives_identical_outputs(trained):
    out, data = trained
    document = json.loads((out / "config.json").read_text())
    assert document["policy"]["method"] == "ofa" and document["fps"] == 15
    assert document["policy"]["observation"]["relative"] is True
    assert len(document["normalization"]["action_std"]) == 12
    assert document["observation_layout"]["images"] == [1, 32, 32, 3]
    assert document["provenance"]["complete"] and document["provenance"]["steps"] == 3
    first, second = Policy.load(out, device="cpu"), Policy.load(out, device="cpu")
    obs = {"images": data.images[5], "state": data.state[5]}
    np.testing.assert_array_equal(first.predict(obs), second.predict(obs))
    # … and the same as the in-memory model the training code holds (normalisation included)
    model = read_checkpoint(out).build_model()
    expected = model.predict(torch.from_numpy(data.images[5:6]), torch.from_numpy(data.state[5:6]))[0]
    np.testing.assert_array_equal(first.predict(obs), expected.numpy())


def _copy(trained_dir, tmp_path):
    import shutil

    target = tmp_path / "copy"
    shutil.copytree(trained_dir, target, ignore=shutil.ignore_patterns("train_state"))
    return target


def test_corrupt_checkpoints_are_refused_clearly(trained, tmp_path):
    out, _ = trained
    with pytest.raises(CheckpointError, match="missing config.json"):
        read_checkpoint(tmp_path / "nowhere")
    ckpt = _copy(out, tmp_path)
    weights = (ckpt / "model.safetensors").read_bytes()
    (ckpt / "model.safetensors").write_bytes(weights[: len(weights) // 2])
    with pytest.raises(CheckpointError, match="does not match the hash"):
        Policy.load(ckpt)
    (ckpt / "config.json").write_text("{ not json")
    with pytest.raises(CheckpointError, match="corrupt JSON"):
        Policy.load(ckpt)


def test_weights_that_do_not_fit_the_config_are_refused(trained, tmp_path):
    out, _ = trained
    ckpt = _copy(out, tmp_path)
    document = json.loads((ckpt / "config.json").read_text())
    document["policy"]["model"]["d_model"] = 64
    (ckpt / "config.json").write_text(json.dumps(document))
    with pytest.raises(CheckpointError, match="do not fit the model"):
        Policy.load(ckpt)


def test_a_checkpoint_for_another_observation_layout_is_refused(trained, tmp_path):
    out, _ = trained
    policy = Policy.load(out, expected_observation=tiny_config().observation.to_observation_config())
    assert policy.method == "ofa"
    with pytest.raises(LayoutMismatch, match="relative: checkpoint True, expected False"):
        Policy.load(out, expected_observation=tiny_config("ofa-no-rel").observation.to_observation_config())
    with pytest.raises(LayoutMismatch, match="sides"):
        Policy.load(out, expected_observation={"sides": ["left", "right"]})
    # the recorded layout must still be what the observation code builds for these settings
    ckpt = _copy(out, tmp_path)
    document = json.loads((ckpt / "config.json").read_text())
    document["observation_layout"]["state"][0] = "right.something_else"
    (ckpt / "config.json").write_text(json.dumps(document))
    with pytest.raises(LayoutMismatch, match="another layout"):
        Policy.load(ckpt)


# ------------------------------------------------------------------ the command line


def _args(*argv):
    parser = training.add_train_arguments(argparse.ArgumentParser())
    return parser.parse_args(list(argv))


def test_ofa_train_command_trains_refuses_to_overwrite_and_resumes(dataset_dir, tmp_path, capsys):
    out = tmp_path / "ckpt"
    tiny = [f"--set={k}={json.dumps(v)}" for k, v in
            {"observation.crop_size": 32, "d_model": 32, "n_heads": 2, "ffn_dim": 64,
             "backbone_channels": [8, 16, 32], "chunk_size": 8, "warmup_steps": 2, "val_every": 2,
             "log_every": 2, "save_every": 2}.items()]
    common = ["--data", str(dataset_dir), "--method", "ofa", "--out", str(out), "--demos", "3",
              "--batch-size", "4", "--cache-dir", str(tmp_path / "cache"), "--no-progress", "--device", "cpu", *tiny]
    assert training.train_main(_args(*common, "--steps", "4")) == training.EXIT_OK
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["step"] == 4 and summary["val_mse_prior"] is not None
    assert training.train_main(_args(*common, "--steps", "4")) == training.EXIT_USAGE
    assert "--resume" in capsys.readouterr().err
    assert training.train_main(_args(*common, "--steps", "6", "--resume")) == training.EXIT_OK
    assert read_checkpoint(out).provenance["steps"] == 6
    policy = Policy.load(out, device="cpu")
    assert policy.observation_config.sides == ("right",) and policy.chunk_size == 8
    assert training.train_main(_args(*common, "--demos", "9")) == training.EXIT_USAGE    # exists
    assert training.train_main(_args(*common, "--demos", "9", "--force")) == training.EXIT_FAILED
    assert "5 successful" in capsys.readouterr().err
    assert training.train_main(_args(*common, "--set", "nonsense=1", "--force")) == training.EXIT_USAGE
