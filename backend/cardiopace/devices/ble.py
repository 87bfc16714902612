"""Pure parsers of the Bluetooth LE characteristics the project reads.

- Heart Rate Measurement (UUID ``0x2A37``, Heart Rate Service): heart rate, sensor
  contact, energy expended and R-R intervals.
- Indoor Bike Data (``0x2AD2``) and Rower Data (``0x2AD1``) of the Fitness Machine
  Service (FTMS): cadence or stroke rate, power, heart rate and the rest.

Each parser takes one whole notification (the characteristic value) and returns a frozen
record. A truncated or inconsistent value raises
:class:`~cardiopace.devices.errors.FrameError` naming the field and the offset; the BLE
client catches it, logs it and raises a technical alarm. All multi-byte fields are
little-endian.

Layouts
-------
Heart Rate Measurement: ``flags`` (uint8), then

==== ================================================ ===========================
bit  meaning                                          field
==== ================================================ ===========================
0    0: HR is uint8, 1: HR is uint16                  Heart Rate Value, bpm
1–2  sensor contact: 0/1 not supported, 2 supported
     but not detected, 3 supported and detected
3    Energy Expended present                          uint16, kJ
4    RR-Interval present                              uint16 each, 1/1024 s, one
                                                      or more, to the end
==== ================================================ ===========================

FTMS data characteristics: ``flags`` (uint16), then the fields whose flag is set, in
bit order. Bit 0 is "More Data" and is *inverted*: when it is 0 the first field group
is present (Instantaneous Speed for the bike, Stroke Rate + Stroke Count for the
rower); when it is 1 the value continues in a later notification. Bits 13–15 are
reserved.

Indoor Bike Data (0x2AD2): 0 (inverted) Instantaneous Speed uint16 0.01 km/h;
1 Average Speed uint16 0.01 km/h; 2 Instantaneous Cadence uint16 0.5 /min;
3 Average Cadence uint16 0.5 /min; 4 Total Distance uint24 m; 5 Resistance Level sint16;
6 Instantaneous Power sint16 W; 7 Average Power sint16 W; 8 Expended Energy (Total
uint16 kcal, Per Hour uint16 kcal, Per Minute uint8 kcal); 9 Heart Rate uint8 bpm;
10 Metabolic Equivalent uint8 0.1; 11 Elapsed Time uint16 s; 12 Remaining Time uint16 s.

Rower Data (0x2AD1): 0 (inverted) Stroke Rate uint8 0.5 /min + Stroke Count uint16;
1 Average Stroke Rate uint8 0.5 /min; 2 Total Distance uint24 m; 3 Instantaneous Pace
uint16 s/500 m; 4 Average Pace uint16 s/500 m; 5 Instantaneous Power sint16 W;
6 Average Power sint16 W; 7 Resistance Level sint16; 8 Expended Energy (as above);
9 Heart Rate uint8 bpm; 10 Metabolic Equivalent uint8 0.1; 11 Elapsed Time uint16 s;
12 Remaining Time uint16 s.

Verification notes. The layouts were checked against public copies of the SIG's
XML/YAML definitions and independent parsers: the Heart Rate Measurement enumeration
(``org.bluetooth.characteristic.heart_rate_measurement``) as quoted in several
parsers; FTMS v1.0 Rower Data as implemented in FitnessKit/BluetoothMessageProtocol
(``CharacteristicRowerData.swift``); the flag bits of both FTMS characteristics as in
RonanB96/bluetooth-sig-python (which cites the GSS YAML). One difference between
sources: that library reads Resistance Level as a *uint8* (resolution 10), whereas
FTMS v1.0 and the FTMS errata make it a *sint16*; captured notifications from real
trainers (Zwift Hub and JetBlack Volt traces in Berg0162/simcline issues #7 and #9)
have the 2-byte field, so this module reads sint16 and reports the raw value
(its resolution, 1 or 0.1, could not be confirmed). "Not available" sentinels (e.g.
0xFFFF for energy) are not interpreted: the raw values are returned.

References
----------
Bluetooth SIG, "Heart Rate Service", v1.0 (2011), and the GATT Specification
Supplement, "Heart Rate Measurement".
Bluetooth SIG, "Fitness Machine Service", v1.0 (2017), "Rower Data" and "Indoor Bike
Data", with the GATT Specification Supplement entries of the same names.
"""

