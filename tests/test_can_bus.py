"""Tests of jointguard/can_bus.py: the bus is chosen by python-can configuration only."""

from __future__ import annotations

import pytest

from jointguard.can_bus import (DEFAULT_PORT, bus_arguments, bus_config, describe, open_bus, remote_channel,
                                remote_config, socketcand_config)


def test_default_is_the_loopback_bus_server():
    assert bus_config() == {"interface": "socketcand", "channel": "jointguard", "host": "127.0.0.1",
                            "port": DEFAULT_PORT, "tcp_tune": True}
    assert bus_config(port=5000) == socketcand_config(5000)
    assert bus_config("socketcand", "other", port=5000) == {**socketcand_config(5000), "channel": "other"}
    assert remote_config(5000) == {"interface": "remote", "channel": "ws://127.0.0.1:5000/"}
    assert describe(socketcand_config(5000)) == "interface=socketcand channel=jointguard host=127.0.0.1 port=5000"


@pytest.mark.parametrize("config", [socketcand_config(5000), remote_config(5001), {"interface": "virtual", "channel": "x"},
                                    {"interface": "socketcan", "channel": "vcan0"}])
def test_bus_arguments_give_the_configuration_back(config):
    args = bus_arguments(config)
    options = dict(zip(args[::2], args[1::2]))
    port = options.get("--port")
    assert bus_config(options["--interface"], options.get("--channel"),
                      port=None if port is None else int(port)) == config


def test_bus_arguments_refuse_what_they_cannot_say():
    with pytest.raises(ValueError, match="--bus-config|expected one that"):
        bus_arguments({**socketcand_config(5000), "host": "10.0.0.2"})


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


def test_socketcand_config_file_types(tmp_path):
    """python-can's INI loader gives strings: the port becomes an int (python-can), tcp_tune a bool (ours)."""
    path = tmp_path / "bus.ini"
    path.write_text("[default]\ninterface = socketcand\nchannel = jointguard\nhost = 127.0.0.1\nport = 5002\n"
                    "tcp_tune = False\n")
    config = bus_config(config_file=path)
    assert (config["port"], config["tcp_tune"]) == (5002, False)


@pytest.mark.parametrize("kwargs, message", [
    ({"interface": "udp_multicast"}, "leaves the loopback"),
    ({"interface": "no-such-bus"}, "expected one of"),
    ({"channel": "vcan0"}, "without --interface"),
    ({"interface": "virtual", "config_file": "x.ini"}, "one or the other"),
    ({"config_file": "/nonexistent/bus.ini"}, "no such file"),
    ({"interface": "remote", "channel": "ws://127.0.0.1:5000/", "port": 5000}, "socketcand only"),
    ({"interface": "socketcand", "port": 70000}, "port 70000"),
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
    with pytest.raises(ValueError, match="cannot open the CAN bus .*port=1\\b.*nothing listens on 127.0.0.1:1"):
        open_bus(socketcand_config(1))       # our check, at once: python-can's client would retry for 10 s


def test_split_frame_warnings_of_the_socketcand_client_are_dropped_others_kept():
    """Only the socketcand client's "incomplete message" warning (a frame split between two TCP
    reads, then read whole) is filtered; its other warnings stay."""
    import logging

    from jointguard.can_bus import _SplitFrameFilter

    def record(text):
        return logging.LogRecord("can.interfaces.socketcand.socketcand", logging.WARNING, __file__, 1, text, (), None)

    split = _SplitFrameFilter()
    assert not split.filter(record("Got incomplete message => waiting for more data"))
    assert split.filter(record("Invalid Frame: < frame 181 >"))
