"""Sensor configuration from TOML: defaults, files, overrides and errors that name the field."""

from __future__ import annotations

import dataclasses
import math

import pytest

from mavsitl.config import ConfigError, build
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


def test_defaults_are_the_documented_ones():
    c = SensorConfig()
    assert (c.imu.rate_hz, c.mag.rate_hz, c.baro.rate_hz, c.gps.rate_hz) == (250.0, 100.0, 50.0, 10.0)
    assert c.imu.gyro.noise_density_rad_s_per_sqrt_Hz == 3.394e-4
    assert c.imu.gyro.bias_random_walk_rad_s2_per_sqrt_Hz == 3.8785e-5
    assert c.imu.accel.noise_density_m_s2_per_sqrt_Hz == 4e-3
    assert c.imu.accel.bias_random_walk_m_s3_per_sqrt_Hz == 6e-3
    assert c.imu.accel.saturation_m_s2 == pytest.approx(16 * 9.80665)
    assert c.imu.gyro.saturation_rad_s == pytest.approx(math.radians(2000))
    assert c.gps.delay_s == 0.01 and c.gps.fix_type == 3


def test_every_field_has_a_unit_and_a_doc():
    for cls in (AccelConfig, GyroConfig, ImuConfig, MagConfig, BaroConfig, GpsConfig, SensorConfig):
        for f in dataclasses.fields(cls):
            assert f.metadata.get("unit") and f.metadata.get("doc"), f"{cls.__name__}.{f.name}"


def test_load_from_file_with_sensors_table_and_overrides(tmp_path):
    p = tmp_path / "run.toml"
    p.write_text("[sensors.gps]\ndelay_s = 0.2\nrate_hz = 5.0\n"
                 "[sensors.imu.gyro]\nbias_correlation_time_s = inf\n")
    c = load_sensor_config(p, {"gps": {"rate_hz": 20.0}, "baro": {"temperature_offset_K": -5.0}})
    assert (c.gps.delay_s, c.gps.rate_hz, c.baro.temperature_offset_K) == (0.2, 20.0, -5.0)
    assert math.isinf(c.imu.gyro.bias_correlation_time_s)
    assert c.imu.rate_hz == 250.0
    assert load_sensor_config(None) == SensorConfig()


@pytest.mark.parametrize("table,field,expected", [
    ({"imu": {"gyro": {"noise_density_rad_s_per_sqrt_Hz": -1.0}}}, "imu.gyro.noise_density_rad_s_per_sqrt_Hz",
     ">= 0"),
    ({"mag": {"rate_hz": 0.0}}, "mag.rate_hz", "> 0"),
    ({"gps": {"rate": 10.0}}, "gps.rate", "unknown key"),
    ({"baro": {"pressure_noise_sigma_Pa": "big"}}, "baro.pressure_noise_sigma_Pa", "a number"),
    ({"imu": {"mount_position_frd_m": [0.1, 0.0]}}, "imu.mount_position_frd_m", "3 values"),
])
def test_bad_configuration_names_the_field(table, field, expected):
    with pytest.raises(ConfigError) as exc:
        build(SensorConfig, table, file="x.toml")
    msg = str(exc.value)
    assert msg.startswith("x.toml: field '" + field + "'") and expected in msg


def test_bad_field_in_a_file_names_file_and_full_path(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text("[sensors.imu]\nrate_hz = -250.0\n")
    with pytest.raises(ConfigError, match=r"bad\.toml: field 'sensors\.imu\.rate_hz': expected a rate"):
        load_sensor_config(p)


def test_run_sensors_airframe_table_then_sensors_file(tmp_path):
    from importlib import resources

    from mavsitl.physics.airframe import load_airframe
    from mavsitl.sensors.config import sensor_config_for_run

    airframe = tmp_path / "af.toml"
    airframe.write_text((resources.files("mavsitl.airframes") / "iris.toml").read_text()
                        + "\n[sensors.mag]\nrate_hz = 50.0\n[sensors.baro]\nrate_hz = 25.0\n")
    assert load_airframe(airframe).name == "iris"  # the airframe loader leaves [sensors] to the suite
    cfg = sensor_config_for_run(airframe, None)
    assert (cfg.mag.rate_hz, cfg.baro.rate_hz, cfg.gps.rate_hz) == (50.0, 25.0, 10.0)
    run = tmp_path / "run.toml"
    run.write_text("[baro]\nrate_hz = 20.0\n")
    cfg = sensor_config_for_run(airframe, run)
    assert (cfg.mag.rate_hz, cfg.baro.rate_hz) == (50.0, 20.0)
    run.write_text("[baro]\nrate_hz = 0.0\n")
    with pytest.raises(ConfigError, match=r"run\.toml: field 'baro\.rate_hz'"):
        sensor_config_for_run(airframe, run)
    airframe.write_text(airframe.read_text().replace("rate_hz = 25.0", "rate_hz = -1.0"))
    with pytest.raises(ConfigError, match=r"af\.toml: field 'sensors\.baro\.rate_hz'"):
        sensor_config_for_run(airframe, None)
