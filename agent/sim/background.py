"""What stands behind and around the stalls of real places: the simulator's background.

An empty stall in a real lot is seldom empty to the radar: through it the sensor sees
whatever stands behind its head line. A scene with background (``SceneOptions.background``,
on by default) lays, per seed:

* behind each nose-in row a backdrop: the next aisle's row parked back to back (its cars'
  noses or tails at this row's head line; in the map or not), a perimeter hedge, wall or
  fence 1-4 m behind the head line (with trees in the strip), or open ground;
* bushes and light poles on the islands at the rows' ends;
* along a street, the frontages behind the tree lawn: hedges, fences and walls 1-4 m
  behind the curb in stretches a property long, broken at driveways, never across the
  sidewalk;
* the place's parking habits (agent.sim.rows.Habits): motorcycles, long vehicles, cars
  over a line or past the head line.

Every choice comes from the scene's background stream (its own Generator), so the same
seed with background off is the plain world it always was, and on it is that world plus
the background. The ranges are plausible real places, not any one place's.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from agent.sim.layout import EXTENDED, Layout
from agent.sim.rows import Habits
from agent.sim.world import KIND_FENCE, KIND_HEDGE, KIND_POLE, KIND_TREE, KIND_WALL, Frame

BACKGROUND_STREAM = 77  # the background's Generator: [seed, scene key, this]

# What lies behind a nose-in row: surveys of US surface lots find most interior rows back
# to back with the next aisle's row, the outer rows against a landscaped perimeter (a hedge,
# a fence, a retaining or building wall), now and then open ground.
BACKDROP_SHARES = (("row", 0.45), ("perimeter", 0.40), ("open", 0.15))
# Back to back: the head lines from shared (a single painted line) to a 0.6 m strip; wider
# than RAISED_DIVIDER_M it is a raised concrete divider, whose curb the radar sees.
BACK_TO_BACK_GAP_M = (0.0, 0.6)
RAISED_DIVIDER_M = 0.3
BACK_ROW_MAPPED = 0.5  # a map may or may not hold the next aisle's rows (OSM often does)
BACK_ROW_OCCUPANCY_SPREAD = 0.15  # the next aisle fills up a little more or less than this one
BACK_ROW_INTERLOCKED = 0.6  # angled: the next aisle one-way the other way (parallel lines)
# A perimeter: the face 1-4 m behind the head line (the curb, a planted strip or a walk);
# hedges are the commonest, then fences, then walls.
PERIMETER_GAP_M = (1.0, 4.0)
PERIMETER_KINDS = ((KIND_HEDGE, 0.5), (KIND_FENCE, 0.3), (KIND_WALL, 0.2))
STRIP_TREE_SPACING_M = (8.0, 20.0)  # trees planted in a perimeter strip wide enough for them
STRIP_TREE_MIN_GAP_M = 1.8  # a strip narrower than this holds no tree
OPEN_HEAD_ROOM_M = 1.0  # behind an open head line a bumper may overhang freely
# Islands at the rows' ends: none to three shrubs, 0.6-1.8 m crowns, and a light pole on
# most (a lot's lights stand on its islands).
ISLAND_BUSHES = (0, 3)
BUSH_DIAMETER_M = (0.6, 1.8)
ISLAND_POLE_PROB = 0.6
# A street's frontages: one property's frontage 10-30 m (US residential lots), each a hedge,
# a fence, a wall or an open lawn; the face 1-4 m behind the curb. The sidewalk (where
# pedestrians walk) is kept clear: a face in front of it ends before it.
FRONTAGE_M = (10.0, 30.0)
FRONTAGE_KINDS = ((KIND_HEDGE, 0.35), (KIND_FENCE, 0.15), (KIND_WALL, 0.10), (None, 0.40))
FRONTAGE_SETBACK_M = (1.0, 4.0)
MIN_THICKNESS_M = 0.3  # a hedge squeezed thinner than this in front of a sidewalk is moved
PROPERTY_GAP_M = 0.5  # the break between two neighbours' hedges or fences


def _pick(rng: np.random.Generator, shares) -> object:
    p = np.array([s for _, s in shares], float)
    return shares[int(rng.choice(len(shares), p=p / p.sum()))][0]


@dataclass
class Background:
    """A scene's background: its stream, its parking habits, and what was laid (for the
    trip's simulation.json)."""

    rng: np.random.Generator
    habits: Habits
    laid: dict = field(default_factory=dict)

    @staticmethod
    def for_scene(enabled: bool, seed: int, key: int, street: bool) -> Background | None:
        if not enabled:
            return None
        rng = np.random.default_rng([int(seed), int(key), BACKGROUND_STREAM])
        return Background(rng, Habits.draw(rng, street))

    def note(self, what: str, value) -> None:
        self.laid.setdefault(what, []).append(value)

    def summary(self) -> dict:
        return {"habits": self.habits.as_dict(), **self.laid}


