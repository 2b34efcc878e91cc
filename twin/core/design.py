"""Uniform designs U_n(n^k) by the good-lattice-point method (docs/model.md "Experiments").

Level u_ij = (i · h_j) mod n, with 0 read as n, for runs i = 1..n and a generator h = (1, h_2, …, h_k)
of distinct integers coprime to n. Among all such generators the one with the smallest centred L2
discrepancy (scipy.stats.qmc.discrepancy, method "CD") of the points (2u − 1)/(2n) is chosen.
"""
from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np

#: Above this many candidate generators the search samples them instead (seeded).
MAX_GENERATORS = 20000


@dataclass(frozen=True)
class UniformDesign:
    """A uniform design: ``levels`` (n × k integers in 1..n), its generator and centred L2 discrepancy."""

    runs: int
    factors: int
    generator: tuple
    levels: np.ndarray
    cd2: float

    @property
    def unit_points(self) -> np.ndarray:
        """Points in [0, 1]^k at the centres of the level cells: (2u − 1) / (2n)."""
        return (2.0 * self.levels - 1.0) / (2.0 * self.runs)

    def scaled(self, low, high) -> np.ndarray:
        """Points mapped linearly from the unit cube to [low, high] per factor."""
        low = np.asarray(low, dtype=float)
        high = np.asarray(high, dtype=float)
        return low + (high - low) * self.unit_points


def glp_levels(runs: int, generator) -> np.ndarray:
    """Level table of the lattice with this generator (n × k, values 1..n)."""
    i = np.arange(1, runs + 1)[:, None]
    u = (i * np.asarray(generator)[None, :]) % runs
    u[u == 0] = runs
    return u


def search_work(runs: int, factors: int) -> int:
    """Work of the generator search ~ candidates × runs² × factors (one CD2 per candidate is O(n² k))."""
    n_coprime = sum(1 for h in range(2, runs) if math.gcd(h, runs) == 1)
    if factors - 1 > n_coprime:
        return 0
    return min(math.comb(n_coprime, factors - 1), MAX_GENERATORS) * runs * runs * factors


def uniform_design(runs: int, factors: int = 2, seed: int = 0) -> UniformDesign:
    """U_runs(runs^factors) by good lattice points with minimum centred L2 discrepancy."""
    if runs < 2:
        raise ValueError(f"runs must be >= 2, got {runs}")
    if factors < 1:
        raise ValueError(f"factors must be >= 1, got {factors}")
    coprime = [h for h in range(2, runs) if math.gcd(h, runs) == 1]
    if factors - 1 > len(coprime):
        raise ValueError(
            f"U_{runs}({runs}^{factors}) needs {factors - 1} generators coprime to {runs} besides 1; "
            f"only {len(coprime)} exist"
        )
    n_comb = math.comb(len(coprime), factors - 1)
    if n_comb <= MAX_GENERATORS:
        candidates = itertools.combinations(coprime, factors - 1)
    else:
        rng = np.random.default_rng(seed)
        candidates = (tuple(sorted(rng.choice(coprime, factors - 1, replace=False))) for _ in range(MAX_GENERATORS))
    from scipy.stats import qmc   # here, not at import: scipy.stats takes ~1.7 s to import

    best = None
    for rest in candidates:
        gen = (1, *rest)
        levels = glp_levels(runs, gen)
        cd = float(qmc.discrepancy((2.0 * levels - 1.0) / (2.0 * runs), method="CD"))
        if best is None or cd < best[0] - 1e-15:
            best = (cd, gen, levels)
    cd, gen, levels = best
    return UniformDesign(runs, factors, tuple(int(g) for g in gen), levels, cd)