from __future__ import annotations

from dataclasses import dataclass

from cardiopace.devices.errors import FrameError

__all__ = [
    "HEART_RATE_MEASUREMENT_UUID16",
    "INDOOR_BIKE_DATA_UUID16",
    "ROWER_DATA_UUID16",
    "HeartRateMeasurement",
    "IndoorBikeData",
    "RowerData",
    "parse_heart_rate_measurement",
    "parse_indoor_bike_data",
    "parse_rower_data",
]

HEART_RATE_MEASUREMENT_UUID16 = 0x2A37
ROWER_DATA_UUID16 = 0x2AD1
INDOOR_BIKE_DATA_UUID16 = 0x2AD2

_FTMS_RESERVED = 0xE000


class _Reader:
    """Little-endian cursor over one notification; runs out with a FrameError."""

    def __init__(self, data: bytes, what: str) -> None:
        self.data = data
        self.what = what
        self.pos = 0

    def _take(self, n: int, field: str) -> bytes:
        left = len(self.data) - self.pos
        if n > left:
            raise FrameError(
                f"{self.what}: {field} needs {n} byte(s) at offset {self.pos}, {left} left",
                self.data,
            )
        chunk = self.data[self.pos : self.pos + n]
        self.pos += n
        return chunk

    def u8(self, field: str) -> int:
        return self._take(1, field)[0]

    def u16(self, field: str) -> int:
        return int.from_bytes(self._take(2, field), "little")

    def s16(self, field: str) -> int:
        return int.from_bytes(self._take(2, field), "little", signed=True)

    def u24(self, field: str) -> int:
        return int.from_bytes(self._take(3, field), "little")

    @property
    def left(self) -> int:
        return len(self.data) - self.pos

    def done(self, tolerate_trailing: bool = False) -> None:
        if self.left and not tolerate_trailing:
            raise FrameError(
                f"{self.what}: {self.left} unexpected byte(s) after the last field "
                f"(offset {self.pos}); the flags do not match the length",
                self.data,
            )


def _as_bytes(data: object) -> bytes:
    if not isinstance(data, bytes | bytearray | memoryview):
        raise TypeError(f"data must be bytes-like, got {type(data).__name__}")
    return bytes(data)


@dataclass(frozen=True, slots=True)
class HeartRateMeasurement:
    """One Heart Rate Measurement notification (0x2A37).

    Attributes
    ----------
    bpm : int, bpm
        Heart rate as sent (0 often means no contact).
    contact : bool or None
        Sensor contact detected; ``None`` when the sensor does not support it.
    energy_kj : int or None, kJ
        Energy expended since the last reset, if present.
    rr_s : tuple of float, s
        R-R intervals, oldest first (possibly empty).
    """

    bpm: int
    contact: bool | None
    energy_kj: int | None
    rr_s: tuple[float, ...]


def parse_heart_rate_measurement(data: bytes) -> HeartRateMeasurement:
    """Decode a Heart Rate Measurement (0x2A37) value.

    Parameters
    ----------
    data : bytes
        The whole characteristic value of one notification.

    Returns
    -------
    HeartRateMeasurement

    Raises
    ------
    FrameError
        If a field the flags announce is missing, the R-R field has an odd length, or
        bytes are left over.

    Examples
    --------
    >>> m = parse_heart_rate_measurement(bytes([0x16, 72, 0x00, 0x04, 0x10, 0x04]))
    >>> m.bpm, m.contact, m.rr_s
    (72, True, (1.0, 1.015625))
    """
    r = _Reader(_as_bytes(data), "Heart Rate Measurement (0x2A37)")
    flags = r.u8("Flags")
    bpm = r.u16("Heart Rate Value (uint16)") if flags & 0x01 else r.u8("Heart Rate Value")
    status = (flags >> 1) & 0x03
    contact = None if status < 2 else status == 3
    energy = r.u16("Energy Expended") if flags & 0x08 else None
    rr: list[float] = []
    if flags & 0x10:
        if r.left % 2:
            raise FrameError(
                f"{r.what}: RR-Interval field has an odd length ({r.left} bytes at offset {r.pos})",
                r.data,
            )
        # The spec says "one or more"; an empty list is accepted, as some belts send it
        # while they are locking on.
        while r.left:
            rr.append(r.u16("RR-Interval") / 1024.0)
    r.done()
    return HeartRateMeasurement(bpm=bpm, contact=contact, energy_kj=energy, rr_s=tuple(rr))


