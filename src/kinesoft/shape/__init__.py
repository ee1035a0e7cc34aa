"""kinesoft.shape: strain -> finger mesh shape estimation (KineSoft model, baselines, metrics, training).

Shapes and units: strain [B, F, S] - (F fingers, S sensors per finger), vertices [B, F, N, 3] m in each
finger's frame (y along the finger, base at y = 0). One model per finger design, shared by its fingers.

    est = ShapeEstimator.pretrained("moe")           # or load_estimator("runs/shape/kinesoft")
    v = est.predict(strain, held=1.0)                 # [B, F, S] -> [B, F, N, 3] m
    v = est.predict_frame(strain[0], held=1.0)        # [F, S] -> [F, N, 3] m, control-loop fast path

held: servo mode, 1.0 while the servos hold, 0.0 when released (kinesthetic); required by models with mode
input (config.mode_input, the default for new configs), ignored by the others (older checkpoints).
"""

from kinesoft.shape.base import MODEL_KINDS, MissingModeError, Normaliser, ShapeModel
from kinesoft.shape.baselines import (
    CCConfig,
    ConstantCurvature,
    CubicProbe,
    DeepSoRo,
    DeepSoRoConfig,
    LinearConfig,
    LinearShape,
    MLPConfig,
    MLPShape,
    ProbeConfig,
)
from kinesoft.shape.checkpoint import (
    CheckpointError,
    DesignMismatchError,
    PretrainedNotFoundError,
    check_design,
    load_estimator,
    load_pretrained,
    pretrained_name,
    save_checkpoint,
)
from kinesoft.shape.evaluate import BenchShapeConfig, EvalShapeConfig, evaluate_model, run_bench_shape, run_eval_shape
from kinesoft.shape.kinesoft_model import KineSoftConfig, ShapeEstimator
from kinesoft.shape.samples import ShapeSamples, as_samples, servos_held, split_by_trajectory
from kinesoft.shape.train import TrainResult, TrainShapeConfig, run_train_shape, train_model

__all__ = [
    "MODEL_KINDS",
    "MissingModeError",
    "BenchShapeConfig",
    "EvalShapeConfig",
    "TrainResult",
    "TrainShapeConfig",
    "evaluate_model",
    "run_bench_shape",
    "run_eval_shape",
    "run_train_shape",
    "train_model",
    "CCConfig",
    "CheckpointError",
    "ConstantCurvature",
    "CubicProbe",
    "DeepSoRo",
    "DeepSoRoConfig",
    "DesignMismatchError",
    "KineSoftConfig",
    "LinearConfig",
    "LinearShape",
    "MLPConfig",
    "MLPShape",
    "Normaliser",
    "PretrainedNotFoundError",
    "ProbeConfig",
    "ShapeEstimator",
    "ShapeModel",
    "ShapeSamples",
    "as_samples",
    "check_design",
    "load_estimator",
    "load_pretrained",
    "pretrained_name",
    "save_checkpoint",
    "servos_held",
    "split_by_trajectory",
]
