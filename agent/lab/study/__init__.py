"""The seed paper's evaluation, reproduced on simulated or recorded trips (`parkagent study`).

One module per part: ``data`` (trips simulated, replayed, with their truth), ``stepone``
(the step-one clustering models compared), ``bandwidth`` (the sweep of the mean-shift
bandwidth), ``steps`` (one step against two), ``segments`` (per-segment error rates and
their regression on speed), ``paper`` (the paper's numbers beside ours), ``figures`` (the
pictures), ``report`` (the Markdown), ``run`` (the whole study in order).
"""

# Simulated trips per scene in a full study (the paper had twelve pilot trips and three days
# of tests; six seeds per scene keep the full study within a few minutes on two cores).
DEFAULT_SEEDS = 6
