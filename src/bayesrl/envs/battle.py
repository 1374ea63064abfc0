"""A Wargus-like tactical battle (thesis ch. 4, sec. 4.1 and 4.5): ``bayesrl/TacticalBattle-v0``.

## Description

A group of friendly units (archers, a ballista, knights) under central control (an MMDP,
sec. 4.1) must destroy an enemy base: guard towers defended by enemy knights and ballistae run
by a fixed script. Our own batched numpy simulator of the thesis's Wargus battles: continuous
2-D positions in tiles on an open ``width x height`` map (no terrain, no collisions), time in
game cycles, a decision epoch every ``cycles_per_epoch`` cycles (default 50).

Unit statistics are Wargus's (:data:`STATS`):

| unit     | HP  | armour | basic | piercing | range | speed (tiles/100 cycles) | attack cycle |
|----------|-----|--------|-------|----------|-------|--------------------------|--------------|
| archer   | 40  | 0      | 3     | 6        | 4     | 6.2                      | 65           |
| ballista | 110 | 5      | 80    | 0        | 2–8   | 3.1                      | 200          |
| knight   | 90  | 4      | 8     | 4        | 1     | 8.3                      | 25           |
| tower    | 130 | 20     | 4     | 12       | 6     | 0 (does not move)        | 60           |

**Damage.** A hit of attacker i on defender j removes dmg − R HP, where
dmg = max(basic_i − armour_j, 1) + piercing_i and R is a uniform integer in
[0, (dmg + 2) // 2); a hit never removes less than 1 HP (the floor never binds, since
(dmg + 2) // 2 − 1 ≤ dmg − 1 for dmg ≥ 1). HP is clipped at 0; a unit is dead at 0 HP and
takes no further part. Example: an archer on a tower, dmg = max(3 − 20, 1) + 6 = 7, removes
7 − R with R ∈ {0, 1, 2, 3}.

**Ranges.** Distances are Euclidean, centre to centre, in tiles. A unit reaches its target
when the distance is at most range + :data:`REACH` (half a tile: units occupy a tile, and the
margin lets a pursuer keep hitting a fleeing target) and at least the minimum range (2 for the
ballista, 0 otherwise). A ballista whose target is closer than 2 tiles holds its ground and
cannot fire at it.

**Physics.** An epoch is simulated in ⌈K / ``substep_cycles``⌉ equal sub-steps (default 5
cycles, 10 per epoch). In each sub-step, with positions and HP as at its start:

1. the enemy script picks the enemy targets (below);
2. every living unit with a living target farther than its (nominal) range moves straight
   towards it by min(speed·dt / 100, distance − range), all units at once; towers never move;
3. cooldowns fall by dt; every living unit whose target is now within reach and whose cooldown
   is 0 fires one hit and its cooldown restarts at its attack cycle (with dt = 5 every attack
   cycle of the table is a whole number of sub-steps, so units fire exactly on cooldown);
4. all hits of the sub-step land simultaneously (a unit killed in it still fired).

Once a side is destroyed the episode freezes for the rest of the epoch.

**Friendly actions (central control).** Units are indexed friendly first (0..U−1), then
enemy (U..U+E−1). Every epoch each friendly unit u picks action 0 = no-op (stand still and do
not attack) or 1 + k = attack unit k (pursue it and hit it when in reach); k may be a friend
(friendly fire) but not u itself. Orders on dead targets, on itself and orders of dead units
are no-ops (:meth:`BattleCore.action_mask` says which actions are valid).

**Enemy script.** Re-evaluated every sub-step: a tower attacks the nearest living friendly
unit within its reach (6.5 tiles); an enemy mobile unit attacks the nearest living friendly
unit within ``sight_radius`` (default 12 tiles) of it, pursuing it like a friendly unit, and
otherwise holds its position. An enemy ballista whose nearest friend is closer than 2 tiles
therefore stays silent: the friendly knights' natural job. Enemy knights waiting in front of
the towers charge whatever comes close, so the archers must stop them before they reach the
ballista, and only the ballista (range 8 > tower reach 6.5) can siege the towers unharmed.

## Action Space

``MultiDiscrete([U + E + 1] * U)``.

## Observation Space

``Box(float64, (4·N,))`` with N = U + E, in four blocks of N: x and y (tiles, in
[0, width] and [0, height]), HP fraction, alive (0/1). The full state (:meth:`BattleCore.reset`)
adds cooldowns, targets and the episode key.

## Rewards

Per epoch: ``damage_weight`` × HP removed from enemy units + ``kill_bonus`` per enemy killed
+ ``win_bonus`` when the last enemy dies, minus the same weights for HP removed from and kills
of friendly units *by friendly units*. Damage taken from the enemy is not penalised (losing
units costs the damage they would have dealt). When friendly and enemy hits land on a friend in
the same sub-step, the HP loss and the kill are charged to friendly fire by its share of the
damage. :meth:`BattleCore.return_bounds` bounds the return of any episode.

## Starting State

The map's positions, each unit moved by a uniform jitter in ±``jitter`` tiles (default 0.5)
per coordinate, full HP, cooldowns 0, no targets.

## Episode End

Terminated when all friendly or all enemy units are dead (:meth:`BattleCore.won` tells which;
when the last units of both sides fall in the same sub-step the battle counts as won);
truncated after ``max_epochs`` epochs (default 100).

## Randomness

``reset`` draws one 53-bit key per episode from the passed generator; the start jitter, every
damage roll and the action draws of :func:`play` come from a counter-based stream of that key
(a SplitMix64 hash of key, stream, epoch/sub-step and unit). An episode is therefore a function
of its key (and of the actions), whichever batch it runs in: stepping a batch equals stepping
each row alone, and ``step`` draws nothing from its generator.

## Arguments

- ``map`` (int 1–5 or :class:`BattleMap`, default 1): :data:`MAPS` hold the team compositions
  of thesis Table 4.1 on positions of ours.
- ``cycles_per_epoch`` (int, default 50), ``substep_cycles`` (float, default 5).
- ``max_epochs`` (int, default 100; ``max_steps`` is accepted as its library-wide synonym).
- ``damage_weight`` (default 0.01 per HP), ``kill_bonus`` (default 1), ``win_bonus``
  (default 10): our values for the thesis's "small reward", "bonus" and "large reward".
- ``sight_radius`` (default 12 tiles), ``jitter`` (default 0.5 tiles).

## Policy interface

The log-linear pseudo-independent policy of eq. 4.1–4.2 acts on the 20 action features
g(s, a_u, A_{1..u−1}) of :meth:`BattleCore.action_features` (:data:`ACTION_FEATURE_NAMES`);
role assignment (sec. 4.3) reads the unit features f_u of :meth:`BattleCore.unit_features`.
:func:`play` records roll-outs of such policies (:class:`BattleTrajectories`),
:func:`expert_theta` gives the hand-set expert of each map and :func:`render_battle` draws a
state.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
from gymnasium import spaces
from numpy.typing import NDArray
from tqdm.auto import tqdm

from bayesrl.envs.core import BatchedCore, Controller, CoreEnv, StepResult, env_metadata
from bayesrl.utils import (
    FloatArray,
    IntArray,
    check_nonnegative,
    check_positive,
    check_positive_int,
)

BoolArray = NDArray[np.bool_]


@dataclass(frozen=True)
class UnitStats:
    """One unit type's Wargus statistics.

    Attributes:
        hp: hit points.
        armour: subtracted from an attacker's basic damage.
        basic: basic damage.
        piercing: piercing damage (ignores armour).
        min_range: the closest distance at which it can fire (tiles).
        max_range: attack range (tiles).
        speed: tiles per 100 game cycles.
        cooldown: game cycles between two attacks.
    """

    hp: float
    armour: float
    basic: float
    piercing: float
    min_range: float
    max_range: float
    speed: float
    cooldown: float


#: Wargus's unit statistics (``DOMAINS.md``).
STATS: dict[str, UnitStats] = {
    "archer": UnitStats(40, 0, 3, 6, 0, 4, 6.2, 65),
    "ballista": UnitStats(110, 5, 80, 0, 2, 8, 3.1, 200),
    "knight": UnitStats(90, 4, 8, 4, 0, 1, 8.3, 25),
    "tower": UnitStats(130, 20, 4, 12, 0, 6, 0.0, 60),
}
#: The unit types, in the order of the type one-hot action features.
UNIT_TYPES: tuple[str, ...] = ("tower", "ballista", "knight", "archer")
#: Reach beyond the nominal range (tiles): a target is hit up to range + REACH away.
REACH = 0.5

#: Names of the unit features f_u of :meth:`BattleCore.unit_features` (raw units).
UNIT_FEATURE_NAMES: tuple[str, ...] = (
    "hp",
    "armour",
    "basic_damage",
    "piercing_damage",
    "max_range",
    "speed",
    "mean_enemy_distance",
    "nearest_enemy_distance",
    "mean_friend_distance",
)

#: Names of the 20 action features g(s, a_u, A_{1..u−1}); :meth:`BattleCore.action_features`
#: documents each.
ACTION_FEATURE_NAMES: tuple[str, ...] = (
    "noop",
    "enemy",
    "friend",
    "tower",
    "ballista",
    "knight",
    "archer",
    "outranges_me",
    "mobile",
    "n_prior",
    "in_range",
    "distance",
    "hp_fraction",
    "threat",
    "danger",
    "undefended",
    "one_hit_kill",
    "persist",
    "attacking_me",
    "damage",
)
N_ACTION_FEATURES = len(ACTION_FEATURE_NAMES)
_F = {name: i for i, name in enumerate(ACTION_FEATURE_NAMES)}


# ----------------------------------------------------------------------------- maps


@dataclass(frozen=True)
class BattleMap:
    """A battle: the map size and every unit's type and start position.

    Attributes:
        name: a label.
        width: map width in tiles (x runs over [0, width]).
        height: map height in tiles (y runs over [0, height]).
        friendly: ``(type, x, y)`` of each friendly unit, in index order.
        enemy: ``(type, x, y)`` of each enemy unit, in index order.
    """

    name: str
    width: float
    height: float
    friendly: tuple[tuple[str, float, float], ...]
    enemy: tuple[tuple[str, float, float], ...]

    def __post_init__(self) -> None:
        check_positive("width", self.width)
        check_positive("height", self.height)
        for side in ("friendly", "enemy"):
            units = getattr(self, side)
            if len(units) == 0:
                raise ValueError(f"map {self.name!r} needs at least one {side} unit")
            for kind, x, y in units:
                if kind not in STATS:
                    raise ValueError(
                        f"unknown unit type {kind!r} in map {self.name!r}; "
                        f"expected one of {sorted(STATS)}"
                    )
                if not (0 <= x <= self.width and 0 <= y <= self.height):
                    raise ValueError(
                        f"{side} {kind} at ({x}, {y}) lies outside the "
                        f"{self.width} x {self.height} map {self.name!r}"
                    )

    @property
    def composition(self) -> dict[str, dict[str, int]]:
        """Unit counts per side and type (thesis Table 4.1)."""
        return {
            side: {kind: sum(u[0] == kind for u in getattr(self, side)) for kind in STATS}
            for side in ("friendly", "enemy")
        }


def _column(kind: str, x: float, ys: Sequence[float]) -> tuple[tuple[str, float, float], ...]:
    return tuple((kind, x, float(y)) for y in ys)


#: The five maps of thesis Table 4.1 (friendly archers/ballista/knights vs enemy towers/
#: ballista/knights); positions are ours: the friendly group on the left, the enemy towers in a
#: column on the right, enemy knights and ballistae in front of them.
MAPS: dict[int, BattleMap] = {
    1: BattleMap(
        "map1",
        36,
        20,
        friendly=(*_column("archer", 5, (6, 8, 10, 12, 14)), ("ballista", 3, 10)),
        enemy=(("tower", 31, 6), ("tower", 31, 14), ("knight", 25, 10)),
    ),
    2: BattleMap(
        "map2",
        36,
        24,
        friendly=(
            *_column("archer", 5, (8, 10, 12, 14, 16)),
            ("ballista", 3, 12),
            ("knight", 6, 4),
        ),
        enemy=(("tower", 31, 8), ("tower", 31, 16), ("ballista", 19, 3), ("knight", 25, 16)),
    ),
    3: BattleMap(
        "map3",
        46,
        40,
        friendly=(
            *_column("archer", 4, (13, 15, 17, 19, 21, 23, 25, 27)),
            *_column("archer", 6, (13, 15, 17, 19, 21, 23, 25, 27)),
            ("ballista", 2, 20),
            ("knight", 6, 4),
            ("knight", 6, 36),
        ),
        enemy=(
            *_column("tower", 41, (11, 17, 23, 29)),
            ("ballista", 24, 3),
            ("ballista", 24, 37),
            *_column("knight", 30, (14, 17, 20, 23, 26)),
        ),
    ),
    4: BattleMap(
        "map4",
        36,
        24,
        friendly=(*_column("archer", 5, (6, 8, 10, 12, 14, 16, 18)), ("ballista", 3, 12)),
        enemy=(("tower", 31, 8), ("tower", 31, 16), ("knight", 25, 6), ("knight", 25, 18)),
    ),
    5: BattleMap(
        "map5",
        40,
        32,
        friendly=(
            *_column("archer", 5, (9, 11, 13, 15, 17, 19, 21, 23)),
            ("ballista", 3, 16),
            ("knight", 6, 4),
        ),
        enemy=(
            *_column("tower", 35, (7, 13, 19, 25)),
            ("ballista", 20, 3),
            ("knight", 27, 14),
            ("knight", 27, 22),
        ),
    ),
}


# ----------------------------------------------------------------------------- randomness

_MIX1 = np.uint64(0xBF58476D1CE4E5B9)
_MIX2 = np.uint64(0x94D049BB133111EB)
_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_STREAM_JITTER, _STREAM_DAMAGE, _STREAM_ACTION = 1, 2, 3
_KEY_BOUND = 2**53  # keys are stored exactly in the float64 state


def _mix(z: NDArray[np.uint64]) -> NDArray[np.uint64]:
    """SplitMix64's finaliser: a bijective avalanche of 64-bit words (overflow wraps)."""
    z = (z ^ (z >> np.uint64(30))) * _MIX1
    z = (z ^ (z >> np.uint64(27))) * _MIX2
    return z ^ (z >> np.uint64(31))


