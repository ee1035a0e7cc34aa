"""The diffusion policies: KineSoft's shape policy and the strain policy (paper, "Imitation Policy" and appendix
"Baselines"), one network and one training recipe after Diffusion Policy (Chi et al. 2023).

Observation at each of the last `obs_horizon` frames (10 Hz):
    state   kinesoft: the estimated vertices of all fingers V [F, N, 3] m, projected on the demonstrations' shape
                      basis (K coefficients per finger, `ShapeBasis`; or the raw vertices with shape_input="vertices")
                      and encoded by h_shape (an MLP);
            strain:   the calibrated strains [F, S], encoded by an MLP of the same width.
    points  the wrist camera's cloud, workspace-cropped and farthest-point sampled to P points [P, 3] m (hand
            frame), encoded by h_pc (DP3). Dropped with use_camera=False.
    wrist   the wrist pose [4, 4] as position + 6-D rotation [9].
Action chunk: the targets of the next `horizon` frames, each
    kinesoft: the change of every finger's shape since the current frame, dV = V_{t+j} - V_t [F, N, 3] m, carried as
              K basis coefficients per finger (relative=False: the absolute shape V_{t+j} in the basis);
    strain:   the change of strain ds = s_{t+j} - s_t [F, S] (relative=False: the absolute strain target);
    wrist:    the motion to the wrist pose at t+j from the current one, in the current hand frame: translation m +
              rotation vector rad [6].
Every low-dimensional input and the action are min-max normalised to [-1, 1] with statistics from the training
demonstrations, stored as buffers (saved with the weights); point coordinates are normalised by the workspace box.

Denoising: DDPM training (diffusers' DDPMScheduler, 100 steps, squared-cosine schedule; the U-Net predicts the clean
chunk by default, or the noise), DDIM sampling with 10 steps at run time (diffusers' DDIMScheduler, same betas).
"""

from __future__ import annotations

import copy
import dataclasses
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from kinesoft.policy.basis import ShapeBasis
from kinesoft.policy.geometry import WRIST_FEATURES, WRIST_MOTION, prepare_cloud, relative_motion, wrist_features
from kinesoft.policy.network import ConditionalUnet1D, PointEncoder, mlp
from kinesoft.policy.normalise import MinMaxNormaliser

POLICY_KINDS = ("kinesoft", "strain")
SHAPE_INPUTS = ("pca", "vertices")
SHAPE_STATE_SCALES = ("finger", "component")


