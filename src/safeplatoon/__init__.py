"""safeplatoon: safe multi-agent RL control of mixed-autonomy vehicle platoons.

Implements "Enforcing Cooperative Safety for Reinforcement Learning-based Mixed-Autonomy
Platoon Control" (Zhou, Yan, Liang, Yang) as specified in SPEC.md.
"""

__version__ = "0.1.0"
