"""Fuzzing of every parser and decoder that outsiders' bytes reach (issue 16, item 2).

The lab's tool, not the car's: ``python -m agent.lab.fuzz`` (the long run) and
tests/test_fuzz.py (the smoke run, a few hundred inputs a target with fixed seeds) run
the same targets, ``agent.lab.fuzz.targets``. Inputs come from hypothesis strategies: real
inputs (``agent.lab.fuzz.seeds``: frames the radar profile encodes, NMEA a receiver writes,
signed messages) mutated byte by byte and line by line, and values built from scratch.

The invariant, for every input: the target returns, or raises the project's own error
(``agent.model.errors.InputError``); what it skips it counts. Anything else is a defect: a
foreign exception, a per-input time limit passed (a hang), memory beyond the process's
limit (MemoryError under RLIMIT_AS), or a target's own check failing (the two candump
readers disagreeing, an internal parser error counted, a message accepted that the
fusion then could not process). Needs hypothesis (the ``test`` extra).
"""
