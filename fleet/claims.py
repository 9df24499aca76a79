"""Resolving nearest-neighbour claims (Alg. 3) when two UAVs claim the same target.

Every UAV applies the same deterministic rule to the same bus view, so they agree without a
round of messages: among the claims of UAVs that are alive, the earliest expected intercept
wins, ties go to the lower UAV id. The losers are the conflicting claims: their UAVs must pick
again (and the bus counts them, `FleetBus.claim_conflicts`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable, Mapping

from fleet.schema import Claim


@dataclass(frozen=True)
class ClaimResolution:
    winners: Mapping[int, Claim]      # target id -> the claim that holds it
    losers: tuple[Claim, ...]         # claims beaten by another UAV's claim on the same target

    def holder(self, target_id: int) -> int | None:
        claim = self.winners.get(target_id)
        return None if claim is None else claim.uav_id

    def lost(self, uav_id: int) -> bool:
        return any(c.uav_id == uav_id for c in self.losers)


def _rank(claim: Claim) -> tuple[float, int]:
    assert claim.intercept_t_s is not None
    return (claim.intercept_t_s, claim.uav_id)


def resolve_claims(claims: Iterable[Claim], alive_uavs: frozenset[int]) -> ClaimResolution:
    """Winners and losers among the latest claim of each UAV (a released claim, with
    `target_id` None, holds nothing; claims of UAVs not alive are ignored)."""
    winners: dict[int, Claim] = {}
    losers: list[Claim] = []
    for claim in sorted((c for c in claims if c.uav_id in alive_uavs and c.target_id is not None),
                        key=_rank):
        if claim.target_id in winners:
            losers.append(claim)
        else:
            winners[claim.target_id] = claim
    return ClaimResolution(winners, tuple(losers))
