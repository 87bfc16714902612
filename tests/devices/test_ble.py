"""BLE characteristic parsers on byte fixtures.

Fixtures are written by hand from the Bluetooth SIG layouts (Heart Rate Service 1.0 /
GATT Specification Supplement "Heart Rate Measurement"; Fitness Machine Service 1.0
"Indoor Bike Data" and "Rower Data"), as summarised in ``cardiopace.devices.ble``,
except where marked as a captured trace.
"""

from __future__ import annotations

import contextlib

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cardiopace.devices.ble import (
    HeartRateMeasurement,
    IndoorBikeData,
    RowerData,
    parse_heart_rate_measurement,
    parse_indoor_bike_data,
    parse_rower_data,
)
from cardiopace.devices.errors import FrameError

# --- Heart Rate Measurement (0x2A37) ---------------------------------------------------


def test_hrm_uint8_contact_and_two_rr_intervals() -> None:
    # flags 0x16: uint8 HR, contact supported (bit 2) and detected (bit 1), RR present.
    m = parse_heart_rate_measurement(bytes([0x16, 72, 0x00, 0x04, 0x10, 0x04]))
    assert m == HeartRateMeasurement(bpm=72, contact=True, energy_kj=None, rr_s=(1.0, 1040 / 1024))
    assert m.rr_s[1] == pytest.approx(1.0156, abs=1e-4)


@pytest.mark.parametrize(
    ("flags", "contact"), [(0x00, None), (0x02, None), (0x04, False), (0x06, True)]
)
def test_hrm_contact_status(flags: int, contact: bool | None) -> None:
    assert parse_heart_rate_measurement(bytes([flags, 60])).contact is contact


def test_hrm_uint16_value_and_energy() -> None:
    # flags 0x09: uint16 HR (0x012C = 300 bpm), energy expended 0x2710 = 10000 kJ.
    m = parse_heart_rate_measurement(bytes([0x09, 0x2C, 0x01, 0x10, 0x27]))
    assert (m.bpm, m.energy_kj, m.rr_s) == (300, 10000, ())


def test_hrm_everything() -> None:
    # flags 0x1F: uint16 HR 0x0050 = 80, contact detected, energy 5 kJ, RR 0x0300 = 0.75 s.
    m = parse_heart_rate_measurement(bytes([0x1F, 0x50, 0x00, 0x05, 0x00, 0x00, 0x03]))
    assert m == HeartRateMeasurement(80, True, 5, (0.75,))


@pytest.mark.parametrize(
    ("payload", "match"),
    [
        (b"", "Flags needs 1 byte"),
        (bytes([0x00]), "Heart Rate Value needs 1 byte"),
        (bytes([0x01, 72]), r"Heart Rate Value \(uint16\) needs 2 byte"),
        (bytes([0x08, 72, 0x01]), "Energy Expended needs 2 byte"),
        (bytes([0x10, 72, 0x00, 0x04, 0x10]), "odd length"),
        (bytes([0x00, 72, 0x00]), "1 unexpected byte"),
    ],
)
def test_hrm_truncated_or_inconsistent(payload: bytes, match: str) -> None:
    with pytest.raises(FrameError, match=match) as info:
        parse_heart_rate_measurement(payload)
    assert info.value.raw == payload
    assert "0x2A37" in info.value.reason


# --- Indoor Bike Data (0x2AD2) ---------------------------------------------------------


def test_bike_speed_cadence_power() -> None:
    # flags 0x0044: speed (bit 0 clear) 0x03E8 = 10.00 km/h, cadence 0x00AA = 85 rpm,
    # power 0x0096 = 150 W.
    d = parse_indoor_bike_data(bytes([0x44, 0x00, 0xE8, 0x03, 0xAA, 0x00, 0x96, 0x00]))
    assert d == IndoorBikeData(more_data=False, speed_kmh=10.0, cadence_rpm=85.0, power_w=150)
    assert d.cadence_hz == pytest.approx(85 / 60)