@dataclass(frozen=True, slots=True)
class IndoorBikeData:
    """One Indoor Bike Data notification (0x2AD2); absent fields are ``None``.

    Attributes
    ----------
    more_data : bool
        Flag bit 0: the value continues in a later notification (no speed here).
    speed_kmh, avg_speed_kmh : float or None, km/h
    cadence_rpm, avg_cadence_rpm : float or None, 1/min
    total_distance_m : int or None, m
    resistance_level : int or None
        Raw sint16 (resolution not confirmed; see module notes).
    power_w, avg_power_w : int or None, W
    energy_total_kcal, energy_per_hour_kcal, energy_per_minute_kcal : int or None, kcal
    hr_bpm : int or None, bpm
    met : float or None
        Metabolic equivalent.
    elapsed_s, remaining_s : int or None, s
    """

    more_data: bool
    speed_kmh: float | None = None
    avg_speed_kmh: float | None = None
    cadence_rpm: float | None = None
    avg_cadence_rpm: float | None = None
    total_distance_m: int | None = None
    resistance_level: int | None = None
    power_w: int | None = None
    avg_power_w: int | None = None
    energy_total_kcal: int | None = None
    energy_per_hour_kcal: int | None = None
    energy_per_minute_kcal: int | None = None
    hr_bpm: int | None = None
    met: float | None = None
    elapsed_s: int | None = None
    remaining_s: int | None = None

    @property
    def cadence_hz(self) -> float | None:
        """Instantaneous cadence, Hz (pedal revolutions per second)."""
        return None if self.cadence_rpm is None else self.cadence_rpm / 60.0


@dataclass(frozen=True, slots=True)
class RowerData:
    """One Rower Data notification (0x2AD1); absent fields are ``None``.

    Attributes
    ----------
    more_data : bool
        Flag bit 0: the value continues in a later notification (no stroke rate here).
    stroke_rate_spm, avg_stroke_rate_spm : float or None, strokes/min
    stroke_count : int or None
    total_distance_m : int or None, m
    pace_s_per_500m, avg_pace_s_per_500m : int or None, s/500 m
    power_w, avg_power_w : int or None, W
    resistance_level : int or None
        Raw sint16 (resolution not confirmed; see module notes).
    energy_total_kcal, energy_per_hour_kcal, energy_per_minute_kcal : int or None, kcal
    hr_bpm : int or None, bpm
    met : float or None
        Metabolic equivalent.
    elapsed_s, remaining_s : int or None, s
    """

    more_data: bool
    stroke_rate_spm: float | None = None
    stroke_count: int | None = None
    avg_stroke_rate_spm: float | None = None
    total_distance_m: int | None = None
    pace_s_per_500m: int | None = None
    avg_pace_s_per_500m: int | None = None
    power_w: int | None = None
    avg_power_w: int | None = None
    resistance_level: int | None = None
    energy_total_kcal: int | None = None
    energy_per_hour_kcal: int | None = None
    energy_per_minute_kcal: int | None = None
    hr_bpm: int | None = None
    met: float | None = None
    elapsed_s: int | None = None
    remaining_s: int | None = None

    @property
    def stroke_rate_hz(self) -> float | None:
        """Instantaneous stroke rate, Hz (strokes per second)."""
        return None if self.stroke_rate_spm is None else self.stroke_rate_spm / 60.0


def _ftms_tail(r: _Reader, flags: int) -> dict[str, int | float | None]:
    """Fields of bits 8–12, common to both FTMS characteristics."""
    out: dict[str, int | float | None] = {}
    if flags & (1 << 8):
        out["energy_total_kcal"] = r.u16("Total Energy")
        out["energy_per_hour_kcal"] = r.u16("Energy Per Hour")
        out["energy_per_minute_kcal"] = r.u8("Energy Per Minute")
    if flags & (1 << 9):
        out["hr_bpm"] = r.u8("Heart Rate")
    if flags & (1 << 10):
        out["met"] = r.u8("Metabolic Equivalent") / 10.0
    if flags & (1 << 11):
        out["elapsed_s"] = r.u16("Elapsed Time")
    if flags & (1 << 12):
        out["remaining_s"] = r.u16("Remaining Time")
    # Reserved bits set: a newer server may append fields this parser does not know.
    r.done(tolerate_trailing=bool(flags & _FTMS_RESERVED))
    return out


