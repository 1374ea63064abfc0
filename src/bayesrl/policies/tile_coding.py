"""CMAC tile coding (Albus 1975; Sutton & Barto 1998, sec. 8.3.2), vectorised over a batch.

A tile coder covers a box [low, high] ⊂ R^k with ``n_tilings`` overlapping grids. Each grid
(a *tiling*) has the same tile width w_j = (high_j − low_j) / n_tiles_j in every dimension
and is displaced from the others by a fraction of a tile, so an observation activates
exactly one tile in each tiling and nearby observations share most of their tiles. A linear
function over the binary tile features then generalises locally with resolution w / n_tilings.

Offsets (our choice, documented on :class:`TileCoder`): tiling i is displaced by
``(i · d_j / n_tilings) mod 1`` tile widths along dimension j, with d_j = 2j + 1 for the
default ``"asymmetric"`` offsets (Miller & Glanz 1996, recommended in Sutton & Barto 2018,
sec. 9.5.4) or d_j = 1 for ``"uniform"`` offsets (the diagonal displacement of Sutton & Barto
1998). Asymmetric displacements avoid tilings whose tiles all lie along the main diagonal.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from bayesrl.utils import FloatArray, check_choice, check_positive_int

OFFSET_MODES = ("asymmetric", "uniform")

# splitmix64's finaliser (Steele, Lea & Flood 2014): a bijective mix of 64-bit keys whose
# residues modulo any memory size are close to uniform, unlike the raw grid coordinates.
_MIX_1 = np.uint64(0xBF58476D1CE4E5B9)
_MIX_2 = np.uint64(0x94D049BB133111EB)


def _mix64(key: NDArray[np.uint64]) -> NDArray[np.uint64]:
    key = (key ^ (key >> np.uint64(30))) * _MIX_1
    key = (key ^ (key >> np.uint64(27))) * _MIX_2
    return key ^ (key >> np.uint64(31))


class TileCoder:
    """Map observations to the indices of their active tiles, one per tiling.

    Tiling i has ``n_tiles_j + 1`` tiles along dimension j: its grid is shifted by an offset
    o_ij ∈ [0, 1) tile widths, so one extra tile is needed to cover the whole box. The tile
    of observation x in tiling i has grid coordinates

        c_ij = ⌊(clip(x_j, low_j, high_j) − low_j) / w_j + o_ij⌋ ∈ {0, …, n_tiles_j},

    and index ``i · T + ravel(c_i)`` with T = Π_j (n_tiles_j + 1) tiles per tiling (C order),
    so the tilings occupy disjoint index ranges and :attr:`n_features` = n_tilings · T.
    Observations outside the box are clipped to it: they share the tiles of its boundary.

    With ``memory_size`` set, the index of (i, c_i) is instead hashed into
    {0, …, memory_size − 1} (Albus's CMAC hashing), for spaces whose full grid would not fit
    in memory (the planar arm's 8 observations). Distinct tiles may then collide, also two
    tiles of one observation; each observation still yields one index per tiling.

    Args:
        low: ``k`` lower bounds of the coded box.
        high: ``k`` upper bounds, each above its lower bound.
        n_tilings: number of tilings.
        n_tiles: tiles per dimension across the box, one integer for all dimensions or ``k``.
        offsets: ``"asymmetric"`` (displacement 2j + 1 along dimension j) or ``"uniform"``
            (displacement 1 along every dimension), see the module docstring.
        memory_size: hash the tiles into this many indices; ``None`` keeps the full grid.

    >>> coder = TileCoder(low=[0.0], high=[1.0], n_tilings=2, n_tiles=2, offsets="uniform")
    >>> coder(np.array([[0.3], [0.8]])).tolist()
    [[0, 4], [1, 5]]
    >>> coder.n_features
    6
    """

    def __init__(
        self,
        low: ArrayLike,
        high: ArrayLike,
        n_tilings: int,
        n_tiles: int | Sequence[int],
        offsets: str = "asymmetric",
        memory_size: int | None = None,
    ) -> None:
        self.low = np.array(low, dtype=np.float64).reshape(-1)
        self.high = np.array(high, dtype=np.float64).reshape(-1)
        k = self.low.size
        if k == 0 or self.high.shape != self.low.shape:
            raise ValueError(
                f"low and high must be non-empty and of equal length, got {self.low.size} "
                f"and {self.high.size} bounds"
            )
        if not (np.all(np.isfinite(self.low)) and np.all(np.isfinite(self.high))):
            raise ValueError(f"low and high must be finite, got {self.low} and {self.high}")
        if np.any(self.low >= self.high):
            raise ValueError(f"low must lie below high, got low={self.low}, high={self.high}")
        self.n_tilings = check_positive_int("n_tilings", n_tilings)
        tiles = [n_tiles] * k if isinstance(n_tiles, int | np.integer) else list(n_tiles)
        if len(tiles) != k:
            raise ValueError(f"n_tiles must be one integer or {k} integers, got {n_tiles!r}")
        self.n_tiles = np.array([check_positive_int("n_tiles", n) for n in tiles])
        self.offsets = check_choice("offsets", offsets, OFFSET_MODES)
        if memory_size is not None:
            memory_size = check_positive_int("memory_size", memory_size)
        self.memory_size = memory_size

        self.width = (self.high - self.low) / self.n_tiles
        displacement = 2 * np.arange(k) + 1 if offsets == "asymmetric" else np.ones(k, int)
        # The offsets are exact multiples of 1 / n_tilings; computing them in integers keeps
        # the hand-checkable tile boundaries free of rounding error.
        numerators = np.outer(np.arange(self.n_tilings), displacement) % self.n_tilings
        self.tiling_offsets: FloatArray = numerators / self.n_tilings
        self.tiles_per_tiling = int(np.prod(self.n_tiles + 1, dtype=object))
        dense = self.n_tilings * self.tiles_per_tiling
        if memory_size is None and dense > np.iinfo(np.int64).max:
            raise ValueError(f"the full grid has {dense} tiles; set memory_size to hash them")

    @property
    def n_features(self) -> int:
        """Number of distinct tile indices (the length of a weight vector over the tiles)."""
        if self.memory_size is not None:
            return self.memory_size
        return self.n_tilings * self.tiles_per_tiling

    @property
    def dim(self) -> int:
        """k, the number of observation components coded."""
        return int(self.low.size)

    def coordinates(self, obs: ArrayLike) -> NDArray[np.int64]:
        """Grid coordinates c_ij of the active tiles: ``... x k`` → ``... x n_tilings x k``."""
        x = np.asarray(obs, dtype=np.float64)
        if x.ndim == 0 or x.shape[-1] != self.dim:
            raise ValueError(f"obs must have last dimension {self.dim}, got shape {x.shape}")
        scaled = (np.clip(x, self.low, self.high) - self.low) / self.width
        coords = np.floor(scaled[..., None, :] + self.tiling_offsets).astype(np.int64)
        # Rounding in the division can put x = high a hair past the last tile boundary.
        return np.minimum(coords, self.n_tiles)

    def __call__(self, obs: ArrayLike) -> NDArray[np.int64]:
        """Active tile indices: ``... x k`` observations → ``... x n_tilings`` integers."""
        coords = self.coordinates(obs)
        tiling = np.arange(self.n_tilings)
        if self.memory_size is None:
            key: NDArray[Any] = np.broadcast_to(tiling, coords.shape[:-1]).astype(np.int64)
        else:
            # Horner's scheme in wrapping 64-bit arithmetic: exact while the grid fits in
            # 2^64 keys, and still a deterministic key for the hash beyond that.
            key = np.broadcast_to(tiling, coords.shape[:-1]).astype(np.uint64)
            coords = coords.astype(np.uint64)
        for j, n in enumerate(self.n_tiles):
            key = key * int(n + 1) + coords[..., j]
        if self.memory_size is None:
            return key
        return (_mix64(key) % np.uint64(self.memory_size)).astype(np.int64)
