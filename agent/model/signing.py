"""The car's side of signing: a vehicle's key from its key file, and the function that signs
its messages (HMAC-SHA256, docs/formats.md §10 (signing and keys)). The live agent signs
before any sink sees a message; ``parkagent replay --key`` signs a recorded trip's messages
the same way, so that the fusion service takes both."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from agent.model.auth import load_keys, sign
from agent.model.errors import InputError


def message_signer(key_file: str | Path, vehicle_id: str) -> Callable[[dict], dict]:
    """The HMAC signer for this vehicle's messages, from a key file in the fusion service's
    format (agent/model/auth.py): the entry under the vehicle's own id. A key file without
    it is refused at start rather than sending messages the service would reject."""
    keys = load_keys(key_file)
    if vehicle_id not in keys:
        raise InputError(
            key_file,
            f"no key for vehicle {vehicle_id!r} (has: {', '.join(sorted(keys)) or 'none'})",
        )
    key = keys[vehicle_id]
    return lambda msg: sign(msg, key)