def counter_uniform(
    key: FloatArray, stream: int, counter: FloatArray | int, size: int
) -> FloatArray:
    """Uniforms in [0, 1) that depend only on (key, stream, counter, index): ``n x size``.

    Args:
        key: ``n`` episode keys (integers below 2^53, as floats).
        stream: which use the numbers serve (jitter, damage, actions).
        counter: ``n`` (or a scalar) time index: the sub-step or the epoch.
        size: how many numbers per episode (``index`` 0..size−1).
    """
    k = np.asarray(key, dtype=np.float64).astype(np.uint64)
    c = np.broadcast_to(np.asarray(counter, dtype=np.float64), k.shape).astype(np.uint64)
    h = _mix(k + np.uint64((int(_GOLDEN) * stream) % 2**64))
    h = _mix(h ^ (c * _MIX2 + np.uint64(1)))
    idx = np.arange(1, size + 1, dtype=np.uint64)
    z = _mix(h[:, None] + _GOLDEN * idx[None, :])
    return np.asarray((z >> np.uint64(11)).astype(np.float64) * 2.0**-53)


# ----------------------------------------------------------------------------- the core


class BattleCore(BatchedCore):
    """Batched tactical battles on one map; see the module docstring for the rules.

    State, ``n x (5N + 2)`` with N = U + E units (friendly first): blocks of N holding x, y,
    HP, cooldown (cycles) and target (unit index, −1 for none: for a friend its order of the
    last epoch, for an enemy its script target at the last sub-step), then the episode key and
    the epoch count.

    Args:
        map: a map of :data:`MAPS` (1–5) or a :class:`BattleMap`.
        cycles_per_epoch: game cycles K between two decisions.
        max_epochs: the episode cap (``max_steps`` of the roll-out engine).
        damage_weight: reward per HP of damage (negative for friendly fire).
        kill_bonus: reward per kill (negative for friendly fire).
        win_bonus: reward when the last enemy dies.
        sight_radius: how close a friend must be for enemy mobile units to attack it.
        jitter: half-width of the uniform start-position jitter (tiles).
        substep_cycles: the physics sub-step (cycles; rounded so it divides K).
        max_steps: synonym of ``max_epochs`` (the library-wide name of the cap).

    >>> core = BattleCore(1)
    >>> core.n_friendly, core.n_enemy, core.n_actions, core.state_dim
    (6, 3, 10, 47)
    >>> float(core.hit_damage[0, 6])  # archer on tower before the roll: max(3 − 20, 1) + 6
    7.0
    >>> core.return_bounds()
    (-9.1, 16.5)
    """

    name: ClassVar[str] = "battle"

    def __init__(
        self,
        map: int | BattleMap = 1,
        cycles_per_epoch: int = 50,
        max_epochs: int = 100,
        damage_weight: float = 0.01,
        kill_bonus: float = 1.0,
        win_bonus: float = 10.0,
        sight_radius: float = 12.0,
        jitter: float = 0.5,
        substep_cycles: float = 5.0,
        max_steps: int | None = None,
    ) -> None:
        if isinstance(map, BattleMap):
            self.map = map
        elif isinstance(map, int | np.integer) and not isinstance(map, bool) and map in MAPS:
            self.map = MAPS[int(map)]
        else:
            raise ValueError(f"map must be one of {sorted(MAPS)} or a BattleMap, got {map!r}")
        self.cycles_per_epoch = check_positive_int("cycles_per_epoch", cycles_per_epoch)
        if max_steps is not None:
            max_epochs = max_steps
        self.max_epochs = check_positive_int("max_epochs", max_epochs)
        self.max_steps = self.max_epochs
        self.damage_weight = check_nonnegative("damage_weight", damage_weight)
        self.kill_bonus = check_nonnegative("kill_bonus", kill_bonus)
        self.win_bonus = check_nonnegative("win_bonus", win_bonus)
        self.sight_radius = check_positive("sight_radius", sight_radius)
        self.jitter = check_nonnegative("jitter", jitter)
        check_positive("substep_cycles", substep_cycles)
        self.n_substeps = max(1, math.ceil(self.cycles_per_epoch / substep_cycles - 1e-9))
        self.dt = self.cycles_per_epoch / self.n_substeps

        units = (*self.map.friendly, *self.map.enemy)
        self.n_friendly = len(self.map.friendly)
        self.n_enemy = len(self.map.enemy)
        self.n_units = n = self.n_friendly + self.n_enemy
        self.n_actions = n + 1
        self.unit_types: tuple[str, ...] = tuple(u[0] for u in units)
        self.start_positions = np.array([[u[1], u[2]] for u in units], dtype=np.float64)
        stats = [STATS[kind] for kind in self.unit_types]
        self.hp_max = np.array([s.hp for s in stats])
        self.armour = np.array([s.armour for s in stats])
        self.min_range = np.array([s.min_range for s in stats])
        self.max_range = np.array([s.max_range for s in stats])
        self.speed = np.array([s.speed for s in stats])
        self.cooldown = np.array([s.cooldown for s in stats])
        basic = np.array([s.basic for s in stats])
        piercing = np.array([s.piercing for s in stats])
        #: ``N x N`` dmg of a hit of i on j before the random reduction.
        self.hit_damage = np.maximum(basic[:, None] - self.armour[None, :], 1.0) + piercing[:, None]
        reduction = np.floor((self.hit_damage + 2) / 2)  # R ~ U{0, ..., reduction − 1}
        self.mean_hit = self.hit_damage - (reduction - 1) / 2
        self.is_enemy = np.arange(n) >= self.n_friendly
        self.is_tower = np.array([k == "tower" for k in self.unit_types])
        self.is_mobile = self.speed > 0
        self.type_onehot = np.array(
            [[k == t for t in UNIT_TYPES] for k in self.unit_types], dtype=np.float64
        )
        self.enemy_towers = np.flatnonzero(self.is_enemy & self.is_tower)
        self.enemy_mobiles = np.flatnonzero(self.is_enemy & self.is_mobile)
        self.friendly_ballistae = np.flatnonzero(
            ~self.is_enemy & (np.array(self.unit_types) == "ballista")
        )
        # Enemy acquisition radius: a tower's reach, a mobile unit's sight.
        enemy = slice(self.n_friendly, n)
        self._acquire = np.where(
            self.is_tower[enemy], self.max_range[enemy] + REACH, self.sight_radius
        )
        self.diagonal = float(np.hypot(self.map.width, self.map.height))

        self.state_dim = 5 * n + 2
        self.observation_names = tuple(  # type: ignore[misc]
            f"{what}_{i}" for what in ("x", "y", "hp_fraction", "alive") for i in range(n)
        )
        low = np.zeros(4 * n)
        high = np.concatenate(
            [np.full(n, float(self.map.width)), np.full(n, float(self.map.height)), np.ones(2 * n)]
        )
        self.observation_space = spaces.Box(low=low, high=high, dtype=np.float64)
        self.action_space = spaces.MultiDiscrete(np.full(self.n_friendly, self.n_actions))
        self.n_features = 4 * n

    # -- state layout -----------------------------------------------------------------------

    def _block(self, state: FloatArray, i: int) -> FloatArray:
        return state[:, i * self.n_units : (i + 1) * self.n_units]

    def positions(self, state: FloatArray) -> tuple[FloatArray, FloatArray]:
        """(x, y) of every unit, each ``n x N`` (tiles)."""
        return self._block(state, 0), self._block(state, 1)

    def hp(self, state: FloatArray) -> FloatArray:
        """HP of every unit, ``n x N``."""
        return self._block(state, 2)

    def targets(self, state: FloatArray) -> IntArray:
        """Current target of every unit, ``n x N`` (−1 for none)."""
        return self._block(state, 4).astype(np.int64)

    def keys(self, state: FloatArray) -> FloatArray:
        """The episode keys, ``n``."""
        return state[:, 5 * self.n_units]

    def epochs(self, state: FloatArray) -> FloatArray:
        """The epochs elapsed, ``n``."""
        return state[:, 5 * self.n_units + 1]

    def alive(self, state: FloatArray) -> BoolArray:
        """Which units live, ``n x N``."""
        return np.asarray(self.hp(state) > 0)

    def won(self, state: FloatArray) -> BoolArray:
        """Whether every enemy unit is dead, ``n``."""
        return np.asarray(~self.alive(state)[:, self.n_friendly :].any(axis=1))

    def lost(self, state: FloatArray) -> BoolArray:
        """Whether every friendly unit is dead, ``n``."""
        return np.asarray(~self.alive(state)[:, : self.n_friendly].any(axis=1))

    # -- dynamics ---------------------------------------------------------------------------

    def reset(self, n: int, rng: np.random.Generator) -> FloatArray:
        """``n`` start states, one fresh key per episode drawn from ``rng``."""
        n = check_positive_int("n", n)
        return self.reset_from_keys(rng.integers(0, _KEY_BOUND, size=n).astype(np.float64))

    def reset_from_keys(self, keys: FloatArray) -> FloatArray:
        """The start states of the episodes with these keys (``n`` integers < 2^53)."""
        keys = np.asarray(keys, dtype=np.float64)
        n, m = len(keys), self.n_units
        shift = (2 * counter_uniform(keys, _STREAM_JITTER, 0, 2 * m) - 1) * self.jitter
        x = np.clip(self.start_positions[:, 0] + shift[:, :m], 0, self.map.width)
        y = np.clip(self.start_positions[:, 1] + shift[:, m:], 0, self.map.height)
        return np.concatenate(
            [
                x,
                y,
                np.tile(self.hp_max, (n, 1)),
                np.zeros((n, m)),
                np.full((n, m), -1.0),
                keys[:, None],
                np.zeros((n, 1)),
            ],
            axis=1,
        )

    def orders(self, state: FloatArray, action: NDArray[Any]) -> IntArray:
        """Friendly targets ``n x U`` of ``action``; invalid orders become −1 (no-op)."""
        action = np.asarray(action, dtype=np.int64)
        alive = self.alive(state)
        target = action - 1
        safe = np.maximum(target, 0)
        ok = (
            (target >= 0)
            & (target != np.arange(self.n_friendly))
            & alive[:, : self.n_friendly]
            & np.take_along_axis(alive, safe, axis=1)
        )
        return np.where(ok, target, -1)

    def step(self, state: FloatArray, action: NDArray[Any], rng: np.random.Generator) -> StepResult:
        """One epoch of K cycles under the friendly orders ``action`` (``n x U``).

        ``rng`` is unused: the damage rolls come from the episode keys (module docstring).
        """
        n_sys, m, n_f = len(state), self.n_units, self.n_friendly
        x, y = (b.copy() for b in self.positions(state))
        hp = self.hp(state).copy()
        cd = self._block(state, 3).copy()
        tgt = self.targets(state).copy()
        keys, epoch = self.keys(state), self.epochs(state)
        tgt[:, :n_f] = self.orders(state, action)
        enemies_before = ~self.won(state)
        rows = np.arange(n_sys)[:, None]
        friendly_attacker = np.arange(m) < n_f
        reward = np.zeros(n_sys)
        step_len = self.speed * self.dt / 100.0
        for sub in range(self.n_substeps):
            alive = hp > 0
            live: BoolArray = np.asarray(alive[:, :n_f].any(axis=1) & alive[:, n_f:].any(axis=1))
            if not live.any():
                break
            tgt[:, n_f:] = np.where(live[:, None], self._enemy_targets(x, y, alive), tgt[:, n_f:])
            has = (tgt >= 0) & alive & live[:, None]
            safe = np.maximum(tgt, 0)
            has &= alive[rows, safe]
            dx, dy = x[rows, safe] - x, y[rows, safe] - y
            dist = np.hypot(dx, dy)
            move = has & (dist > self.max_range)
            travel = np.where(move, np.minimum(step_len, dist - self.max_range), 0.0)
            frac = travel / np.maximum(dist, 1e-12)
            x, y = x + frac * dx, y + frac * dy
            dist = np.hypot(x[rows, safe] - x, y[rows, safe] - y)
            cd = np.where(live[:, None], np.maximum(cd - self.dt, 0.0), cd)
            fire = has & (dist >= self.min_range) & (dist <= self.max_range + REACH) & (cd <= 1e-9)
            if not fire.any():
                continue
            cd = np.where(fire, self.cooldown, cd)
            dmg = self.hit_damage[np.arange(m), safe]
            roll = np.floor(
                counter_uniform(keys, _STREAM_DAMAGE, epoch * self.n_substeps + sub, m)
                * np.floor((dmg + 2) / 2)
            )
            hit = np.where(fire, np.maximum(dmg - roll, 1.0), 0.0)
            flat = (rows * m + safe).ravel()
            total = np.bincount(flat, hit.ravel(), n_sys * m).reshape(n_sys, m)
            own = hit * (friendly_attacker & (safe < n_f))
            friendly_fire = np.bincount(flat, own.ravel(), n_sys * m).reshape(n_sys, m)
            loss = np.minimum(hp, total)
            killed = (hp > 0) & (hp - loss <= 0)
            hp = hp - loss
            share = np.divide(friendly_fire, total, out=np.zeros_like(total), where=total > 0)
            reward += self.damage_weight * (
                loss[:, n_f:].sum(axis=1) - (loss * share)[:, :n_f].sum(axis=1)
            )
            reward += self.kill_bonus * (
                killed[:, n_f:].sum(axis=1) - (killed * share)[:, :n_f].sum(axis=1)
            )
        hp = np.maximum(hp, 0.0)
        next_state = np.concatenate(
            [x, y, hp, cd, tgt.astype(np.float64), keys[:, None], epoch[:, None] + 1], axis=1
        )
        won = self.won(next_state)
        reward += self.win_bonus * (won & enemies_before)
        return StepResult(next_state, reward, won | self.lost(next_state))

    def _enemy_targets(self, x: FloatArray, y: FloatArray, alive: BoolArray) -> IntArray:
        """The script: each enemy's nearest living friend within its acquisition radius."""
        n_f = self.n_friendly
        d = np.hypot(x[:, n_f:, None] - x[:, None, :n_f], y[:, n_f:, None] - y[:, None, :n_f])
        ok = alive[:, None, :n_f] & (d <= self._acquire[None, :, None])
        nearest = np.argmin(np.where(ok, d, np.inf), axis=2)
        return np.where(ok.any(axis=2) & alive[:, n_f:], nearest, -1)

    def return_bounds(self) -> tuple[float, float]:
        """Guaranteed ``(low, high)`` bounds on the return of any episode on this map.

        low = −(``damage_weight`` · Σ friendly HP + ``kill_bonus`` · U) (everything lost to
        friendly fire), high = ``damage_weight`` · Σ enemy HP + ``kill_bonus`` · E +
        ``win_bonus``.
        """
        n_f = self.n_friendly
        low = -(self.damage_weight * self.hp_max[:n_f].sum() + self.kill_bonus * n_f)
        high = (
            self.damage_weight * self.hp_max[n_f:].sum()
            + self.kill_bonus * self.n_enemy
            + self.win_bonus
        )
        return float(low), float(high)

    # -- observation ------------------------------------------------------------------------

    def observe(self, state: FloatArray) -> FloatArray:
        x, y = self.positions(state)
        hp = self.hp(state)
        return np.concatenate([x, y, hp / self.hp_max, (hp > 0).astype(np.float64)], axis=1)

    def features(self, obs: FloatArray) -> FloatArray:
        """φ(s) is the observation itself; the battle's policy acts on :meth:`action_features`."""
        return np.asarray(obs, dtype=np.float64).copy()

    def terminal(self, obs: FloatArray) -> NDArray[np.bool_]:
        alive = np.asarray(obs)[..., 3 * self.n_units :] > 0.5
        n_f = self.n_friendly
        return np.asarray(~alive[..., :n_f].any(axis=-1) | ~alive[..., n_f:].any(axis=-1))

    def info(self, state: FloatArray) -> dict[str, FloatArray]:
        return {"won": self.won(state).astype(np.float64)}

    render_fps: ClassVar[int] = 4

    def frame(self, state: FloatArray, path: FloatArray | None = None) -> NDArray[np.uint8]:
        """:func:`render_battle` of one state."""
        return render_battle(self, state)

    def reference_controller(self) -> Controller:
        """:func:`role_script`: the natural roles, as fixed orders from the observation."""

        def controller(obs: FloatArray, rng: np.random.Generator | None = None) -> IntArray:
            return role_script(self, obs)

        return controller

    # -- policy interface -------------------------------------------------------------------

    def unit_features(self) -> FloatArray:
        """f_u of sec. 4.5, ``U x 9`` (:data:`UNIT_FEATURE_NAMES`), raw units.

        The unit's stats (HP, armour, basic and piercing damage, max range, speed) and, at the
        map's start positions (no jitter), its mean and smallest distance to the enemy units
        and its mean distance to the other friendly units (0 for a lone unit).
        """
        n_f = self.n_friendly
        stats = [STATS[k] for k in self.unit_types[:n_f]]
        innate = np.array(
            [[s.hp, s.armour, s.basic, s.piercing, s.max_range, s.speed] for s in stats]
        )
        p = self.start_positions
        d = np.hypot(*(p[:, None, :] - p[None, :, :]).transpose(2, 0, 1))
        to_enemy = d[:n_f, n_f:]
        to_friend = d[:n_f, :n_f]
        mean_friend = to_friend.sum(axis=1) / max(n_f - 1, 1)
        context = np.stack([to_enemy.mean(axis=1), to_enemy.min(axis=1), mean_friend], axis=1)
        return np.concatenate([innate, context], axis=1)

    def action_mask(self, state: FloatArray, u: int) -> BoolArray:
        """Valid actions of friendly unit ``u``, ``n x A``.

        No-op is always valid; attacking k is valid when k lives, k ≠ u and u lives.
        """
        return self._masks(state, np.array([u]))[:, 0]

    def _masks(self, state: FloatArray, units: IntArray) -> BoolArray:
        alive = self.alive(state)
        attack = alive[:, None, :] & alive[:, units, None]
        attack = attack & (np.arange(self.n_units)[None, None, :] != units[None, :, None])
        noop = np.ones((len(state), len(units), 1), dtype=bool)
        return np.concatenate([noop, attack], axis=2)

    def action_features(
        self, state: FloatArray, u: int, previous: NDArray[Any]
    ) -> NDArray[np.float32]:
        """g(s, a_u, A_{1..u−1}) of every candidate action of unit ``u``: ``n x A x 20``.

        ``previous`` (``n x u`` ints) holds the actions of units 0..u−1 this epoch. For the
        attack on unit k (action 1 + k), with "me" = u:

        - ``noop``: 1 for action 0 (all other features of action 0 are 0 but ``persist``).
        - ``enemy`` / ``friend``: k is an enemy / a friend.
        - ``tower``, ``ballista``, ``knight``, ``archer``: k's type.
        - ``outranges_me``: k's range exceeds mine (thesis).
        - ``mobile``: k can move (thesis).
        - ``n_prior``: how many of units 0..u−1 chose k this epoch (a count; thesis).
        - ``in_range``: k is within my reach now (and beyond my minimum range).
        - ``distance``: my distance to k / the map diagonal.
        - ``hp_fraction``: k's HP / its maximum.
        - ``threat``: k is an enemy mobile unit targeting a friendly ballista, or the enemy
          mobile unit nearest to a living friendly ballista.
        - ``danger``: where I would stand to hit k (on the line to k at my range, or here if
          already in range) lies within reach of a living enemy tower.
        - ``undefended``: k is an enemy tower and no enemy mobile unit lives.
        - ``one_hit_kill``: k's HP is at most my largest hit on it.
        - ``persist``: this is the order I gave last epoch (for action 0: I gave no order).
        - ``attacking_me``: k's current target is me.
        - ``damage``: my mean hit on k / k's maximum HP, clipped at 1.
        """
        g = self._features(state, np.array([u]))[:, 0]
        previous = np.asarray(previous, dtype=np.int64).reshape(len(state), -1)
        if previous.shape[1] != u:
            raise ValueError(f"previous must be n x {u} (units 0..{u - 1}), got {previous.shape}")
        g[:, :, _F["n_prior"]] = self._counts(previous)
        return g

    def _counts(self, previous: IntArray) -> NDArray[np.float32]:
        """``n x A`` how many of ``previous``'s units chose each attack (0 for no-op)."""
        n = len(previous)
        counts = np.zeros((n, self.n_actions), dtype=np.float32)
        np.add.at(counts, (np.repeat(np.arange(n), previous.shape[1]), previous.ravel()), 1.0)
        counts[:, 0] = 0.0
        return counts

    def _features(self, state: FloatArray, units: IntArray) -> NDArray[np.float32]:
        """Every action feature but ``n_prior`` (left 0): ``n x V x A x 20`` for V units."""
        n, m, v = len(state), self.n_units, len(units)
        x, y = self.positions(state)
        hp = self.hp(state)
        alive = hp > 0
        tgt = self.targets(state)
        out = np.zeros((n, v, self.n_actions, N_ACTION_FEATURES), dtype=np.float32)
        g = out[:, :, 1:, :]
        g[:, :, :, _F["enemy"]] = self.is_enemy
        g[:, :, :, _F["friend"]] = ~self.is_enemy
        for i, kind in enumerate(UNIT_TYPES):
            g[:, :, :, _F[kind]] = self.type_onehot[:, i]
        g[:, :, :, _F["outranges_me"]] = self.max_range[None, :] > self.max_range[units, None]
        g[:, :, :, _F["mobile"]] = self.is_mobile

        dx = x[:, None, :] - x[:, units, None]  # n x V x N, from me to k
        dy = y[:, None, :] - y[:, units, None]
        dist = np.hypot(dx, dy)
        rmin, rmax = self.min_range[units, None], self.max_range[units, None]
        g[..., _F["in_range"]] = (dist >= rmin) & (dist <= rmax + REACH)
        g[..., _F["distance"]] = dist / self.diagonal
        g[..., _F["hp_fraction"]] = (hp / self.hp_max)[:, None, :]
        g[..., _F["threat"]] = self._threat(x, y, alive, tgt)[:, None, :]

        # Where I would stand to hit k: on my side of k at my range, or here if closer.
        pull = np.minimum(1.0, rmax / np.maximum(dist, 1e-12))
        sx = x[:, None, :] - pull * dx
        sy = y[:, None, :] - pull * dy
        towers = self.enemy_towers
        if len(towers):
            reach = (self.max_range[towers] + REACH)[None, None, None, :]
            tx, ty = x[:, None, None, towers], y[:, None, None, towers]
            live_tower = alive[:, None, None, towers]
            at_stand = np.hypot(sx[..., None] - tx, sy[..., None] - ty) <= reach
            g[..., _F["danger"]] = (at_stand & live_tower).any(axis=-1)
        defended: BoolArray = np.asarray(alive[:, self.enemy_mobiles].any(axis=1))
        g[..., _F["undefended"]] = (self.is_enemy & self.is_tower)[None, None, :] & ~defended[
            :, None, None
        ]
        best_hit = self.hit_damage[units, :][None, :, :]
        g[..., _F["one_hit_kill"]] = alive[:, None, :] & (hp[:, None, :] <= best_hit)
        g[..., _F["persist"]] = tgt[:, units, None] == np.arange(m)
        g[..., _F["attacking_me"]] = tgt[:, None, :] == units[None, :, None]
        g[..., _F["damage"]] = np.minimum(self.mean_hit[units, :] / self.hp_max[None, :], 1.0)
        out[:, :, 0, _F["noop"]] = 1.0
        out[:, :, 0, _F["persist"]] = tgt[:, units] < 0
        return out

    def _threat(self, x: FloatArray, y: FloatArray, alive: BoolArray, tgt: IntArray) -> BoolArray:
        """``n x N``: enemy mobile units targeting, or nearest to, a living friendly ballista."""
        threat = np.zeros(alive.shape, dtype=bool)
        fb, em = self.friendly_ballistae, self.enemy_mobiles
        if len(fb) == 0 or len(em) == 0:
            return threat
        fb_alive = alive[:, fb]  # n x B
        targeting = np.isin(tgt[:, em], fb) & alive[:, em]
        safe = np.maximum(tgt[:, em], 0)
        targeting &= alive[np.arange(len(x))[:, None], safe]
        d = np.hypot(x[:, fb, None] - x[:, None, em], y[:, fb, None] - y[:, None, em])
        d = np.where(alive[:, None, em], d, np.inf)  # n x B x M
        nearest = np.argmin(d, axis=2)
        hit = np.zeros((len(x), len(em)), dtype=bool)
        for b in range(len(fb)):
            ok = fb_alive[:, b] & np.isfinite(d[:, b].min(axis=1))
            hit[np.flatnonzero(ok), nearest[ok, b]] = True
        threat[:, em] = targeting | hit
        return threat


