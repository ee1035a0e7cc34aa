"""kinesoft.policy: imitation policies for the soft hand (KineSoft paper, "Imitation Policy").

    from kinesoft.policy import Policy, TrainPolicyConfig, run_train_policy, rollout

    res = run_train_policy(TrainPolicyConfig(data=Path("data/T.zarr"), policy="kinesoft", out=Path("runs/policy/T")))
    policy = Policy.load("runs/policy/T", design_hash=estimator.design_hash, n_vertices=estimator.n_vertices)
    log = rollout(policy, hand, shape_controller, arm=arm, camera=camera, clock=clock, frames=100)

- the KineSoft shape policy: estimated finger vertices (in a PCA basis of the demonstrations), the wrist camera's
  cloud (DP3 encoder) and the wrist pose in; a chunk of 16 shape changes and wrist motions out, tracked by the
  100 Hz ShapeController;
- the strain policy (the paper's baseline): the same with raw strains in and strain targets out, tracked by the
  StrainTrackingController.

Never imports the simulator or the world: policies see arrays and the `kinesoft.devices` protocols.
"""

from kinesoft.policy.basis import ShapeBasis
from kinesoft.policy.checkpoint import (
    PolicyCheckpointError,
    PolicyMismatchError,
    check_hand,
    load_policy,
    pretrained_policy_dir,
    read_policy_meta,
    save_policy,
)
from kinesoft.policy.dataset import DemoDataError
from kinesoft.policy.geometry import (
    apply_motion,
    crop_to_box,
    farthest_point_sample,
    prepare_cloud,
    relative_motion,
    wrist_features,
)
from kinesoft.policy.model import EMA, DiffusionPolicy, Policy, PolicyConfig, PolicySpec
from kinesoft.policy.normalise import MinMaxNormaliser
from kinesoft.policy.runner import Observation, PolicyRunner, RolloutLog, RunnerConfig, rollout
from kinesoft.policy.train import TrainPolicyConfig, TrainPolicyResult, run_train_policy

__all__ = [
    "EMA",
    "DemoDataError",
    "DiffusionPolicy",
    "MinMaxNormaliser",
    "Observation",
    "Policy",
    "PolicyCheckpointError",
    "PolicyConfig",
    "PolicyMismatchError",
    "PolicyRunner",
    "PolicySpec",
    "RolloutLog",
    "RunnerConfig",
    "ShapeBasis",
    "TrainPolicyConfig",
    "TrainPolicyResult",
    "apply_motion",
    "check_hand",
    "crop_to_box",
    "farthest_point_sample",
    "load_policy", "pretrained_policy_dir",
    "prepare_cloud",
    "read_policy_meta",
    "relative_motion",
    "rollout",
    "run_train_policy",
    "save_policy",
    "wrist_features",
]
