"""What a command handler answers: a MAV_RESULT and, when there is one, the reason for the operator."""
from __future__ import annotations

from typing import NamedTuple

from pymavlink.dialects.v20 import common as mavlink

from ..commander import Refused

# Refused.kind -> MAV_RESULT
RESULT_OF_REFUSAL = {"temporarily_rejected": mavlink.MAV_RESULT_TEMPORARILY_REJECTED,
                     "denied": mavlink.MAV_RESULT_DENIED, "failed": mavlink.MAV_RESULT_FAILED}


class Outcome(NamedTuple):
    result: int                  # MAV_RESULT
    text: str | None = None      # sent as STATUSTEXT before the COMMAND_ACK

    @classmethod
    def of_refusal(cls, exc: Refused) -> "Outcome":
        return cls(RESULT_OF_REFUSAL[exc.kind], str(exc))


Outcome.ACCEPTED = Outcome(mavlink.MAV_RESULT_ACCEPTED)
