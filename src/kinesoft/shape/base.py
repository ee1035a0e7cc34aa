"""Common machinery of all shape models: normaliser buffers, the predict API, config (de)serialisation.

Every model maps one finger's strains [S] to that finger's vertices [N, 3] (m, finger frame). A hand of F fingers
of the same design shares one model: `predict` folds the finger axis into the batch.

Servo mode. A model whose config has `mode_input=True` also takes `held` per frame: 1.0 while the servos hold
(the software called `command_servos`), 0.0 once they are released (`release_servos`, kinesthetic teaching).
One strain pattern occurs in both modes with different shapes (a tendon bend and a push can read alike), and
the software always knows the mode, so it is an input, not something to infer. Such a model called without
`held` raises MissingModeError; a model without mode input accepts and ignores it.
"""

from __future__ import annotations

import dataclasses
import itertools
import types
import typing
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
import torch
from torch import Tensor, nn

from kinesoft.shape.samples import SamplesLike, design_hash_of

MODEL_KINDS: dict[str, type[ShapeModel]] = {}


class MissingModeError(ValueError):
    """A model with mode input (config.mode_input) was called without `held` (servos holding 1.0 / released 0.0)."""


def register(cls: type[ShapeModel]) -> type[ShapeModel]:
    """Class decorator: make a model kind loadable from a checkpoint by its `kind` string."""
    MODEL_KINDS[cls.kind] = cls
    return cls


