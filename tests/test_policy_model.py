"""The policy model, its configurations and the inference API (services/policy): method
layouts, shapes, padding masks, the KL term, chunk execution and temporal ensembling,
bad observations and non-finite predictions, full-size predictions, and the inference time
(printed, not asserted)."""

from __future__ import annotations

import time

import numpy as np
import pytest
import torch

from services.policy.config import (ACT_CHUNK_SIZE, ARRIVAL, MANIPULATION, METHODS, START_INITIAL,
                                    START_PRE_MANIPULATION, PolicyConfig, make_config)
from services.policy.checkpoint import Checkpoint
from services.policy.inference import (ChunkExecutor, NonFinitePrediction, ObservationError, Policy,
                                       PolicyError, TemporalEnsembler, make_action_selector)
from services.policy.model import ActionChunkCVAE, Layout, NormStats, cvae_loss
from services.policy.train import chunk_indices

TINY = {"crop_size": 32, "full_image_size": (48, 27), "d_model": 32, "n_heads": 2, "ffn_dim": 64,
        "backbone_channels": (8, 16, 32), "n_encoder_layers": 1, "n_decoder_layers": 1,
        "n_vae_encoder_layers": 1, "latent_dim": 8, "chunk_size": 8, "batch_size": 8,
        "warmup_steps": 5, "log_every": 5, "val_every": 10, "save_every": 10_000}


def tiny_config(method: str = "ofa", sides=("right",), **overrides) -> PolicyConfig:
    """A model small enough to train in seconds in a test."""
    return make_config(method, **{**TINY, "observation.sides": sides, **overrides})


def tiny_model(config: PolicyConfig, layout: Layout, stats: NormStats | None = None) -> ActionChunkCVAE:
    torch.manual_seed(0)
    return ActionChunkCVAE(config.model, layout, config.chunk_size, stats).eval()


