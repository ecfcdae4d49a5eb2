"""What one message may ask of the fusion service: documented maxima, checked on arrival.

The wire format's own bounds are generous (a Profile may carry 2²⁰ points, a SweepDone any
range of sequence numbers) so that it can carry what a future scanner makes; the service admits
less, so that no single well-formed message can stall it or fill its memory. Measured before
these limits: one SweepDone claiming sequence numbers 0 … 2·10⁷ froze ingest and status for
≈ 57 s (+1.5 GB), three Profiles of 1,048,576 points took the map from 3,738 to 3,149,466
voxels (+1 GB) and its obstacles from 5 to 0. A message past a limit is a counted reject (the
receiver's ``by_field`` names the limit), never an error that stops anything.

=====================  =========  ==========================================================
limit                  value      why
=====================  =========  ==========================================================
message size           256 KiB    a 4,096-point Profile is 57,784 B; status and SweepDone < 1 KiB
points per Profile     4,096      a 640 × 480 camera gives ≤ 640 per line, 1,280 × 960 ≤ 1,280
point range            3 m        every point within 3 m of its robot's ``base_link`` (the
                                  scanner's range is ≤ 1.5 m: SCANNER.md, issue 14's goal 1.2 m)
SweepDone range        10,000     ``last_seq - first_seq + 1``: a sweep is 61 Profiles by default
resend request         10,000     sequence numbers per ``cmd/resend`` (:data:`keys.MAX_SEQS`)
=====================  =========  ==========================================================
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Final

import numpy as np

from triscan.protocol.errors import DecodeError
from triscan.protocol.messages import AnyMessage, Profile, SweepDone

_SQRT3: Final = 3.0**0.5

MAX_MESSAGE_BYTES: Final = 256 * 1024
MAX_PROFILE_POINTS: Final = 4096
MAX_POINT_RANGE_M: Final = 3.0
MAX_SWEEP_SEQS: Final = 10_000


@dataclass(frozen=True, slots=True)
class Limits:
    """The maxima the service admits (defaults: the table above)."""

    message_bytes: int = MAX_MESSAGE_BYTES
    profile_points: int = MAX_PROFILE_POINTS
    point_range_m: float = MAX_POINT_RANGE_M
    sweep_seqs: int = MAX_SWEEP_SEQS

    def check_size(self, n_bytes: int) -> None:
        """Raise DecodeError (field ``size``) for a payload over :attr:`message_bytes`."""
        if n_bytes > self.message_bytes:
            raise DecodeError("size", f"{n_bytes} B is over the service's limit of {self.message_bytes} B")

    def check(self, msg: AnyMessage) -> None:
        """Raise DecodeError naming the limit a decoded message is past; O(points) at most."""
        if isinstance(msg, Profile):
            n = len(msg.points)
            if n > self.profile_points:
                raise DecodeError("points", f"{n} points is over the limit of {self.profile_points} per Profile")
            # no point is farther than √3 × its largest coordinate: most Profiles pass on that alone
            if n and float(np.abs(msg.points).max()) * _SQRT3 > self.point_range_m:
                r2 = np.einsum("ij,ij->i", msg.points, msg.points, dtype=np.float64)
                worst = float(np.sqrt(r2.max()))
                if worst > self.point_range_m:
                    raise DecodeError("points", f"a point {worst:.2f} m from the robot is beyond the scanner's "
                                                f"range (limit {self.point_range_m:g} m)")
        elif isinstance(msg, SweepDone):
            span = msg.last_seq - msg.first_seq + 1
            if msg.last_seq < msg.first_seq or span > self.sweep_seqs:
                raise DecodeError("last_seq", f"a sweep of seqs {msg.first_seq}..{msg.last_seq} ({span}) is over the "
                                              f"limit of {self.sweep_seqs} Profiles")
