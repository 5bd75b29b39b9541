"""Rows of stalls and the vehicles in them, parked the way people park.

A nose-in row (perpendicular, or angled at 45-70 degrees) is laid in a local frame: x along
the row, the stalls' aisle ends on y = 0, their heads at y = -depth (the row on the right
of a car driving along +x). An angled stall is the parallelogram its paint makes: sides
along the cars' axis, the aisle and head ends parallel to the aisle.

Every car is first drawn square in its stall, a little off centre and off angle, from the
scene's own stream. A place's ``Habits`` (drawn per scene from the ranges below, from a
stream of their own so that without them the plain world is what it always was) then turn
some of them into what real rows hold: a motorcycle, a long pickup or van overhanging the
aisle end, a car over a side line, one pulled past the head line over the curb, one left
short with its tail in the aisle. A car goes over a line only towards a stall no vehicle
takes during the trip, so that no two bodies overlap; its neighbour's truth then follows
agent.sim.stall_truth.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from agent.sim.layout import FOREVER, Layout
from agent.sim.vehicles import VehicleMix, draw_car, draw_special
from agent.sim.world import KIND_CAR, KIND_MOTORCYCLE, Frame, Stall

# Shares of a place's cars, drawn per scene. Counts of lot use find a few to a tenth of the
# cars touching or straddling a line; many drivers pull in until a tyre touches the curb or
# the wheel stop, so the bumper's 0.8-1.0 m overhang reaches past the head line; a few stop
# short and leave the tail in the aisle.
OVER_LINE_SHARE = (0.03, 0.10)
OVER_HEAD_SHARE = (0.10, 0.35)
SHORT_SHARE = (0.02, 0.08)
# How far: a car's side past the line, from touching it to a third of the next stall; the
# bumper past the head line (front overhang less what the curb leaves); the tail in the aisle.
OVER_LINE_M = (0.15, 0.90)
OVER_HEAD_M = (0.10, 0.80)
SHORT_M = (0.20, 0.80)
OVER_LINE_YAW_DEG = 3.0  # a car parked across a line is seldom square to it either
# Parallel stalls: a car's bumper past the stall's end line, from a nudge to a metre and more.
OVER_END_M = (0.20, 1.20)
NOSE_IN_PERPENDICULAR = 0.8  # most drivers pull into a perpendicular stall forwards
NOSE_IN_ANGLED = 0.97  # an angled stall off a one-way aisle is hardly ever backed into
MOTORCYCLE_BACKED_IN = 0.7  # riders back in, to ride out forwards
HEAD_CLEARANCE_M = 0.2  # what a driver leaves between the bumper and whatever is behind
# How far a body may stand out into the aisle past the stalls' ends: a lot's 7.3 m two-way
# aisle leaves ~1.8 m between the stall ends and a passing car's side; 0.4 m of that stay
# for the passing driver's wander and nerve.
AISLE_ROOM_M = 1.4


@dataclass(frozen=True)
class Habits:
    """How a place's vehicles are parked, beyond square in the stall (all zero: square)."""

    mix: VehicleMix = VehicleMix()
    over_line: float = 0.0
    over_head: float = 0.0
    short: float = 0.0

    @property
    def active(self) -> bool:
        m = self.mix
        return (
            max(self.over_line, self.over_head, self.short, m.motorcycle, m.long_vehicle)
            + m.box_truck
            > 0
        )

    @staticmethod
    def draw(rng: np.random.Generator, street: bool) -> Habits:
        return Habits(
            VehicleMix.draw(rng, street),
            float(rng.uniform(*OVER_LINE_SHARE)),
            float(rng.uniform(*OVER_HEAD_SHARE)),
            float(rng.uniform(*SHORT_SHARE)),
        )

    def as_dict(self) -> dict:
        m = self.mix
        return {
            "motorcycle_share": round(m.motorcycle, 4),
            "long_vehicle_share": round(m.long_vehicle, 4),
            "box_truck_share": round(m.box_truck, 4),
            "over_line_share": round(self.over_line, 4),
            "over_head_share": round(self.over_head, 4),
            "short_share": round(self.short, 4),
        }


@dataclass
class _Placed:
    """A vehicle decided in a row, laid down once the whole row is known."""

    stall: int  # index within the row
    kind: int
    length: float
    width: float
    rcs: float
    t_on: float
    t_off: float
    head_gap: float  # nose (or tail) short of the head line; < 0: past it
    lat: float  # across the stall, towards the next stall positive
    yaw: float
    nose_in: bool
    over_m: float = 0.0  # wanted: past a side line by this much
    over_side: int = 1
    short_m: float = 0.0  # the tail this far into the aisle instead


