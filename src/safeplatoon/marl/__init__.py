"""MAPPO with the differentiable CBF safety layer in the loop (benchmarks M2-M5).

- :mod:`.config`: :class:`MAPPOConfig` (config section ``mappo``); the methods M2-M5 are in
  :mod:`safeplatoon.methods`;
- :mod:`.mappo`: the algorithm (:class:`MAPPOTrainer`, :func:`train`), one file top to bottom;
- :mod:`.networks`, :mod:`.normalizers`, :mod:`.buffer`: actor/critic, running normalisers,
  rollout storage and GAE;
- :mod:`.safety_head`: the method's CBF layer and predictor between actor mean and distribution;
- :mod:`.checkpoint`, :mod:`.policy`: checkpoints and the evaluation controller;
- :mod:`.logs`: ``log.csv`` and the training-curve figure (paper Fig. 7).

The ``safeplatoon train`` command is :mod:`safeplatoon.commands.train`.
"""

from .config import MAPPOConfig
from .mappo import MAPPOTrainer, train
from .policy import PolicyController, load_policy, shipped_log_path, shipped_policy_path

__all__ = [
    "MAPPOConfig",
    "MAPPOTrainer",
    "PolicyController",
    "load_policy",
    "shipped_log_path",
    "shipped_policy_path",
    "train",
]
