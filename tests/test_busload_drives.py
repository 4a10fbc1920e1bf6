"""The bus-load budget of the drive protocols: the figures of the mappings, and a mapping
that does not fit refused naming the bus, the figures and the frames."""

from __future__ import annotations

import pytest

from drivers import busload as b
from drivers.cia402 import Cia402Config, Mapping402
from drivers.drive import GearedAxis
from drivers.odrive import OdriveConfig
from tdarc_hil.base.errors import ConfigError

KHZ = 0.001
MBIT = 1_000_000


def _load(traffic: list[b.Traffic], protocol: str = "x") -> b.DriveBusLoad:
    return b.drive_bus_load(protocol, "can0", traffic, bitrate=MBIT, period_s=KHZ)


@pytest.mark.parametrize(("traffic", "nominal", "worst"), [
    # SYNC 47 + 3 x RPDO1 (2 B) 63 + 3 x TPDO1 (8 B) 111; worst 55 + 3 x 75 + 3 x 135
    (b.cia402_traffic(Mapping402.LEAN, 3, period_s=KHZ), 569, 685),
    # + controlword in RPDO1 (4 B, 79) and TPDO2 statusword + torque actual (4 B, 79)
    (b.cia402_traffic(Mapping402.FULL, 3, period_s=KHZ), 854, 1030),
    # 3 x (Set_Input_Torque 8 B + estimates 8 B) = 6 x 111
    (b.odrive_traffic(3, period_s=KHZ, torque_bytes=8), 666, 810),
    # + Get_Torques: 9 x 111
    (b.odrive_traffic(3, period_s=KHZ, torque_bytes=8, torques_feedback=True), 999, 1215),
    # the 4-byte torque frame: 3 x (79 + 111)
    (b.odrive_traffic(3, period_s=KHZ), 570, 690),
], ids=["cia402-lean", "cia402-full", "odrive-8", "odrive-8-torques", "odrive-4"])
def test_budgets_of_three_drives_at_1_khz(traffic: list[b.Traffic], nominal: int,
                                          worst: int) -> None:
    load = _load(traffic)
    assert load.nominal_bits_per_cycle == nominal
    assert load.bits_per_cycle == worst
    assert load.load_percent == pytest.approx(worst / 10)


def test_heartbeats_are_amortised() -> None:
    lean = _load(b.cia402_traffic(Mapping402.LEAN, 3, period_s=KHZ, heartbeat_ms=100))
    assert lean.nominal_bits_per_cycle == pytest.approx(569 + 3 * 0.01 * 55)
    axes = _load(b.odrive_traffic(3, period_s=KHZ, heartbeat_rate_ms=100))
    assert axes.bits_per_cycle == pytest.approx(690 + 3 * 0.01 * 135)


def test_estimates_at_a_lower_rate_cost_less() -> None:
    half = _load(b.odrive_traffic(3, period_s=KHZ, encoder_rate_ms=2))
    assert half.nominal_bits_per_cycle == 3 * 79 + 1.5 * 111


def test_the_lean_mapping_and_the_4_byte_odrive_fit() -> None:
    b.check_drive_loads([_load(b.cia402_traffic(Mapping402.LEAN, 3, period_s=KHZ,
                                                heartbeat_ms=100), "cia402"),
                         _load(b.odrive_traffic(3, period_s=KHZ, heartbeat_rate_ms=100),
                               "odrive")])


def test_full_feedback_is_refused_naming_the_bus_and_the_frames() -> None:
    load = _load(b.cia402_traffic(Mapping402.FULL, 3, period_s=KHZ), "cia402")
    with pytest.raises(ConfigError) as err:
        b.check_drive_loads([load])
    assert str(err.value) == (
        "CAN bus load over the limit: bus can0 (cia402): 103.0 % > limit 80 % (1030 bits worst"
        " case, 854 nominal, of 1000 per cycle: 1 x SYNC (0 B), 3 x RPDO1 (4 B), 3 x TPDO1"
        " (8 B), 3 x TPDO2 (4 B)); map fewer objects, use fewer drives per bus, a longer"
        " period or a higher bitrate")


def test_odrives_8_byte_torque_frame_is_over_the_worst_case_limit() -> None:
    load = _load(b.odrive_traffic(3, period_s=KHZ, torque_bytes=8, heartbeat_rate_ms=100),
                 "odrive")
    assert load.nominal_percent < 70.0  # fits by the nominal figure ...
    assert load.load_percent > b.DEFAULT_LIMIT_PERCENT  # ... not by the worst case
    with pytest.raises(ConfigError, match=r"bus can0 \(odrive\): 81\.4 % > limit 80 %"):
        b.check_drive_loads([load])


def test_a_leg_config_gives_its_traffic() -> None:
    cia = Cia402Config(node_ids=(1, 2, 3), axes=(GearedAxis(),) * 3,
                       rated_torque_nm=(0.5,) * 3, encoder_counts_per_rev=(4096,) * 3)
    assert b.link_traffic(cia, KHZ)[0] == "cia402"
    od = OdriveConfig(node_ids=(0, 1, 2), axes=(GearedAxis(),) * 3, torque_bytes=8)
    protocol, traffic = b.link_traffic(od, KHZ)
    assert protocol == "odrive"
    assert _load(traffic).nominal_bits_per_cycle == pytest.approx(666 + 3 * 0.01 * 111)
