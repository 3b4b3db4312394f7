"""Flight modes per autopilot family."""

from __future__ import annotations

import pytest

from swarmgcs.link.modes import (
    Autopilot,
    CopterMode,
    ModeIntent,
    Px4Mode,
    decode_mode,
    mode_command_params,
    resolve_mode,
)

AP, PX4 = Autopilot.ARDUPILOT, Autopilot.PX4


def test_ardupilot_copter_numbers():
    names = ("STABILIZE", "GUIDED", "LOITER", "RTL", "LAND", "BRAKE")
    assert [CopterMode[n].value for n in names] == [0, 4, 5, 6, 9, 17]
    assert decode_mode(AP, 4, 0x81) is CopterMode.GUIDED
    assert decode_mode(AP, 99, 0x81) is None
    assert decode_mode(AP, 4, 0x80) is None  # custom mode flag not set


def test_px4_custom_mode_packs_main_and_sub_mode():
    assert Px4Mode.OFFBOARD.custom_mode == 6 << 16 == 393216
    assert Px4Mode.AUTO_LAND.custom_mode == (4 << 16) | (6 << 24)
    for m in Px4Mode:
        assert decode_mode(PX4, m.custom_mode, 0x01) is m
    assert decode_mode(PX4, (3 << 16) | (7 << 24), 1) is Px4Mode.POSCTL  # stray sub mode
    assert Px4Mode.AUTO_RTL.label == "AUTO.RTL" and Px4Mode.OFFBOARD.label == "OFFBOARD"


def test_intents_resolve_per_family():
    expect = {
        ModeIntent.GUIDED: (CopterMode.GUIDED, Px4Mode.OFFBOARD),
        ModeIntent.LAND: (CopterMode.LAND, Px4Mode.AUTO_LAND),
        ModeIntent.RTL: (CopterMode.RTL, Px4Mode.AUTO_RTL),
        ModeIntent.LOITER: (CopterMode.LOITER, Px4Mode.AUTO_LOITER),
        ModeIntent.BRAKE: (CopterMode.BRAKE, Px4Mode.AUTO_LOITER),
    }
    for intent, (ap, px4) in expect.items():
        assert resolve_mode(AP, intent) is ap
        assert resolve_mode(PX4, intent) is px4
    assert resolve_mode(AP, "guided") is CopterMode.GUIDED
    assert resolve_mode(PX4, "AUTO.LAND") is Px4Mode.AUTO_LAND
    assert resolve_mode(PX4, "guided") is Px4Mode.OFFBOARD
    assert resolve_mode(Autopilot.GENERIC, "LAND") is CopterMode.LAND


def test_wrong_family_or_unknown_name_is_refused():
    with pytest.raises(ValueError, match="PX4"):
        resolve_mode(PX4, CopterMode.GUIDED)
    with pytest.raises(ValueError, match="no flight mode"):
        resolve_mode(AP, "WARP")


def test_set_mode_params():
    assert mode_command_params(CopterMode.BRAKE) == (1.0, 17.0, 0.0)
    assert mode_command_params(Px4Mode.AUTO_RTL) == (1.0, 4.0, 5.0)
    assert Autopilot.from_heartbeat(3) is AP and Autopilot.from_heartbeat(42) is Autopilot.GENERIC
