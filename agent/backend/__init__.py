"""Cooperative mapping: many probe cars' occupancy messages fused into one parking map.

- ``belief``: the per-stall recursive Bayesian update (pure): a two-state Markov model of
  arrivals and departures decays the belief toward the prior between observations, and
  each observation multiplies in its likelihood from the measured Type I / II rates.
- ``calibration``: those rates per parking kind, from ``parkagent evaluate`` results,
  in a JSON or TOML calibration file (``parkagent calibrate``).
- ``auth``: the HMAC-SHA256 wire form of a signed message, and the per-vehicle key file.
- ``ingest``: validation, forgery and replay rejection, counted per kind; datagram and
  spool-file sources.
- ``store``: the service's state in SQLite (WAL).
- ``geojson`` / ``http``: the fused map as GeoJSON, as a file and over HTTP.
- ``service``: ``parkagent fuse``, all of it in one process.
"""
