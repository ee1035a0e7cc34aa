"""Min-max normalisation to [-1, 1] (Diffusion Policy's "limits" mode), kept as module buffers so the statistics are
saved with the weights and travel with the checkpoint."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

# A dimension whose training range is below this is constant: it is shifted to 0 and not scaled (no 0/0).
MIN_RANGE = 1e-9


class MinMaxNormaliser(nn.Module):
    """x [..., D] (physical units) <-> y = 2 (x - low) / (high - low) - 1 in [-1, 1] on the training data.

    Buffers low, high [D] in the units of x. A constant dimension maps to 0, and back to its value (whatever the
    network put there)."""

    def __init__(self, dim: int):
        super().__init__()
        if dim < 1:
            raise ValueError(f"normaliser dimension must be >= 1, got {dim}")
        self.register_buffer("low", -torch.ones(dim))
        self.register_buffer("high", torch.ones(dim))

    @property
    def dim(self) -> int:
        return int(self.low.shape[0])

    def fit(self, x: np.ndarray | Tensor) -> MinMaxNormaliser:
        """Set low/high from data x [..., D] (NaN rows ignored); returns self."""
        a = np.asarray(x.detach().cpu() if isinstance(x, Tensor) else x, dtype=np.float64).reshape(-1, self.dim)
        a = a[np.isfinite(a).all(axis=1)]
        if len(a) == 0:
            raise ValueError(f"cannot fit a normaliser on no finite data (input shape {np.shape(x)})")
        self.low.copy_(torch.as_tensor(a.min(axis=0)))
        self.high.copy_(torch.as_tensor(a.max(axis=0)))
        return self

    def share_scale(self, groups: int) -> MinMaxNormaliser:
        """Give each of `groups` equal, consecutive blocks of dimensions one half-range, the largest in the block
        (each dimension keeps its own centre, so its training data still lies in [-1, 1]); returns self.
        For coordinates in one physical unit (a finger's shape-basis coefficients, m), where scaling every
        dimension to its own range would magnify the least varying ones, and their noise, the most."""
        if groups < 1 or self.dim % groups:
            raise ValueError(f"cannot split {self.dim} dimensions into {groups} equal groups")
        centre = 0.5 * (self.high + self.low)
        half = (0.5 * (self.high - self.low)).reshape(groups, -1).amax(dim=1, keepdim=True)
        half = half.expand(groups, self.dim // groups).reshape(-1)
        self.low.copy_(centre - half)
        self.high.copy_(centre + half)
        return self

    def _scale(self) -> tuple[Tensor, Tensor]:
        span = self.high - self.low
        const = span < MIN_RANGE
        half = torch.where(const, torch.ones_like(span), 0.5 * span)
        centre = torch.where(const, self.low, 0.5 * (self.high + self.low))
        return centre, half

    def forward(self, x: Tensor) -> Tensor:
        """Normalise x [..., D]."""
        centre, half = self._scale()
        return (x - centre) / half

    def inverse(self, y: Tensor) -> Tensor:
        """Back to physical units: y [..., D]. A constant dimension returns its training value whatever y says:
        the data never moved it, so nothing a network outputs there is information (unscaled, a sampled 0.05 there
        came back as 50 mm of wrist motion that no demonstration made)."""
        centre, half = self._scale()
        const = (self.high - self.low) < MIN_RANGE
        return torch.where(const, self.low.to(y.dtype), y * half + centre)

    def to_dict(self) -> dict[str, Any]:
        return {"low": self.low.double().tolist(), "high": self.high.double().tolist()}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> MinMaxNormaliser:
        low, high = np.asarray(d["low"], np.float64), np.asarray(d["high"], np.float64)
        if low.shape != high.shape or low.ndim != 1:
            raise ValueError(f"normaliser low/high must be equal-length vectors, got {low.shape} and {high.shape}")
        n = cls(len(low))
        n.low.copy_(torch.as_tensor(low))
        n.high.copy_(torch.as_tensor(high))
        return n
