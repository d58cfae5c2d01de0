"""Tests of jointguard/can_bus.py: the bus is chosen by python-can configuration only."""

from __future__ import annotations

import pytest

from jointguard.can_bus import DEFAULT_PORT, bus_config, open_bus, remote_channel, remote_config


def test_default_is_the_loopback_bus_server():
    assert bus_config() == {"interface": "remote", "channel": f"ws://127.0.0.1:{DEFAULT_PORT}/"}
    assert remote_config(5000) == {"interface": "remote", "channel": "ws://127.0.0.1:5000/"}


def test_interface_and_channel_pass_through():
    """socketcan/vcan0 is what a Linux box with vcan uses (not testable here: no AF_CAN)."""
    assert bus_config("socketcan", "vcan0") == {"interface": "socketcan", "channel": "vcan0"}
    assert bus_config("virtual", "x") == {"interface": "virtual", "channel": "x"}


def test_config_file_in_python_cans_format(tmp_path):
    path = tmp_path / "bus.ini"
    path.write_text("[default]\ninterface = virtual\nchannel = from-file\n\n[ur5]\ninterface = remote\n"
                    "channel = ws://127.0.0.1:5001/\n")
    assert bus_config(config_file=path)["channel"] == "from-file"
    config = bus_config(config_file=path, context="ur5")
    assert (config["interface"], config["channel"]) == ("remote", "ws://127.0.0.1:5001/")
    bus = open_bus(bus_config(config_file=path))
    bus.shutdown()


@pytest.mark.parametrize("kwargs, message", [
    ({"interface": "udp_multicast"}, "leaves the loopback"),
    ({"interface": "no-such-bus"}, "expected one of"),
    ({"channel": "vcan0"}, "without --interface"),
    ({"interface": "virtual", "config_file": "x.ini"}, "one or the other"),
    ({"config_file": "/nonexistent/bus.ini"}, "no such file"),
])
def test_bad_choices_are_one_line_errors(kwargs, message):
    with pytest.raises(ValueError, match=message) as info:
        bus_config(**kwargs)
    assert "\n" not in str(info.value)


def test_unreachable_bus_names_itself():
    with pytest.raises(ValueError, match="cannot open the CAN bus .*ws://127.0.0.1:1/"):
        open_bus(remote_config(1))
    with pytest.raises(ValueError, match="port 0"):
        remote_channel(0)
