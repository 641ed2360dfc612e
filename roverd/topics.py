"""Every bus topic of the daemon, with its message type, so publishers and subscribers agree by construction."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Generic, TypeVar

from roverd.messages import (
    ArduinoStatus,
    CmdVel,
    EncoderTicks,
    FusedState,
    FusionStatus,
    GpsFix,
    ImuSample,
    MotorCmd,
    SafetyState,
    SimTruth,
    SonarEcho,
    SonarRange,
    SonarScan,
    WheelOdom,
    WheelTargets,
)

T = TypeVar("T")


@dataclass(frozen=True)
class TopicName(Generic[T]):
    """A topic's name and the type of its messages."""

    name: str
    msg_type: type[T]


ARDUINO_ENCODERS = TopicName("arduino/encoders", EncoderTicks)
ARDUINO_SONAR = TopicName("arduino/sonar", SonarEcho)
ARDUINO_STATUS = TopicName("arduino/status", ArduinoStatus)
PHONE_IMU = TopicName("phone/imu", ImuSample)
PHONE_GPS = TopicName("phone/gps", GpsFix)
CMD_VEL = TopicName("cmd/vel", CmdVel)
WHEEL_TARGETS = TopicName("drive/wheel_targets", WheelTargets)
MOTOR_CMD = TopicName("drive/motor_cmd", MotorCmd)
ODOM_WHEEL = TopicName("odom/wheel", WheelOdom)
SONAR_RANGE = TopicName("sonar/range", SonarRange)
SONAR_SCAN = TopicName("sonar/scan", SonarScan)
FUSION_LOCAL = TopicName("fusion/local", FusedState)
FUSION_GLOBAL = TopicName("fusion/global", FusedState)
FUSION_STATUS = TopicName("fusion/status", FusionStatus)
SAFETY_STATE = TopicName("safety/state", SafetyState)
SIM_TRUTH = TopicName("sim/truth", SimTruth)

ALL: tuple[TopicName[object], ...] = (
    ARDUINO_ENCODERS,
    ARDUINO_SONAR,
    ARDUINO_STATUS,
    PHONE_IMU,
    PHONE_GPS,
    CMD_VEL,
    WHEEL_TARGETS,
    MOTOR_CMD,
    ODOM_WHEEL,
    SONAR_RANGE,
    SONAR_SCAN,
    FUSION_LOCAL,
    FUSION_GLOBAL,
    FUSION_STATUS,
    SAFETY_STATE,
    SIM_TRUTH,
)  # type: ignore[assignment]
