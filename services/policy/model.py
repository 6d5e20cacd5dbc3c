"""The policy network: an ACT-style conditional VAE sized for a CPU (paper §3.4, Eq. 2).

    images (B, n, 3, H, W) ──► ConvBackbone ──► 1x1 proj ──► tokens + 2-D sine + camera embedding ─┐
    proprio (B, d_s) ──► linear ─────────────────────────────────────────────────────────────────┤
    z (B, latent) ──► linear ────────────────────────────────────────────────────────────────────┤
                                              transformer encoder over [z, proprio, image tokens] ◄┘
    chunk queries (k learned) ──► transformer decoder (cross-attends the encoder) ──► (B, k, d_a)

    training only: CVAE encoder over [CLS, proprio, action chunk] ──► q(z | a, ō) = N(μ, σ²)
    inference: z = 0 (the prior's mean)

The observation ō the CVAE encoder sees is the observation without images, as in Eq. 2.
Inputs and outputs of ``forward`` are *normalised*; ``Normalizer`` (buffers set from the
checkpoint's stats) does the conversion, so training and inference share it. Every decoder
layer contributes (the reference ACT code uses only the first one, a known bug).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn
from torch.nn import functional as F

from .config import ModelConfig


def resolve_device(device: str = "auto") -> torch.device:
    """``auto``: CUDA when present, else CPU; anything else is passed to ``torch.device``."""
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(device)


@dataclass(frozen=True)
class Layout:
    """The tensor layout a model is built for; it comes from the data, not the config."""

    n_images: int
    image_size: tuple[int, int]         # (H, W)
    state_dim: int
    action_dim: int

    def to_dict(self) -> dict:
        return {"n_images": self.n_images, "image_size": list(self.image_size),
                "state_dim": self.state_dim, "action_dim": self.action_dim}

    @classmethod
    def from_dict(cls, data: dict) -> "Layout":
        return cls(n_images=int(data["n_images"]), image_size=tuple(int(v) for v in data["image_size"]),
                   state_dim=int(data["state_dim"]), action_dim=int(data["action_dim"]))


@dataclass(frozen=True)
class NormStats:
    """Per-dimension mean/std of proprio and actions, per-channel of images in [0, 1]."""

    state_mean: tuple[float, ...]
    state_std: tuple[float, ...]
    action_mean: tuple[float, ...]
    action_std: tuple[float, ...]
    image_mean: tuple[float, float, float]
    image_std: tuple[float, float, float]

    def to_dict(self) -> dict:
        return {name: list(getattr(self, name)) for name in self.__dataclass_fields__}

    @classmethod
    def from_dict(cls, data: dict) -> "NormStats":
        return cls(**{name: tuple(float(v) for v in data[name]) for name in cls.__dataclass_fields__})

    @classmethod
    def identity(cls, layout: Layout) -> "NormStats":
        return cls((0.0,) * layout.state_dim, (1.0,) * layout.state_dim,
                   (0.0,) * layout.action_dim, (1.0,) * layout.action_dim,
                   (0.0,) * 3, (1.0,) * 3)


class Normalizer(nn.Module):
    """Mean/std normalisation. The buffers are not persistent: ``config.json`` is the one
    source of the stats, and the safetensors file holds learned weights only."""

    def __init__(self, stats: NormStats):
        super().__init__()
        for name in NormStats.__dataclass_fields__:
            self.register_buffer(name, torch.tensor(getattr(stats, name), dtype=torch.float32),
                                 persistent=False)

    def state(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.state_mean) / self.state_std

    def action(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.action_mean) / self.action_std

    def unaction(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.action_std + self.action_mean

    def image(self, x: torch.Tensor) -> torch.Tensor:
        """``x``: (..., 3, H, W) in [0, 1]."""
        return (x - self.image_mean[:, None, None]) / self.image_std[:, None, None]


# ------------------------------------------------------------------ image backbone


class ResidualBlock(nn.Module):
    """A ResNet basic block. GroupNorm, not BatchNorm: per-sample statistics behave the same
    in training and at run time and do not depend on the batch (or on a changed background
    shifting the batch statistics the way running BN stats would be shifted)."""

    def __init__(self, c_in: int, c_out: int, stride: int):
        super().__init__()
        self.conv1 = nn.Conv2d(c_in, c_out, 3, stride, 1, bias=False)
        self.norm1 = _group_norm(c_out)
        self.conv2 = nn.Conv2d(c_out, c_out, 3, 1, 1, bias=False)
        self.norm2 = _group_norm(c_out)
        self.skip = nn.Identity()
        if stride != 1 or c_in != c_out:
            self.skip = nn.Sequential(nn.Conv2d(c_in, c_out, 1, stride, bias=False), _group_norm(c_out))

    def forward(self, x):
        y = F.relu(self.norm1(self.conv1(x)))
        return F.relu(self.norm2(self.conv2(y)) + self.skip(x))


def _group_norm(channels: int) -> nn.GroupNorm:
    return nn.GroupNorm(min(8, channels), channels)


class ConvBackbone(nn.Module):
    """A compact ResNet trained from scratch: a 5x5 stride-2 stem, then one stride-2 residual
    block per further channel count; (32, 64, 128, 128) gives stride 16."""

    def __init__(self, channels: tuple[int, ...]):
        super().__init__()
        self.stem = nn.Sequential(nn.Conv2d(3, channels[0], 5, 2, 2, bias=False),
                                  _group_norm(channels[0]), nn.ReLU())
        self.blocks = nn.Sequential(*[ResidualBlock(c_in, c_out, 2)
                                      for c_in, c_out in zip(channels[:-1], channels[1:])])
        self.out_channels = channels[-1]

    def forward(self, x):
        return self.blocks(self.stem(x))


def sine_embedding_2d(height: int, width: int, dim: int) -> torch.Tensor:
    """(height*width, dim) fixed 2-D sine/cosine position embedding (half the channels for y)."""
    quarter = dim // 4
    freqs = 1.0 / (10000 ** (torch.arange(quarter, dtype=torch.float32) / quarter))
    ys = torch.arange(height, dtype=torch.float32)[:, None] * freqs
    xs = torch.arange(width, dtype=torch.float32)[:, None] * freqs
    y_emb = torch.cat([ys.sin(), ys.cos()], dim=1)[:, None, :].expand(height, width, -1)
    x_emb = torch.cat([xs.sin(), xs.cos()], dim=1)[None, :, :].expand(height, width, -1)
    emb = torch.cat([y_emb, x_emb], dim=2).reshape(height * width, 4 * quarter)
    return F.pad(emb, (0, dim - 4 * quarter))


def sine_embedding_1d(length: int, dim: int) -> torch.Tensor:
    half = dim // 2
    freqs = 1.0 / (10000 ** (torch.arange(half, dtype=torch.float32) / half))
    angles = torch.arange(length, dtype=torch.float32)[:, None] * freqs
    return F.pad(torch.cat([angles.sin(), angles.cos()], dim=1), (0, dim - 2 * half))


def residual_dropout(x: torch.Tensor, p: float, training: bool) -> torch.Tensor:
    """Dropout drawn with ``bernoulli_`` on a fresh tensor: the same regularisation as
    ``F.dropout`` but ~5x cheaper on CPU, where dropout was a sixth of a training step."""
    if not training or p == 0.0:
        return x
    return x * torch.empty_like(x).bernoulli_(1.0 - p).div_(1.0 - p)


class Attention(nn.Module):
    def __init__(self, d_model: int, n_heads: int):
        super().__init__()
        self.n_heads = n_heads
        self.q = nn.Linear(d_model, d_model)
        self.kv = nn.Linear(d_model, 2 * d_model)
        self.out = nn.Linear(d_model, d_model)

    def forward(self, x, context, keep=None):
        """``keep``: (B, L_context) bool, False for keys that must not be attended (padding)."""
        b, n, d = x.shape
        q = self.q(x).view(b, n, self.n_heads, -1).transpose(1, 2)
        k, v = self.kv(context).view(b, context.shape[1], 2, self.n_heads, -1).permute(2, 0, 3, 1, 4)
        mask = None if keep is None else keep[:, None, None, :]
        y = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
        return self.out(y.transpose(1, 2).reshape(b, n, d))


class TransformerBlock(nn.Module):
    """Pre-norm block (stable when training from scratch): self-attention, optional
    cross-attention to a memory, feed-forward; dropout on each residual branch."""

    def __init__(self, cfg: ModelConfig, cross: bool):
        super().__init__()
        d = cfg.d_model
        self.dropout = cfg.dropout
        self.self_norm, self.self_attn = nn.LayerNorm(d), Attention(d, cfg.n_heads)
        self.cross_norm = nn.LayerNorm(d) if cross else None
        self.cross_attn = Attention(d, cfg.n_heads) if cross else None
        self.ffn_norm = nn.LayerNorm(d)
        self.ffn = nn.Sequential(nn.Linear(d, cfg.ffn_dim), nn.GELU(), nn.Linear(cfg.ffn_dim, d))

    def forward(self, x, keep=None, memory=None):
        h = self.self_norm(x)
        x = x + residual_dropout(self.self_attn(h, h, keep), self.dropout, self.training)
        if self.cross_attn is not None:
            h = self.cross_norm(x)
            x = x + residual_dropout(self.cross_attn(h, memory), self.dropout, self.training)
        return x + residual_dropout(self.ffn(self.ffn_norm(x)), self.dropout, self.training)


class Transformer(nn.Module):
    """A stack of blocks and a final norm; ``cross=True`` makes it a decoder over a memory."""

    def __init__(self, cfg: ModelConfig, layers: int, cross: bool = False):
        super().__init__()
        self.blocks = nn.ModuleList(TransformerBlock(cfg, cross) for _ in range(layers))
        self.norm = nn.LayerNorm(cfg.d_model)

    def forward(self, x, keep=None, memory=None):
        for block in self.blocks:
            x = block(x, keep, memory)
        return self.norm(x)


# ------------------------------------------------------------------ the CVAE


class ActionChunkCVAE(nn.Module):
    def __init__(self, cfg: ModelConfig, layout: Layout, chunk_size: int, stats: NormStats | None = None):
        super().__init__()
        self.cfg, self.layout, self.chunk_size = cfg, layout, chunk_size
        d = cfg.d_model
        self.normalizer = Normalizer(stats or NormStats.identity(layout))
        # image tokens
        self.backbone = ConvBackbone(tuple(cfg.backbone_channels))
        self.image_proj = nn.Conv2d(self.backbone.out_channels, d, 1)
        self.camera_embed = nn.Parameter(torch.zeros(layout.n_images, d))
        h, w = self.feature_size(layout.image_size, len(cfg.backbone_channels))
        self.register_buffer("image_pos", sine_embedding_2d(h, w, d), persistent=False)
        # observation encoder + action decoder
        self.state_proj = nn.Linear(layout.state_dim, d)
        self.latent_proj = nn.Linear(cfg.latent_dim, d)
        self.token_embed = nn.Parameter(torch.zeros(2, d))       # [z, proprio] positions
        self.encoder = Transformer(cfg, cfg.n_encoder_layers)
        self.queries = nn.Parameter(torch.zeros(chunk_size, d))
        self.decoder = Transformer(cfg, cfg.n_decoder_layers, cross=True)
        self.action_head = nn.Linear(d, layout.action_dim)
        # CVAE encoder q(z | a, ō), training only
        self.vae_cls = nn.Parameter(torch.zeros(1, d))
        self.vae_state_proj = nn.Linear(layout.state_dim, d)
        self.vae_action_proj = nn.Linear(layout.action_dim, d)
        self.register_buffer("vae_pos", sine_embedding_1d(chunk_size + 2, d), persistent=False)
        self.vae_encoder = Transformer(cfg, cfg.n_vae_encoder_layers)
        self.vae_head = nn.Linear(d, 2 * cfg.latent_dim)
        self._init_parameters()

    @staticmethod
    def feature_size(image_size: tuple[int, int], n_convs: int) -> tuple[int, int]:
        """Spatial size after the stem and the stride-2 blocks (each conv halves, rounding up)."""
        h, w = image_size
        for _ in range(n_convs):
            h, w = (h + 1) // 2, (w + 1) // 2
        return h, w

    def _init_parameters(self):
        for p in (self.camera_embed, self.token_embed, self.queries, self.vae_cls):
            nn.init.normal_(p, std=0.02)

    # -- pieces

    def image_tokens(self, images: torch.Tensor) -> torch.Tensor:
        """(B, n, 3, H, W) normalised images → (B, n*h*w, d) tokens with positions."""
        b, n = images.shape[:2]
        features = self.image_proj(self.backbone(images.flatten(0, 1)))  # (B*n, d, h, w)
        tokens = features.flatten(2).transpose(1, 2) + self.image_pos    # (B*n, h*w, d)
        tokens = tokens.reshape(b, n, -1, tokens.shape[-1]) + self.camera_embed[None, :, None]
        return tokens.flatten(1, 2)

    def posterior(self, state: torch.Tensor, actions: torch.Tensor, action_is_pad: torch.Tensor):
        """μ, log σ² of q(z | a, ō); padded chunk steps are masked out of attention."""
        b = state.shape[0]
        tokens = torch.cat([self.vae_cls.expand(b, -1, -1), self.vae_state_proj(state)[:, None],
                            self.vae_action_proj(actions)], dim=1) + self.vae_pos
        keep_first = torch.ones(b, 2, dtype=torch.bool, device=state.device)
        out = self.vae_encoder(tokens, keep=torch.cat([keep_first, ~action_is_pad], dim=1))
        mu, logvar = self.vae_head(out[:, 0]).chunk(2, dim=-1)
        return mu, logvar

    def decode(self, images: torch.Tensor, state: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        """Normalised (images, proprio, z) → normalised action chunk (B, k, d_a)."""
        b = state.shape[0]
        first = torch.stack([self.latent_proj(z), self.state_proj(state)], dim=1) + self.token_embed
        memory = self.encoder(torch.cat([first, self.image_tokens(images)], dim=1))
        out = self.decoder(self.queries.expand(b, -1, -1), memory=memory)
        return self.action_head(out)

    # -- the two uses

    def forward(self, images, state, actions=None, action_is_pad=None):
        """Training (actions given): returns (pred, μ, log σ²) with z sampled from q.
        Inference (no actions): returns (pred, None, None) with z = 0."""
        if actions is None:
            z = state.new_zeros(state.shape[0], self.cfg.latent_dim)
            return self.decode(images, state, z), None, None
        mu, logvar = self.posterior(state, actions, action_is_pad)
        z = mu + torch.randn_like(mu) * (0.5 * logvar).exp()
        return self.decode(images, state, z), mu, logvar

    @torch.no_grad()
    def predict(self, images_uint8: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        """Raw observation → raw action chunk: images (B, n, H, W, 3) uint8, state (B, d_s)."""
        images = self.prepare_images(images_uint8.permute(0, 1, 4, 2, 3).float().div_(255.0))
        pred, _, _ = self(images, self.normalizer.state(state))
        return self.normalizer.unaction(pred)

    def prepare_images(self, images01: torch.Tensor) -> torch.Tensor:
        """(B, n, 3, H, W) in [0, 1] → normalised model input."""
        return self.normalizer.image(images01)


def cvae_loss(pred, target, action_is_pad, mu, logvar, kl_weight: float) -> dict[str, torch.Tensor]:
    """Eq. 2: MSE over the real (not padded) chunk steps + η · KL(q(z|a, ō) ‖ N(0, I)).

    The MSE is the mean over every valid step and action dimension; the KL is summed over the
    latent dimensions and averaged over the batch (ACT's convention, for which η = 10 is tuned).
    """
    valid = (~action_is_pad).unsqueeze(-1).to(pred.dtype)
    squared = (pred - target).square() * valid
    recon = squared.sum() / (valid.sum() * pred.shape[-1]).clamp_min(1.0)
    kl = (-0.5 * (1 + logvar - mu.square() - logvar.exp())).sum(-1).mean()
    return {"loss": recon + kl_weight * kl, "recon": recon, "kl": kl}