def parse_indoor_bike_data(data: bytes) -> IndoorBikeData:
    """Decode an FTMS Indoor Bike Data (0x2AD2) value.

    Parameters
    ----------
    data : bytes
        The whole characteristic value of one notification.

    Returns
    -------
    IndoorBikeData

    Raises
    ------
    FrameError
        If a field the flags announce is missing or bytes are left over (leftover bytes
        are tolerated when a reserved flag bit is set).

    Examples
    --------
    >>> d = parse_indoor_bike_data(bytes([0x44, 0x00, 0xE8, 0x03, 0xAA, 0x00, 0x96, 0x00]))
    >>> d.speed_kmh, d.cadence_rpm, d.power_w
    (10.0, 85.0, 150)
    """
    r = _Reader(_as_bytes(data), "Indoor Bike Data (0x2AD2)")
    flags = r.u16("Flags")
    f: dict[str, int | float | None] = {}
    if not flags & (1 << 0):
        f["speed_kmh"] = r.u16("Instantaneous Speed") / 100.0
    if flags & (1 << 1):
        f["avg_speed_kmh"] = r.u16("Average Speed") / 100.0
    if flags & (1 << 2):
        f["cadence_rpm"] = r.u16("Instantaneous Cadence") / 2.0
    if flags & (1 << 3):
        f["avg_cadence_rpm"] = r.u16("Average Cadence") / 2.0
    if flags & (1 << 4):
        f["total_distance_m"] = r.u24("Total Distance")
    if flags & (1 << 5):
        f["resistance_level"] = r.s16("Resistance Level")
    if flags & (1 << 6):
        f["power_w"] = r.s16("Instantaneous Power")
    if flags & (1 << 7):
        f["avg_power_w"] = r.s16("Average Power")
    f.update(_ftms_tail(r, flags))
    return IndoorBikeData(more_data=bool(flags & 1), **f)  # type: ignore[arg-type]


def parse_rower_data(data: bytes) -> RowerData:
    """Decode an FTMS Rower Data (0x2AD1) value.

    Parameters
    ----------
    data : bytes
        The whole characteristic value of one notification.

    Returns
    -------
    RowerData

    Raises
    ------
    FrameError
        If a field the flags announce is missing or bytes are left over (leftover bytes
        are tolerated when a reserved flag bit is set).

    Examples
    --------
    >>> d = parse_rower_data(bytes([0x00, 0x00, 48, 0x0A, 0x00]))
    >>> d.stroke_rate_spm, d.stroke_count, d.stroke_rate_hz
    (24.0, 10, 0.4)
    """
    r = _Reader(_as_bytes(data), "Rower Data (0x2AD1)")
    flags = r.u16("Flags")
    f: dict[str, int | float | None] = {}
    if not flags & (1 << 0):
        f["stroke_rate_spm"] = r.u8("Stroke Rate") / 2.0
        f["stroke_count"] = r.u16("Stroke Count")
    if flags & (1 << 1):
        f["avg_stroke_rate_spm"] = r.u8("Average Stroke Rate") / 2.0
    if flags & (1 << 2):
        f["total_distance_m"] = r.u24("Total Distance")
    if flags & (1 << 3):
        f["pace_s_per_500m"] = r.u16("Instantaneous Pace")
    if flags & (1 << 4):
        f["avg_pace_s_per_500m"] = r.u16("Average Pace")
    if flags & (1 << 5):
        f["power_w"] = r.s16("Instantaneous Power")
    if flags & (1 << 6):
        f["avg_power_w"] = r.s16("Average Power")
    if flags & (1 << 7):
        f["resistance_level"] = r.s16("Resistance Level")
    f.update(_ftms_tail(r, flags))
    return RowerData(more_data=bool(flags & 1), **f)  # type: ignore[arg-type]
