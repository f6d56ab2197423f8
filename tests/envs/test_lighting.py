"""Tests of the lighting presets and schedules."""

from __future__ import annotations

import numpy as np
import pytest

from ppl_rl.envs.lighting import LIGHT_PRESETS, LightingSchedule, valid_lighting


def test_static_presets_are_constant():
    for name in ("warm", "cold", "dark"):
        sched = LightingSchedule(name, horizon=50)
        assert sched.is_static
        np.testing.assert_array_equal(sched(0), LIGHT_PRESETS[name].as_array())
        np.testing.assert_array_equal(sched(49), sched(0))


def test_schedules_interpolate_between_presets():
    warm, cold, dark = (LIGHT_PRESETS[n].as_array() for n in ("warm", "cold", "dark"))
    two = LightingSchedule("warm->cold", horizon=100)
    np.testing.assert_allclose(two(0), warm)
    np.testing.assert_allclose(two(50), 0.5 * (warm + cold))
    np.testing.assert_allclose(two(100), cold)
    np.testing.assert_allclose(two(1000), cold)  # clamped past the horizon
    three = LightingSchedule("warm->cold->dark", horizon=100)
    np.testing.assert_allclose(three(50), cold)
    np.testing.assert_allclose(three(75), 0.5 * (cold + dark))
    np.testing.assert_allclose(three(100), dark)


def test_unknown_lighting_lists_valid_values():
    with pytest.raises(ValueError) as err:
        LightingSchedule("disco", horizon=10)
    for name in valid_lighting():
        assert name in str(err.value)
    with pytest.raises(ValueError, match="horizon"):
        LightingSchedule("warm", horizon=0)
