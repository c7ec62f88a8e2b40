"""The plant interface: what the co-simulation loop needs from a flying (or spinning) body.

Two plants implement it: `fastrot.glider.JSBSimGlider` (JSBSim flying our sailplane) and
`fastrot.turntable.Turntable` (the seed's record-player bench rig, kinematic).

A plant owns one `Truth` object and updates it in place on every `advance`, so the loop can read
it without allocating. Frames and units follow docs/conventions.md.
"""

from __future__ import annotations

import enum

import numpy as np


class PlantStatus(str, enum.Enum):
    """Why a plant stopped, or that it is still running."""

    RUNNING = "running"
    GROUND_IMPACT = "ground_impact"
    DIVERGED = "diverged"


# Layout of Truth.values: (name, first index, shape). One flat buffer lets the co-simulation loop
# record the whole truth with a single row copy per step.
TRUTH_LAYOUT = (
    ("dcm", 0, (3, 3)),  # body (FRD) -> earth (NED): v_ned = dcm @ v_body
    ("body_rate", 9, (3,)),  # inertial angular rate in body axes, rad/s (what a perfect gyro reads)
    ("body_angular_accel", 12, (3,)),  # rad/s^2, for an IMU's lever arm
    ("specific_force", 15, (3,)),  # at the centre of gravity, body axes, m/s^2; level and still: (0, 0, -g)
    ("velocity_ned", 18, (3,)),  # m/s
    ("position_ned", 21, (3,)),  # m from the start point
    ("latitude", 24, ()),  # rad
    ("longitude", 25, ()),  # rad
    ("altitude", 26, ()),  # m above mean sea level
    ("height_agl", 27, ()),  # m above ground
    ("airspeed", 28, ()),  # m/s, true airspeed
    ("alpha", 29, ()),  # rad, angle of attack
    ("beta", 30, ()),  # rad, sideslip
)
TRUTH_SIZE = 31
STANDARD_GRAVITY = 9.80665


class Truth:
    """The true state of the plant at `time`, all of it in one flat float64 buffer `values`.

    Array attributes (`dcm`, `body_rate`, ...) are views into `values`: update them in place
    (`truth.dcm[...] = m`); they cannot be rebound. Scalar attributes read and write the buffer.
    """

    __slots__ = ("time", "values", "dcm", "body_rate", "body_angular_accel", "specific_force",
                 "velocity_ned", "position_ned")

    def __init__(self) -> None:
        self.time = 0.0
        self.values = np.zeros(TRUTH_SIZE)
        for name, start, shape in TRUTH_LAYOUT:
            if shape:
                size = int(np.prod(shape))
                setattr(self, name, self.values[start : start + size].reshape(shape))
        self.dcm[...] = np.eye(3)
        self.specific_force[2] = -STANDARD_GRAVITY

    def __setattr__(self, name, value):
        if name in _ARRAY_FIELDS and hasattr(self, name):
            raise AttributeError(f"Truth.{name} is a view into Truth.values: assign in place ({name}[...] = x)")
        object.__setattr__(self, name, value)


_ARRAY_FIELDS = frozenset(name for name, _, shape in TRUTH_LAYOUT if shape) | {"values"}


def _scalar_property(index: int, doc: str) -> property:
    def get(self: Truth) -> float:
        return self.values[index]

    def set_(self: Truth, value: float) -> None:
        self.values[index] = value

    return property(get, set_, doc=doc)


for _name, _start, _shape in TRUTH_LAYOUT:
    if not _shape:
        setattr(Truth, _name, _scalar_property(_start, _name))


class Plant:
    """Base of the plants: advance in time, expose the truth, take control-surface commands."""

    #: physics time step, s
    dt: float

    def __init__(self) -> None:
        self.truth = Truth()
        self.status = PlantStatus.RUNNING

    def advance(self, time: float) -> PlantStatus:
        """Integrate up to `time` (s) in whole physics steps; update `self.truth`; return the status."""
        raise NotImplementedError

    def set_controls(self, aileron: float, elevator: float, rudder: float) -> None:
        """Control-surface commands, normalised to [-1, 1].

        Signs: positive aileron rolls right, positive elevator pitches the nose *up*, positive rudder
        yaws the nose right. (JSBSim's elevator is nose-down positive; the glider flips it.)
        Plants without surfaces ignore the call.
        """