def test_bike_every_field() -> None:
    payload = bytes(
        [
            0xFE, 0x1F,  # flags: bits 1-12, bit 0 clear (speed present)
            0xB8, 0x0B,  # speed 3000 -> 30.00 km/h
            0xC4, 0x09,  # average speed 2500 -> 25.00 km/h
            0xB4, 0x00,  # cadence 180 -> 90 rpm
            0xA0, 0x00,  # average cadence 160 -> 80 rpm
            0x39, 0x30, 0x00,  # distance 12345 m (uint24)
            0xFB, 0xFF,  # resistance -5 (sint16)
            0xFA, 0x00,  # power 250 W
            0xFF, 0xFF,  # average power -1 W (sint16)
            0x96, 0x00, 0x58, 0x02, 0x0A,  # energy 150 kcal, 600 kcal/h, 10 kcal/min
            0x96,  # heart rate 150 bpm
            0x55,  # MET 85 -> 8.5
            0x10, 0x0E,  # elapsed 3600 s
            0x3C, 0x00,  # remaining 60 s
        ]
    )  # fmt: skip
    assert parse_indoor_bike_data(payload) == IndoorBikeData(
        more_data=False,
        speed_kmh=30.0,
        avg_speed_kmh=25.0,
        cadence_rpm=90.0,
        avg_cadence_rpm=80.0,
        total_distance_m=12345,
        resistance_level=-5,
        power_w=250,
        avg_power_w=-1,
        energy_total_kcal=150,
        energy_per_hour_kcal=600,
        energy_per_minute_kcal=10,
        hr_bpm=150,
        met=8.5,
        elapsed_s=3600,
        remaining_s=60,
    )


def test_bike_captured_traces() -> None:
    # Captured notifications, as printed in Berg0162/simcline's issues 7 (Zwift Hub) and
    # 9 (JetBlack Volt); decoded here by hand from the FTMS layout. Their lengths
    # (20 and 11 bytes) confirm the 2-byte Resistance Level field.
    hub = bytes.fromhex("FE02FE0934088E007C004A01001400C700680000")
    d = parse_indoor_bike_data(hub)
    assert (d.speed_kmh, d.avg_speed_kmh, d.cadence_rpm, d.avg_cadence_rpm) == (
        25.58,
        21.0,
        71.0,
        62.0,
    )
    assert (d.total_distance_m, d.resistance_level, d.power_w, d.avg_power_w, d.hr_bpm) == (
        330,
        20,
        199,
        104,
        0,
    )
    volt = parse_indoor_bike_data(bytes.fromhex("6402000000001400000000"))
    assert (volt.speed_kmh, volt.cadence_rpm, volt.resistance_level, volt.power_w) == (
        0.0,
        0.0,
        20,
        0,
    )


def test_bike_more_data_means_no_speed() -> None:
    d = parse_indoor_bike_data(bytes([0x01, 0x02, 0x8C]))  # more data, HR 140
    assert d == IndoorBikeData(more_data=True, hr_bpm=140)
    assert d.cadence_hz is None


@pytest.mark.parametrize(
    ("payload", "match"),
    [
        (bytes([0x44]), "Flags needs 2 byte"),
        (bytes([0x44, 0x00, 0xE8, 0x03, 0xAA]), "Instantaneous Cadence needs 2 byte"),
        (bytes([0x11, 0x00, 0x01, 0x02]), "Total Distance needs 3 byte"),
        (bytes([0x01, 0x01, 0x01, 0x02, 0x03, 0x04]), "Energy Per Minute needs 1 byte"),
        (bytes([0x01, 0x00, 0x00]), "1 unexpected byte"),
    ],
)
def test_bike_truncated_or_inconsistent(payload: bytes, match: str) -> None:
    with pytest.raises(FrameError, match=match):
        parse_indoor_bike_data(payload)


