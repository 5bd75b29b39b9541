"""What is parked: the US fleet's cars, and the vehicles a lot or a street also holds.

Footprints (length, width in m) are real models' outlines; the mean RCS (dBsm, 24 GHz, seen
from the front or the rear) grows with the body's size. ``draw_car`` is the plain fleet the
scenes have always parked; ``draw_parked`` adds what real places also hold (long pickups and
full-size vans that overhang a stall, motorcycles, on a street a box truck) at a place's
own shares (``VehicleMix``), drawn per scene from the ranges below.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from agent.sim.world import KIND_CAR, KIND_MOTORCYCLE, KIND_TRUCK

# (name, share, L range, W range, mean RCS dBsm).
CAR_CATALOG = (
    ("compact", 0.28, (3.90, 4.65), (1.70, 1.80), 8.0),
    ("sedan", 0.25, (4.70, 4.95), (1.80, 1.87), 10.0),
    ("suv", 0.30, (4.50, 5.05), (1.83, 2.00), 12.0),
    ("pickup", 0.11, (5.35, 5.95), (1.90, 2.06), 14.0),
    ("minivan", 0.06, (5.10, 5.20), (1.96, 2.00), 13.0),
)
# Crew-cab long-bed pickups (F-250, Ram 2500: 6.2-6.6 m; a half-ton crew cab with the long
# bed 6.1 m) and full-size vans (Transit / Sprinter / Express, 5.5-6.0 m; extended 6.4 m):
# longer than a 5.5 m stall.
LONG_VEHICLES = (
    ("long-pickup", 0.55, (5.90, 6.50), (2.01, 2.11), 15.0),
    ("van", 0.45, (5.50, 6.40), (2.02, 2.10), 16.0),
)
# A 14-26 ft box truck (a rental or a delivery truck): overall 6.5-9.5 m, 2.3-2.5 m wide; a
# flat steel box is a strong reflector.
BOX_TRUCK_L_M = (6.5, 9.5)
BOX_TRUCK_W_M = (2.30, 2.50)
BOX_TRUCK_RCS_DBSM = 20.0
# Motorcycles: 2.0-2.3 m long, 0.75-0.95 m wide (handlebars); a small, sparse target: the
# engine, wheels and rider-less frame give a few dBsm, far below a car's.
MOTORCYCLE_L_M = (2.00, 2.30)
MOTORCYCLE_W_M = (0.75, 0.95)
MOTORCYCLE_RCS_DBSM = 2.0
RCS_SPREAD_DB = 1.5  # one vehicle's mean RCS about its type's (trim, paint, aspect)

# The shares of a place's parked vehicles that are not plain cars, drawn per scene:
# motorcycles are ~3 % of US registrations but parked far less in winter and far more near a
# campus in summer; long pickups and vans 3-12 % of a lot's vehicles (more at a workplace,
# fewer at a mall); box trucks a few in a hundred kerbside vehicles on a commercial street.
MOTORCYCLE_SHARE = (0.01, 0.06)
LONG_VEHICLE_SHARE = (0.03, 0.12)
BOX_TRUCK_SHARE_STREET = (0.0, 0.05)


@dataclass(frozen=True)
class Parked:
    """One vehicle to park: its kind, footprint and mean RCS."""

    kind: int
    length_m: float
    width_m: float
    rcs_dbsm: float
    name: str


@dataclass(frozen=True)
class VehicleMix:
    """A place's shares of vehicles that are not plain cars (all zero: the plain fleet)."""

    motorcycle: float = 0.0
    long_vehicle: float = 0.0
    box_truck: float = 0.0

    @staticmethod
    def draw(rng: np.random.Generator, street: bool) -> VehicleMix:
        return VehicleMix(
            float(rng.uniform(*MOTORCYCLE_SHARE)),
            float(rng.uniform(*LONG_VEHICLE_SHARE)),
            float(rng.uniform(*BOX_TRUCK_SHARE_STREET)) if street else 0.0,
        )


def _from_catalog(rng: np.random.Generator, catalog) -> tuple[str, float, float, float]:
    shares = np.array([c[1] for c in catalog])
    c = catalog[int(rng.choice(len(catalog), p=shares / shares.sum()))]
    return c[0], float(rng.uniform(*c[2])), float(rng.uniform(*c[3])), float(c[4])


def draw_car(rng: np.random.Generator) -> tuple[float, float, float]:
    """(length, width, rcs) of a random car of the fleet."""
    _, length, width, rcs = _from_catalog(rng, CAR_CATALOG)
    return length, width, rcs + float(rng.normal(0.0, RCS_SPREAD_DB))


def draw_special(rng: np.random.Generator, mix: VehicleMix) -> Parked | None:
    """A vehicle that is not a plain car, at the mix's shares; None for a plain car (the
    caller parks the car it drew from its own stream, so that the plain fleet's draws stay
    what they are without the mix)."""
    u = float(rng.random())
    if u < mix.motorcycle:
        return Parked(
            KIND_MOTORCYCLE,
            float(rng.uniform(*MOTORCYCLE_L_M)),
            float(rng.uniform(*MOTORCYCLE_W_M)),
            MOTORCYCLE_RCS_DBSM + float(rng.normal(0.0, RCS_SPREAD_DB)),
            "motorcycle",
        )
    u -= mix.motorcycle
    if u < mix.box_truck:
        return Parked(
            KIND_TRUCK,
            float(rng.uniform(*BOX_TRUCK_L_M)),
            float(rng.uniform(*BOX_TRUCK_W_M)),
            BOX_TRUCK_RCS_DBSM + float(rng.normal(0.0, RCS_SPREAD_DB)),
            "box-truck",
        )
    u -= mix.box_truck
    if u < mix.long_vehicle:
        name, length, width, rcs = _from_catalog(rng, LONG_VEHICLES)
        return Parked(KIND_CAR, length, width, rcs + float(rng.normal(0.0, RCS_SPREAD_DB)), name)
    return None


def draw_parked(rng: np.random.Generator, mix: VehicleMix) -> Parked:
    """A vehicle of the place's mix: mostly the plain fleet."""
    special = draw_special(rng, mix)
    if special is not None:
        return special
    length, width, rcs = draw_car(rng)
    return Parked(KIND_CAR, length, width, rcs, "car")
