"""Shared fixtures. Presets are frozen dataclasses, so no test can leak a modified preset into another."""

from __future__ import annotations

import pytest

from mavsitl.physics.airframe import load_airframe, preset_names


@pytest.fixture(params=preset_names())
def preset(request):
    return load_airframe(request.param)
