"""Bus-load budget: kernel frame lengths, per-cycle load, the daemon's check, the CLI."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from drivers import busload as bl
from tdarc_hil.base.errors import ConfigError
from tdarc_hil.base.resources import config_path
from tdarc_hil.cli.main import main
from tdarc_hil.model.config import load_robot
from tests.helpers.configs import variant

CCUB = config_path("ccub.toml")


@pytest.mark.parametrize(
    ("data_len", "extended", "nominal", "worst"),
    [
        (8, False, 111, 135),  # FACTS.md section 2: 111 bits, 135 with worst-case stuffing
        (0, False, 47, 55),  # the kernel's classic "47 bits" SFF overhead
        (2, False, 63, 75),  # SYNC
        (4, False, 79, 95),  # HEARTBEAT, EMCY
        (8, True, 131, 160),  # a 29-bit id would cost 25 more bits
    ],
    ids=["sff-8", "sff-0", "sync", "heartbeat", "eff-8"],
)
def test_frame_bits_match_the_kernel_formula(
    data_len: int, extended: bool, nominal: int, worst: int
) -> None:
    assert bl.can_frame_bits(data_len, extended=extended, bitstuffing=False) == nominal
    assert bl.can_frame_bits(data_len, extended=extended) == worst


def test_frames_of_8_bytes_per_millisecond_at_1_mbit() -> None:
    # At most 7 (worst case) to 9 (no stuffing) 8-byte frames fit one 1 ms cycle.
    assert 1000 // bl.can_frame_bits(8) == 7
    assert 1000 // bl.can_frame_bits(8, bitstuffing=False) == 9


def test_frame_bits_refuses_classic_can_over_8_bytes() -> None:
    with pytest.raises(ValueError, match=r"data length 9 out of range \[0, 8\]"):
        bl.can_frame_bits(9)


def test_ccub_bus_load() -> None:
    # 1 SYNC (75) + 3 STATE (3 x 135) + 1 TORQUE (135) + 3 heartbeats every 100 cycles (95)
    loads = bl.check_bus_load(load_robot(CCUB))
    assert [load.channel for load in loads] == ["can0", "can1"]
    for load in loads:
        assert load.frames_per_cycle == pytest.approx(5.03)
        assert load.bits_per_cycle == pytest.approx(75 + 3 * 135 + 135 + 0.03 * 95)
        assert load.load_percent == pytest.approx(61.785)
        assert load.wire_time_s == pytest.approx(617.85e-6)


def test_two_legs_on_one_bus_do_not_fit_1_khz() -> None:
    (load,) = bl.robot_bus_loads(
        [("can0", 3), ("can0", 3)], bitrate=1_000_000, period_s=0.001, heartbeat_period_s=0.1
    )
    assert (load.boards, load.legs) == (6, 2)
    assert load.load_percent == pytest.approx((75 + 6 * 135 + 2 * 135 + 0.06 * 95) / 10)
    with pytest.raises(ConfigError) as info:
        bl.check_loads([load], 80.0)
    assert str(info.value) == (
        "CAN bus load over the limit: bus can0: 116.1 % > limit 80 % (1161 bits = 1161 us"
        " of 1000 us per cycle at 1000000 bit/s, 6 boards, 2 torque frame(s)); use fewer"
        " boards per bus, a longer period or a higher bitrate"
    )


def test_daemon_check_refuses_a_slow_bus(tmp_path: Path) -> None:
    config = load_robot(variant(tmp_path, ("bitrate = 1_000_000", "bitrate = 500_000")))
    with pytest.raises(ConfigError, match=r"bus can0: 123\.6 % > limit 80 %.*bus can1: 123\.6 %"):
        bl.check_bus_load(config)
    # a caller may pass its own limit
    with pytest.raises(ConfigError, match=r"bus can0: 61\.8 % > limit 50 %"):
        bl.check_bus_load(load_robot(CCUB), limit_percent=50.0)


def test_bad_numbers_are_config_errors() -> None:
    with pytest.raises(ConfigError, match="bus can0: bitrate 0 bit/s"):
        bl.bus_load("can0", boards=3, bitrate=0, period_s=0.001)


def test_cli_json_has_exactly_the_documented_keys(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["busload", "--config", str(CCUB), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert set(doc) == {"limit_percent", "buses"}
    assert doc["limit_percent"] == 80.0
    assert [set(bus) for bus in doc["buses"]] == [
        {"channel", "protocol", "bitrate", "frames_per_cycle", "bits_per_cycle", "load_percent"}
    ] * 2
    assert doc["buses"][0] == {
        "channel": "can0", "protocol": "tdarc", "bitrate": 1_000_000, "frames_per_cycle": 5.03,
        "bits_per_cycle": 617.85, "load_percent": 61.785,
    }


def test_cli_table_and_exit_status(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["busload"]) == 0
    out = capsys.readouterr().out
    assert "can0  1000 kbit/s  3       5.03          617.9       618 us     61.8 %  ok" in out
    slow = variant(tmp_path, ("bitrate = 1_000_000", "bitrate = 500_000"))
    assert main(["busload", "--config", str(slow)]) == 1
    assert "123.6 %  OVER LIMIT" in capsys.readouterr().out


def test_cli_missing_config_is_a_usage_error(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["busload", "--config", "no-such-robot"]) == 2
    assert "no-such-robot.toml" in capsys.readouterr().err