@dataclass(frozen=True)
class Backdrop:
    """What stands behind one nose-in row."""

    kind: str  # "row", "perimeter", "open"
    gap_m: float  # from the row's head line to the next row's head line or the face
    mapped: bool = False  # a back-to-back row in the map
    reflector: int = -1  # the perimeter's kind
    occupancy: float = 0.0  # a back-to-back row's
    interlocked: bool = True  # angled back-to-back: lines parallel (else mirrored)

    @property
    def head_room_m(self) -> float:
        """How far a bumper may reach past the head line before touching what is there (back
        to back: half the gap, the other row's bumpers have the other half)."""
        if self.kind == "open":
            return OPEN_HEAD_ROOM_M
        return self.gap_m / 2 if self.kind == "row" else self.gap_m

    @property
    def head_curb(self) -> bool:
        return self.kind != "row" or self.gap_m > RAISED_DIVIDER_M

    def as_dict(self) -> dict:
        d = {"kind": self.kind, "gap_m": round(self.gap_m, 3)}
        if self.kind == "row":
            d.update(mapped=self.mapped, occupancy=round(self.occupancy, 3))
            d["interlocked"] = self.interlocked
        if self.kind == "perimeter":
            d["reflector"] = {KIND_HEDGE: "hedge", KIND_FENCE: "fence", KIND_WALL: "wall"}[
                self.reflector
            ]
        return d


def draw_backdrop(rng: np.random.Generator, occupancy: float) -> Backdrop:
    kind = _pick(rng, BACKDROP_SHARES)
    if kind == "row":
        occ = float(np.clip(occupancy + rng.normal(0.0, BACK_ROW_OCCUPANCY_SPREAD), 0.2, 0.95))
        return Backdrop(
            "row",
            float(rng.uniform(*BACK_TO_BACK_GAP_M)),
            bool(rng.random() < BACK_ROW_MAPPED),
            occupancy=occ,
            interlocked=bool(rng.random() < BACK_ROW_INTERLOCKED),
        )
    if kind == "perimeter":
        return Backdrop(
            "perimeter", float(rng.uniform(*PERIMETER_GAP_M)), reflector=_pick(rng, PERIMETER_KINDS)
        )
    return Backdrop("open", 0.0)


def lay_perimeter(
    L: Layout, F: Frame, rng, x0: float, x1: float, y_face: float, kind: int, away: float = -1.0
) -> int:
    """A hedge, wall or fence whose near face runs along y = y_face from x0 to x1, its body
    on the ``away`` side. Returns the pieces laid."""
    thick = float(rng.uniform(*EXTENDED[kind][0]))
    y_c = y_face + away * thick / 2
    return L.extended(F, kind, x0, y_c, x1, y_c, rng, thickness_m=thick)


def lay_strip_trees(L: Layout, F: Frame, rng, x0: float, x1: float, y: float) -> int:
    """Trees planted along a strip at y from x0 to x1."""
    n = 0
    x = x0 + float(rng.uniform(0.0, STRIP_TREE_SPACING_M[0]))
    while x < x1:
        L.reflector(F, KIND_TREE, x, y + rng.normal(0.0, 0.1), rng)
        n += 1
        x += float(rng.uniform(*STRIP_TREE_SPACING_M))
    return n


