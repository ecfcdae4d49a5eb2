"""What the three calibration fits share: :class:`CalibrationError`, the refusal every fit raises.

The fits themselves: :mod:`triscan.agent.calib_intrinsics` (the camera, from chessboard views),
:mod:`triscan.agent.calib_laser` (the laser plane) and :mod:`triscan.agent.calib_joint` (the
bending joint's encoder zero and hinge offset).
"""

from __future__ import annotations

from triscan.protocol.errors import TriscanError

__all__ = ["CalibrationError"]



class CalibrationError(TriscanError, ValueError):
    """Calibration data that cannot support the fit asked for.

    Parameters
    ----------
    step : str
        ``"intrinsics"``, ``"laser"`` or ``"joint"``.
    reason : str
        What was found, with the numbers.
    advice : str
        What to do about it ("move the far target farther", ...).
    """

    def __init__(self, step: str, reason: str, advice: str) -> None:
        super().__init__(f"{step} calibration refused: {reason}; {advice}")
        self.step = step
        self.reason = reason
        self.advice = advice

    def __reduce__(self) -> tuple[type[CalibrationError], tuple[str, str, str]]:
        return (type(self), (self.step, self.reason, self.advice))