def random_batch(layout: Layout, chunk: int, batch: int = 4, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    h, w = layout.image_size
    return (torch.rand(batch, layout.n_images, 3, h, w, generator=g),
            torch.randn(batch, layout.state_dim, generator=g),
            torch.randn(batch, chunk, layout.action_dim, generator=g))


# ------------------------------------------------------------------ methods as configurations


@pytest.mark.parametrize("method, focus, relative, phases, start", [
    ("ofa", True, True, (MANIPULATION,), START_PRE_MANIPULATION),
    ("ofa-no-rel", True, False, (MANIPULATION,), START_PRE_MANIPULATION),
    ("ofa-no-focus", False, True, (MANIPULATION,), START_PRE_MANIPULATION),
    ("ofa-no-rel-no-focus", False, False, (MANIPULATION,), START_PRE_MANIPULATION),
    ("act", False, False, (ARRIVAL, MANIPULATION), START_INITIAL),
])
def test_each_method_is_a_configuration_of_one_model(method, focus, relative, phases, start):
    config = make_config(method)
    assert (config.observation.focus, config.observation.relative) == (focus, relative)
    assert config.phases == phases and config.start == start
    # everything else is shared: one model code path, the same size and training recipe; the
    # baseline keeps ACT's published horizon (2 s: 100 steps at 50 Hz, 30 at our 15 fps)
    reference = make_config("ofa")
    assert config.model == reference.model and config.train == reference.train
    assert config.augment == reference.augment
    assert config.chunk_size == (ACT_CHUNK_SIZE if method == "act" else reference.chunk_size)


@pytest.mark.parametrize("method", list(METHODS))
@pytest.mark.parametrize("sides", [("right",), ("left", "right")])
def test_observation_layout_of_each_method(method, sides):
    config = make_config(method, **{"observation.sides": sides})
    obs = config.observation.to_observation_config()
    n_hands = len(sides)
    if config.observation.focus:      # one square hand-focus crop per hand
        assert obs.image_shape == (n_hands, 96, 96, 3)
    else:                             # the whole 16:9 head image
        assert obs.image_shape == (1, 108, 192, 3)
    assert obs.state_dim == obs.action_dim == 12 * n_hands
    pose_names = obs.state_names()[:6]
    expected = ["dp_x", "dp_y", "dp_z", "dw_x", "dw_y", "dw_z"] if config.observation.relative \
        else ["x", "y", "z", "rx", "ry", "rz"]
    assert [n.split(".")[1] for n in pose_names] == expected


def test_overrides_dotted_bare_and_top_level():
    config = make_config("act", chunk_size=30, lr=1e-4, **{"model.d_model": 64, "observation.crop_size": 64})
    assert config.chunk_size == 30 and config.train.lr == 1e-4
    assert config.model.d_model == 64 and config.observation.crop_size == 64
    assert config.phases == (ARRIVAL, MANIPULATION)         # the method's own settings stay
    with pytest.raises(ValueError, match="unknown config key"):
        make_config("ofa", learning_rate=1.0)
    with pytest.raises(ValueError, match="unknown method"):
        make_config("diffusion")
    with pytest.raises(ValueError, match="multiple of n_heads"):
        make_config("ofa", d_model=30, n_heads=4)


def test_config_round_trips_through_json_types():
    import json

    config = make_config("ofa-no-focus", **{"observation.sides": ["left", "right"]})
    again = PolicyConfig.from_dict(json.loads(json.dumps(config.to_dict())))
    assert again == config
    with pytest.raises(ValueError, match="unknown keys"):
        PolicyConfig.from_dict({**config.to_dict(), "extra": 1})


# ------------------------------------------------------------------ the network


@pytest.mark.parametrize("n_images", [1, 2])
def test_shapes_in_training_and_at_inference(n_images):
    config = tiny_config()
    layout = Layout(n_images, (32, 32), 12 * n_images, 12 * n_images)
    model = tiny_model(config, layout).train()
    images, state, actions = random_batch(layout, config.chunk_size)
    pad = torch.zeros(4, config.chunk_size, dtype=torch.bool)
    pred, mu, logvar = model(images, state, actions, pad)
    assert pred.shape == (4, config.chunk_size, layout.action_dim)
    assert mu.shape == logvar.shape == (4, config.model.latent_dim)
    model.eval()
    pred, mu, logvar = model(images, state)
    assert pred.shape == (4, config.chunk_size, layout.action_dim) and mu is None
    raw = model.predict(torch.randint(0, 256, (2, n_images, 32, 32, 3), dtype=torch.uint8),
                        torch.randn(2, layout.state_dim))
    assert raw.shape == (2, config.chunk_size, layout.action_dim)


def test_non_square_images_give_the_right_token_count():
    config = tiny_config("ofa-no-focus")
    layout = Layout(1, (27, 48), 12, 12)
    model = tiny_model(config, layout)
    assert ActionChunkCVAE.feature_size((27, 48), 3) == (4, 6)
    assert model.image_pos.shape == (24, config.model.d_model)
    images, state, _ = random_batch(layout, config.chunk_size)
    assert model(images, state)[0].shape == (4, config.chunk_size, 12)


def test_padded_steps_do_not_contribute_to_the_loss_or_the_latent():
    config = tiny_config()
    layout = Layout(1, (32, 32), 12, 12)
    model = tiny_model(config, layout)            # eval: no dropout, so only the mask differs
    images, state, actions = random_batch(layout, config.chunk_size)
    pad = torch.zeros(4, config.chunk_size, dtype=torch.bool)
    pad[:, 5:] = True
    pad[0, 2:] = True
    changed = actions.clone()
    changed[pad] = 1e3 * torch.randn(int(pad.sum()), 12)
    mu_a, logvar_a = model.posterior(state, actions, pad)
    mu_b, logvar_b = model.posterior(state, changed, pad)
    torch.testing.assert_close(mu_a, mu_b)
    torch.testing.assert_close(logvar_a, logvar_b)
    pred = model.decode(images, state, mu_a).detach().requires_grad_(True)
    loss_a = cvae_loss(pred, actions, pad, mu_a, logvar_a, 10.0)
    loss_b = cvae_loss(pred, changed, pad, mu_a, logvar_a, 10.0)
    torch.testing.assert_close(loss_a["loss"], loss_b["loss"])
    loss_a["recon"].backward()
    assert torch.all(pred.grad[pad] == 0) and torch.any(pred.grad[~pad] != 0)
    # the mean runs over real steps only: a batch of one real step equals its own MSE
    only_first = torch.ones_like(pad)
    only_first[:, 0] = False
    expected = (pred[:, 0] - actions[:, 0]).square().mean()
    torch.testing.assert_close(cvae_loss(pred, actions, only_first, mu_a, logvar_a, 0.0)["recon"], expected)


def test_kl_is_zero_at_the_prior_and_weighted_by_eta():
    pred = target = torch.zeros(2, 3, 4)
    pad = torch.zeros(2, 3, dtype=torch.bool)
    zero = cvae_loss(pred, target, pad, torch.zeros(2, 8), torch.zeros(2, 8), 10.0)
    assert float(zero["kl"]) == 0.0
    mu = torch.ones(2, 8)
    off = cvae_loss(pred, target, pad, mu, torch.zeros(2, 8), 10.0)
    assert float(off["kl"]) == pytest.approx(4.0)                 # ½ Σ μ² over 8 dims
    assert float(off["loss"]) == pytest.approx(40.0)


def test_chunk_indices_pad_past_the_end_and_across_skipped_frames():
    index, pad = chunk_indices(np.array([0, 1, 2, 3, 7, 8]), 3)
    assert index.tolist() == [[0, 1, 2], [1, 2, 3], [2, 3, 3], [3, 3, 3], [4, 5, 5], [5, 5, 5]]
    assert pad.tolist() == [[False, False, False], [False, False, False], [False, False, True],
                            [False, True, True], [False, False, True], [False, True, True]]


# ------------------------------------------------------------------ the inference API


def make_policy(config: PolicyConfig | None = None, stats: NormStats | None = None) -> Policy:
    config = config or tiny_config()
    layout = Layout(1, (32, 32), 12, 12)
    model = tiny_model(config, layout, stats)
    weights = {k: v.clone() for k, v in model.state_dict().items()}
    return Policy(Checkpoint(config, layout, stats or NormStats.identity(layout), 15.0, weights=weights), "cpu")


def observation(seed: int = 0, n: int = 1, size: int = 32, state_dim: int = 12) -> dict:
    rng = np.random.default_rng(seed)
    return {"images": rng.integers(0, 256, (n, size, size, 3), dtype=np.uint8),
            "state": rng.normal(size=state_dim).astype(np.float32)}


def test_predict_returns_raw_actions_and_reports_its_layout():
    stats = NormStats((0.0,) * 12, (1.0,) * 12, tuple(range(12)), (1e-6,) * 12, (0.5,) * 3, (0.25,) * 3)
    policy = make_policy(stats=stats)
    chunk = policy.predict(observation())
    assert chunk.shape == (policy.chunk_size, 12) and chunk.dtype == np.float32
    np.testing.assert_allclose(chunk, np.broadcast_to(np.arange(12.0), chunk.shape), atol=1e-3)  # un-normalised
    assert policy.fps == 15.0 and policy.start == START_PRE_MANIPULATION
    assert policy.observation_config.image_shape == (1, 32, 32, 3)


def test_bad_observations_are_refused_clearly():
    policy = make_policy()
    with pytest.raises(ObservationError, match=r"expects uint8\(1, 32, 32, 3\)"):
        policy.predict(observation(size=48))
    with pytest.raises(ObservationError, match=r"expects \(12,\)"):
        policy.predict(observation(state_dim=24))
    bad = observation()
    bad["images"] = bad["images"].astype(np.float32)
    with pytest.raises(ObservationError):
        policy.predict(bad)
    bad = observation()
    bad["state"][3] = np.nan
    with pytest.raises(ObservationError, match="not finite"):
        policy.predict(bad)
    with pytest.raises(ObservationError):
        policy.predict({"images": observation()["images"]})


def test_a_non_finite_prediction_is_an_error_not_an_action():
    policy = make_policy()
    with torch.no_grad():
        policy.model.action_head.bias[3] = float("nan")
    with pytest.raises(NonFinitePrediction, match="non-finite") as info:
        policy.predict(observation())
    assert info.value.code == "nan_prediction"


def test_chunk_executor_runs_a_chunk_then_asks_for_the_next():
    executor = ChunkExecutor(chunk_size=4, n_action_steps=3)
    assert executor.needs_chunk()
    executor.add_chunk(np.arange(8.0).reshape(4, 2))
    assert [executor.next_action().tolist() for _ in range(3)] == [[0, 1], [2, 3], [4, 5]]
    assert executor.needs_chunk()
    with pytest.raises(PolicyError):
        executor.next_action()


def test_temporal_ensembler_weights_older_predictions_exp_minus_m_i():
    m = 0.5
    ensembler = TemporalEnsembler(chunk_size=3, m=m)
    ensembler.add_chunk(np.array([[0.0], [10.0], [20.0]]))   # predicted at step 0
    assert ensembler.next_action()[0] == pytest.approx(0.0)
    ensembler.add_chunk(np.array([[1.0], [11.0], [21.0]]))   # at step 1: its [0] is for step 1
    w = np.exp(-m * np.arange(2))
    assert ensembler.next_action()[0] == pytest.approx((w @ [10.0, 1.0]) / w.sum())
    ensembler.add_chunk(np.array([[2.0], [12.0], [22.0]]))
    w = np.exp(-m * np.arange(3))
    assert ensembler.next_action()[0] == pytest.approx((w @ [20.0, 11.0, 2.0]) / w.sum())
    # without new chunks it runs on what it has, then says so
    assert ensembler.next_action()[0] == pytest.approx((w[:2] @ [21.0, 12.0]) / w[:2].sum())
    ensembler.next_action()
    with pytest.raises(PolicyError):
        ensembler.next_action()
    ensembler.reset()
    assert ensembler.needs_chunk()


def test_action_selectors_by_name():
    assert isinstance(make_action_selector("chunk", 10, n_action_steps=5), ChunkExecutor)
    assert isinstance(make_action_selector("ensemble", 10, ensemble_m=0.01), TemporalEnsembler)
    with pytest.raises(ValueError):
        make_action_selector("average", 10)


def test_full_size_policies_predict_the_same_chunk_for_the_same_observation():
    """At full size and on full-size observations, each method's policy answers a finite
    (chunk, action) chunk; the same observation gives the same chunk (no dropout, no sampled
    latent at run time), another image or state another one. The inference time is printed:
    the budget is 10 ms per chunk on the 2-core CPU (measured here, not asserted)."""
    for method in ("ofa", "act"):
        config = make_config(method, **{"observation.sides": ("right",)})
        obs_cfg = config.observation.to_observation_config()
        n, h, w, _ = obs_cfg.image_shape
        layout = Layout(n, (h, w), obs_cfg.state_dim, obs_cfg.action_dim)
        model = tiny_model(config, layout)
        checkpoint = Checkpoint(config, layout, NormStats.identity(layout), 15.0,
                                weights={k: v.clone() for k, v in model.state_dict().items()})
        policy = Policy(checkpoint, "cpu")
        rng = np.random.default_rng(0)
        obs = {"images": rng.integers(0, 256, obs_cfg.image_shape, dtype=np.uint8),
               "state": rng.normal(size=obs_cfg.state_dim).astype(np.float32)}
        chunk = policy.predict(obs)
        assert chunk.shape == (config.chunk_size, obs_cfg.action_dim) and chunk.dtype == np.float32, method
        assert np.isfinite(chunk).all(), method
        times = []
        for _ in range(15):
            start = time.perf_counter()
            again = policy.predict(obs)
            times.append(time.perf_counter() - start)
            np.testing.assert_array_equal(again, chunk, err_msg=f"{method}: the same observation, another chunk")
        other_image = {**obs, "images": 255 - obs["images"]}
        other_state = {**obs, "state": obs["state"] + 1.0}
        for other in (other_image, other_state):
            assert np.abs(policy.predict(other) - chunk).max() > 1e-4, f"{method} ignores part of its observation"
        print(f"\n{method}: predict {1e3 * np.median(times):.1f} ms median, {1e3 * min(times):.1f} ms min "
              f"({torch.get_num_threads()} threads, images {obs_cfg.image_shape})")
