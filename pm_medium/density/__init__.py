"""Eq. 4 density over a particle map, and the pieces that make its lookups cheap.

- ``bound_grid``: ``BoundGrid``, per-cell upper bounds of eq. 4 (local majorants), search radii
  and start nodes.
- ``candidates``: ``CandidateTable``, the certified per-cell neighbour tables for lookups inside
  kernels.
- ``particle_density``: ``ParticleDensity``, eq. 4 from the two, with exact and thinned lookups.
"""

from __future__ import annotations

from .bound_grid import EPS, BoundGrid, default_resolution
from .candidates import CANDIDATES, MAX_CANDIDATES, CandidateTable, default_candidates
from .particle_density import SEARCH_MODES, ParticleDensity, hash01

__all__ = [
    "EPS",
    "BoundGrid",
    "default_resolution",
    "CANDIDATES",
    "MAX_CANDIDATES",
    "CandidateTable",
    "default_candidates",
    "SEARCH_MODES",
    "ParticleDensity",
    "hash01",
]
