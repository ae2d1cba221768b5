"""State-wise safe reinforcement learning from pixels on Stable-Baselines3.

Importing the package registers the PyBullet pixel safety tasks (``SafetyBullet/*-v0``).
"""

import envs_bullet  # noqa: F401  (registers the SafetyBullet tasks with gymnasium)
from sb3_latent_barrier.agent import LatentBarrierAgent
from sb3_latent_barrier.baselines import CPO, PPOLagrangian, TRPOLagrangian
from sb3_latent_barrier.buffers import SequenceReplayBuffer, SequenceSamples
from sb3_latent_barrier.policies import CnnPolicy, LatentBarrierPolicy, MlpPolicy, MultiInputPolicy
from sb3_latent_barrier.safety import CostMonitor, CostTracker, SafetyEvalCallback, evaluate_safe_policy
from sb3_latent_barrier.version import __version__

__all__ = [
    "CPO",
    "CnnPolicy",
    "CostMonitor",
    "CostTracker",
    "LatentBarrierAgent",
    "LatentBarrierPolicy",
    "MlpPolicy",
    "MultiInputPolicy",
    "PPOLagrangian",
    "SafetyEvalCallback",
    "SequenceReplayBuffer",
    "SequenceSamples",
    "TRPOLagrangian",
    "__version__",
    "evaluate_safe_policy",
]
