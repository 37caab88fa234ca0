"""FoAM and its baselines: five presets of one PolicyConfig, one network, one wrapper.

The config (and aggregation) import without torch; the torch-backed names load on first use,
so ``import foam.policy`` stays light.
"""

from __future__ import annotations

import importlib

from foam.policy.config import POLICIES, PRESETS, PolicyConfig, PolicyFeatures

_LAZY = {
    "FoamPolicy": "foam.policy.policy",
    "NormalizationStats": "foam.policy.policy",
    "CheckpointMismatchError": "foam.policy.policy",
    "policy_info": "foam.policy.policy",
    "PolicyCore": "foam.policy.core",
    "TemporalAggregator": "foam.policy.aggregation",
}

__all__ = ["POLICIES", "PRESETS", "PolicyConfig", "PolicyFeatures", *_LAZY]


def __getattr__(name: str):
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'foam.policy' has no attribute {name!r}")
