"""Connection strings: mavutil spellings, port ranges, clear errors."""

from __future__ import annotations

import pytest

from swarmgcs.link.urls import ConnectionURL, Scheme, URLError, parse_url, parse_urls


def test_socket_schemes():
    assert parse_url("udpin:0.0.0.0:14550") == [ConnectionURL(Scheme.UDPIN, "0.0.0.0", 14550)]
    assert parse_url("udpout:127.0.0.1:14541") == [ConnectionURL(Scheme.UDPOUT, "127.0.0.1", 14541)]
    assert parse_url("tcp:localhost:5770")[0].port == 5770
    assert parse_url("udp::14550")[0] == ConnectionURL(Scheme.UDPIN, "0.0.0.0", 14550)
    assert parse_url("udpin:127.0.0.1:0")[0].port == 0  # any free port
    assert parse_url("udpout:[::1]:14541")[0].host == "::1"
    assert str(parse_url("udpout:127.0.0.1:14541")[0]) == "udpout:127.0.0.1:14541"


def test_port_range_names_one_connection_per_port():
    urls = parse_url("udpout:127.0.0.1:14541-14560")
    assert len(urls) == 20
    assert [u.port for u in urls] == list(range(14541, 14561))
    assert {u.scheme for u in urls} == {Scheme.UDPOUT}


def test_serial_devices():
    (u,) = parse_url("/dev/ttyUSB0,57600")
    assert (u.scheme, u.device, u.baud) == (Scheme.SERIAL, "/dev/ttyUSB0", 57600)
    assert parse_url("/dev/ttyACM0")[0].baud == 57600
    assert parse_url("serial:/dev/ttyS1:115200")[0].baud == 115200
    assert str(u) == "/dev/ttyUSB0,57600"


def test_lists_keep_a_serial_baud_with_its_device():
    urls = parse_urls("udpout:127.0.0.1:14541-14542,/dev/ttyUSB0,921600,tcp:127.0.0.1:5760")
    assert [u.scheme for u in urls] == [Scheme.UDPOUT, Scheme.UDPOUT, Scheme.SERIAL, Scheme.TCP]
    assert urls[2].baud == 921600
    assert len(parse_urls(["udpout:h:1", "udpout:h:2,udpout:h:3"])) == 3


@pytest.mark.parametrize(
    "bad",
    [
        "",
        "udpout:127.0.0.1",
        "udpout::14541",
        "udpout:127.0.0.1:70000",
        "udpout:127.0.0.1:0",
        "udpout:127.0.0.1:14560-14541",
        "udpout:127.0.0.1:1-60000",
        "tcp:host:port",
        "http://example:80",
        "ttyUSB0,57600",
        "/dev/ttyUSB0,fast",
        "udpout:127.0.0.1:14541,,udpout:127.0.0.1:14542",
    ],
)
def test_bad_strings_raise_a_value_error_naming_them(bad):
    with pytest.raises(URLError) as err:
        parse_urls(bad)
    assert isinstance(err.value, ValueError)
    msg = str(err.value)
    assert "\n" not in msg
    assert repr(bad) in msg or bad in msg
