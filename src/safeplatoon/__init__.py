"""safeplatoon: safe multi-agent RL control of mixed-autonomy vehicle platoons.

Implements "Enforcing Cooperative Safety for Reinforcement Learning-based Mixed-Autonomy
Platoon Control" (Zhou, Yan, Liang, Yang) as specified in SPEC.md.
"""

import os as _os

# numba's default OpenMP threading layer shares libgomp with PyTorch: launching it sets PyTorch's
# intra-op thread count to the core count, and on a busy 2-core machine small torch ops then ran
# ~1000x slower (measured: torch.cos on 625x8 went from 6 us to 7 ms). The QP kernels do not use
# numba's parallel layer (they run on their own thread pool), so the workqueue layer is enough.
# An explicit NUMBA_THREADING_LAYER from the user wins.
_os.environ.setdefault("NUMBA_THREADING_LAYER", "workqueue")

__version__ = "0.1.0"
