"""safeplatoon: safe multi-agent RL control of mixed-autonomy vehicle platoons.

Implements "Enforcing Cooperative Safety for Reinforcement Learning-based Mixed-Autonomy
Platoon Control" (Zhou, Yan, Liang, Yang) as specified in SPEC.md.

Side effect of importing the package (see :mod:`safeplatoon.runtime.threads`): torch is set to one
intra-op thread (``SAFEPLATOON_TORCH_THREADS`` overrides), and ``NUMBA_THREADING_LAYER`` /
``OMP_WAIT_POLICY`` get defaults (``workqueue`` / ``PASSIVE``) unless already set.
"""

from .runtime import threads as _threads

# before torch loads (apply() imports it), so that OpenMP still reads OMP_WAIT_POLICY
_threads.set_environment_defaults()
_threads.apply()

__version__ = "0.1.0"
