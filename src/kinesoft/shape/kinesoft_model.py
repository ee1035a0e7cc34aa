"""The KineSoft shape estimator: per-finger strain encoder + vertex decoder conditioned on the rest vertex.

Paper (method "Shape Estimation Model"): z_j = h_enc(R_j) in R^128, dv_ji = h_dec(v0_ji, z_j), v = v0 + dv.
Two decoder forms, both functions of (rest vertex, z), both with every strain-independent part computed once
per model (the rest-vertex half of the first decoder layer and everything else that depends on v0 only):

* "separable" (default): dv_i = B(v0_i) c(z) + b(v0_i). B, b: a pos-net of the rest vertex (with Fourier
  features) -> [3, K+1]; c = W_c z + b_c in R^K. The v0 half of the decoder becomes a per-vertex [3, K] basis
  and its z half a K-vector, so a frame costs one [F, K] x [K, 3N] product, and the pos-net can be as wide as
  accuracy needs (it never runs at inference). Its output layer is linear in a Kronecker design and is solved
  exactly after training (`refit_output`).
* "pointwise" (paper-literal): dv_i = MLP(act(W_v phi(v0_i) + W_z z + b)), phi = pos-net (identity when
  pos_hidden = ()). W_v phi(v0) + b is precomputed [H1, N]; per frame only W_z z is broadcast-added, then the
  remaining per-vertex layers run over all N vertices (cost ~ N * sum(H_k H_k+1) per finger).

Measured `predict_frame` cost, [3, 4] -> [3, 2000, 3], one thread of the 2-core AMD EPYC (Zen 1, AVX2) dev VM
under shared load (`evaluate.decoder_cost_table`; frames/s): separable K=32 (default) 6600, K=48 5700,
K=64 4600-5200, K=96 3800, K=128 3100; pointwise 32: 3300, 48: 2800, 64: 2400, 32-32: 1300, 64-64: 530,
128-128 paper-like 120-160. A per-vertex hidden layer of width H costs ~N*H*(H+...) multiply-adds per
finger per frame, so the >= 4000 frames/s target rules out every pointwise decoder with a hidden layer after
the first; the separable one meets it with margin (a frame is memory-bound on reading the [K, 3N] basis).
On the MOE data a K=48 basis spans the displacements to 3e-5 mm (PCA), so K is not the accuracy limit. The
default K=32 is for the hollow MOE finger (5307 vertices), where the decode dominates: a quiet core, 3 runs of
3000 frames, trained per-mode models: K=48 316-334 us (~3100 frames/s), K=32 246-249 us (~4050, the target
4000), held-out error tendon-only 0.0449 -> 0.0459 mm, pushes 1.085 -> 1.088, kinesthetic 0.882 -> 0.890.

Servo mode (mode_input, default for new configs): the encoder takes the flag `held` (1 servos holding, 0
released) as one more input beside the normalised strains, z_j = h_enc(R_j, held). Concatenation, not FiLM:
the flag's column of the first layer is a per-mode bias on every hidden unit, so the (nonlinear) encoder can
route the two modes through different units and hand the shared decoder basis different coefficients for the
same strains, which is what the two modes need (one strain pattern, two shapes); the decoder basis itself is
shared, as the displacements of both modes lie in one low-dimensional space. At inference it costs one rank-1
update of the first layer ([F] x [H]), nothing in the decoder. Without mode input (the ablation, and every
checkpoint written before mode_input existed) the model is the strain-only one above.

Mode split (mode_split, default for new configs): one complete estimator per servo mode, chosen by `held`
(`branches[1]` while the servos hold, `branches[0]` when they are released), each trained on its own mode's
frames only, with its own normaliser fitted on them (`train.train_model`). Measured on the MOE data (README,
`bench shape`): with the flag as one more input the shared network still fits the kinesthetic frames' large,
strain-unobservable residuals at the expense of the tendon-only map (0.096 mm, target 0.05); the same network
trained on held frames alone reaches 0.041 mm; on the hollow finger the split reaches 0.045 mm against the one
network's 0.111. A split costs nothing per frame (one branch runs) and doubles
the weights. A `held` strictly between 0 and 1 blends the two branches' vertices linearly (both run).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from kinesoft.shape.base import MissingModeError, ShapeModel, act_fn, linear_layers, mlp, register, vertex_loss
from kinesoft.shape.samples import SamplesLike, servos_held


@dataclass
class KineSoftConfig:
    """Architecture of the KineSoft estimator (all widths are layer output sizes).

    latent_dim: z size (paper: 128). encoder_hidden: S -> ... -> latent_dim.
    decoder: "separable" | "pointwise" (see module doc). basis_dim: K of the separable decoder.
    pos_hidden: widths of the network on the normalised rest vertex (precomputed; free at inference).
    pos_fourier: L > 0 appends sin / cos(2^k pi v), k < L, to its input (Fourier features: lets the
      pos-net represent sharper spatial detail than a plain MLP of coordinates, which is spectrally biased).
    decoder_hidden: pointwise only, per-vertex widths after concatenating (phi(v0), z): paper-like
      "3+128 -> 128 -> 128 -> 3" is pos_hidden=(), decoder_hidden=(128, 128).
    activation: encoder and pos-net; decoder_activation: pointwise per-vertex layers (relu is cheapest).
    mode_input: the encoder also takes the servo mode `held` (1 holding, 0 released; see module doc). A
      checkpoint whose JSON has no mode_input (written before it existed) loads as False.
    mode_split: with mode_input, one whole estimator (this config without mode input) per servo mode,
      selected by `held` (see module doc); ignored without mode_input. A checkpoint whose JSON has no
      mode_split loads as False.
    """

    latent_dim: int = 128
    encoder_hidden: tuple[int, ...] = (128, 128)
    decoder: str = "separable"
    basis_dim: int = 32
    pos_hidden: tuple[int, ...] = (128, 512)
    pos_fourier: int = 4
    decoder_hidden: tuple[int, ...] = (48,)
    activation: str = "silu"
    decoder_activation: str = "relu"
    mode_input: bool = True
    mode_split: bool = True


@register
class ShapeEstimator(ShapeModel):
    """KineSoft shape estimator (kind "kinesoft"); one set of weights shared by all fingers of a design.

    predict(strain [B, F, S], held) -> vertices [B, F, N, 3] m; predict_frame(strain [F, S], held) -> [F, N, 3] m;
    held (1 servos holding, 0 released; scalar or per frame) is required when config.mode_input.
    """

    kind = "kinesoft"
    config_cls = KineSoftConfig
    fast_is_graph_free = True

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        c: KineSoftConfig = self.config
        if c.decoder not in ("separable", "pointwise"):
            raise ValueError(f"decoder must be 'separable' or 'pointwise', got {c.decoder!r}")
        self.branches: nn.ModuleList | None = None
        if c.mode_split and c.mode_input:
            # One strain-only estimator per mode; index = held (0 released, 1 holding). Same mesh, normaliser
            # and design as this model.
            sub = dataclasses.replace(c, mode_input=False, mode_split=False)
            rest, faces = self.rest_vertices.numpy(), self.surface_faces.numpy()
            self.branches = nn.ModuleList([  # copies: each branch owns its buffers (safetensors needs that)
                ShapeEstimator(rest.copy(), faces.copy(), self.normaliser, sub, self.design_hash, self.design)
                for _ in range(2)])
            return
        n_in = self.n_sensors + (1 if c.mode_input else 0)  # strains (+ the servo-mode flag)
        self.encoder = mlp([n_in, *c.encoder_hidden, c.latent_dim], c.activation)
        lat = c.latent_dim
        p_in = 3 + 6 * c.pos_fourier
        if c.decoder == "separable":
            # 3 (K + 1) outputs: K basis fields and one strain-independent field (coefficient fixed at 1).
            self.pos_net = mlp([p_in, *c.pos_hidden, 3 * (c.basis_dim + 1)], c.activation)
            self.coef = nn.Linear(lat, c.basis_dim)
        else:
            if not c.decoder_hidden:
                raise ValueError("pointwise decoder needs at least one hidden width")
            self.pos_net = mlp([p_in, *c.pos_hidden], c.activation, last_act=True) if c.pos_hidden else nn.Identity()
            p = c.pos_hidden[-1] if c.pos_hidden else p_in
            h1 = c.decoder_hidden[0]
            self.dec_v = nn.Linear(p, h1)  # rest-vertex half of the first decoder layer (holds the bias)
            self.dec_z = nn.Linear(lat, h1, bias=False)  # latent half
            self.dec_rest = mlp([*c.decoder_hidden, 3], c.decoder_activation)

    # -- differentiable path (training, batch predict) --------------------------------------------------------
    def _rest_n(self, index: Tensor | None) -> Tensor:
        """Decoder input of rest vertices `index` (None: all): centred, scaled, plus Fourier features."""
        v = self.rest_vertices if index is None else self.rest_vertices[index]
        v = (v - self.rest_centre) / self.rest_scale
        n_f = self.config.pos_fourier
        if n_f <= 0:
            return v
        freq = math.pi * 2.0 ** torch.arange(n_f, dtype=v.dtype, device=v.device)  # [L]
        a = (v[:, :, None] * freq).reshape(v.shape[0], -1)  # [V, 3L]
        return torch.cat([v, torch.sin(a), torch.cos(a)], dim=1)

    def latent(self, strain: Tensor, held: Tensor | None = None) -> Tensor:
        """strain [B, S] -, held [B] (mode input) -> z [B, latent_dim]."""
        return self.encoder(self.network_input(strain, held))

    def displacement_n(self, strain: Tensor, index: Tensor | None = None, held: Tensor | None = None) -> Tensor:
        """strain [B, S] -, held [B] -> displacement / disp_scale [B, V, 3] at rest vertices `index` [V] (None:
        all N)."""
        z = self.latent(strain, held)  # [B, L (+P)]
        v = self._rest_n(index)  # [V, 3]
        if self.config.decoder == "separable":
            k = self.config.basis_dim + 1
            basis = self.pos_net(v).reshape(-1, k)  # [V*3, K+1]
            coef = self.coef(z)
            return (coef @ basis[:, :-1].T + basis[:, -1]).reshape(z.shape[0], -1, 3)
        h = self.dec_v(self.pos_net(v))[None] + self.dec_z(z)[:, None]  # [B, V, H1]
        h = act_fn(self.config.decoder_activation)(h)
        return self.dec_rest(h)

    def forward(self, strain: Tensor, held: Tensor | None = None) -> Tensor:
        """strain: [B, S] -, held: [B] (1 holding, 0 released; mode input only) -> vertices [B, N, 3] m."""
        if self.branches is not None:
            return self._split(strain, held, lambda b, x: b(x))
        return self.rest_vertices + self.disp_scale * self.displacement_n(strain, held=held)

    def _split(self, strain: Tensor, held: Tensor | float | None, run) -> Tensor:
        """Mode split: run(branch, strain) of the branch `held` selects (held: a float or [B]); a batch of mixed
        modes runs both branches and takes each frame from its own, values in between blend the two outputs."""
        if held is None:
            raise MissingModeError(self._missing_mode_message())
        released, holding = self.branches
        if isinstance(held, float):
            if held in (0.0, 1.0):
                return run(holding if held == 1.0 else released, strain)
            return held * run(holding, strain) + (1.0 - held) * run(released, strain)
        h = held.to(strain.dtype).reshape(-1)
        on, off = h == 1.0, h == 0.0
        if bool(on.all()):
            return run(holding, strain)
        if bool(off.all()):
            return run(released, strain)
        if bool((on | off).all()):  # both on the whole batch, so a frame's result does not depend on the mix
            return torch.where(on[:, None, None], run(holding, strain), run(released, strain))
        w = h[:, None, None]
        return w * run(holding, strain) + (1.0 - w) * run(released, strain)

    def _no_split(self, what: str) -> None:
        if self.branches is not None:
            raise ValueError(f"{what}: a mode-split estimator is trained branch by branch (train.train_model)")

    def targets(self, s: SamplesLike) -> Tensor:
        self._no_split("targets")
        d = torch.as_tensor(s.vertices, dtype=torch.float32) - self.rest_vertices.cpu()
        return d / self.disp_scale.cpu()

    def batch_loss(self, strain: Tensor, target: Tensor, index: Tensor | None, loss: str = "mse",
                   held: Tensor | None = None) -> Tensor:
        self._no_split("batch_loss")
        # Paper loss: MSE of vertex displacements (here in units of disp_scale, a constant factor).
        return vertex_loss(self.displacement_n(strain, index, held), target, loss)

    def refit_output(
        self,
        s: SamplesLike,
        select: SamplesLike | None = None,
        sample_weight: np.ndarray | None = None,
        rconds: tuple[float, ...] = (1e-6, 1e-5, 1e-4, 1e-3, 1e-2),
        chunk: int = 512,
    ) -> dict:
        """Closed-form least-squares refit of the separable decoder's output layer on samples `s`.

        With Phi [N, J+1] the pos-net's last hidden features (+1) and C [R, K+1] the coefficients (+1), the
        decoder is dv[r, i, d] = sum_kj W_d[k, j] C[r, k] Phi[i, j]: linear in W with a Kronecker design, so
        the least-squares optimum is W_d = C^+ Y_d Phi^+T. Pseudo-inverses by SVD (float64) with Tikhonov
        filtering at rcond * sigma_max: the factors are badly conditioned (normal equations would square
        that), and an unfiltered optimum has huge cancelling weights that float32 inference cannot
        reproduce; so each rcond of `rconds` is tried and the one with the lowest float32 rms on `select`
        (held-out samples; default `s`) kept, the old weights if none improves. Larger rcond regularises more,
        which matters when part of the shape is unobservable (pushes) and the exact fit would chase noise.
        Gradient descent reaches this optimum only slowly; the refit removes the output layer's share of the
        error. sample_weight [R]: weighted least squares (rows scaled by sqrt(w): the Kronecker structure
        survives). Returns {"error_before", "error_after", "rcond"}: mean vertex error on `select`, m.
        """
        if self.config.decoder != "separable":
            raise ValueError("refit_output needs the separable decoder")
        if self.branches is not None:
            raise ValueError("a mode-split estimator refits each branch on its own mode's samples "
                             "(branches[m].refit_output; train_model does this)")
        k1 = self.config.basis_dim + 1
        lin = linear_layers(self.pos_net)[-1]

        sel = s if select is None else select
        with torch.no_grad():
            old = self._fit_error(sel, chunk)
            h = self._rest_n(None)
            for mod in list(self.pos_net)[:-1]:
                h = mod(h)
            phi = torch.cat([h, torch.ones_like(h[:, :1])], 1).double()  # [N, J+1]
            strain = torch.as_tensor(np.asarray(s.sensor_strain), dtype=torch.float32)
            coef = self.coef(self.latent(strain, torch.as_tensor(servos_held(s))))
            cmat = torch.cat([coef, torch.ones_like(coef[:, :1])], 1).double()  # [R, K+1]
            sw = torch.ones(len(cmat), dtype=torch.float64) if sample_weight is None else torch.as_tensor(
                np.asarray(sample_weight, np.float64)).sqrt()
            cmat = cmat * sw[:, None]
            # a^+ = V diag(f(sigma)) U^T with Tikhonov filter f = sigma / (sigma^2 + (rcond sigma_max)^2).
            uc, sc, vct = torch.linalg.svd(cmat, full_matrices=False)
            up, sp, vpt = torch.linalg.svd(phi, full_matrices=False)
            rest = self.rest_vertices.double()
            scale = float(self.disp_scale)
            uty = torch.zeros(3, uc.shape[1], up.shape[1], dtype=torch.float64)  # U_c^T Y_d U_phi
            for i in range(0, len(strain), chunk):
                y = (torch.as_tensor(np.asarray(s.vertices[i : i + chunk]), dtype=torch.float64) - rest) / scale
                y = y * sw[i : i + chunk, None, None]
                uty += torch.einsum("rk,rnd,nj->dkj", uc[i : i + chunk], y, up)
            best = (old, None, lin.weight.clone(), lin.bias.clone())
            for rc in rconds:
                fc, fp = sc / (sc**2 + (rc * sc[0]) ** 2), sp / (sp**2 + (rc * sp[0]) ** 2)
                core = fc[None, :, None] * uty * fp[None, None, :]
                w = vct.T[None] @ core @ vpt[None]  # [3, K+1, J+1]
                new_w = w.reshape(3 * k1, -1)  # output index d * (K+1) + k, as reshape(-1, K+1) of [V, 3(K+1)]
                lin.weight.copy_(new_w[:, :-1].float())
                lin.bias.copy_(new_w[:, -1].float())
                rms = self._fit_error(sel, chunk)
                if rms < best[0]:
                    best = (rms, rc, lin.weight.clone(), lin.bias.clone())
            lin.weight.copy_(best[2])
            lin.bias.copy_(best[3])
            return {"error_before": old, "error_after": best[0], "rcond": best[1]}

    def _fit_error(self, s: SamplesLike, chunk: int) -> float:
        """Mean vertex error (m) on samples s (the selection criterion of refit_output)."""
        tot, n = 0.0, 0
        held = torch.as_tensor(servos_held(s))
        with torch.no_grad():
            for i in range(0, len(s.sensor_strain), chunk):
                x = torch.as_tensor(np.asarray(s.sensor_strain[i : i + chunk]), dtype=torch.float32)
                y = torch.as_tensor(np.asarray(s.vertices[i : i + chunk]), dtype=torch.float32)
                tot += float(torch.linalg.norm(self(x, held[i : i + chunk]) - y, dim=-1).sum())
                n += y.shape[0] * y.shape[1]
        return tot / max(n, 1)

    # -- fast single-frame path --------------------------------------------------------------------------------
    def build_cache(self) -> dict:
        c: KineSoftConfig = self.config
        if self.branches is not None:
            return {}  # each branch keeps its own cache
        enc = linear_layers(self.encoder)
        ws = [m.weight.detach().clone() for m in enc]
        bs = [m.bias.detach().clone() for m in enc]
        # Fold (s - mean) / std into the first layer's strain columns: one op less per frame. The mode flag
        # (column S, mode input only) enters unnormalised.
        s = self.n_sensors
        w_s = ws[0][:, :s] / self.strain_std[None, :]
        bs[0] = bs[0] - w_s @ self.strain_mean
        ws[0] = torch.cat([w_s, ws[0][:, s:]], dim=1)
        # No activation after the encoder's last layer, so the next linear map (coef / W_z) folds into it.
        nxt_w = self.coef.weight if c.decoder == "separable" else self.dec_z.weight
        nxt_b = self.coef.bias if c.decoder == "separable" else torch.zeros(nxt_w.shape[0])
        bs[-1] = nxt_w @ bs[-1] + nxt_b
        ws[-1] = nxt_w @ ws[-1]
        # The flag's column comes off the first layer (after every fold): per frame it is a rank-1 update.
        held_w = ws[0][:, s].contiguous() if c.mode_input else None
        ws[0] = ws[0][:, :s]
        cache = {"enc": [(w.T.contiguous(), b.contiguous()) for w, b in zip(ws, bs, strict=True)],
                 "act": act_fn(c.activation), "held_w": held_w, "held_bias": {}}
        v = self._rest_n(None)
        n = self.n_vertices
        # "decoder": (field, tail) of _fast_decode at all N vertices; fast_rows slices it.
        if c.decoder == "separable":
            basis = self.disp_scale * self.pos_net(v).reshape(n, 3, c.basis_dim + 1)  # [N, 3, K+1] m
            cache["decoder"] = (basis[..., :-1].permute(2, 0, 1).reshape(c.basis_dim, 3 * n).contiguous(),
                                (self.rest_vertices + basis[..., -1]).reshape(-1).contiguous())
        else:
            lins = linear_layers(self.dec_rest)
            layers = [(m.weight.detach().clone(), m.bias.detach().clone()[:, None]) for m in lins]
            w_last, b_last = layers[-1]
            layers[-1] = (self.disp_scale * w_last, self.disp_scale * b_last + self.rest_vertices.T)  # [3, N]
            cache["decoder"] = (self.dec_v(self.pos_net(v)).T.contiguous(),  # [H1, N]
                                [(w.contiguous(), b.contiguous()) for w, b in layers])
        return cache

    def fast_frame(self, strain: Tensor, held: Tensor | float | None = None) -> Tensor:
        """strain [F, S] float32, held [F] or a float (mode input) -> vertices [F, N, 3] m (inference mode, no
        autograd)."""
        if self.branches is not None:
            return self._split(strain, held, lambda b, x: b.fast_frame(x))
        c = self._cache()
        return self._fast_decode(self._fast_encode(c, strain, held), *c["decoder"])

    def fast_rows(self, strain: Tensor, held: Tensor | float | None, rows: Tensor) -> Tensor:
        """fast_frame at output points rows [M] only: -> [B, M, 3] m. Decodes only those columns (the decode
        reads the basis, 3 N K floats, for every frame); the rows' slice of the cache is kept until they or the
        weights change."""
        if self.branches is not None:
            return self._split(strain, held, lambda b, x: b.fast_rows(x, None, rows))
        c = self._cache()
        key = rows.numpy().tobytes()
        if c.get("rows_key") != key:
            r = rows.long()
            field, tail = c["decoder"]
            if self.config.decoder == "separable":  # the rows' columns of the basis and of the rest field
                k = field.shape[0]
                sub = (field.view(k, -1, 3)[:, r].reshape(k, -1).contiguous(),
                       tail.view(-1, 3)[r].reshape(-1).contiguous())
            else:  # the rows' columns of the vertex part and of the last layer's (rest-holding) bias
                w_last, b_last = tail[-1]
                sub = (field[:, r].contiguous(), [*tail[:-1], (w_last, b_last[:, r].contiguous())])
            c["rows_key"], c["rows_decoder"] = key, sub
        return self._fast_decode(self._fast_encode(c, strain, held), *c["rows_decoder"])

    def _fast_encode(self, c: dict, strain: Tensor, held: Tensor | float | None) -> Tensor:
        """The encoder of the fast path: strain [B, S] -> [B, K] basis coefficients (separable) or [B, H1] the
        latent part of the first decoder layer (pointwise)."""
        h = strain
        enc = c["enc"]
        for i, (wt, b) in enumerate(enc):
            if i == 0 and held is not None and c["held_w"] is not None:
                if isinstance(held, float):  # one mode for the whole hand: bias b + held * w_held, cached
                    bias = c["held_bias"].get(held)
                    if bias is None:
                        bias = c["held_bias"][held] = b + held * c["held_w"]
                    h = torch.addmm(bias, h, wt)
                else:  # per finger: + held[f] * w_held, the flag's column of the first layer (rank-1 update)
                    h = torch.addmm(b, h, wt).addr_(held, c["held_w"])
            else:
                h = torch.addmm(b, h, wt)
            if i < len(enc) - 1:
                h = c["act"](h)
        return h

    def _fast_decode(self, h: Tensor, field: Tensor, tail: Any) -> Tensor:
        """Decode _fast_encode's h [B, *] at the M points of a cache's "decoder" (or its rows' slice) -> [B, M, 3]
        m. Separable: field = basis [K, 3 M] m, tail = rest + strain-independent field [3 M] m; pointwise: field =
        the vertex part of the first layer [H1, M], tail = the per-vertex layers [(W, b)]."""
        if self.config.decoder == "separable":
            # h is already the K coefficients c(z) (coef folded into the encoder's last layer).
            return torch.addmm(tail, h, field).view(h.shape[0], -1, 3)
        act = self.config.decoder_activation
        x = torch.add(field[None], h[:, :, None])  # [B, H1, M]: precomputed v-part + broadcast z-part
        x = x.relu_() if act == "relu" else act_fn(act)(x)
        for i, (w, b) in enumerate(tail):
            x = torch.matmul(w, x).add_(b)  # [B, out, M]: vertices on the fast (last) axis suits GEMM
            if i < len(tail) - 1:
                x = x.relu_() if act == "relu" else act_fn(act)(x)
        return x.transpose(1, 2).contiguous()
