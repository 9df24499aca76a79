"""Key expressions of the fleet bus (layout version 1; see docs/fleet.md).

Everything a UAV publishes sits under its own key space `sunpatrol/<fleet>/uav/<id>/...`, so
a zenoh access-control rule "UAV k may put only under uav/k/**" is enough to stop one UAV from
speaking for another, and the receiver can check that the id inside a payload is the id in its
key. The `<fleet>` segment lets several runs share one network without hearing each other.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from enum import Enum

ROOT = "sunpatrol"
KEY_LAYOUT_VERSION = 1

_FLEET_RE = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")
_MAX_ID = 2**31 - 1


class Kind(Enum):
    """What a key carries; the payload's `type` must agree with it."""

    UAV_STATE = "uav_state"
    CLAIM = "claim"
    VISIT = "visit"
    VISIT_LOG = "visit_log"
    TARGET_STATE = "target_state"


@dataclass(frozen=True)
class ParsedKey:
    """A concrete key split into its parts. `owner_uav_id` is the UAV whose key space it is
    (None for target keys); `target_id` is set for target, visit and visit-log keys."""

    kind: Kind
    owner_uav_id: int | None
    target_id: int | None


def check_fleet_name(fleet: str) -> str:
    if not _FLEET_RE.match(fleet):
        raise ValueError(f"fleet name {fleet!r}: use 1-64 letters, digits, '_', '-' or '.'")
    return fleet


def _check_id(value: int, what: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value <= _MAX_ID:
        raise ValueError(f"{what} must be an integer in [0, {_MAX_ID}], got {value!r}")
    return value


def fleet_prefix(fleet: str) -> str:
    return f"{ROOT}/{check_fleet_name(fleet)}"


def everything(fleet: str) -> str:
    return f"{fleet_prefix(fleet)}/**"


def uav_space(fleet: str, uav_id: int) -> str:
    return f"{fleet_prefix(fleet)}/uav/{_check_id(uav_id, 'uav id')}/**"


def uav_state(fleet: str, uav_id: int) -> str:
    return f"{fleet_prefix(fleet)}/uav/{_check_id(uav_id, 'uav id')}/state"


def claim(fleet: str, uav_id: int) -> str:
    return f"{fleet_prefix(fleet)}/uav/{_check_id(uav_id, 'uav id')}/claim"


def visit(fleet: str, uav_id: int, target_id: int) -> str:
    return (f"{fleet_prefix(fleet)}/uav/{_check_id(uav_id, 'uav id')}/visit/"
            f"{_check_id(target_id, 'target id')}")


def visit_log(fleet: str, uav_id: int, target_id: int) -> str:
    return (f"{fleet_prefix(fleet)}/uav/{_check_id(uav_id, 'uav id')}/ledger/"
            f"{_check_id(target_id, 'target id')}")


def target_space(fleet: str) -> str:
    return f"{fleet_prefix(fleet)}/target/**"


def target_state(fleet: str, target_id: int) -> str:
    return f"{fleet_prefix(fleet)}/target/{_check_id(target_id, 'target id')}/state"


# Liveliness tokens live in their own branch so a data subscriber never sees them.
def alive_uav(fleet: str, uav_id: int) -> str:
    return f"{fleet_prefix(fleet)}/alive/uav/{_check_id(uav_id, 'uav id')}"


def alive_uavs(fleet: str) -> str:
    return f"{fleet_prefix(fleet)}/alive/uav/*"


def alive_targets(fleet: str) -> str:
    return f"{fleet_prefix(fleet)}/alive/targets"


def _parse_id(text: str) -> int | None:
    # str.isdigit accepts other scripts' digits; ids on the wire are ASCII decimal only.
    if not text or len(text) > 10 or not text.isascii() or not text.isdigit():
        return None
    if len(text) > 1 and text[0] == "0":
        return None
    value = int(text)
    return value if value <= _MAX_ID else None


def parse(fleet: str, key: str) -> ParsedKey | None:
    """The parts of a concrete data key of this fleet, or None if it is not one of ours."""
    prefix = fleet_prefix(fleet) + "/"
    if not key.startswith(prefix):
        return None
    parts = key[len(prefix):].split("/")
    if parts[0] == "uav" and len(parts) >= 3:
        uav_id = _parse_id(parts[1])
        if uav_id is None:
            return None
        if len(parts) == 3 and parts[2] == "state":
            return ParsedKey(Kind.UAV_STATE, uav_id, None)
        if len(parts) == 3 and parts[2] == "claim":
            return ParsedKey(Kind.CLAIM, uav_id, None)
        if len(parts) == 4 and parts[2] in ("visit", "ledger"):
            target_id = _parse_id(parts[3])
            if target_id is None:
                return None
            kind = Kind.VISIT if parts[2] == "visit" else Kind.VISIT_LOG
            return ParsedKey(kind, uav_id, target_id)
        return None
    if parts[0] == "target" and len(parts) == 3 and parts[2] == "state":
        target_id = _parse_id(parts[1])
        return None if target_id is None else ParsedKey(Kind.TARGET_STATE, None, target_id)
    return None


def parse_alive_uav(fleet: str, key: str) -> int | None:
    prefix = fleet_prefix(fleet) + "/alive/uav/"
    return _parse_id(key[len(prefix):]) if key.startswith(prefix) else None
