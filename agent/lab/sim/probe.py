"""The simulated probe car: its body and where its six short-range radars and GPS antenna sit.

Modelled on the seed paper's probe (a UMTRI IVBSS sedan, about 4.9 m x 1.85 m, six 80-degree
~10 m SRR): corner radars behind the bumper fascia look out at +-45 degrees (front) and
+-135 degrees (rear), the two side radars at +-90 degrees. Sensor ids 0..5 are the ``s`` of
the CAN ids (0x60A + 0x10 s). The reference point is the body's centroid.
"""

from __future__ import annotations

from agent.model.vehicle import RadarProfileConfig, SensorMount, VehicleConfig

PROBE_LENGTH_M = 4.93
PROBE_WIDTH_M = 1.84
SRR_FOV_DEG = 80.0
SRR_RANGE_M = 10.0

# (id, x forward, y left, yaw): corners sit ~0.2 m inside the bumper's corner, sides at the
# B-pillar line, slightly ahead of the centroid.
_MOUNTS = (
    (0, 2.25, 0.76, 45.0),  # front left
    (1, 2.25, -0.76, -45.0),  # front right
    (2, 0.20, 0.92, 90.0),  # left side
    (3, 0.20, -0.92, -90.0),  # right side
    (4, -2.20, 0.76, 135.0),  # rear left
    (5, -2.20, -0.76, -135.0),  # rear right
)


def probe_vehicle(vehicle_id: str = "sim-probe-01", own_buses: bool = False) -> VehicleConfig:
    """The probe; ``own_buses``: each radar on a CAN bus of its own (can0..can5), as a car
    wires sensors that report more objects than one shared 500 kbit/s bus carries."""
    sensors = tuple(
        SensorMount(
            id=i,
            x_m=x,
            y_m=y,
            yaw_deg=yaw,
            fov_deg=SRR_FOV_DEG,
            range_m=SRR_RANGE_M,
            channel=f"can{i}" if own_buses else None,
        )  # fmt: skip
        for i, x, y, yaw in _MOUNTS
    )
    # The GPS antenna is on the roof, a little behind the centroid.
    return VehicleConfig(
        vehicle_id=vehicle_id,
        antenna_x_m=-0.30,
        antenna_y_m=0.0,
        radar=RadarProfileConfig(),
        sensors=sensors,
    )