def role_script(core: BattleCore, obs: FloatArray) -> IntArray:
    """The natural roles as a deterministic script on observations: ``n x obs_dim`` → ``n x U``.

    The ballista attacks the nearest living enemy tower; friendly knights the nearest enemy
    ballista, else the nearest enemy knight; archers the nearest enemy mobile unit; units
    without such a target wait. With no friendly ballista left, everyone attacks the nearest
    enemy.
    """
    obs = np.asarray(obs, dtype=np.float64)
    m, n_f = core.n_units, core.n_friendly
    x, y = obs[:, :m], obs[:, m : 2 * m]
    alive = obs[:, 3 * m :] > 0.5
    d = np.hypot(x[:, :n_f, None] - x[:, None, :], y[:, :n_f, None] - y[:, None, :])
    kinds = np.array(core.unit_types)
    enemy = core.is_enemy

    def nearest(candidates: BoolArray) -> IntArray:
        ok = candidates[None, None, :] & alive[:, None, :]
        best = np.argmin(np.where(ok, d, np.inf), axis=2)
        return np.where(ok.any(axis=2), best + 1, 0)

    tower = nearest(enemy & (kinds == "tower"))
    ballista = nearest(enemy & (kinds == "ballista"))
    knight = nearest(enemy & (kinds == "knight"))
    mobile = nearest(enemy & core.is_mobile)
    anything = nearest(enemy)
    mine = kinds[:n_f]
    action = np.zeros((len(obs), n_f), dtype=np.int64)
    action = np.where(mine == "ballista", np.where(tower > 0, tower, anything), action)
    action = np.where(mine == "knight", np.where(ballista > 0, ballista, knight), action)
    action = np.where(mine == "archer", mobile, action)
    no_siege = ~(alive[:, :n_f] & (mine == "ballista")).any(axis=1)
    action = np.where(no_siege[:, None], anything, action)
    return np.where(alive[:, :n_f], action, 0)


