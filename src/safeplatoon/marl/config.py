"""The ``mappo`` config section: :class:`~safeplatoon.config.MAPPOConfig`, defined with every other
section in :mod:`safeplatoon.config` (its comments explain the budget and episode counting) and
re-exported here for the MARL package's modules. The methods are in :mod:`safeplatoon.methods`."""

from ..config import MAPPOConfig

__all__ = ["MAPPOConfig"]
