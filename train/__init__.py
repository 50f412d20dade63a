"""rgdagger.train: the novice (Fig. 3.3 network and ensembles), its training and checkpoints.

``from rgdagger.train import load_novice`` works without importing torch up front: the
names below resolve lazily.
"""

from __future__ import annotations

import importlib
from typing import Any

_LAZY = {
    "Novice": "rgdagger.train.novice",
    "NoviceOutput": "rgdagger.train.novice",
    "NoviceBatch": "rgdagger.train.novice",
    "load_novice": "rgdagger.train.novice",
    "load_novice_bytes": "rgdagger.train.novice",
    "init_novice": "rgdagger.train.novice",
}

__all__ = sorted(_LAZY)


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'rgdagger.train' has no attribute {name!r}")