@dataclass(frozen=True)
class PolicyConfig:
    """Network, horizons and diffusion settings (MOE / CPU defaults; the paper's horizons).

    The U-Net is sized for one CPU core: down_dims (32, 64), kernel 5 (0.5 M parameters) costs 1.9 ms of CPU per
    denoising pass on the shared machine (Diffusion Policy's three levels, (32, 64, 128), cost 4.2 ms: 10 DDIM steps
    would not fit the 30 ms budget for a chunk). Larger sizes are one flag away (--net.down-dims).
    """

    obs_horizon: int = 2
    """Observation frames the policy conditions on (Diffusion Policy's To)."""
    horizon: int = 16
    """Action frames predicted per chunk (Tp); a multiple of 2^(len(down_dims) - 1)."""
    action_steps: int = 8
    """Action frames executed per chunk before the next one is sampled (Ta)."""
    use_camera: bool = True
    """Condition on the wrist camera's point cloud (False: the no-camera ablation)."""
    n_points: int = 64
    """P, points per cloud after farthest-point sampling (stored clouds with more are re-sampled to P). 64 for the
    CPU: the per-point MLP costs as much as the U-Net at 64 points and twice as much at 128."""
    workspace_low: tuple[float, float, float] = (-0.12, -0.12, -0.02)
    """Crop box low corner [m], hand frame (also normalises point coordinates to [-1, 1])."""
    workspace_high: tuple[float, float, float] = (0.12, 0.12, 0.22)
    """Crop box high corner [m], hand frame."""
    shape_input: str = "pca"
    """h_shape input: "pca" (the K basis coefficients per finger; fast, and the basis is fitted on the same
    demonstrations) or "vertices" (all F x N x 3 estimated coordinates)."""
    n_components: int | None = None
    """K, shape-basis components per finger (None: smallest K with mean training reconstruction error <=
    basis_tolerance)."""
    basis_tolerance: float = 2e-5
    """m, mean vertex reconstruction error the automatic K aims at on the training shapes (target: <= 1e-4 held
    out)."""
    max_components: int = 32
    """Cap on the automatic K."""
    shape_state_scale: str = "finger"
    """How the "pca" shape state is scaled to [-1, 1]: "finger" (one half-range per finger, the largest of its K
    components', each component centred on its own range: a millimetre of shape weighs the same in every
    component) or "component" (Diffusion Policy's per-dimension min-max, as before session 10). Per component,
    the last components, whose demonstrations span only ~0.02 mm of vertex motion, were magnified 20-80x over
    the first: the held-servo estimate of a lid demonstration's own strains then sat 10x outside their training
    range and the lid policy's wrist predictions went 24-87 mm off (measured; README, Table 3)."""
    relative: bool = True
    """Vertex (strain) actions as changes from the current frame (True) or absolute targets (False)."""
    state_dim: int = 64
    """h_shape (or strain encoder) output features."""
    state_hidden: int = 256
    """h_shape hidden width."""
    point_dim: int = 64
    """h_pc output features (DP3: 64)."""
    down_dims: tuple[int, ...] = (32, 64)
    """U-Net channels per level."""
    kernel_size: int = 5
    """U-Net temporal kernel."""
    groups: int = 8
    """GroupNorm groups in the U-Net."""
    step_dim: int = 64
    """Diffusion step embedding size."""
    train_steps: int = 100
    """DDPM diffusion steps."""
    inference_steps: int = 10
    """DDIM steps at run time."""
    beta_schedule: str = "squaredcos_cap_v2"
    """diffusers beta schedule."""
    prediction_type: str = "sample"
    """What the U-Net predicts: "sample" (the clean chunk; LeRobot's DP option) or "epsilon" (the noise, Diffusion
    Policy's default). "sample" by default for the CPU budget: overfitting one demonstration, the sample loss fell
    to 0.003 in 200 steps while the epsilon loss was still 0.73 after 300 (same network, data and lr)."""

    def __post_init__(self) -> None:
        if self.obs_horizon < 1 or self.horizon < 1 or not 1 <= self.action_steps <= self.horizon:
            raise ValueError(f"need obs_horizon >= 1 and 1 <= action_steps <= horizon, got obs_horizon="
                             f"{self.obs_horizon}, action_steps={self.action_steps}, horizon={self.horizon}")
        mult = 2 ** (len(self.down_dims) - 1)
        if self.horizon % mult:
            raise ValueError(f"horizon {self.horizon} must be a multiple of {mult} for down_dims {self.down_dims}")
        if self.shape_input not in SHAPE_INPUTS:
            raise ValueError(f"shape_input must be one of {SHAPE_INPUTS}, got {self.shape_input!r}")
        if not np.all(np.asarray(self.workspace_high) > np.asarray(self.workspace_low)):
            raise ValueError(f"workspace box needs low < high, got {self.workspace_low} .. {self.workspace_high}")
        if self.shape_state_scale not in SHAPE_STATE_SCALES:
            raise ValueError(f"shape_state_scale must be one of {SHAPE_STATE_SCALES}, got {self.shape_state_scale!r}")
        if self.prediction_type not in ("epsilon", "sample"):
            raise ValueError(f"prediction_type must be 'epsilon' or 'sample', got {self.prediction_type!r}")
        if self.n_points < 1 or self.inference_steps < 1 or self.train_steps < self.inference_steps:
            raise ValueError("need n_points >= 1 and 1 <= inference_steps <= train_steps")


