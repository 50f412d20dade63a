"""Bootstrap parts for ensembles (thesis 3.5), pure and seeded.

The data is split into K parts of equal size (±1 row, rows assigned by a seeded permutation).
Each member then walks over the parts in a fresh random order, again and again, taking each
part it meets with probability 0.5 (a part may be taken more than once: sampling with
replacement), until its parts hold 80% of the rows, to within half a part (the draw nearest to
80%). With K = 10 every member thus gets exactly 8 part draws, so members train on the same
amount of data (the thesis's fairness condition) but on different mixes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Bootstrap:
    """Part of every row and the parts each member draws."""

    parts: int
    """K, the number of parts."""
    row_parts: np.ndarray
    """(N,) int16: the part of each row."""
    members: tuple[tuple[int, ...], ...]
    """Each member's part draws, sorted (a repeated id: that part twice)."""
    fraction: float
    probability: float
    seed: int

    def as_dict(self) -> dict:
        """The ``bootstrap`` object of dataset.json."""
        return {
            "parts": self.parts,
            "members": [list(m) for m in self.members],
            "fraction": self.fraction,
            "probability": self.probability,
            "seed": self.seed,
        }


def assign_parts(n: int, parts: int, rng: np.random.Generator) -> np.ndarray:
    """(n,) part ids, each part holding n // parts or n // parts + 1 rows, seeded."""
    if parts < 1:
        raise ValueError(f"bootstrap parts must be >= 1, got {parts}")
    out = np.empty(n, dtype=np.int16)
    out[rng.permutation(n)] = np.arange(n, dtype=np.int64) % parts
    return out


def draw_member(
    sizes: np.ndarray, fraction: float, probability: float, rng: np.random.Generator
) -> tuple[int, ...]:
    """One member's part draws: passes over the parts in random order, each taken with
    ``probability``, until the drawn rows reach ``fraction`` of all rows, to within half a
    part of average size (so equal parts give round(fraction * K) draws)."""
    total = int(sizes.sum())
    if total <= 0:
        return ()
    target = max(fraction * total - 0.5 * total / len(sizes), 1e-9)
    drawn: list[int] = []
    have = 0
    while have < target:
        for part in rng.permutation(len(sizes)):
            if rng.random() < probability:
                drawn.append(int(part))
                have += int(sizes[part])
                if have >= target:
                    break
    return tuple(sorted(drawn))


def make_bootstrap(
    n: int,
    parts: int,
    members: int,
    seed: int,
    fraction: float = 0.8,
    probability: float = 0.5,
) -> Bootstrap:
    """Parts of ``n`` rows and ``members`` members' draws; the same seed gives the same."""
    if members < 0:
        raise ValueError(f"bootstrap members must be >= 0, got {members}")
    if not 0 < fraction <= 1:
        raise ValueError(f"bootstrap fraction must be in (0, 1], got {fraction}")
    if not 0 < probability <= 1:
        raise ValueError(f"bootstrap probability must be in (0, 1], got {probability}")
    rng = np.random.default_rng(np.random.SeedSequence([seed, 35]))  # 3.5
    row_parts = assign_parts(n, parts, rng)
    sizes = np.bincount(row_parts, minlength=parts)
    drawn = tuple(draw_member(sizes, fraction, probability, rng) for _ in range(members))
    return Bootstrap(parts, row_parts, drawn, float(fraction), float(probability), int(seed))