# ----------------------------------------------------------------------------- experts


def _theta(**weights: float) -> FloatArray:
    row = np.zeros(N_ACTION_FEATURES)
    for name, value in weights.items():
        row[_F[name]] = value
    return row


#: Hand-set expert θ rows per friendly unit type (the natural roles of sec. 4.5): the ballista
#: sieges the nearest tower from outside its reach, the archers shoot enemy knights (first
#: those threatening the ballista) and keep out of tower reach, the knights hunt the enemy
#: ballistae (spreading over them) and then the enemy knights.
EXPERT_ROLES: dict[str, FloatArray] = {
    "ballista": _theta(tower=6.0, enemy=2.0, danger=-8.0, distance=-6.0, persist=2.0, friend=-10.0),
    "archer": _theta(
        knight=3.0,
        enemy=1.0,
        threat=2.0,
        tower=-3.0,
        danger=-5.0,
        undefended=10.0,
        n_prior=0.5,
        distance=-3.0,
        outranges_me=-2.0,
        hp_fraction=-1.0,
        in_range=1.0,
        persist=1.0,
        friend=-10.0,
    ),
    "knight": _theta(
        ballista=6.0,
        knight=2.0,
        enemy=1.0,
        n_prior=-2.0,
        tower=-4.0,
        danger=-6.0,
        distance=-8.0,
        persist=2.0,
        friend=-10.0,
    ),
}


