"""Controllers: the DNMPC reference policy, its tightening/certificate checks, the safety filter."""

from dnmpc_gym.controllers.dnmpc import DNMPC, DNMPCConfig
from dnmpc_gym.controllers.safety_filter import SafetyFilter, SafetyFilterConfig
from dnmpc_gym.controllers.tightening import (
    ConstantTube,
    DynamicsTube,
    EmptyTightenedSetError,
    LipschitzTube,
    NoTightening,
    TubeValidityWarning,
    certificate,
    make_tightening,
    tube_validity,
)

__all__ = [
    "DNMPC",
    "DNMPCConfig",
    "ConstantTube",
    "DynamicsTube",
    "EmptyTightenedSetError",
    "LipschitzTube",
    "NoTightening",
    "SafetyFilter",
    "SafetyFilterConfig",
    "TubeValidityWarning",
    "certificate",
    "make_tightening",
    "tube_validity",
]
