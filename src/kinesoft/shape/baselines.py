"""Baselines under the ShapeModel interface (paper appendix "Baselines" and ablations), plus the probe.

* "cc": constant curvature, fitted per frame from the strains through the sensor strain model.
* "deepsoro": encoder + FoldingNet decoder of a fixed 2-D grid into absolute points, trained with Chamfer
  distance (no vertex correspondence: predict returns points [B, F, P, 3]; evaluate with Chamfer/UCD only).
* "linear": ridge least squares strains -> vertex displacements ("naive" ablation).
* "mlp": unconstrained fully connected strains -> all absolute vertex coordinates.
* "probe": observability probe, ridge regression on all monomials up to degree 3 of the strains (not for
  deployment; it estimates how much of the shape the strains determine).

"linear" and "mlp" take the servo mode `held` (1 holding, 0 released) like the KineSoft estimator when their
config says mode_input (the default for new configs), so the comparison is fair; see base.py.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from scipy.optimize import minimize
from torch import Tensor, nn

from kinesoft.shape.base import (
    MissingModeError,
    ShapeModel,
    act_fn,
    linear_layers,
    mlp,
    monomial_exponents,
    monomials,
    register,
    vertex_loss,
)
from kinesoft.shape.samples import SamplesLike, sensor_polylines, servos_held

# ---------------------------------------------------------------------------------------------------------------
# Closed-form ridge models (linear, probe)
# ---------------------------------------------------------------------------------------------------------------


class _RidgeShape(ShapeModel):
    """Vertices = rest + features(normalised strain) @ W; W [M, 3N] by ridge least squares (float64).

    With mode input (config.mode_input) the features are [phi, held * phi]: the strongest use a model linear
    in its features can make of a binary flag, a separate map per mode (appending held alone would only shift
    the shape by a constant per mode).
    """

    fit_mode = "closed_form"

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.setup_features()
        m = self.n_features() * (2 if self.mode_input else 1)
        self.register_buffer("weight", torch.zeros(m, 3 * self.n_vertices))

    def setup_features(self) -> None:
        """Register whatever buffers `features` needs (called before the weight is sized)."""

    def n_features(self) -> int:
        raise NotImplementedError

    def features(self, x: Tensor) -> Tensor:
        """Normalised strain [B, S] -> features [B, M] (the first one is the constant 1)."""
        raise NotImplementedError

    def design_matrix(self, strain: Tensor, held: Tensor | None) -> Tensor:
        """strain [B, S] -, held [B] (mode input) -> [B, M] features, or [B, 2M] = [phi, held * phi]."""
        phi = self.features(self.normalise_strain(strain))
        if not self.mode_input:
            return phi
        if held is None:
            raise MissingModeError(self._missing_mode_message())
        return torch.cat([phi, held.to(phi.dtype)[:, None] * phi], dim=1)

    def forward(self, strain: Tensor, held: Tensor | None = None) -> Tensor:
        """strain: [B, S] -, held: [B] (mode input only) -> vertices [B, N, 3] m."""
        d = self.design_matrix(strain, held) @ self.weight
        return self.rest_vertices + d.reshape(strain.shape[0], -1, 3)

    def fit(self, train: SamplesLike, sample_weight: np.ndarray | None = None) -> dict:
        strain = torch.as_tensor(np.asarray(train.sensor_strain), dtype=torch.float32)
        phi = self.design_matrix(strain, torch.as_tensor(servos_held(train))).double().numpy()  # [R, M]
        y = (np.asarray(train.vertices, np.float64) - np.asarray(train.rest_vertices, np.float64)[None]).reshape(
            len(phi), -1
        )
        sw = np.ones(len(phi)) if sample_weight is None else np.asarray(sample_weight, np.float64)
        # Ridge relative to the (weighted) data size, on standardised features; the constant is not penalised.
        lam = self.config.ridge * sw.sum()
        reg = np.full(phi.shape[1], lam)
        reg[0] = 0.0  # (the held-mode constant of [phi, held * phi] is: data of one mode only must not be singular)
        a = (phi * sw[:, None]).T @ phi + np.diag(reg)
        w = np.linalg.solve(a, (phi * sw[:, None]).T @ y)
        self.weight.copy_(torch.as_tensor(w, dtype=torch.float32))
        return {"n_features": int(phi.shape[1]), "ridge": float(self.config.ridge)}

    def build_cache(self) -> dict:
        return {"w": self.weight, "rest": self.rest_vertices.reshape(-1)}

    def fast_frame(self, strain: Tensor, held: Tensor | float | None = None) -> Tensor:
        c = self._cache()
        f = self.design_matrix(strain, self.held_tensor(held, strain.shape[0]))
        return torch.addmm(c["rest"], f, c["w"]).view(strain.shape[0], -1, 3)


@dataclass
class LinearConfig:
    """ridge: penalty per sample on standardised strains (small: it only guards against collinearity).
    mode_input: a separate linear map per servo mode (see _RidgeShape); False for checkpoints without it."""

    ridge: float = 1e-6
    mode_input: bool = True


@register
class LinearShape(_RidgeShape):
    """Linear map (with bias) from strains [S] to vertex displacements [N, 3] m."""

    kind = "linear"
    config_cls = LinearConfig

    def n_features(self) -> int:
        return 1 + self.n_sensors

    def features(self, x: Tensor) -> Tensor:
        return torch.cat([torch.ones_like(x[:, :1]), x], dim=1)


@dataclass
class ProbeConfig:
    """degree: highest total degree of the strain monomials (3: 35 features for 4 sensors)."""

    degree: int = 3
    ridge: float = 1e-6


@register
class CubicProbe(_RidgeShape):
    """Observability probe: all monomials of the S strains up to `degree` -> vertex displacements (ridge)."""

    kind = "probe"
    config_cls = ProbeConfig

    def setup_features(self) -> None:
        self.register_buffer("exponents", monomial_exponents(self.n_sensors, self.config.degree))

    def n_features(self) -> int:
        return int(self.exponents.shape[0])

    def features(self, x: Tensor) -> Tensor:
        return monomials(x, self.exponents)


# ---------------------------------------------------------------------------------------------------------------
# Unconstrained MLP
# ---------------------------------------------------------------------------------------------------------------


@dataclass
class MLPConfig:
    """hidden: widths of strains -> ... -> 3N absolute coordinates (normalised by rest centre/scale).
    mode_input: the servo mode `held` is one more input beside the strains (False for checkpoints without it)."""

    hidden: tuple[int, ...] = (256, 256)
    activation: str = "silu"
    mode_input: bool = True


@register
class MLPShape(ShapeModel):
    """Unconstrained fully connected model: strains [S] -> all N vertex positions [N, 3] m at once."""

    kind = "mlp"
    config_cls = MLPConfig

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        c: MLPConfig = self.config
        self.net = mlp([self.n_sensors + (1 if c.mode_input else 0), *c.hidden, 3 * self.n_vertices], c.activation)
        with torch.no_grad():
            # Start at the rest shape: absolute outputs, but not a handicap of random initial geometry.
            last = linear_layers(self.net)[-1]
            last.bias.copy_(((self.rest_vertices - self.rest_centre) / self.rest_scale).reshape(-1))
            last.weight.mul_(0.1)

    def forward(self, strain: Tensor, held: Tensor | None = None) -> Tensor:
        """strain: [B, S] -, held: [B] (mode input only) -> vertices [B, N, 3] m."""
        y = self.net(self.network_input(strain, held)).reshape(strain.shape[0], -1, 3)
        return self.rest_centre + self.rest_scale * y

    def targets(self, s: SamplesLike) -> Tensor:
        v = torch.as_tensor(np.asarray(s.vertices), dtype=torch.float32)
        return (v - self.rest_centre.cpu()) / self.rest_scale.cpu()

    def _output_at(self, strain: Tensor, held: Tensor | None, index: Tensor | None) -> Tensor:
        """Normalised outputs [B, V, 3] at vertices index [V] (None: all N), through only those vertices' rows
        of the last layer."""
        lins = linear_layers(self.net)
        h = self.network_input(strain, held)
        for m in lins[:-1]:
            h = act_fn(self.config.activation)(m(h))
        w, b = lins[-1].weight, lins[-1].bias
        if index is not None:
            rows = (3 * index.long()[:, None] + torch.arange(3)[None]).reshape(-1)
            w, b = w[rows], b[rows]
        return (h @ w.T + b).reshape(strain.shape[0], -1, 3)

    def fast_rows(self, strain: Tensor, held: Tensor | float | None, rows: Tensor) -> Tensor:
        return self.rest_centre + self.rest_scale * self._output_at(strain, self.held_tensor(held, strain.shape[0]),
                                                                    rows)

    def batch_loss(self, strain: Tensor, target: Tensor, index: Tensor | None, loss: str = "mse",
                   held: Tensor | None = None) -> Tensor:
        y = self._output_at(strain, held, index)  # only the sampled vertices' output rows
        # Same units as the displacement models (disp_scale), so learning rates transfer.
        return vertex_loss(y * (self.rest_scale / self.disp_scale), target * (self.rest_scale / self.disp_scale),
                           loss)


# ---------------------------------------------------------------------------------------------------------------
# Constant curvature
# ---------------------------------------------------------------------------------------------------------------


@dataclass
class CCConfig:
    """axial: include the axial strain term (arc length scales by 1 + eps).
    calibrate: fit gains (curvature, axial) and the bending start y0 on up to calib_samples training
    samples by Nelder-Mead on the mean squared vertex error; otherwise gains 1 and y0 = lowest sensor point.
    """

    axial: bool = True
    calibrate: bool = True
    calib_samples: int = 64


def cc_deform(
    rest: Tensor, eps: Tensor, kappa: Tensor, y0: Tensor | float, axial: bool = True
) -> Tensor:
    """Constant-curvature deformation of rest vertices [N, 3] m (finger frame, y along the finger).

    eps: [B] axial strain; kappa: [B, 2] curvature vector (x, z) 1/m, pointing to the centre of curvature.
    Vertices with y <= y0 stay put; above, a vertex (u along the bending direction d, w across, arc length
    s = (y - y0)(1 + eps)) maps to y0 + s sinc(theta) - u sin(theta) along y and s (1 - cos theta) / theta +
    u cos(theta) along d, theta = |kappa| s: its cross-section swept rigidly along the arc. Returns [B, N, 3].
    """
    k = torch.linalg.norm(kappa, dim=1, keepdim=True)  # [B, 1]
    d = torch.where(k > 1e-12, kappa / k.clamp_min(1e-12), torch.tensor([1.0, 0.0], dtype=kappa.dtype))
    x, y, z = rest[:, 0][None], rest[:, 1][None], rest[:, 2][None]  # [1, N]
    u = x * d[:, :1] + z * d[:, 1:]
    w = -x * d[:, 1:] + z * d[:, :1]
    above = y > y0
    s = (y - y0).clamp_min(0.0)
    if axial:
        s = s * (1.0 + eps[:, None])
    th = k * s
    sinc = torch.sinc(th / math.pi)
    one_m_cos = torch.where(th > 1e-6, (1.0 - torch.cos(th)) / th.clamp_min(1e-6), 0.5 * th)
    ny = torch.where(above, y0 + s * sinc - u * torch.sin(th), y)
    nd = torch.where(above, s * one_m_cos + u * torch.cos(th), u)
    nx = nd * d[:, :1] - w * d[:, 1:]
    nz = nd * d[:, 1:] + w * d[:, :1]
    return torch.stack([nx, ny, nz], dim=-1)


@register
class ConstantCurvature(ShapeModel):
    """Constant-curvature baseline: strains [S] -> (axial strain, curvature vector) -> arc-swept vertices.

    Strain model: e_i = eps - kappa . c_i, c_i = length-weighted mean (x, z) of sensor i's polyline (its
    distance from the neutral axis y, projected on the bending direction). (eps, kappa) = pinv(A) e, A rows
    [1, -c_ix, -c_iz], fitted per frame by least squares from the S >= 3 strains.
    """

    kind = "cc"
    config_cls = CCConfig
    fit_mode = "closed_form"

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        lines = sensor_polylines(self.design)
        if len(lines) != self.n_sensors:
            raise ValueError(f"design has {len(lines)} sensors but the strains have {self.n_sensors}")
        offs = []
        for p in lines:
            seg = np.linalg.norm(np.diff(p, axis=0), axis=1)
            mid = 0.5 * (p[1:] + p[:-1])
            offs.append((mid[:, [0, 2]] * seg[:, None]).sum(0) / seg.sum())
        offs = np.asarray(offs)
        a = np.concatenate([np.ones((len(offs), 1)), -offs], axis=1)  # [S, 3]
        self.register_buffer("sensor_offset", torch.as_tensor(offs, dtype=torch.float32))
        self.register_buffer("pinv", torch.as_tensor(np.linalg.pinv(a), dtype=torch.float32))  # [3, S]
        # Bending starts where the clamp ends (FingerDesign "fixed" y_max), else at the lowest sensor point.
        fixed = self.design.get("fixed")
        y_max = fixed.get("y_max") if isinstance(fixed, dict) else None
        y_start = float(y_max) if y_max is not None else float(min(p[:, 1].min() for p in lines))
        # gain_kappa, gain_eps, y0 (m); calibrated by fit().
        self.register_buffer("calib", torch.tensor([1.0, 1.0, y_start], dtype=torch.float32))

    def _params(self, strain: Tensor, calib: Tensor) -> tuple[Tensor, Tensor]:
        p = strain @ self.pinv.T  # [B, 3]: eps, kappa_x, kappa_z
        return calib[1] * p[:, 0], calib[0] * p[:, 1:]

    def forward(self, strain: Tensor, held: Tensor | None = None) -> Tensor:
        """strain: [B, S] - -> vertices [B, N, 3] m (held is ignored: no mode input)."""
        eps, kappa = self._params(strain, self.calib)
        return cc_deform(self.rest_vertices, eps, kappa, self.calib[2], self.config.axial)

    def fit(self, train: SamplesLike, sample_weight: np.ndarray | None = None) -> dict:
        if not self.config.calibrate:
            return {"calibrated": False, "calib": self.calib.tolist()}
        pool = np.arange(len(train.sensor_strain))
        if sample_weight is not None:  # calibrate on the samples that count (weight > 0), unweighted
            pool = pool[np.asarray(sample_weight) > 0]
        sel = pool[np.linspace(0, len(pool) - 1, min(len(pool), self.config.calib_samples)).astype(np.int64)]
        e = torch.as_tensor(np.asarray(train.sensor_strain)[sel], dtype=torch.float64)
        v = torch.as_tensor(np.asarray(train.vertices)[sel], dtype=torch.float64)
        rest = self.rest_vertices.double()
        pinv = self.pinv.double()
        scale = float(self.rest_scale)

        def loss(q: np.ndarray) -> float:
            # q = (log gain_kappa, log gain_eps, y0 / scale): logs keep gains positive.
            p = e @ pinv.T
            pred = cc_deform(rest, math.exp(q[1]) * p[:, 0], math.exp(q[0]) * p[:, 1:], q[2] * scale,
                             self.config.axial)
            return float(torch.mean(torch.sum((pred - v) ** 2, dim=-1)))

        q0 = np.array([0.0, 0.0, float(self.calib[2]) / scale])
        with torch.no_grad():
            res = minimize(loss, q0, method="Nelder-Mead", options={"xatol": 1e-4, "fatol": 1e-12, "maxiter": 400})
        q = res.x
        self.calib.copy_(torch.tensor([math.exp(q[0]), math.exp(q[1]), q[2] * scale], dtype=torch.float32))
        return {"calibrated": True, "gain_kappa": float(self.calib[0]), "gain_eps": float(self.calib[1]),
                "y0_m": float(self.calib[2]), "rms_vertex_error_m": math.sqrt(res.fun), "iterations": int(res.nit)}


# ---------------------------------------------------------------------------------------------------------------
# DeepSoRo (FoldingNet decoder, Chamfer-trained, no correspondence)
# ---------------------------------------------------------------------------------------------------------------


@dataclass
class DeepSoRoConfig:
    """latent_dim / encoder_hidden: strain encoder. grid: side of the square 2-D template (P = grid^2 points;
    0: the smallest square >= the number of surface vertices, capped at max_grid). fold_hidden: widths of each
    of the two folding MLPs. target_points: surface vertices sampled per training step for the Chamfer loss.
    eval_grid: side of the template grid evaluated outside training (0: the training grid). The folding is a
    continuous map of the 2-D template, so a denser grid gives a denser predicted surface at no training cost.
    It matters for any point-to-surface score: even the exact surface, sampled at 256 points by farthest-point
    sampling, is 2.86 mm (mean) from the MOE finger's 1140 surface vertices, about DeepSoRo's whole measured
    UCD; a 16 x 16 output grid measured the point spacing, not the model. jitter: draw the training template
    points uniformly inside their grid cells each step, so the map is learnt between the nodes too.
    """

    latent_dim: int = 128
    encoder_hidden: tuple[int, ...] = (128, 128)
    grid: int = 0
    max_grid: int = 16
    fold_hidden: tuple[int, ...] = (64, 64)
    activation: str = "relu"
    target_points: int = 256
    eval_grid: int = 32
    jitter: bool = True


class _Fold(nn.Module):
    """One folding step: (point [P, d], z [B, L]) -> point [B, P, 3]; first layer split into point + z halves."""

    def __init__(self, d_in: int, latent: int, hidden: tuple[int, ...], act: str) -> None:
        super().__init__()
        self.lin_p = nn.Linear(d_in, hidden[0])
        self.lin_z = nn.Linear(latent, hidden[0], bias=False)
        self.rest = mlp([*hidden, 3], act)
        self.act = act

    def forward(self, pts: Tensor, z: Tensor) -> Tensor:
        p = self.lin_p(pts)
        h = (p[None] if p.ndim == 2 else p) + self.lin_z(z)[:, None]
        return self.rest(act_fn(self.act)(h))


def _square_grid(side: int) -> Tensor:
    """[side^2, 2] points of a regular grid over [-1, 1]^2."""
    g = torch.linspace(-1.0, 1.0, side)
    return torch.stack(torch.meshgrid(g, g, indexing="ij"), -1).reshape(-1, 2)


def chamfer_sq(a: Tensor, b: Tensor) -> Tensor:
    """Symmetric squared Chamfer distance, mean over points: a [B, P, 3], b [B, Q, 3] -> [B].

    The nearest neighbours are found without autograd on the [B, P, Q] distance matrix (|a|^2 + |b|^2 - 2 a.b,
    one batched matmul); the loss is then evaluated on the matched pairs only. The value and the gradient are
    those of the min-over-matrix formulation (the min's gradient flows through the selected pair alone), but
    autograd no longer stores and back-propagates through B x P x Q elementwise ops: 4-5x cheaper per
    DeepSoRo training step on this CPU.
    """
    with torch.no_grad():
        a0, b0 = a.detach(), b.detach()
        d = (a0 * a0).sum(-1)[:, :, None] + (b0 * b0).sum(-1)[:, None, :] - 2.0 * a0 @ b0.transpose(1, 2)
        nn_of_a = d.argmin(dim=2)  # [B, P] index into b
        nn_of_b = d.argmin(dim=1)  # [B, Q] index into a
    b_at = torch.gather(b, 1, nn_of_a[..., None].expand(-1, -1, 3))
    a_at = torch.gather(a, 1, nn_of_b[..., None].expand(-1, -1, 3))
    return ((a - b_at) ** 2).sum(-1).mean(dim=1) + ((b - a_at) ** 2).sum(-1).mean(dim=1)


@register
class DeepSoRo(ShapeModel):
    """DeepSoRo-style baseline: strains -> latent -> FoldingNet (2-D grid -> 3-D -> 3-D) absolute points.

    forward: strain [B, S] -> points [B, P, 3] m, finger frame, without vertex correspondence.
    """

    kind = "deepsoro"
    config_cls = DeepSoRoConfig
    has_correspondence = False

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        c: DeepSoRoConfig = self.config
        surf = torch.unique(self.surface_faces.reshape(-1)) if self.surface_faces.numel() else torch.arange(
            self.n_vertices
        )
        self.register_buffer("surface_index", surf)
        side = c.grid or min(c.max_grid, math.ceil(math.sqrt(len(surf))))
        self.register_buffer("template", _square_grid(side))
        # Not persistent: derived from the config, so checkpoints from before eval_grid existed still load.
        self.register_buffer("eval_template", _square_grid(c.eval_grid) if c.eval_grid else self.template.clone(),
                             persistent=False)
        self._cell = 2.0 / max(side - 1, 1)
        self.encoder = mlp([self.n_sensors, *c.encoder_hidden, c.latent_dim], c.activation)
        self.fold1 = _Fold(2, c.latent_dim, c.fold_hidden, c.activation)
        self.fold2 = _Fold(3, c.latent_dim, c.fold_hidden, c.activation)

    @property
    def n_outputs(self) -> int:
        """Points per prediction outside training (the evaluation grid)."""
        return int(self.eval_template.shape[0])

    def points_n(self, strain: Tensor) -> Tensor:
        z = self.encoder(self.normalise_strain(strain))
        if self.training:
            t = self.template
            if self.config.jitter:  # uniform inside each grid cell: the map is learnt between the nodes too
                t = (t + self._cell * (torch.rand_like(t) - 0.5)).clamp(-1.0, 1.0)
        else:
            t = self.eval_template
        p1 = self.fold1(t, z)
        return self.fold2(p1, z) + p1  # residual second fold (FoldingNet refines the first fold)

    def forward(self, strain: Tensor, held: Tensor | None = None) -> Tensor:
        """strain: [B, S] - -> points [B, P, 3] m (no correspondence with mesh vertices; held is ignored)."""
        return self.rest_centre + self.rest_scale * self.points_n(strain)

    def targets(self, s: SamplesLike) -> Tensor:
        v = torch.as_tensor(np.asarray(s.vertices), dtype=torch.float32)[:, self.surface_index.cpu()]
        return (v - self.rest_centre.cpu()) / self.rest_scale.cpu()

    def target_subset(self, n: int, gen: torch.Generator) -> Tensor | None:
        q = len(self.surface_index)
        n = self.config.target_points
        return None if n <= 0 or n >= q else torch.randperm(q, generator=gen)[:n]

    def batch_loss(self, strain: Tensor, target: Tensor, index: Tensor | None, loss: str = "mse",
                   held: Tensor | None = None) -> Tensor:
        # Chamfer training whatever `loss` says: DeepSoRo has no correspondence to put a vertex loss on.
        return chamfer_sq(self.points_n(strain), target)
