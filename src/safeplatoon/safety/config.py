"""The ``safety`` config section (SPEC.md section 6): :class:`~safeplatoon.config.SafetyConfig`,
defined with every other section in :mod:`safeplatoon.config` and re-exported here for the
safety package's modules."""

from ..config import SAFETY_MODES, SafetyConfig, SafetyMode

__all__ = ["SAFETY_MODES", "SafetyConfig", "SafetyMode"]
