from __future__ import annotations

import torch

# one intra-op thread, as the CLI uses (safeplatoon.cli._set_threads): the tensors are small and
# more threads only compete with the QP solver's pool on a 2-core machine
torch.set_num_threads(1)
