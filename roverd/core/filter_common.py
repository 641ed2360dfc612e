"""What every filter path and the measurements share: the state indices, the float array type, the gate kind.

A leaf: core/ekf.py, core/ekf2d.py and core/measurement.py import it, it imports none of them.
"""

from __future__ import annotations

from enum import Enum, IntEnum

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


class StateMember(IntEnum):
    """Index of each state variable (robot_localization's StateMemberX ... StateMemberAz)."""

    X = 0
    Y = 1
    Z = 2
    ROLL = 3
    PITCH = 4
    YAW = 5
    VX = 6
    VY = 7
    VZ = 8
    VROLL = 9
    VPITCH = 10
    VYAW = 11
    AX = 12
    AY = 13
    AZ = 14


STATE_SIZE = 15


class Gate(Enum):
    """How a measurement's mahalanobis_threshold is read."""

    # threshold is a probability p in (0, 1]: reject when d^2 >= chi2.ppf(p, dim); p = 1 (or inf) never rejects
    CHI2 = "chi2"
    # robot_localization parity (its issue #630): reject when d^2 >= threshold^2 whatever the dimension
    SIGMA = "sigma"
