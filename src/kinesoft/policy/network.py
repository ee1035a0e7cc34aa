"""Networks of the policies: observation encoders and the 1-D temporal U-Net denoiser.

- `mlp`: the state encoders (h_shape over the fingers' shape coefficients or vertices; the strain policy's over raw
  strains).
- `PointEncoder`: DP3's encoder (Ze et al. 2024): a per-point MLP 3-64-128-256 with LayerNorm, max-pooled over
  points, projected to 64 (with a final LayerNorm, as DP3 does).
- `ConditionalUnet1D`: Diffusion Policy's denoiser (Chi et al. 2023), written compactly: residual Conv1d blocks
  (GroupNorm, Mish) whose features are modulated by FiLM (per-channel scale and bias) from the diffusion step
  embedding concatenated with the observation encoding; two downsamplings over the action horizon and back, with
  skip connections. Input and output: noisy / predicted action chunk [B, H, Da]; H must be divisible by 4.
  The FiLM parameters depend on the step and the observation only: `film` computes them (for all of a sampler's
  steps in one batched call), `denoise` runs the convolution path with them; forward = denoise(film(...)).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import Tensor, nn


def mlp(dims: Sequence[int], layer_norm: bool = True) -> nn.Sequential:
    """Linear layers dims[0] -> ... -> dims[-1], each hidden one followed by LayerNorm (optional) and Mish."""
    if len(dims) < 2:
        raise ValueError(f"an MLP needs at least input and output sizes, got {list(dims)}")
    layers: list[nn.Module] = []
    for i in range(len(dims) - 1):
        layers.append(nn.Linear(dims[i], dims[i + 1]))
        if i < len(dims) - 2:
            if layer_norm:
                layers.append(nn.LayerNorm(dims[i + 1]))
            layers.append(nn.Mish())
    return nn.Sequential(*layers)


class PointEncoder(nn.Module):
    """DP3 point encoder: points [B, P, 3] (normalised coordinates) -> features [B, out_dim]."""

    def __init__(self, out_dim: int = 64, hidden: Sequence[int] = (64, 128, 256)):
        super().__init__()
        layers: list[nn.Module] = []
        d = 3
        for h in hidden:
            layers += [nn.Linear(d, h), nn.LayerNorm(h), nn.ReLU()]
            d = h
        self.point_mlp = nn.Sequential(*layers)
        self.project = nn.Sequential(nn.Linear(d, out_dim), nn.LayerNorm(out_dim))

    def forward(self, points: Tensor) -> Tensor:
        # Max over points: invariant to their order and to duplicates (padding by repetition changes nothing).
        return self.project(self.point_mlp(points).amax(dim=-2))


class SinusoidalStepEmbedding(nn.Module):
    """Diffusion step k [B] -> [B, dim] sin/cos features (Transformer positional encoding)."""

    def __init__(self, dim: int):
        super().__init__()
        if dim % 2:
            raise ValueError(f"step embedding dimension must be even, got {dim}")
        self.dim = dim

    def forward(self, k: Tensor) -> Tensor:
        half = self.dim // 2
        freq = torch.exp(-math.log(10000.0) * torch.arange(half, device=k.device, dtype=torch.float32) / (half - 1))
        a = k.float()[:, None] * freq[None]
        return torch.cat([a.sin(), a.cos()], dim=-1)


class ConvBlock(nn.Module):
    """Conv1d (same length) -> GroupNorm -> Mish on [B, C, H]."""

    def __init__(self, c_in: int, c_out: int, kernel: int, groups: int):
        super().__init__()
        self.block = nn.Sequential(nn.Conv1d(c_in, c_out, kernel, padding=kernel // 2),
                                   nn.GroupNorm(groups, c_out), nn.Mish())

    def forward(self, x: Tensor) -> Tensor:
        return self.block(x)


class FiLMResBlock(nn.Module):
    """Two ConvBlocks; between them the features are scaled and shifted per channel by a linear map of the
    conditioning vector (FiLM, Perez et al. 2018); a 1x1 convolution matches the residual's channels."""

    def __init__(self, c_in: int, c_out: int, cond_dim: int, kernel: int, groups: int):
        super().__init__()
        self.first = ConvBlock(c_in, c_out, kernel, groups)
        self.second = ConvBlock(c_out, c_out, kernel, groups)
        self.film = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, 2 * c_out))
        self.residual = nn.Conv1d(c_in, c_out, 1) if c_in != c_out else nn.Identity()
        self.c_out = c_out

    def forward(self, x: Tensor, cond: Tensor) -> Tensor:
        return self.modulated(x, self.film(cond))

    def modulated(self, x: Tensor, film: Tensor) -> Tensor:
        """The block on x [B, C_in, H] with its FiLM parameters film [B, 2 C_out] = self.film(cond) given."""
        h = self.first(x)
        scale, bias = film.unsqueeze(-1).chunk(2, dim=1)  # [B, C, 1] each
        h = self.second(scale * h + bias)
        return h + self.residual(x)