def expert_theta(map: int | BattleMap | BattleCore = 1) -> FloatArray:
    """The expert log-linear policy of a map: ``U x 20``, one :data:`EXPERT_ROLES` row per unit.

    The rows are finite (|θ| ≤ 10), so every valid action keeps a positive probability.
    """
    core = map if isinstance(map, BattleCore) else BattleCore(map)
    return np.stack([EXPERT_ROLES[k] for k in core.unit_types[: core.n_friendly]])


# ----------------------------------------------------------------------------- roll-outs


@dataclass
class Decisions:
    """The active decisions of a batch of battles, flattened to R rows.

    Attributes:
        features: ``R x A x 20`` float32 action features of every candidate action.
        mask: ``R x A`` valid actions.
        actions: ``R`` chosen actions.
        unit: ``R`` friendly unit index.
        episode: ``R`` episode index.
    """

    features: NDArray[np.float32]
    mask: BoolArray
    actions: IntArray
    unit: IntArray
    episode: IntArray


@dataclass(frozen=True)
class BattleTrajectories:
    """n battles of log-linear policies, padded to the longest length T.

    Attributes:
        features: ``n x T x U x A x 20`` float32 g of every candidate action at each decision.
        mask: ``n x T x U x A`` valid actions.
        actions: ``n x T x U`` int64 chosen actions (0 where inactive).
        active: ``n x T x U`` true where the episode runs at epoch t and unit u lives.
        rewards: ``n x T`` float64 (0 after the end).
        lengths: ``n`` epochs played.
        won: ``n`` whether every enemy died.
        logp: ``n`` log P(ξ | θ): the sum over active decisions of log π_u(a | s, A_{1..u−1}).
    """

    features: NDArray[np.float32]
    mask: BoolArray
    actions: IntArray
    active: BoolArray
    rewards: FloatArray
    lengths: IntArray
    won: BoolArray
    logp: FloatArray

    @property
    def returns(self) -> FloatArray:
        """Total reward of each episode, ``n``."""
        return np.asarray(self.rewards.sum(axis=1))

    def decisions(self) -> Decisions:
        """The R active (episode, epoch, unit) decisions, flattened in that order."""
        episode, _, unit = np.nonzero(self.active)
        return Decisions(
            features=self.features[self.active],
            mask=self.mask[self.active],
            actions=self.actions[self.active],
            unit=unit.astype(np.int64),
            episode=episode.astype(np.int64),
        )

    @classmethod
    def concatenate(cls, parts: Sequence[BattleTrajectories]) -> BattleTrajectories:
        """Join batches of the same map along the episode axis, padding to a common T."""
        if not parts:
            raise ValueError("concatenate needs at least one BattleTrajectories")
        horizon = max(p.rewards.shape[1] for p in parts)

        def pad(a: NDArray[Any], t: int) -> NDArray[Any]:
            widths = [(0, 0), (0, horizon - t)] + [(0, 0)] * (a.ndim - 2)
            return np.pad(a, widths)

        def joined(name: str) -> NDArray[Any]:
            return np.concatenate([pad(getattr(p, name), p.rewards.shape[1]) for p in parts])

        return cls(
            features=joined("features"),
            mask=joined("mask"),
            actions=joined("actions"),
            active=joined("active"),
            rewards=joined("rewards"),
            lengths=np.concatenate([p.lengths for p in parts]),
            won=np.concatenate([p.won for p in parts]),
            logp=np.concatenate([p.logp for p in parts]),
        )