@dataclass(frozen=True)
class PolicySpec:
    """What the policy observes and does on which hand: the observation/action layout stored in checkpoints.

    kind: "kinesoft" | "strain". n_fingers F, n_sensors S, n_vertices N (the estimator's mesh; 0 for a strain
    policy trained without vertices), n_components K (0 for strain), design_hash: finger design the vertices
    refer to, frame_rate_hz: policy rate (the demonstrations' frame rate). mounts: [F, 4, 4] finger -> hand.
    """

    kind: str
    n_fingers: int
    n_sensors: int
    n_vertices: int
    n_components: int
    design_hash: str
    frame_rate_hz: float = 10.0
    mounts: tuple = ()
    source: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.kind not in POLICY_KINDS:
            raise ValueError(f"policy kind must be one of {POLICY_KINDS}, got {self.kind!r}")
        if self.kind == "kinesoft" and (self.n_vertices < 1 or self.n_components < 1):
            raise ValueError(f"a kinesoft policy needs n_vertices >= 1 and n_components >= 1, got "
                             f"{self.n_vertices} and {self.n_components}")
        if self.n_fingers < 1 or self.n_sensors < 1 or not self.frame_rate_hz > 0:
            raise ValueError(f"need F >= 1, S >= 1, frame_rate_hz > 0; got {self.n_fingers}, {self.n_sensors}, "
                             f"{self.frame_rate_hz}")

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["mounts"] = np.asarray(self.mounts, np.float64).tolist()
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> PolicySpec:
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise ValueError(f"unknown policy spec keys {sorted(unknown)}")
        kw = dict(d)
        kw["mounts"] = tuple(map(tuple, np.asarray(d.get("mounts", ()), np.float64).reshape(-1, 16).tolist()))
        return cls(**kw)

    def layout(self, config: PolicyConfig) -> dict[str, Any]:
        """The observation and action layout (names, shapes, units) for humans and for checks."""
        f, s, n, k = self.n_fingers, self.n_sensors, self.n_vertices, self.n_components
        state = ({"vertices": [f, n, 3], "unit": "m", "encoded_as": f"{config.shape_input} [{f}, {k}]"
                  if config.shape_input == "pca" else f"[{f * n * 3}]"} if self.kind == "kinesoft"
                 else {"strain": [f, s], "unit": "-"})
        action = ({"vertex_change" if config.relative else "vertices": [f, n, 3], "carried_as": [f, k], "unit": "m"}
                  if self.kind == "kinesoft" else {"strain_change" if config.relative else "strain": [f, s],
                                                   "unit": "-"})
        obs = {"state": state, "wrist_pose": {"shape": [4, 4], "unit": "m", "encoded_as": [WRIST_FEATURES]},
               "frames": config.obs_horizon}
        if config.use_camera:
            obs["points"] = {"shape": [config.n_points, 3], "unit": "m", "frame": "hand",
                             "workspace": [list(config.workspace_low), list(config.workspace_high)]}
        return {"observation": obs,
                "action": {**action, "wrist_motion": {"shape": [WRIST_MOTION], "unit": "m, rad",
                                                      "frame": "current hand frame"},
                           "horizon": config.horizon, "executed": config.action_steps,
                           "frame_rate_hz": self.frame_rate_hz}}

    @property
    def state_dim(self) -> int:
        return self.n_fingers * (self.n_components if self.kind == "kinesoft" else self.n_sensors)


class EMA:
    """Exponential moving average of a module's weights (Diffusion Policy's EMAModel schedule: decay
    1 - (1 + step)^-power, capped at max_decay, so early averages forget the random start quickly)."""

    def __init__(self, model: nn.Module, power: float = 0.75, max_decay: float = 0.9999):
        self.model = copy.deepcopy(model).eval().requires_grad_(False)
        self.power, self.max_decay = power, max_decay
        self.step = 0

    @torch.no_grad()
    def update(self, model: nn.Module) -> float:
        self.step += 1
        decay = min(self.max_decay, 1.0 - (1.0 + self.step) ** -self.power)
        for avg, p in zip(self.model.parameters(), model.parameters(), strict=True):
            avg.lerp_(p.detach(), 1.0 - decay)
        for avg, b in zip(self.model.buffers(), model.buffers(), strict=True):
            avg.copy_(b)
        return decay


class _StepFiLMs(nn.Module):
    """policy.step_films over plain tensors (steps, state, wrist[, points]), to be traced."""

    def __init__(self, policy: DiffusionPolicy):
        super().__init__()
        self.policy = policy

    def forward(self, steps: Tensor, state: Tensor, wrist: Tensor, points: Tensor | None = None) -> Tensor:
        batch = {"state": state, "wrist": wrist, **({} if points is None else {"points": points})}
        return self.policy.step_films(steps, batch)


class _Denoise(nn.Module):
    """unet.denoise as a module's forward, to be traced."""

    def __init__(self, unet: ConditionalUnet1D):
        super().__init__()
        self.unet = unet

    def forward(self, actions: Tensor, film: Tensor) -> Tensor:
        return self.unet.denoise(actions, film)