def lay_island(
    L: Layout,
    F: Frame,
    rng,
    x_lo: float,
    x_hi: float,
    y_lo: float,
    y_hi: float,
    pole: bool,
    avoid: list[tuple[float, float]] = (),
) -> int:
    """Shrubs (and a light pole at the centre, if ``pole``) on an island spanning the local
    box; the shrubs keep clear of each other, of the pole and of the ``avoid`` points (what
    already stands there). Returns the shrubs laid."""
    xc, yc = 0.5 * (x_lo + x_hi), 0.5 * (y_lo + y_hi)
    keep_clear = [(float(a), float(b), 0.2) for a, b in avoid]
    if pole and rng.random() < ISLAND_POLE_PROB:
        L.reflector(F, KIND_POLE, xc, yc, rng)
        keep_clear.append((xc, yc, 0.2))
    placed: list[tuple[float, float, float]] = []
    for _ in range(int(rng.integers(ISLAND_BUSHES[0], ISLAND_BUSHES[1] + 1))):
        d = float(rng.uniform(*BUSH_DIAMETER_M))
        r = d / 2
        if x_hi - x_lo < d or y_hi - y_lo < d:
            continue
        for _try in range(8):
            x = float(rng.uniform(x_lo + r, x_hi - r))
            y = float(rng.uniform(y_lo + r, y_hi - r))
            if all(np.hypot(x - a, y - b) > r + c + 0.1 for a, b, c in placed + keep_clear):
                L.bush(F, x, y, d, rng)
                placed.append((x, y, r))
                break
    return len(placed)


def lay_frontage(
    L: Layout,
    F: Frame,
    rng,
    curb_y: float,
    away: float,
    x_from: float,
    x_to: float,
    cuts: list[tuple[float, float]],
    sidewalk_m: tuple[float, float],
) -> dict:
    """A street side's frontages behind the curb at y = curb_y (``away``: the sign of y
    going away from the street), property by property from x_from to x_to; no face
    across a curb cut (a driveway, a cross street) or the sidewalk band (distances behind
    the curb). Returns the metres of each kind laid."""
    out = {"hedge": 0.0, "fence": 0.0, "wall": 0.0}
    names = {KIND_HEDGE: "hedge", KIND_FENCE: "fence", KIND_WALL: "wall"}
    x = x_from
    while x < x_to:
        w = float(rng.uniform(*FRONTAGE_M))
        kind = _pick(rng, FRONTAGE_KINDS)
        near = float(rng.uniform(*FRONTAGE_SETBACK_M))
        thick = float(rng.uniform(*EXTENDED[kind][0])) if kind is not None else 0.0
        a, b = x, min(x + w - PROPERTY_GAP_M, x_to)
        x += w
        if kind is None:
            continue
        sw_lo, sw_hi = sidewalk_m
        if near + thick > sw_lo and near < sw_hi:  # it would stand on the sidewalk
            if sw_lo - near >= MIN_THICKNESS_M:
                thick = sw_lo - near  # a trimmed hedge between the tree lawn and the walk
            else:
                near = sw_hi  # at the back of the walk
        y_c = curb_y + away * (near + thick / 2)
        for lo, hi in _split(a, b, cuts):
            if hi - lo < 1.0:
                continue
            L.extended(F, kind, lo, y_c, hi, y_c, rng, thickness_m=thick)
            out[names[kind]] += hi - lo
    return out


def _split(a: float, b: float, cuts: list[tuple[float, float]]) -> list[tuple[float, float]]:
    """[a, b] less the cuts (each widened by the property gap)."""
    parts = [(a, b)]
    for c0, c1 in cuts:
        c0, c1 = c0 - PROPERTY_GAP_M, c1 + PROPERTY_GAP_M
        nxt = []
        for lo, hi in parts:
            if c1 <= lo or c0 >= hi:
                nxt.append((lo, hi))
                continue
            if c0 > lo:
                nxt.append((lo, c0))
            if c1 < hi:
                nxt.append((c1, hi))
        parts = nxt
    return parts
