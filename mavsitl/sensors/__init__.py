"""Sensor models (IMU, magnetometer, barometer, GPS), their noise toolbox and the sensor suite.

See :mod:`mavsitl.sensors.suite` for the scheduling protocol and :mod:`mavsitl.sensors.config` for
the parameters and their sources.
"""

from mavsitl.sensors.config import (
    AccelConfig,
    BaroConfig,
    GpsConfig,
    GyroConfig,
    ImuConfig,
    MagConfig,
    SensorConfig,
    load_sensor_config,
)
from mavsitl.sensors.samples import BaroSample, GpsSample, ImuSample, MagSample, SensorReadings
from mavsitl.sensors.suite import SensorSuite

__all__ = [
    "AccelConfig", "BaroConfig", "GpsConfig", "GyroConfig", "ImuConfig", "MagConfig", "SensorConfig",
    "load_sensor_config", "BaroSample", "GpsSample", "ImuSample", "MagSample", "SensorReadings",
    "SensorSuite",
]