@dataclass(frozen=True)
class BattleOutcome:
    """What :func:`evaluate` keeps of n battles: ``returns``, ``won``, ``lengths``, ``logp``."""

    returns: FloatArray
    won: BoolArray
    lengths: IntArray
    logp: FloatArray


def _theta_batch(core: BattleCore, theta_units: FloatArray, n: int) -> FloatArray:
    theta = np.asarray(theta_units, dtype=np.float64)
    shape = (core.n_friendly, N_ACTION_FEATURES)
    if theta.shape == shape:
        return np.broadcast_to(theta, (n, *shape))
    if theta.shape == (n, *shape):
        return theta
    raise ValueError(
        f"theta_units must be {shape} or ({n}, {shape[0]}, {shape[1]}), got {theta.shape}"
    )


def _rollout(
    core: BattleCore,
    theta_units: FloatArray,
    n: int,
    rng: np.random.Generator | None,
    start: FloatArray | None,
    record: bool,
    progress: bool,
) -> dict[str, Any]:
    if start is None:
        if rng is None:
            raise ValueError("play needs rng unless start states are given")
        state = core.reset(n, rng)
    else:
        state = np.array(start, dtype=np.float64)
        if state.shape != (n, core.state_dim):
            raise ValueError(f"start must be {n} x {core.state_dim}, got {state.shape}")
    theta = _theta_batch(core, theta_units, n)
    n_f, n_a = core.n_friendly, core.n_actions
    rewards, steps = [], []
    logp = np.zeros(n)
    lengths = np.zeros(n, dtype=np.int64)
    running = np.arange(n)
    unused = np.random.default_rng(0)  # step draws nothing from its generator
    bar = tqdm(range(core.max_epochs), desc=core.map.name, leave=False, disable=not progress)
    for t in bar:
        s = state[running]
        g = core._features(s, np.arange(n_f))
        mask = core._masks(s, np.arange(n_f))
        uniform = counter_uniform(core.keys(s), _STREAM_ACTION, core.epochs(s), n_f)
        chosen = np.zeros((len(running), n_f), dtype=np.int64)
        counts = np.zeros((len(running), n_a), dtype=np.float32)
        active = core.alive(s)[:, :n_f]
        th = theta[running]
        rows = np.arange(len(running))
        for u in range(n_f):
            g[:, u, :, _F["n_prior"]] = counts
            logits = np.einsum("raf,rf->ra", g[:, u], th[:, u])
            logits = np.where(mask[:, u], logits, -np.inf)
            top = logits.max(axis=1, keepdims=True)
            log_z = top[:, 0] + np.log(np.exp(logits - top).sum(axis=1))
            cdf = np.cumsum(np.exp(logits - log_z[:, None]), axis=1)
            a = np.minimum((cdf < uniform[:, u : u + 1] * cdf[:, -1:]).sum(axis=1), n_a - 1)
            chosen[:, u] = a
            counts[rows, a] += 1.0
            counts[:, 0] = 0.0
            logp[running] += np.where(active[:, u], logits[rows, a] - log_z, 0.0)
        result = core.step(s, chosen, unused)
        step_rewards = np.zeros(n)
        step_rewards[running] = result.reward
        rewards.append(step_rewards)
        if record:
            steps.append((running, g, mask, chosen, active))
        state[running] = result.state
        lengths[running] = t + 1
        running = running[~result.terminated]
        if len(running) == 0:
            break
    bar.close()
    out: dict[str, Any] = {
        "rewards": np.stack(rewards, axis=1),
        "lengths": lengths,
        "won": core.won(state),
        "logp": logp,
    }
    if record:
        horizon = len(steps)
        shape = (n, horizon, n_f)
        features = np.zeros((*shape, n_a, N_ACTION_FEATURES), dtype=np.float32)
        masks = np.zeros((*shape, n_a), dtype=bool)
        actions = np.zeros(shape, dtype=np.int64)
        actives = np.zeros(shape, dtype=bool)
        for t, (idx, g, mask, chosen, active) in enumerate(steps):
            features[idx, t] = g
            masks[idx, t] = mask
            actions[idx, t] = np.where(active, chosen, 0)
            actives[idx, t] = active
        out.update(features=features, mask=masks, actions=actions, active=actives)
    return out


