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
# OpenMP worker threads that spin after each op steal the cores the QP kernels need (measured 3x
# slower QP at B = 10,000); passive waiting costs nothing here. Only effective when safeplatoon is
# imported before torch (as the CLI does); a user's own setting wins.
_os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

__version__ = "0.1.0"