def choose_occupied(rng: np.random.Generator, n: int, occupancy: float) -> np.ndarray:
    """Exactly round(occupancy n) stalls occupied, chosen at random."""
    k = int(round(np.clip(occupancy, 0.0, 1.0) * n))
    occ = np.zeros(n, bool)
    occ[rng.choice(n, size=k, replace=False)] = True
    return occ


def occupancy_intervals(
    rng: np.random.Generator,
    occupied_at_start: bool,
    occupancy: float,
    t0: float,
    t1: float,
    turnover_per_h: float,
) -> list[tuple[float, float]]:
    """Occupied intervals of a stall over [t0, t1]: an alternating renewal process with
    ``turnover_per_h`` changes per hour whose long-run occupied share is ``occupancy``.
    Without turnover a stall keeps its state for the whole trip."""
    if turnover_per_h <= 0:
        return [(-FOREVER, FOREVER)] if occupied_at_start else []
    occupancy = float(np.clip(occupancy, 0.05, 0.95))
    cycle_s = 2 * 3600.0 / turnover_per_h  # one arrival and one departure per cycle
    mean_s = {True: cycle_s * occupancy, False: cycle_s * (1 - occupancy)}
    out: list[tuple[float, float]] = []
    state, seg_start, t = occupied_at_start, -FOREVER, t0
    while True:
        t_change = t + float(rng.exponential(mean_s[state]))
        if t_change >= t1:
            if state:
                out.append((seg_start, FOREVER))
            return out
        if state:
            out.append((seg_start, t_change))
        seg_start = t = t_change
        state = not state


def row_depth_m(stall_len_m: float, theta_deg: float) -> float:
    """How far a row's heads lie from its aisle end: the slanted side's reach."""
    return stall_len_m * math.sin(math.radians(theta_deg))


def angled_side_m(theta_deg: float, design_l_m: float = 5.8, design_w_m: float = 2.1) -> float:
    """The length along the cars' axis an angled stall needs so that a design vehicle's
    rectangle (5.8 x 2.1 m, the US design car of stall layouts) fits between the aisle and
    head lines: its depth perpendicular to the aisle is L sin(t) + W cos(t)."""
    t = math.radians(theta_deg)
    return (design_l_m * math.sin(t) + design_w_m * math.cos(t)) / math.sin(t)