def play(
    core: BattleCore,
    theta_units: FloatArray,
    n: int,
    rng: np.random.Generator | None,
    progress: bool = False,
    start: FloatArray | None = None,
) -> BattleTrajectories:
    """Roll out n battles of the log-linear policy of eq. 4.1–4.2 and record every decision.

    At each epoch the units choose in index order: unit u draws a_u ~ softmax(g · θ_u) over its
    valid actions, g = ``core.action_features(state, u, A_{0..u−1})``; then the joint action
    is stepped. The action draws use the episode keys (module docstring), so a batch and its
    rows played alone from the same start states give the same battles.

    Args:
        core: the battle.
        theta_units: ``U x 20`` parameters, or ``n x U x 20`` per episode.
        n: number of battles.
        rng: draws the episode keys (unused when ``start`` is given).
        progress: show a tqdm bar over epochs.
        start: optional ``n x state_dim`` start states instead of ``core.reset(n, rng)``.
    """
    n = check_positive_int("n", n)
    return BattleTrajectories(**_rollout(core, theta_units, n, rng, start, True, progress))


def evaluate(
    core: BattleCore,
    theta_units: FloatArray,
    n: int,
    rng: np.random.Generator | None,
    progress: bool = False,
    start: FloatArray | None = None,
) -> BattleOutcome:
    """The battles of :func:`play` without recording the decisions (same draws, less memory)."""
    n = check_positive_int("n", n)
    out = _rollout(core, theta_units, n, rng, start, False, progress)
    return BattleOutcome(out["rewards"].sum(axis=1), out["won"], out["lengths"], out["logp"])