class ConditionalUnet1D(nn.Module):
    """Denoiser eps(a_k, k, cond): a [B, H, Da] noisy actions, k [B] diffusion steps, cond [B, Dc] -> [B, H, Da].

    down_dims: channels per level (its length - 1 downsamplings by 2 along H). kernel: temporal kernel size.
    groups: GroupNorm groups (must divide every entry of down_dims). step_dim: diffusion step embedding size.
    """

    def __init__(self, action_dim: int, cond_dim: int, down_dims: Sequence[int] = (64, 128, 256), kernel: int = 5,
                 groups: int = 8, step_dim: int = 64):
        super().__init__()
        dims = [int(d) for d in down_dims]
        if not dims or any(d % groups for d in dims):
            raise ValueError(f"down_dims {dims} must be non-empty and divisible by groups={groups}")
        self.step_encoder = nn.Sequential(SinusoidalStepEmbedding(step_dim), nn.Linear(step_dim, 4 * step_dim),
                                          nn.Mish(), nn.Linear(4 * step_dim, step_dim))
        c = step_dim + cond_dim
        self.down = nn.ModuleList()
        for i, (a, b) in enumerate(zip([action_dim, *dims[:-1]], dims, strict=True)):
            last = i == len(dims) - 1
            self.down.append(nn.ModuleList([
                FiLMResBlock(a, b, c, kernel, groups), FiLMResBlock(b, b, c, kernel, groups),
                nn.Conv1d(b, b, 3, stride=2, padding=1) if not last else nn.Identity()]))
        self.mid = nn.ModuleList([FiLMResBlock(dims[-1], dims[-1], c, kernel, groups),
                                  FiLMResBlock(dims[-1], dims[-1], c, kernel, groups)])
        self.up = nn.ModuleList()
        for a, b in zip(reversed(dims[1:]), reversed(dims[:-1]), strict=True):
            # Input: this level's features concatenated with the skip connection of the same resolution.
            self.up.append(nn.ModuleList([
                FiLMResBlock(2 * a, b, c, kernel, groups), FiLMResBlock(b, b, c, kernel, groups),
                nn.ConvTranspose1d(b, b, 4, stride=2, padding=1)]))
        self.final = nn.Sequential(ConvBlock(dims[0], dims[0], kernel, groups), nn.Conv1d(dims[0], action_dim, 1))
        self.horizon_multiple = 2 ** (len(dims) - 1)
        self.film_sizes = [b.film[-1].out_features for b in self.film_blocks()]

    def film_blocks(self) -> list[FiLMResBlock]:
        """The FiLM blocks in the order a pass runs them (down, mid, up)."""
        return ([b for level in self.down for b in level[:2]] + list(self.mid)
                + [b for level in self.up for b in level[:2]])

    def film(self, steps: Tensor, cond: Tensor) -> Tensor:
        """Every block's FiLM parameters for diffusion steps k [B] and observation encodings cond [B, Dc]:
        [B, sum(film_sizes)] (scale and bias per channel, block after block). They do not depend on the noisy
        actions, so a sampler computes them for all its steps at once, and `denoise` runs only the convolutions."""
        c = torch.cat([self.step_encoder(steps), cond], dim=-1)
        return torch.cat([b.film(c) for b in self.film_blocks()], dim=-1)

    def forward(self, actions: Tensor, steps: Tensor, cond: Tensor) -> Tensor:
        return self.denoise(actions, self.film(steps, cond))

    def denoise(self, actions: Tensor, film: Tensor) -> Tensor:
        """forward(actions, steps, cond) with film = self.film(steps, cond) [B, sum(film_sizes)] given."""
        if actions.shape[1] % self.horizon_multiple:
            raise ValueError(f"action horizon {actions.shape[1]} must be a multiple of {self.horizon_multiple}")
        films = iter(film.split(self.film_sizes, dim=-1))
        x = actions.transpose(1, 2)  # [B, Da, H]: convolve along time
        skips = []
        for block1, block2, down in self.down:
            x = block2.modulated(block1.modulated(x, next(films)), next(films))
            skips.append(x)
            x = down(x)
        for block in self.mid:
            x = block.modulated(x, next(films))
        # As in Diffusion Policy: each up level takes the skip of its input resolution (deepest first), so the
        # finest level's skip is left unused.
        for block1, block2, up in self.up:
            x = block2.modulated(block1.modulated(torch.cat([x, skips.pop()], dim=1), next(films)), next(films))
            x = up(x)
        return self.final(x).transpose(1, 2)
