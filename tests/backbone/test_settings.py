import pytest

from shared.errors import ConfigError
from shared.settings import load_deployment


def write(tmp_path, text):
    p = tmp_path / "d.toml"
    p.write_text(text)
    return p


def test_shipped_deployment_loads_with_scouting_off():
    dep = load_deployment("deploy/sim.toml")
    assert dep.cell.name == "sim"
    assert dep.zenoh.multicast_scouting is False
    assert dep.router.listen == ["tcp/127.0.0.1:7447"]
    assert dep.devices["arm"] == "sim://ur10"


@pytest.mark.parametrize("text, needle", [
    ('[zenoh]\nconnect = ["127.0.0.1:7447"]\n', "zenoh.connect"),
    ('[zenoh]\nmode = "server"\n', "zenoh.mode"),
    ('[cell]\nname = "a/b"\n', "cell.name"),
    ('[devices]\narm = "ur10"\n', "expected an address like 'sim://ur10'"),
    ('[[process]]\nname = "x"\n', "process.0.kind"),
    ('[[process]]\nname = "x"\nkind = "router"\n[[process]]\nname = "x"\nkind = "heartbeat"\n', "unique"),
    ('[cel]\nname = "x"\n', "cel"),
    ("this is = not toml [", "expected TOML"),
])
def test_errors_name_the_field_and_expected_form(tmp_path, text, needle):
    with pytest.raises(ConfigError, match=needle.replace("[", r"\[")):
        load_deployment(write(tmp_path, text))


def test_missing_file_is_clear(tmp_path):
    with pytest.raises(ConfigError, match="does not exist"):
        load_deployment(tmp_path / "nope.toml")


def test_environment_overrides_file(tmp_path, monkeypatch):
    p = write(tmp_path, '[cell]\nname = "a"\n[devices]\narm = "sim://ur10"\n')
    monkeypatch.setenv("FLEXCELL_CELL__NAME", "line2")
    monkeypatch.setenv("FLEXCELL_ZENOH__CONNECT", '["tcp/127.0.0.1:7500"]')
    dep = load_deployment(p)
    assert dep.cell.name == "line2"
    assert dep.zenoh.connect == ["tcp/127.0.0.1:7500"]
    monkeypatch.setenv("FLEXCELL_ZENOH__CONNECT", '["nonsense"]')
    with pytest.raises(ConfigError, match="zenoh.connect"):
        load_deployment(p)


@pytest.mark.parametrize("path", ["deploy/sim.toml", "deploy/lab.toml"])
def test_every_shipped_device_address_names_a_registered_backend(path):
    """Addresses resolve to a backend of their kind and its options parse (no device is opened)."""
    from drivers.registry import load_class, resolve

    dep = load_deployment(path)
    assert dep.devices
    for name, address in dep.devices.items():
        kind = name.split("_")[0]
        backend, addr = resolve(address, kind)
        cls = load_class(backend)
        unknown = set(addr.options) - set(cls.options_spec)
        assert not unknown, f"{path} devices.{name}: options {unknown} unknown to {backend.target}"