def test_bike_reserved_flag_tolerates_unknown_trailing_fields() -> None:
    d = parse_indoor_bike_data(bytes([0x05, 0x20, 0xAA, 0x00, 0x99, 0x99]))
    assert d.cadence_rpm == 85.0


# --- Rower Data (0x2AD1) ---------------------------------------------------------------


def test_rower_typical() -> None:
    payload = bytes(
        [
            0x2C, 0x0A,  # flags 0x0A2C: bits 2, 3, 5, 9, 11; bit 0 clear
            0x30,  # stroke rate 48 -> 24 strokes/min
            0x0A, 0x00,  # stroke count 10
            0xE8, 0x03, 0x00,  # distance 1000 m
            0x78, 0x00,  # pace 120 s/500 m
            0xC8, 0x00,  # power 200 W
            0x8C,  # heart rate 140 bpm
            0x2C, 0x01,  # elapsed 300 s
        ]
    )  # fmt: skip
    d = parse_rower_data(payload)
    assert d == RowerData(
        more_data=False,
        stroke_rate_spm=24.0,
        stroke_count=10,
        total_distance_m=1000,
        pace_s_per_500m=120,
        power_w=200,
        hr_bpm=140,
        elapsed_s=300,
    )
    assert d.stroke_rate_hz == pytest.approx(0.4, abs=1e-12)


def test_rower_every_field() -> None:
    payload = bytes(
        [
            0xFE, 0x1F,  # flags: bits 1-12, bit 0 clear
            0x3D,  # stroke rate 61 -> 30.5 /min
            0x34, 0x12,  # stroke count 0x1234
            0x3A,  # average stroke rate 58 -> 29 /min
            0x10, 0x27, 0x00,  # distance 10000 m
            0x73, 0x00,  # pace 115 s/500 m
            0x78, 0x00,  # average pace 120 s/500 m
            0xF6, 0xFF,  # power -10 W (sint16)
            0xB4, 0x00,  # average power 180 W
            0x02, 0x00,  # resistance 2
            0x2C, 0x01, 0x20, 0x03, 0x0D,  # energy 300 kcal, 800 kcal/h, 13 kcal/min
            0xA0,  # heart rate 160
            0x64,  # MET 10.0
            0x08, 0x07,  # elapsed 1800 s
            0x00, 0x00,  # remaining 0 s
        ]
    )  # fmt: skip
    assert parse_rower_data(payload) == RowerData(
        more_data=False,
        stroke_rate_spm=30.5,
        stroke_count=0x1234,
        avg_stroke_rate_spm=29.0,
        total_distance_m=10000,
        pace_s_per_500m=115,
        avg_pace_s_per_500m=120,
        power_w=-10,
        avg_power_w=180,
        resistance_level=2,
        energy_total_kcal=300,
        energy_per_hour_kcal=800,
        energy_per_minute_kcal=13,
        hr_bpm=160,
        met=10.0,
        elapsed_s=1800,
        remaining_s=0,
    )


def test_rower_more_data() -> None:
    d = parse_rower_data(bytes([0x01, 0x02, 0x8C]))
    assert d == RowerData(more_data=True, hr_bpm=140)
    assert d.stroke_rate_hz is None


@pytest.mark.parametrize(
    ("payload", "match"),
    [
        (bytes([0x00, 0x00, 0x30, 0x0A]), "Stroke Count needs 2 byte"),
        (bytes([0x00, 0x02, 0x30, 0x0A, 0x00]), "Heart Rate needs 1 byte"),
        (bytes([0x01, 0x00, 0x30]), "1 unexpected byte"),
    ],
)
def test_rower_truncated_or_inconsistent(payload: bytes, match: str) -> None:
    with pytest.raises(FrameError, match=match):
        parse_rower_data(payload)


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=40))
def test_random_values_give_a_record_or_a_frame_error(payload: bytes) -> None:
    for parse in (parse_heart_rate_measurement, parse_indoor_bike_data, parse_rower_data):
        with contextlib.suppress(FrameError):  # anything else fails the test
            parse(payload)
