"""Step 0: radar cycles thinned to the probe's travel. Pure.

An SRR's object list reports a parked car cycle after cycle, 14-20 times a second, from
wherever the probe is. At 10 mph a cycle is 0.3 m of travel: each cycle sees the row from
a new place. Creeping at 1 mph it is 3 cm, and standing at a light or in a queue it is
nothing: the same objects from the same place, cycle after cycle. Such cycles add no
geometry - a cycle 3 cm on says what the one before said - yet every one of them counts in
the mean-shift density (a car seen while the probe stood beside it outweighs the rest of
the row), in the SVM fits and in every per-point step. They are also what makes a segment
hold 30,000 to 50,000 points: a 1 mph pass along a lot row, minutes at a red light.

So each sensor's cycles are kept one per ``min_travel_m`` of travel: the first cycle of
each stretch of that length (all of its detections). At 3.4 mph and above, where a cycle is
0.1 m or more of travel at 15 Hz, every cycle is kept and nothing changes; a slow pass keeps
the density of a 3.4 mph one, which is still three times that of a 10 mph pass. Travel is
the receiver's Doppler speed integrated over time, not the distance between fixes: those
wander by decimetres from fix to fix while the probe stands still.

The detector downstream sees the thinned cycles as the sensor's cycles (its expected
points per car follow from their rate), so its thresholds stay consistent.
"""

from __future__ import annotations

import numpy as np

from agent.car.geo.track_smoothing import cumulative_integral
from agent.car.points import Poses


def keep_by_travel(
    t: np.ndarray, sensor: np.ndarray, poses: Poses, min_travel_m: float
) -> np.ndarray:
    """Which detections (``t``: their cycle's time, ``sensor``) belong to a kept cycle."""
    n = t.shape[0]
    if n == 0 or min_travel_m <= 0 or len(poses) < 2:
        return np.ones(n, dtype=bool)
    v = np.nan_to_num(np.asarray(poses.speed_mps, float), nan=0.0)
    pt = np.asarray(poses.t, float)
    travel_p = cumulative_integral(pt, v)
    # floor of the travel in units of min_travel_m: the stretch each cycle was reported in
    stretch = np.floor(np.interp(t, pt, travel_p) / min_travel_m).astype(np.int64)
    order = np.lexsort((t, stretch, sensor))
    s_o, k_o, t_o = sensor[order], stretch[order], t[order]
    new_group = np.ones(n, dtype=bool)
    new_group[1:] = (s_o[1:] != s_o[:-1]) | (k_o[1:] != k_o[:-1])
    # each (sensor, stretch) group's first time, spread over the group
    first_t = t_o[np.flatnonzero(new_group)][np.cumsum(new_group) - 1]
    keep = np.empty(n, dtype=bool)
    keep[order] = t_o == first_t
    return keep
