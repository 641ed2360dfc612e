"""Every bus topic of the daemon, with its message type, so publishers and subscribers agree by construction."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Generic, TypeVar

from roverd.messages import (
    ArduinoHealth,
    ArduinoStatus,
    CmdVel,
    DriveStatus,
    EncoderTicks,
    FusedState,
    FusionStatus,
    GpsFix,
    HostPower,
    ImuSample,
    MotorCmd,
    PhoneHealth,
    SafetyState,
    SimTruth,
    SonarEcho,
    SonarRange,
    SonarScan,
    SweepCmd,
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
DRIVE_STATUS = TopicName("drive/status", DriveStatus)
ODOM_WHEEL = TopicName("odom/wheel", WheelOdom)
SONAR_RANGE = TopicName("sonar/range", SonarRange)
SONAR_SCAN = TopicName("sonar/scan", SonarScan)
SONAR_SWEEP = TopicName("sonar/sweep", SweepCmd)
FUSION_LOCAL = TopicName("fusion/local", FusedState)
FUSION_GLOBAL = TopicName("fusion/global", FusedState)
FUSION_STATUS = TopicName("fusion/status", FusionStatus)
SAFETY_STATE = TopicName("safety/state", SafetyState)
SIM_TRUTH = TopicName("sim/truth", SimTruth)
LINK_ARDUINO = TopicName("link/arduino", ArduinoHealth)
LINK_PHONE = TopicName("link/phone", PhoneHealth)
HOST_POWER = TopicName("host/power", HostPower)

ALL: tuple[TopicName[object], ...] = (
    ARDUINO_ENCODERS,
    ARDUINO_SONAR,
    ARDUINO_STATUS,
    PHONE_IMU,
    PHONE_GPS,
    CMD_VEL,
    WHEEL_TARGETS,
    MOTOR_CMD,
    DRIVE_STATUS,
    ODOM_WHEEL,
    SONAR_RANGE,
    SONAR_SCAN,
    SONAR_SWEEP,
    FUSION_LOCAL,
    FUSION_GLOBAL,
    FUSION_STATUS,
    SAFETY_STATE,
    SIM_TRUTH,
    LINK_ARDUINO,
    LINK_PHONE,
    HOST_POWER,
)  # type: ignore[assignment]
