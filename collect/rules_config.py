"""Config section of the decision rules (Table 3.1 defaults, plus the rules beyond the thesis)."""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class RulesConfig:
    """Hyperparameters of every decision rule; a rule reads only its own."""

    beta0: float = 0.75
    """Vanilla DAgger: β0, the expert's share at iteration 0."""
    lam: float = 0.91
    """Vanilla DAgger: decay, β_i = λ^i β0 (0.91 reproduces the thesis's t_full of 1387 s)."""
    tau: float = 0.8
    """Ensemble/Safe DAgger: discrepancy threshold on ‖mean − a_exp‖²."""
    chi: float = 0.02
    """Ensemble DAgger: doubt threshold on the ensemble variance."""
    hg_offset_m: float = 0.9
    """HG-DAgger: the expert takes over when |lateral offset| exceeds this."""
    hg_heading_deg: float = 25.0
    """HG-DAgger: ... or when |heading error| exceeds this."""
    hg_release: float = 0.5
    """HG-DAgger: hands back when both are below this fraction of their thresholds."""
    safe_threshold: float = 0.5
    """SafeDAgger: expert drives when the classifier's P(unsafe) exceeds this."""
    doubt_scale: float = 0.02
    """RG-doubt: variance at which the RG probability is left unscaled (familiar below)."""
    doubt_floor: float = 0.0
    """RG-doubt: smallest familiarity factor; the share of the RG probability kept even in the
    most familiar states (0: a state the novice is sure of never hands control over)."""

    def __post_init__(self) -> None:
        for name in ("beta0", "lam", "hg_release", "safe_threshold", "doubt_floor"):
            v = getattr(self, name)
            if not (math.isfinite(v) and 0.0 <= v <= 1.0):
                raise ValueError(f"rules.{name} must be in [0, 1], got {v!r}")
        for name in ("tau", "chi", "hg_offset_m", "hg_heading_deg", "doubt_scale"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"rules.{name} must be positive, got {v!r}")