def nose_in_row(
    L: Layout,
    F: Frame,
    rng,
    prefix: str,
    n: int,
    stall_w: float,
    occupied: np.ndarray,
    stall_len: float = 5.5,
    t_span: tuple[float, float] = (0.0, 0.0),
    turnover_per_h: float = 0.0,
    occupancy: float = 0.7,
    head_curb: bool = True,
    theta_deg: float = 90.0,
    mapped: bool = True,
    habits: Habits | None = None,
    rng_bg: np.random.Generator | None = None,
    head_room_m: float = 1.0,
    aisle_room_m: float = AISLE_ROOM_M,
) -> list[Stall]:
    """A row of ``n`` stalls ``stall_w`` wide (across the cars' axis) in frame ``F``, the
    slanted sides ``stall_len`` long at ``theta_deg`` to the aisle (90: perpendicular).
    Occupied stalls get a vehicle pulled in to near the head; the head curb is a
    ground-clutter line. ``mapped``: the stalls go into the map (else only their vehicles
    are in the world). ``head_room_m``: the room behind the head line before the next thing
    (a car's bumper goes no closer to it than HEAD_CLEARANCE_M); ``aisle_room_m``: how far
    a body may reach into the aisle past the stalls' ends (a longer one is pulled further
    in, past the head line if need be: traffic has to pass). Returns the row's stalls."""
    t = math.radians(theta_deg)
    sin_t, cos_t = math.sin(t), math.cos(t)
    depth = stall_len * sin_t
    pitch = stall_w / sin_t
    shift = depth * cos_t / sin_t  # how far along the row a head corner lies from its entry
    kind = "perpendicular" if abs(theta_deg - 90.0) < 1e-9 else "angled"
    nose_in_p = NOSE_IN_PERPENDICULAR if kind == "perpendicular" else NOSE_IN_ANGLED
    use_habits = habits is not None and habits.active and rng_bg is not None
    stalls: list[Stall] = []
    placed: list[_Placed] = []
    for i in range(n):
        x0 = i * pitch
        lx = np.array([x0 + shift, x0 + pitch + shift, x0 + pitch, x0])
        ly = np.array([-depth, -depth, 0.0, 0.0])
        px, py = F.xy(lx, ly)  # counter-clockwise
        stall = Stall(f"{prefix}-{i + 1:03d}", kind, np.stack([px, py], -1))
        intervals = occupancy_intervals(rng, bool(occupied[i]), occupancy, *t_span, turnover_per_h)
        stall.occupied = intervals
        stalls.append(stall)
        for t_on, t_off in intervals:
            length, width, rcs = draw_car(rng)
            head_gap = rng.uniform(0.05, 0.6)  # nose (or tail) short of the head line
            lat = float(np.clip(rng.normal(0.0, 0.15), -0.3, 0.3))
            yaw = float(np.clip(rng.normal(0.0, np.radians(2.0)), -0.09, 0.09))
            nose_in = rng.random() < nose_in_p
            p = _Placed(i, KIND_CAR, length, width, rcs, t_on, t_off, head_gap, lat, yaw, nose_in)
            if use_habits:
                _apply_habits(p, habits, rng_bg, stall_w, head_room_m)
            placed.append(p)
    _settle_over_line(placed, n, stall_w)
    base = len(L.stalls)
    if mapped:
        L.stalls.extend(stalls)
    a = np.array([cos_t, -sin_t])  # the cars' axis, from the aisle into the stall
    nrm = np.array([sin_t, cos_t])  # across it, towards the next stall
    for p in placed:
        x0 = p.stall * pitch
        # The nose's centre short of the head line; an angled stall's acute corner comes
        # first, so the centre line stops half the car's width times cos(t) earlier.
        s_nose = (depth - p.head_gap - 0.5 * p.width * abs(cos_t)) / sin_t
        s_c = s_nose - p.length / 2
        # The rear's deepest corner lies half the width times |cos(t)| before its centre.
        rear_corner = 0.5 * p.width * abs(cos_t)
        if p.short_m > 0:
            s_c = (-p.short_m + rear_corner) / sin_t + p.length / 2
        s_rear = s_c - p.length / 2  # the rear face's centre, along the axis
        out = -(s_rear * sin_t - rear_corner)  # how far it reaches into the aisle
        if out > aisle_room_m:
            s_c += (out - aisle_room_m) / sin_t
        cx_l = x0 + pitch / 2 + s_c * a[0] + p.lat * nrm[0]
        cy_l = s_c * a[1] + p.lat * nrm[1]
        h_l = math.atan2(a[1], a[0]) + p.yaw + (0.0 if p.nose_in else math.pi)
        cx, cy = F.xy(cx_l, cy_l)
        L.vehicle(
            p.kind,
            cx,
            cy,
            float(F.heading(h_l)),
            p.length,
            p.width,
            p.rcs,
            p.t_on,
            p.t_off,
            base + p.stall if mapped else -1,
        )
    if head_curb:
        L.curb(F, shift - 0.2, -depth - 0.15, n * pitch + shift + 0.2, -depth - 0.15)
    return stalls


def _apply_habits(p: _Placed, h: Habits, rng, stall_w: float, head_room_m: float) -> None:
    """Turns a square-parked car into what the place's habits make of it (in place)."""
    special = draw_special(rng, h.mix)
    if special is not None:
        p.kind, p.rcs = special.kind, special.rcs_dbsm
        p.length, p.width = special.length_m, special.width_m
        if special.kind == KIND_MOTORCYCLE:
            # Backed in to near the head, anywhere across the stall.
            p.nose_in = bool(rng.random() >= MOTORCYCLE_BACKED_IN)
            p.head_gap = float(rng.uniform(0.2, 1.0))
            room = max(0.0, (stall_w - p.width) / 2 - 0.1)
            p.lat = float(rng.uniform(-room, room))
            return
    u = float(rng.random())
    if u < h.over_line:
        p.over_m = float(rng.uniform(*OVER_LINE_M))
        p.over_side = 1 if rng.random() < 0.5 else -1
        p.yaw += float(np.clip(rng.normal(0.0, math.radians(OVER_LINE_YAW_DEG)), -0.1, 0.1))
    elif u < h.over_line + h.over_head:
        over = min(float(rng.uniform(*OVER_HEAD_M)), head_room_m - HEAD_CLEARANCE_M)
        if over > 0:
            p.head_gap = -over
    elif u < h.over_line + h.over_head + h.short:
        p.short_m = float(rng.uniform(*SHORT_M))