# ----------------------------------------------------------------------------- rendering

_SIDE_COLOURS = ((200, 40, 40), (40, 80, 210))
_TYPE_COLOURS = {
    "archer": (250, 215, 60),
    "ballista": (20, 20, 20),
    "knight": (250, 250, 250),
    "tower": (150, 150, 150),
}
_DEAD = (150, 150, 150)
_GROUND = (205, 222, 175)


def render_battle(
    core: BattleCore,
    state_row: FloatArray,
    unit_colors: Sequence[tuple[int, int, int]] | None = None,
    scale: int = 16,
) -> NDArray[np.uint8]:
    """A top-down picture of one state: ``(height·scale) x (width·scale) x 3`` uint8.

    Mobile units are discs (friendly red, enemy blue, or ``unit_colors[u]`` for friendly unit
    u, e.g. its learned role) with an inner dot of their type's colour (archer yellow, ballista
    black, knight white); towers are blue squares with a grey centre; dead units are small grey
    dots; a green bar over each living unit shows its HP fraction.

    Args:
        core: the battle.
        state_row: one state, ``state_dim``.
        unit_colors: optional RGB per friendly unit (``U`` triples).
        scale: pixels per tile.
    """
    state = np.asarray(state_row, dtype=np.float64).reshape(1, -1)
    if unit_colors is not None and len(unit_colors) != core.n_friendly:
        raise ValueError(f"unit_colors needs {core.n_friendly} colours, got {len(unit_colors)}")
    h, w = round(core.map.height * scale), round(core.map.width * scale)
    image = np.empty((h, w, 3), dtype=np.uint8)
    image[:] = _GROUND
    x, y = (p[0] * scale for p in core.positions(state))
    frac = (core.hp(state) / core.hp_max)[0]
    # Every shape of a unit lies within 1.2 tiles of its centre: paint in that window only.
    margin = 1.5 * scale + 2

    for k, kind in enumerate(core.unit_types):
        cx, cy = x[k], y[k]
        r0, r1 = max(0, math.floor(cy - margin)), min(h, math.ceil(cy + margin))
        c0, c1 = max(0, math.floor(cx - margin)), min(w, math.ceil(cx + margin))
        if r0 >= r1 or c0 >= c1:
            continue
        window = image[r0:r1, c0:c1]
        rows, cols = np.mgrid[r0:r1, c0:c1]

        def paint(shape: BoolArray, colour: tuple[int, int, int], window=window) -> None:
            window[shape] = colour

        dx, dy = cols + 0.5 - cx, rows + 0.5 - cy
        if frac[k] <= 0:
            paint(dx**2 + dy**2 <= (0.2 * scale) ** 2, _DEAD)
            continue
        side = _SIDE_COLOURS[int(core.is_enemy[k])]
        if unit_colors is not None and k < core.n_friendly:
            side = tuple(int(c) for c in unit_colors[k])  # type: ignore[assignment]
        if kind == "tower":
            half = 0.8 * scale
            paint((np.abs(dx) <= half) & (np.abs(dy) <= half), side)
            paint((np.abs(dx) <= half / 2) & (np.abs(dy) <= half / 2), _TYPE_COLOURS[kind])
            top = cy - half - 0.3 * scale
        else:
            paint(dx**2 + dy**2 <= (0.5 * scale) ** 2, side)
            paint(dx**2 + dy**2 <= (0.22 * scale) ** 2, _TYPE_COLOURS[kind])
            top = cy - 0.8 * scale
        bar_rows = (rows >= top) & (rows < top + max(2, scale // 8))
        bar = bar_rows & (np.abs(dx) <= 0.5 * scale)
        paint(bar, (60, 60, 60))
        paint(bar & (dx <= -0.5 * scale + frac[k] * scale), (40, 200, 40))
    return image


class BattleEnv(CoreEnv):
    """
    ## Description

    A Wargus-like tactical battle under central control (thesis ch. 4): friendly archers, a
    ballista and knights against enemy guard towers, knights and ballistae run by a fixed
    script. The module docstring of :mod:`bayesrl.envs.battle` has every rule (unit stats,
    damage, ranges, sub-steps, the enemy script, randomness).

    ## Action Space

    ``MultiDiscrete([U + E + 1] * U)``: per friendly unit, 0 = no-op or 1 + k = attack unit k
    (friends first, then enemies; friendly fire allowed). Invalid orders are no-ops.

    ## Observation Space

    ``Box(float64, (4·(U + E),))``: x, y (tiles), HP fraction and alive flag of every unit.

    ## Rewards

    ``damage_weight`` per HP of enemy damage + ``kill_bonus`` per enemy kill + ``win_bonus``
    on victory, the same weights negative for friendly fire (defaults 0.01, 1, 10).

    ## Starting State

    The map's positions with ±``jitter`` tiles of uniform jitter, full HP.

    ## Episode End

    Terminated when a side is destroyed; truncated after ``max_epochs`` (100) epochs.

    ## Arguments

    ``map`` (1–5 or a :class:`BattleMap`), ``cycles_per_epoch`` (50), ``max_epochs`` (100),
    ``damage_weight``, ``kill_bonus``, ``win_bonus``, ``sight_radius`` (12), ``jitter``
    (0.5), ``substep_cycles`` (5), ``render_mode`` (``None``, ``"rgb_array"`` or
    ``"human"``). Set :attr:`role_colors` (one RGB per friendly unit) to colour friendly units
    by role.
    """

    metadata = env_metadata(BattleCore)

    def __init__(self, render_mode: str | None = None, **kwargs: Any) -> None:
        super().__init__(BattleCore(**kwargs), render_mode)
        self.role_colors: Sequence[tuple[int, int, int]] | None = None

    def _frame(self) -> NDArray[np.uint8]:
        assert isinstance(self.core, BattleCore)
        return render_battle(self.core, self.state, self.role_colors)