class DiffusionPolicy(nn.Module):
    """KineSoft shape policy or strain policy (see the module doc). Build with a config and a spec; the basis and
    normalisers are filled by `prepare` (training) or by loading a checkpoint (`kinesoft.policy.load_policy`).

    Numpy API (physical units) for the runner: `observation_features`, `predict_chunk`.
    Torch API for training: `loss(batch)`, `sample(batch)` on normalised tensors from `normalise_batch`.
    """

    def __init__(self, config: PolicyConfig, spec: PolicySpec):
        super().__init__()
        self.config, self.spec = config, spec
        f = spec.n_fingers
        if spec.kind == "kinesoft":
            self.basis = ShapeBasis(spec.n_vertices, spec.n_components)
            state_in = f * spec.n_components if config.shape_input == "pca" else f * spec.n_vertices * 3
            self.state_encoder = mlp([state_in, config.state_hidden, config.state_dim])
        else:
            self.basis = None
            state_in = f * spec.n_sensors
            self.state_encoder = mlp([state_in, config.state_hidden, config.state_dim])
        self.state_in = state_in
        self.action_dim = spec.state_dim + WRIST_MOTION
        self.state_norm = MinMaxNormaliser(state_in)
        self.wrist_norm = MinMaxNormaliser(WRIST_FEATURES)
        self.action_norm = MinMaxNormaliser(self.action_dim)
        self.point_encoder = PointEncoder(config.point_dim) if config.use_camera else None
        self.register_buffer("box_low", torch.tensor(config.workspace_low, dtype=torch.float32))
        self.register_buffer("box_high", torch.tensor(config.workspace_high, dtype=torch.float32))
        frame_dim = config.state_dim + WRIST_FEATURES + (config.point_dim if config.use_camera else 0)
        self.cond_dim = config.obs_horizon * frame_dim
        self.unet = ConditionalUnet1D(self.action_dim, self.cond_dim, config.down_dims, config.kernel_size,
                                      config.groups, config.step_dim)
        self.training_summary: dict[str, Any] = {}
        self._schedulers: tuple[Any, Any] | None = None

    # -- diffusion schedulers (diffusers) ------------------------------------------------------------------------
    def schedulers(self) -> tuple[Any, Any]:
        """(DDPMScheduler for training, DDIMScheduler for sampling), on the same squared-cosine betas."""
        if self._schedulers is None:
            from diffusers import DDIMScheduler, DDPMScheduler

            c = self.config
            kw = {"num_train_timesteps": c.train_steps, "beta_schedule": c.beta_schedule, "clip_sample": True,
                  "prediction_type": c.prediction_type}
            ddim = DDIMScheduler(**kw, set_alpha_to_one=True, steps_offset=0)
            ddim.set_timesteps(c.inference_steps)
            self._schedulers = (DDPMScheduler(**kw, variance_type="fixed_small"), ddim)
        return self._schedulers

    # -- observation and action preparation (numpy, physical units) ----------------------------------------------
    def state_of(self, measurement: np.ndarray) -> np.ndarray:
        """One frame's measurement -> raw state features [..., state_in]: vertices [..., F, N, 3] m (kinesoft) or
        strains [..., F, S] (strain policy)."""
        m = np.asarray(measurement, dtype=np.float64)
        f = self.spec.n_fingers
        if self.spec.kind == "kinesoft":
            if m.shape[-3:] != (f, self.spec.n_vertices, 3):
                raise ValueError(f"kinesoft policy needs vertices [..., {f}, {self.spec.n_vertices}, 3] m, got "
                                 f"{m.shape}")
            if self.config.shape_input == "pca":
                return self.basis.encode_np(m).reshape(*m.shape[:-3], -1)
            return m.reshape(*m.shape[:-3], -1)
        if m.shape[-2:] != (f, self.spec.n_sensors):
            raise ValueError(f"strain policy needs strains [..., {f}, {self.spec.n_sensors}], got {m.shape}")
        return m.reshape(*m.shape[:-2], -1)

    def target_code(self, measurement: np.ndarray) -> np.ndarray:
        """Measurement -> the coordinates actions are expressed in, [..., F * (K or S)]."""
        m = np.asarray(measurement, dtype=np.float64)
        if self.spec.kind == "kinesoft":
            return self.basis.encode_np(m).reshape(*m.shape[:-3], -1)
        return m.reshape(*m.shape[:-2], -1)

    def actions_from(self, measurements: np.ndarray, poses: np.ndarray) -> np.ndarray:
        """Training actions of one chunk: measurements [1 + H, ...] and wrist poses [1 + H, 4, 4] of the current
        frame followed by the H target frames -> actions [H, Da] (physical units)."""
        code = self.target_code(measurements)
        target = code[1:] - code[0] if self.config.relative else code[1:]
        return np.concatenate([target, relative_motion(poses[0], poses[1:])], axis=-1)

    def decode_chunk(self, actions: np.ndarray, current: np.ndarray, pose: np.ndarray) -> dict[str, np.ndarray]:
        """Actions [H, Da] (physical) at the frame with measurement `current` and wrist pose `pose` [4, 4] ->
        {"targets": [H, F, N, 3] m vertices (kinesoft) or [H, F, S] strains, "wrist": [H, 4, 4] poses,
        "wrist_motion": [H, 6]}."""
        from kinesoft.policy.geometry import apply_motion

        a = np.asarray(actions, dtype=np.float64)
        f, d = self.spec.n_fingers, self.spec.state_dim
        code = a[:, :d].reshape(len(a), f, -1)
        cur = np.asarray(current, dtype=np.float64)
        if self.spec.kind == "kinesoft":
            # Decoded as one [H * F, K] matrix (numpy's stacked matmul over [H, F, K] took twice as long), and the
            # current shape added in place: [H, F, N, 3] is 1.8 MB for the shipped policy.
            targets = self.basis.decode_np(code.reshape(-1, code.shape[-1]), change=self.config.relative)
            targets = targets.reshape(*code.shape[:2], *targets.shape[1:])
            if self.config.relative:
                targets += cur
        else:
            targets = cur[None] + code if self.config.relative else code
        return {"targets": targets, "wrist": apply_motion(pose, a[:, d:]), "wrist_motion": a[:, d:]}

    def prepare_points(self, points: np.ndarray) -> np.ndarray:
        """A raw camera cloud [M, 3] m (hand frame) -> [P, 3] float32: the policy's crop and sampling."""
        c = self.config
        return prepare_cloud(points, np.asarray(c.workspace_low), np.asarray(c.workspace_high), c.n_points)[0]

    # -- torch side ----------------------------------------------------------------------------------------------
    def normalise_batch(self, state: np.ndarray | Tensor, wrist: np.ndarray | Tensor,
                        points: np.ndarray | Tensor | None, actions: np.ndarray | Tensor | None = None
                        ) -> dict[str, Tensor]:
        """Physical arrays -> normalised tensors: state [B, To, Ds], wrist [B, To, 4, 4] or [B, To, 9],
        points [B, To, P, 3] m, actions [B, H, Da]."""
        def t(x):
            return torch.as_tensor(np.asarray(x) if not isinstance(x, Tensor) else x, dtype=torch.float32)

        w = t(wrist)
        if w.shape[-2:] == (4, 4):
            w = t(wrist_features(np.asarray(wrist)))
        out = {"state": self.state_norm(t(state)), "wrist": self.wrist_norm(w)}
        if self.point_encoder is not None:
            if points is None:
                raise ValueError("this policy uses the camera: points [B, To, P, 3] are required")
            p = t(points)
            out["points"] = 2.0 * (p - self.box_low) / (self.box_high - self.box_low) - 1.0
        if actions is not None:
            out["actions"] = self.action_norm(t(actions))
        return out

    def condition(self, batch: dict[str, Tensor]) -> Tensor:
        """Observation encoding [B, To * frame_dim] (FiLM conditioning of the U-Net)."""
        feats = [self.state_encoder(batch["state"]), batch["wrist"]]
        if self.point_encoder is not None:
            feats.append(self.point_encoder(batch["points"]))
        return torch.cat(feats, dim=-1).flatten(1)

    def loss(self, batch: dict[str, Tensor], generator: torch.Generator | None = None) -> Tensor:
        """DDPM loss on a normalised batch (see normalise_batch): MSE of the predicted noise (or clean chunk)."""
        ddpm, _ = self.schedulers()
        a = batch["actions"]
        noise = torch.randn(a.shape, generator=generator)
        k = torch.randint(0, self.config.train_steps, (a.shape[0],), generator=generator)
        noisy = ddpm.add_noise(a, noise, k)
        target = noise if self.config.prediction_type == "epsilon" else a
        return nn.functional.mse_loss(self.unet(noisy, k, self.condition(batch)), target)

    def step_films(self, steps: Tensor, batch: dict[str, Tensor]) -> Tensor:
        """The U-Net's FiLM parameters [S, B, F] for diffusion steps [S] on a normalised observation batch of B
        (see normalise_batch): the observation encoding, the step embedding and every block's FiLM layer, which do
        not depend on the noisy actions, for all of a sampler's steps in one batched pass."""
        cond = self.condition(batch)
        s, b = steps.shape[0], cond.shape[0]
        # Row i * B + j: step i with observation j.
        return self.unet.film(steps.repeat_interleave(b), cond.repeat(s, 1)).view(s, b, -1)

    @torch.no_grad()
    def sample(self, batch: dict[str, Tensor], generator: torch.Generator | None = None) -> Tensor:
        """DDIM sampling of normalised action chunks [B, H, Da] given a normalised observation batch.

        The same chain as running the U-Net's forward(a_k, k, cond) at each DDIM step k, computed as: the FiLM
        parameters of all steps first (`step_films`: encoders and conditioning in one pass), then per step only the
        U-Net's convolution path (`ConditionalUnet1D.denoise`) and diffusers' DDIMScheduler.step."""
        _, ddim = self.schedulers()
        b = batch["state"].shape[0]
        films, denoise = self.inference_modules(batch)
        film = films(ddim.timesteps, batch)  # [S, B, F]
        a = torch.randn((b, self.config.horizon, self.action_dim), generator=generator)
        # Python ints for the steps: the scheduler's arithmetic on them is then plain Python, not 0-d tensor ops
        # (the same alphas_cumprod entries, so the same samples).
        for film_k, k in zip(film, ddim.timesteps.tolist(), strict=True):
            a = ddim.step(denoise(a, film_k), k, a, return_dict=False)[0]
        return a

    trace_inference: bool = True
    """Run sampling's two networks (`step_films`, the U-Net's `denoise` pass) as TorchScript traces, frozen, in
    eval mode (not while training). At batch 1 on one CPU core a pass is overhead-bound (~100 small convolutions,
    norms and activations): measured 7.4-7.9 ms eager under no_grad against 2.7-2.9 ms traced and frozen on a quiet
    machine, the same outputs to float rounding (`kinesoft bench policy`). TorchScript is deprecated from torch
    2.13 (torch.compile would need a C++ compiler at run time); where tracing fails, sampling falls back to the
    modules themselves."""

    def inference_modules(self, batch: dict[str, Tensor]) -> tuple[Any, Any]:
        """(films, denoise) as `sample` runs them for this batch's shapes: films(steps [S], batch) -> [S, B, F]
        (`step_films`), denoise(actions [B, H, Da], film [B, F]) -> [B, H, Da] (`ConditionalUnet1D.denoise`).

        In eval mode with trace_inference: frozen TorchScript traces, kept until a weight or normaliser statistic
        changes in place (the key includes every parameter's and buffer's version counter, which optimiser steps,
        EMA updates and load_state_dict bump); otherwise the eager methods."""
        if self.training or not self.trace_inference:
            return self.step_films, self.unet.denoise
        _, ddim = self.schedulers()
        inputs = (ddim.timesteps, batch["state"], batch["wrist"])
        if self.point_encoder is not None:
            inputs += (batch["points"],)
        cache = self.__dict__.setdefault("_traced", {})
        # Listing the tensors walks every submodule (0.2 ms a call); they are the same objects for the policy's
        # life (in-place updates only), so list them once.
        if "tensors" not in cache:
            cache["tensors"] = [*self.parameters(), *self.buffers()]
        tensors = cache["tensors"]
        key = (tuple(tuple(x.shape) for x in inputs), sum(t._version for t in tensors))
        if cache.get("key") != key:
            import warnings

            cache.pop("modules", None)  # weights changed, or other shapes: one pair of traces at a time
            b = inputs[1].shape[0]
            x = torch.zeros(b, self.config.horizon, self.action_dim)
            film = torch.zeros(b, sum(self.unet.film_sizes))
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", torch.jit.TracerWarning)  # shape checks: shapes are fixed here
                warnings.simplefilter("ignore", DeprecationWarning)  # torch 2.13 deprecates TorchScript
                try:
                    traced = (torch.jit.freeze(torch.jit.trace(_StepFiLMs(self).eval(), inputs, check_trace=False)),
                              torch.jit.freeze(torch.jit.trace(_Denoise(self.unet).eval(), (x, film),
                                                               check_trace=False)))
                except Exception as e:  # a torch without TorchScript: the modules themselves, only slower
                    warnings.warn(f"TorchScript tracing of the policy's networks failed ({e}); sampling runs them "
                                  "eagerly", RuntimeWarning, stacklevel=2)
                    self.trace_inference = False
                    return self.step_films, self.unet.denoise
            cache["key"], cache["modules"] = key, traced
        films, denoise = cache["modules"]
        has_points = self.point_encoder is not None

        def traced_films(steps: Tensor, batch: dict[str, Tensor]) -> Tensor:
            return films(steps, batch["state"], batch["wrist"], *((batch["points"],) if has_points else ()))

        return traced_films, denoise

    def __getstate__(self) -> dict[str, Any]:
        # Copies (EMA's deepcopy, pickling) leave the traces behind: they hold the old weights as constants.
        state = dict(self.__dict__)
        state.pop("_traced", None)
        return state

    def _apply(self, fn, *args, **kwargs):
        # .to()/.float()/... may swap the tensors behind the parameters without bumping their version counters:
        # drop the traces and the listed tensors with them.
        self.__dict__.pop("_traced", None)
        return super()._apply(fn, *args, **kwargs)

    # inference_mode, not just no_grad: it also skips version counting and view tracking (~6% of a chunk at batch
    # 1 on one core); safe here as only numpy arrays leave.
    @torch.inference_mode()
    def predict_chunk(self, measurements: np.ndarray, poses: np.ndarray, points: np.ndarray | None = None,
                      generator: torch.Generator | None = None) -> dict[str, np.ndarray]:
        """One action chunk from the last To frames: measurements [To, F, N, 3] m or [To, F, S], wrist poses
        [To, 4, 4], prepared points [To, P, 3] m (see prepare_points; None without camera). Returns decode_chunk's
        dict relative to the last frame, plus "actions" [H, Da] (physical)."""
        m = np.asarray(measurements)
        if len(m) != self.config.obs_horizon or len(poses) != self.config.obs_horizon:
            raise ValueError(f"need {self.config.obs_horizon} observation frames, got {len(m)} measurements and "
                             f"{len(poses)} poses")
        batch = self.normalise_batch(self.state_of(m)[None], np.asarray(poses)[None],
                                     None if points is None else np.asarray(points)[None])
        a = self.action_norm.inverse(self.sample(batch, generator))[0].double().numpy()
        out = self.decode_chunk(a, m[-1], np.asarray(poses)[-1])
        out["actions"] = a
        return out

    def warm_up(self) -> float:
        """Make one chunk from a synthetic observation of this policy's shapes (`synthetic_observation`, its own
        seeded generator, so no random stream a rollout uses is touched), which traces and freezes the inference
        networks (in eval mode; 5 s for a bottle policy on this machine, against ~15-30 ms a chunk after it), so
        that a rollout's first chunk does not pay it. Returns the seconds it took."""
        from kinesoft.policy.synthetic import synthetic_observation

        t0 = time.perf_counter()
        m, poses, points = synthetic_observation(self, np.random.default_rng(0))
        self.predict_chunk(m, poses, points, generator=torch.Generator().manual_seed(0))
        return time.perf_counter() - t0

    # -- persistence (kinesoft.policy.checkpoint) ----------------------------------------------------------------
    def save(self, path: Any, training: dict[str, Any] | None = None) -> Any:
        """Write a safetensors + JSON checkpoint directory (see kinesoft.policy.checkpoint)."""
        from kinesoft.policy.checkpoint import save_policy

        return save_policy(self, path, training)

    @classmethod
    def load(cls, path: Any, **hand: Any) -> DiffusionPolicy:
        """Load a checkpoint directory; hand: design_hash=, n_vertices=, n_fingers=, n_sensors= to check."""
        from kinesoft.policy.checkpoint import load_policy

        return load_policy(path, **hand)


Policy = DiffusionPolicy
