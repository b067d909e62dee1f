"""Controllers: the DNMPC reference policy, its tightening/certificate checks, the safety filter."""

from dnmpc_gym.controllers.dnmpc import DNMPC, DNMPCConfig
from dnmpc_gym.controllers.safety_filter import SafetyFilter, SafetyFilterConfig
from dnmpc_gym.controllers.tightening import (
    ConstantTube,
    EmptyTightenedSetError,
    LipschitzTube,
    NoTightening,
    certificate,
    make_tightening,
)

__all__ = [
    "DNMPC",
    "DNMPCConfig",
    "ConstantTube",
    "EmptyTightenedSetError",
    "LipschitzTube",
    "NoTightening",
    "SafetyFilter",
    "SafetyFilterConfig",
    "certificate",
    "make_tightening",
]