@dataclass
class Normaliser:
    """Input/output scaling learnt from the training split (stored in checkpoints and as model buffers).

    strain_mean, strain_std: [S] -; disp_scale: m (RMS displacement component); rest_centre: [3] m (mean rest
    vertex); rest_scale: m (largest |rest vertex - centre| component).
    """

    strain_mean: np.ndarray
    strain_std: np.ndarray
    disp_scale: float
    rest_centre: np.ndarray
    rest_scale: float

    @classmethod
    def fit(cls, s: SamplesLike) -> Normaliser:
        e = np.asarray(s.sensor_strain, dtype=np.float64)
        rest = np.asarray(s.rest_vertices, dtype=np.float64)
        d = np.asarray(s.vertices, dtype=np.float64) - rest[None]
        centre = rest.mean(axis=0)
        return cls(
            strain_mean=e.mean(axis=0),
            # Floors keep a dead sensor or a static dataset from producing inf/NaN weights.
            strain_std=np.maximum(e.std(axis=0), 1e-6),
            disp_scale=float(max(np.sqrt(np.mean(d**2)), 1e-6)),
            rest_centre=centre,
            rest_scale=float(max(np.abs(rest - centre).max(), 1e-6)),
        )

    def to_dict(self) -> dict[str, Any]:
        return {
            "strain_mean": np.asarray(self.strain_mean, dtype=np.float64).tolist(),
            "strain_std": np.asarray(self.strain_std, dtype=np.float64).tolist(),
            "disp_scale": float(self.disp_scale),
            "rest_centre": np.asarray(self.rest_centre, dtype=np.float64).tolist(),
            "rest_scale": float(self.rest_scale),
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Normaliser:
        return cls(
            strain_mean=np.asarray(d["strain_mean"], dtype=np.float64),
            strain_std=np.asarray(d["strain_std"], dtype=np.float64),
            disp_scale=float(d["disp_scale"]),
            rest_centre=np.asarray(d["rest_centre"], dtype=np.float64),
            rest_scale=float(d["rest_scale"]),
        )


def config_to_dict(cfg: Any) -> dict[str, Any]:
    return {k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(cfg).items()}


def config_from_dict(cls: type, d: dict[str, Any]) -> Any:
    """Rebuild a config dataclass from JSON; lists become tuples; unknown keys are an error (not ignored)."""
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = set(d) - names
    if unknown:
        raise ValueError(f"unknown {cls.__name__} fields {sorted(unknown)}")
    hints = typing.get_type_hints(cls)
    kw = {}
    for k, v in d.items():
        origin = typing.get_origin(hints.get(k))
        is_tuple = origin is tuple or (
            origin in (typing.Union, types.UnionType)
            and any(typing.get_origin(a) is tuple for a in typing.get_args(hints.get(k)))
        )
        kw[k] = tuple(v) if is_tuple and isinstance(v, list) else v
    return cls(**kw)


def mlp(sizes: typing.Sequence[int], act: str, last_act: bool = False) -> nn.Sequential:
    """Fully connected stack sizes[0] -> ... -> sizes[-1]; activation between layers (and after the last)."""
    layers: list[nn.Module] = []
    for i in range(len(sizes) - 1):
        layers.append(nn.Linear(sizes[i], sizes[i + 1]))
        if i < len(sizes) - 2 or last_act:
            layers.append(activation(act))
    return nn.Sequential(*layers)


def activation(name: str) -> nn.Module:
    acts = {"relu": nn.ReLU, "silu": nn.SiLU, "tanh": nn.Tanh, "gelu": nn.GELU}
    if name not in acts:
        raise ValueError(f"unknown activation {name!r}; choose from {sorted(acts)}")
    return acts[name]()


def act_fn(name: str):
    return {"relu": torch.relu, "silu": torch.nn.functional.silu, "tanh": torch.tanh,
            "gelu": torch.nn.functional.gelu}[name]


def monomial_exponents(n: int, degree: int, constant: bool = True) -> Tensor:
    """Exponents [P, n] int64 of all monomials of n variables with total degree <= degree (from 0 or 1)."""
    combos = [c for d in range(0 if constant else 1, degree + 1)
              for c in itertools.combinations_with_replacement(range(n), d)]
    exps = torch.zeros((len(combos), n), dtype=torch.int64)
    for i, c in enumerate(combos):
        for j in c:
            exps[i, j] += 1
    return exps


def monomials(x: Tensor, exponents: Tensor) -> Tensor:
    """x [B, n], exponents [P, n] -> [B, P] products prod_j x_j^e_j."""
    return torch.prod(x[:, None, :] ** exponents[None].to(x.dtype), dim=2)


LOSSES = ("mse", "l2")


def vertex_loss(pred: Tensor, target: Tensor, loss: str = "mse", eps: float = 1e-3) -> Tensor:
    """Per-sample loss [B] of pred, target [B, V, 3] (normalised units).

    "mse": mean squared component error (paper). "l2": mean per-vertex distance, smoothed as
    sqrt(d^2 + eps^2) - eps so its gradient is defined at 0; it is the evaluation metric itself and, being
    a median-type loss, lets unpredictable residuals (pushes the strains cannot see) pull the fit less.
    """
    d2 = ((pred - target) ** 2).sum(-1)  # [B, V]
    if loss == "mse":
        return d2.mean(-1) / 3.0
    if loss == "l2":
        return (torch.sqrt(d2 + eps * eps) - eps).mean(-1)
    raise ValueError(f"unknown loss {loss!r}; choose from {LOSSES}")


def linear_layers(seq: nn.Sequential) -> list[nn.Linear]:
    return [m for m in seq if isinstance(m, nn.Linear)]


class ShapeModel(nn.Module):
    """Base of all shape models: strains of one finger [S] -> its vertices [N, 3] m (or points [P, 3] m).

    Buffers: rest_vertices [N, 3] m, surface_faces [K, 3], strain_mean/std [S], rest_centre [3] m,
    disp_scale and rest_scale (0-d, m). Subclasses implement `forward` and, if trained by gradient descent,
    `targets` + `batch_loss`; closed-form ones implement `fit`.
    """

    kind: ClassVar[str] = ""
    config_cls: ClassVar[type] = object
    #: False for models whose output points have no vertex correspondence (DeepSoRo): Chamfer/UCD only.
    has_correspondence: ClassVar[bool] = True
    #: "gradient" (trained by run_train_shape's loop) or "closed_form" (fit(train) once).
    fit_mode: ClassVar[str] = "gradient"
    #: fast_frame touches only tensors from build_cache (no parameters), so it needs no no-grad context.
    fast_is_graph_free: ClassVar[bool] = False

    def __init__(
        self,
        rest_vertices: np.ndarray,
        surface_faces: np.ndarray,
        normaliser: Normaliser,
        config: Any = None,
        design_hash: str = "",
        design: dict[str, Any] | None = None,
    ) -> None:
        super().__init__()
        self.config = config if config is not None else self.config_cls()
        self.normaliser = normaliser
        self.design_hash = design_hash
        self.design = dict(design or {})
        self.training_summary: dict[str, Any] = {}
        f32 = torch.float32
        self.register_buffer("rest_vertices", torch.as_tensor(np.asarray(rest_vertices), dtype=f32))
        self.register_buffer("surface_faces", torch.as_tensor(np.asarray(surface_faces), dtype=torch.int64))
        self.register_buffer("strain_mean", torch.as_tensor(normaliser.strain_mean, dtype=f32))
        self.register_buffer("strain_std", torch.as_tensor(normaliser.strain_std, dtype=f32))
        self.register_buffer("disp_scale", torch.tensor(normaliser.disp_scale, dtype=f32))
        self.register_buffer("rest_centre", torch.as_tensor(normaliser.rest_centre, dtype=f32))
        self.register_buffer("rest_scale", torch.tensor(normaliser.rest_scale, dtype=f32))
        self._fast: dict[str, Any] | None = None
        self._fast_key: tuple | None = None
        self._watch: list[Tensor] | None = None

    # -- construction -----------------------------------------------------------------------------------------
    @classmethod
    def from_samples(cls, train: SamplesLike, config: Any = None) -> ShapeModel:
        """A fresh (untrained) model with mesh, normaliser and design taken from the training split."""
        return cls(
            rest_vertices=np.asarray(train.rest_vertices),
            surface_faces=np.asarray(getattr(train, "surface_faces", np.zeros((0, 3), np.int64))),
            normaliser=Normaliser.fit(train),
            config=config,
            design_hash=design_hash_of(train),
            design=dict(getattr(train, "design", {}) or {}),
        )

    def set_normaliser(self, normaliser: Normaliser) -> None:
        """Replace the normaliser (its buffers are overwritten in place, so fast-path caches rebuild)."""
        self.normaliser = normaliser
        with torch.no_grad():
            self.strain_mean.copy_(torch.as_tensor(normaliser.strain_mean))
            self.strain_std.copy_(torch.as_tensor(normaliser.strain_std))
            self.disp_scale.fill_(float(normaliser.disp_scale))
            self.rest_centre.copy_(torch.as_tensor(normaliser.rest_centre))
            self.rest_scale.fill_(float(normaliser.rest_scale))

    @property
    def n_vertices(self) -> int:
        return int(self.rest_vertices.shape[0])

    @property
    def n_sensors(self) -> int:
        return int(self.strain_mean.shape[0])

    @property
    def n_outputs(self) -> int:
        """Points per finger that forward returns (N, or P for point-cloud models)."""
        return self.n_vertices

    def normalise_strain(self, strain: Tensor) -> Tensor:
        return (strain - self.strain_mean) / self.strain_std

    @property
    def mode_input(self) -> bool:
        """True if the model takes the servo mode `held` beside the strains (config.mode_input)."""
        return bool(getattr(self.config, "mode_input", False))

    def network_input(self, strain: Tensor, held: Tensor | None) -> Tensor:
        """strain [B, S] -, held [B] (1 holding, 0 released) -> [B, S] normalised strain, with held appended as
        column S when the model has mode input ([B, S + 1])."""
        x = self.normalise_strain(strain)
        if not self.mode_input:
            return x
        if held is None:
            raise MissingModeError(self._missing_mode_message())
        return torch.cat([x, held.to(x.dtype).reshape(-1, 1)], dim=1)

    def _missing_mode_message(self) -> str:
        return (f"this {self.kind!r} shape model has mode input (mode_input=True) and needs `held` (1.0 while the "
                "servos hold, 0.0 when released) beside the strains; pass held=...")

    # -- the model --------------------------------------------------------------------------------------------
    def forward(self, strain: Tensor, held: Tensor | None = None) -> Tensor:
        """strain: [B, S] -, held: [B] (mode-input models; others ignore it) -> vertices [B, N, 3] m."""
        raise NotImplementedError

    def fast_frame(self, strain: Tensor, held: Tensor | float | None = None) -> Tensor:
        """One hand frame, strain [F, S] float32, held [F] or a float (one mode for the hand) or None ->
        [F, N, 3] m. Override with a precomputed path."""
        return self.forward(strain, self.held_tensor(held, strain.shape[0]))

    def fast_rows(self, strain: Tensor, held: Tensor | float | None, rows: Tensor) -> Tensor:
        """fast_frame at output points rows [M] only: strain [B, S] -> [B, M, 3] m. Override to decode only
        those points."""
        return self.fast_frame(strain, held)[:, rows]

    def held_tensor(self, held: Tensor | float | None, n: int) -> Tensor | None:
        """fast_frame's held (None, a float, or [n]) as None or a float32 tensor [n]."""
        if held is None or isinstance(held, Tensor):
            return held
        return torch.full((n,), float(held), dtype=torch.float32, device=self.strain_mean.device)

    # -- public inference API ---------------------------------------------------------------------------------
    def predict(self, strain: np.ndarray | Tensor, held: Any = None, chunk: int = 256,
                rows: np.ndarray | Tensor | None = None) -> np.ndarray | Tensor:
        """Vertices of every finger of every frame.

        strain: [B, F, S] - (numpy or torch). held: servo mode, 1.0 holding / 0.0 released, a scalar or [B]
        per frame (or [B, F] per finger); required by models with mode input (MissingModeError without it),
        ignored by the others. Returns [B, F, N, 3] m (numpy float32 for numpy input, else a float32 tensor on
        the model's device); point-cloud models return [B, F, P, 3] m without correspondence.
        chunk: frames*fingers evaluated at once (bounds memory). rows: [M] indices of the output points wanted
        (None: all): returns [B, F, M, 3] m, computed at those points only where the model can (a calibration
        scores a few hundred of a finger's thousands of vertices).

        Runs the inference path (`fast_frame`: strain-independent parts such as a basis decoded once and cached),
        equal to the differentiable `forward` to float32 round-off: calibration predicts thousands of frames
        per CMA-ES generation, and re-evaluating the strain-independent decoder for every chunk was most of it.
        """
        is_np = not isinstance(strain, Tensor)
        x = self._as_input(strain, 3, "[B, F, S]")
        b, f, s = x.shape
        flat = x.reshape(b * f, s)
        h = self._held_input(held, (b, f), "[B]")
        hflat = None if h is None else h.reshape(b * f)
        r = None
        if rows is not None:
            r = torch.as_tensor(np.asarray(rows) if not isinstance(rows, Tensor) else rows).long().reshape(-1)
            if len(r) and not 0 <= int(r.min()) <= int(r.max()) < self.n_outputs:
                raise ValueError(f"rows must index the model's {self.n_outputs} output points, got "
                                 f"{int(r.min())}..{int(r.max())}")
        outs = []
        with torch.inference_mode():
            for i in range(0, b * f, chunk):
                hi = None if hflat is None else hflat[i : i + chunk]
                outs.append(self.fast_frame(flat[i : i + chunk], hi) if r is None else
                            self.fast_rows(flat[i : i + chunk], hi, r))
        n_out = self.n_outputs if r is None else len(r)
        y = torch.cat(outs, 0).reshape(b, f, -1, 3) if outs else x.new_zeros((b, f, n_out, 3))
        return y.cpu().numpy() if is_np else y

    def predict_frame(self, strain: np.ndarray | Tensor, held: Any = None) -> np.ndarray | Tensor:
        """Single-frame fast path for the control loop: strain [F, S] - -> vertices [F, N, 3] m.

        held: servo mode of the frame, 1.0 holding / 0.0 released (scalar, or [F] per finger); required by
        models with mode input, ignored by the others. Numerically equal to predict(strain[None], held)[0]
        (float32 round-off); precomputed, strain-independent parts are cached and rebuilt automatically when
        parameters change.
        """
        is_np = not isinstance(strain, Tensor)
        x = self._as_input(strain, 2, "[F, S]")
        h = self._held_input(held, (x.shape[0],), "[F]", scalar_as_float=True)
        if self.fast_is_graph_free:
            y = self.fast_frame(x, h)  # only cached (no-grad) tensors: no autograd context needed (saves ~4 us)
        else:
            with torch.inference_mode():
                y = self.fast_frame(x, h)
        return y.numpy() if is_np else y

    def _held_input(self, held: Any, shape: tuple[int, ...], spec: str,
                    scalar_as_float: bool = False) -> Tensor | float | None:
        """held (scalar, [shape[0]] or [*shape]) -> float32 tensor [*shape] on the model's device (a python
        float for a scalar when scalar_as_float: the fast path folds it into a cached bias), or None for a
        model without mode input. Values must lie in [0, 1] (1 holding, 0 released)."""
        if not self.mode_input:
            return None
        if held is None:
            raise MissingModeError(self._missing_mode_message())
        if isinstance(held, (bool, int, float, np.bool_, np.integer, np.floating)):  # the control loop's case
            v = float(held)
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"held must lie in [0, 1] (1.0 servos holding, 0.0 released), got {v}")
            if scalar_as_float:
                return v
            return torch.full(shape, v, dtype=torch.float32, device=self.strain_mean.device)
        h = held if isinstance(held, Tensor) else torch.as_tensor(np.asarray(held, np.float32))
        h = h.to(device=self.strain_mean.device, dtype=torch.float32)
        if h.ndim == 0:
            h = h.expand(shape)
        elif tuple(h.shape) == shape[:1]:
            h = h.reshape(shape[:1] + (1,) * (len(shape) - 1)).expand(shape)
        elif tuple(h.shape) != shape:
            raise ValueError(f"held must be a scalar or {spec} (1.0 servos holding, 0.0 released), got shape "
                             f"{tuple(h.shape)} for {len(shape)}-d input of leading size {shape[0]}")
        if not bool(((h >= 0.0) & (h <= 1.0)).all()):
            raise ValueError("held must lie in [0, 1]: 1.0 while the servos hold, 0.0 when they are released")
        return h

    def _as_input(self, strain: np.ndarray | Tensor, ndim: int, spec: str) -> Tensor:
        if isinstance(strain, np.ndarray) and strain.dtype == np.float32 and strain.flags.c_contiguous:
            x = torch.from_numpy(strain)  # zero-copy: the 100 Hz loop's common case
        else:
            x = torch.as_tensor(np.asarray(strain, np.float32) if not isinstance(strain, Tensor) else strain,
                                dtype=torch.float32)
        dev = self.strain_mean.device
        if dev.type != "cpu" or x.device.type != "cpu":
            x = x.to(dev)
        if x.ndim != ndim or x.shape[-1] != self.n_sensors:
            raise ValueError(f"strain must be {spec} with S={self.n_sensors}, got shape {tuple(x.shape)}")
        return x

    def _cache(self) -> dict[str, Any]:
        """Strain-independent tensors for fast_frame, rebuilt when any parameter/buffer changed in place.

        The key is every tensor's in-place version counter (an optimiser step or load_state_dict bumps it);
        the tensor list itself is refreshed when the cache is rebuilt or the module is moved.
        """
        watch = self._watch
        if self._fast is not None and watch is not None:
            key = tuple(t._version for t in watch)
            if key == self._fast_key:
                return self._fast
        self._watch = watch = [*self.parameters(), *self.buffers()]
        with torch.no_grad():  # plain (not inference) tensors: usable inside and outside inference mode
            self._fast = self.build_cache()
        self._fast_key = tuple(t._version for t in watch)
        return self._fast

    def clear_cache(self) -> None:
        """Drop the fast-path cache (needed only after replacing parameter objects by assignment)."""
        self._fast, self._watch = None, None

    def _apply(self, fn, *args, **kwargs):
        # .to()/.float()/... replace tensors: drop the cache and the watched-tensor list.
        self._fast, self._watch = None, None
        return super()._apply(fn, *args, **kwargs)

    def build_cache(self) -> dict[str, Any]:
        return {}

    # -- training hooks (gradient models) ---------------------------------------------------------------------
    def targets(self, s: SamplesLike) -> Tensor:
        """Dense per-sample training targets [R, Q, 3] (model-specific normalisation)."""
        raise NotImplementedError

    def target_subset(self, n: int, gen: torch.Generator) -> Tensor | None:
        """Indices [V] into the target's Q axis to use this step (None: all)."""
        q = self.n_vertices
        if n <= 0 or n >= q:
            return None
        return torch.randperm(q, generator=gen)[:n]

    def batch_loss(self, strain: Tensor, target: Tensor, index: Tensor | None, loss: str = "mse",
                   held: Tensor | None = None) -> Tensor:
        """Per-sample training losses [B]: strain [B, S], target [B, V, 3] (= targets()[batch][:, index]),
        held [B] servo mode (mode-input models).

        loss: "mse" (mean squared vertex error, the paper's) or "l2" (mean vertex distance, see vertex_loss).
        """
        raise NotImplementedError

    def fit(self, train: SamplesLike, sample_weight: np.ndarray | None = None) -> dict[str, Any]:
        """Closed-form models: fit on the training split (sample_weight [R] >= 0); returns a summary dict."""
        raise NotImplementedError

    # -- persistence --------------------------------------------------------------------------------------------
    def config_dict(self) -> dict[str, Any]:
        return config_to_dict(self.config)

    def save(self, path: str, training: dict[str, Any] | None = None) -> None:
        """Write the checkpoint directory `path` (shape.json + shape.safetensors); see checkpoint.py."""
        from kinesoft.shape.checkpoint import save_checkpoint

        save_checkpoint(self, path, training=training)

    @classmethod
    def pretrained(cls, name: str = "moe") -> ShapeModel:
        """The checkpoint shipped in the package at kinesoft/assets/shape/<name>/."""
        from kinesoft.shape.checkpoint import load_pretrained

        return load_pretrained(name)