def _settle_over_line(placed: list[_Placed], n: int, stall_w: float) -> None:
    """A car wanted over a line goes over it towards a neighbour no vehicle takes during
    the trip (its wanted side first), else it stays square: no two bodies overlap."""
    taken = {p.stall for p in placed}
    for p in placed:
        if p.over_m <= 0:
            continue
        for side in (p.over_side, -p.over_side):
            j = p.stall + side
            if 0 <= j < n and j not in taken:
                # Its side this far past the line: the offset of its centre across the stall.
                p.lat = side * ((stall_w - p.width) / 2 + p.over_m)
                p.over_side = side
                break
        else:
            p.over_m = 0.0


# ---------------------------------------------------------------- kerbside (parallel)

# A motorcycle in a kerbside stall is backed against the curb at an angle to it (so that it
# can ride out), its rear wheel near the curb, anywhere along the stall.
MOTORCYCLE_CURB_ANGLE_DEG = (55.0, 125.0)  # to the street's direction
SPAN_REAR_GAP_M = (0.15, 0.5)  # a vehicle longer than its stall starts this far into it


@dataclass
class Curbside:
    """A vehicle decided in a kerbside stall (local frame: x along the street, y towards
    the lane), laid down once the whole street is known."""

    stall: int  # index among the street's stalls
    group: int  # stalls of one group (between driveways) are neighbours
    x_stall: float  # where the stall starts
    stall_len: float
    kind: int
    length: float
    width: float
    rcs: float
    cx: float
    cy: float
    yaw: float
    t_on: float
    t_off: float
    span: bool = False  # longer than its stall: wants a free neighbour to reach into
    over_m: float = 0.0  # wanted: the bumper this far past an end line
    over_side: int = 1


def curbside_habits(p: Curbside, h: Habits, rng, curb_y: float) -> None:
    """What the place's habits make of a car parked square at the curb (in place)."""
    special = draw_special(rng, h.mix)
    if special is not None:
        p.kind, p.rcs = special.kind, special.rcs_dbsm
        p.length, p.width = special.length_m, special.width_m
        if special.kind == KIND_MOTORCYCLE:
            a = math.radians(float(rng.uniform(*MOTORCYCLE_CURB_ANGLE_DEG)))
            p.yaw = a
            reach = 0.5 * (p.length * abs(math.sin(a)) + p.width * abs(math.cos(a)))
            p.cy = curb_y + 0.15 + reach
            along = 0.5 * (p.length * abs(math.cos(a)) + p.width * abs(math.sin(a)))
            p.cx = p.x_stall + float(
                rng.uniform(along + 0.3, max(along + 0.3, p.stall_len - along))
            )
            return
        p.cy = curb_y + float(rng.uniform(0.12, 0.45)) + p.width / 2
        room = p.stall_len - p.length
        if room < 0.2:
            p.span = True
        p.cx = p.x_stall + p.stall_len / 2 + float(rng.uniform(-0.4, 0.4)) * max(room, 0.0)
        return
    if float(rng.random()) < h.over_line:
        p.over_m = float(rng.uniform(*OVER_END_M))
        p.over_side = 1 if rng.random() < 0.5 else -1


def settle_curbside(placed: list[Curbside], stall_group: list[int], rng) -> None:
    """Vehicles that reach into a neighbour (longer than their stall, or over an end line)
    do so towards a neighbour of their group (``stall_group``: every stall's) that no
    vehicle takes during the trip; with no such neighbour a long one is shortened to its
    stall less 0.3 m (a shorter van), one over a line stays square."""
    taken = {p.stall for p in placed}
    for p in placed:
        if not (p.span or p.over_m > 0):
            continue
        side = p.over_side if p.over_m > 0 else (1 if rng.random() < 0.5 else -1)
        chosen = 0
        for s in (side, -side):
            j = p.stall + s
            if 0 <= j < len(stall_group) and j not in taken and stall_group[j] == p.group:
                chosen = s
                break
        if chosen == 0:
            if p.span:
                p.length = p.stall_len - 0.3
                p.cx = p.x_stall + p.stall_len / 2
                p.span = False
            p.over_m = 0.0
            continue
        taken.add(p.stall + chosen)  # it reaches in: no second vehicle reaches there too
        if p.span:
            gap = float(rng.uniform(*SPAN_REAR_GAP_M))
            if chosen > 0:
                p.cx = p.x_stall + gap + p.length / 2
            else:
                p.cx = p.x_stall + p.stall_len - gap - p.length / 2
        else:
            end = p.x_stall + (p.stall_len if chosen > 0 else 0.0)
            p.cx = end + chosen * (p.over_m - p.length / 2)
            p.over_side = chosen
