"""Addresses pick backends; bad addresses and options get the expected form and a 'did you mean'."""

from __future__ import annotations

import pytest

from drivers.address import parse_address
from drivers.arm.arm_sim import SimArm
from drivers.registry import kind_of, open_device, resolve
from shared.errors import ConfigError


def test_parse_address_parts() -> None:
    a = parse_address("robotiq-ft://dev/ttyUSB0?slave=9&baud=19200")
    assert (a.scheme, a.target, a.options) == ("robotiq-ft", "dev/ttyUSB0", {"slave": "9", "baud": "19200"})
    assert parse_address("sim://camera/left").segments == ["camera", "left"]


@pytest.mark.parametrize("bad", ["ur10", "sim:/ur10", "://x", "SIM ://x", ""])
def test_malformed_address_shows_the_form(bad: str) -> None:
    with pytest.raises(ConfigError, match="scheme://target"):
        parse_address(bad)


def test_duplicate_option_refused() -> None:
    with pytest.raises(ConfigError, match="twice"):
        parse_address("sim://ur10?rate_hz=125&rate_hz=500")


def test_kinds_from_addresses() -> None:
    assert kind_of(parse_address("sim://ur10")) == "arm"
    assert kind_of(parse_address("sim://camera/depth")) == "camera"
    assert kind_of(parse_address("can://virtual/cell0?node=0x21")) == "toolchanger"


def test_open_device_is_lazy_and_unconnected() -> None:
    drv = open_device("sim://ur10?rate_hz=125")
    assert isinstance(drv, SimArm) and not drv.is_connected
    assert drv.features.rate_hz == 125.0 and len(drv.features.joint_names) == 6


def test_unknown_scheme_suggests_the_closest() -> None:
    with pytest.raises(ConfigError) as e:
        resolve("sm://ur10", kind="arm")
    msg = str(e.value)
    assert "did you mean 'sim'" in msg and "sim://ur10" in msg


def test_unknown_scheme_without_kind() -> None:
    with pytest.raises(ConfigError, match="did you mean 'can'"):
        resolve("cann://virtual/cell0?node=0x21")


def test_unknown_sim_device_suggests() -> None:
    with pytest.raises(ConfigError, match="did you mean 'sim://tension'"):
        resolve("sim://tensoin")


def test_unknown_option_suggests() -> None:
    with pytest.raises(ConfigError) as e:
        open_device("sim://ur10?rate_h=500")
    assert "did you mean 'rate_hz'" in str(e.value) and "sim://ur10" in str(e.value)


def test_bad_option_value_says_what_is_expected() -> None:
    with pytest.raises(ConfigError, match="125 \\(CB3\\) or 500"):
        open_device("sim://ur10?rate_hz=200")


def test_unknown_kind() -> None:
    with pytest.raises(ConfigError, match="did you mean 'camera'"):
        resolve("sim://ur10", kind="camra")


def test_sim_camera_name_checked() -> None:
    with pytest.raises(ConfigError, match="left"):
        open_device("sim://camera/middle")


def test_entry_point_backends_are_found(monkeypatch: pytest.MonkeyPatch) -> None:
    """A backend from another package (entry-point group flexcell.drivers) is resolved like a built-in."""
    from importlib.metadata import EntryPoint

    import drivers.registry as reg

    eps = [EntryPoint(name="arm.fakerobot", value="drivers.arm.arm_sim:SimArm", group=reg.ENTRY_POINT_GROUP)]
    monkeypatch.setattr(reg, "entry_points", lambda group: eps if group == reg.ENTRY_POINT_GROUP else [])
    backend, addr = reg.resolve("fakerobot://10.0.0.9")
    assert backend.kind == "arm" and backend.target == "drivers.arm.arm_sim:SimArm" and addr.target == "10.0.0.9"
    bad = [EntryPoint(name="gripper", value="x:Y", group=reg.ENTRY_POINT_GROUP)]
    monkeypatch.setattr(reg, "entry_points", lambda group: bad)
    with pytest.raises(ConfigError, match="<kind>.<scheme>"):
        reg.resolve("sim://ur10")
