"""The compiled HIL codec and the fast MAVLink codec write and read exactly pymavlink's bytes."""
from __future__ import annotations

import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from autopilot.estimator import measurement_from_odometry, odometry_vector
from sitl.sensors import SENSOR_LEN, Sensors, sensor_values
from sitl.vehicle_params import GRAVITY_M_S2
from spider_link import hil_codec as hc
from spider_link.fastlink import HIL_MESSAGES, STREAM_MESSAGES, FastLink, parse_datagram

SYS, COMP = 1, mavlink.MAV_COMP_ID_SYSTEM_CONTROL
NAN21 = [math.nan] + [0.0] * 20


def f32(v: float) -> float:
    return float(np.float32(v))


def reference_mav(seq: int = 0) -> mavlink.MAVLink:
    mav = mavlink.MAVLink(None, srcSystem=SYS, srcComponent=COMP)
    mav.seq = seq
    return mav


def quaternion(phi, theta, psi):
    q = np.empty(4)
    hc.euler_to_quaternion(phi, theta, psi, q)
    return q


STATE = np.array([0.5, -1.25, -1.0, 0.1, -0.2, 0.05, 0.02, -0.03, 0.4, 0.3, -0.1, 0.05, 1880, 1881, 1879, 1880.5])
SENSOR = np.array([0.3, -0.1, 0.05, 0.12, -0.4, -9.7, 1001.3, 1.0, 1.02])


def packed(mav, msg) -> bytes:
    """pymavlink's frame, counting the sequence as send() does (pack() alone does not)."""
    data = msg.pack(mav)
    mav.seq = (mav.seq + 1) % 256
    return data


def reference_sensor_frame(seq: int, t_us: int, sonar: bool) -> bytes:
    mav = reference_mav(seq)
    s, x = SENSOR, STATE
    out = packed(mav, mav.hil_sensor_encode(t_us, *s[3:6], *s[0:3], 0.2, 0.0, 0.4, s[6], 0.0, s[7], 20.0,
                                            hc.HIL_SENSOR_FIELDS, 0))
    if sonar:
        out += packed(mav, mav.distance_sensor_encode(t_us // 1000, 44, 400, int(round(s[8] * 100)),
                                          mavlink.MAV_DISTANCE_SENSOR_ULTRASOUND, 0,
                                          mavlink.MAV_SENSOR_ROTATION_PITCH_270, 0, 0.0, 0.0, (0.0,) * 4, 0))
    out += packed(mav, mav.odometry_encode(t_us, mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_LOCAL_NED, *x[0:3],
                                           quaternion(*x[6:9]).tolist(), *x[3:6], *x[9:12], NAN21, NAN21, 0, 0, 0))
    return out


def test_layout_constants_are_pymavlinks():
    for cls, mid, size, crc in (
            (mavlink.MAVLink_hil_sensor_message, hc.HIL_SENSOR_ID, hc.HIL_SENSOR_LEN, hc.HIL_SENSOR_CRC),
            (mavlink.MAVLink_odometry_message, hc.ODOMETRY_ID, hc.ODOMETRY_LEN, hc.ODOMETRY_CRC),
            (mavlink.MAVLink_distance_sensor_message, hc.DISTANCE_SENSOR_ID, hc.DISTANCE_SENSOR_LEN,
             hc.DISTANCE_SENSOR_CRC),
            (mavlink.MAVLink_hil_actuator_controls_message, hc.HIL_ACTUATOR_CONTROLS_ID,
             hc.HIL_ACTUATOR_CONTROLS_LEN, hc.HIL_ACTUATOR_CONTROLS_CRC)):
        assert (cls.id, cls.unpacker.size, cls.crc_extra) == (mid, size, crc), cls.msgname
    assert hc.MAV_FRAME_LOCAL_NED == mavlink.MAV_FRAME_LOCAL_NED
    assert hc.MAV_DISTANCE_SENSOR_ULTRASOUND == mavlink.MAV_DISTANCE_SENSOR_ULTRASOUND
    assert hc.MAV_SENSOR_ROTATION_PITCH_270 == mavlink.MAV_SENSOR_ROTATION_PITCH_270
    assert hc.MAV_MODE_FLAG_SAFETY_ARMED == mavlink.MAV_MODE_FLAG_SAFETY_ARMED


@pytest.mark.parametrize("sonar", [False, True])
@pytest.mark.parametrize("seq", [0, 254])
def test_sensor_frame_bytes_equal_pymavlinks(sonar, seq):
    out, scratch = hc.new_frame_buffer(), hc.new_scratch()
    n, frames = hc.pack_sensor_frame(out, scratch, seq, SYS, COMP, 123_455_000, SENSOR, STATE, sonar)
    assert frames == (3 if sonar else 2)
    assert bytes(out[:n]) == reference_sensor_frame(seq, 123_455_000, sonar)


def test_an_out_of_range_sonar_sends_no_distance_sensor():
    out, scratch = hc.new_frame_buffer(), hc.new_scratch()
    sensor = SENSOR.copy()
    sensor[hc.S_SONAR_M] = math.nan
    n, frames = hc.pack_sensor_frame(out, scratch, 0, SYS, COMP, 5000, sensor, STATE, True)
    assert frames == 2
    mav = reference_mav()
    msgs, left = parse_datagram(mav, bytes(out[:n]))
    assert [m.get_type() for m in msgs] == ["HIL_SENSOR", "ODOMETRY"] and left == 0


@pytest.mark.parametrize("motors", [(0.0, 0.0, 0.0, 0.0), (255.3, 10.0, 499.9, 250.0)])
def test_actuator_frame_bytes_equal_pymavlinks(motors):
    out, scratch = hc.new_frame_buffer(), hc.new_scratch()
    n = hc.pack_actuator_frame(out, scratch, 7, 2, mavlink.MAV_COMP_ID_AUTOPILOT1, 5000, np.array(motors), 500.0)
    mav = mavlink.MAVLink(None, srcSystem=2, srcComponent=mavlink.MAV_COMP_ID_AUTOPILOT1)
    mav.seq = 7
    armed = mavlink.MAV_MODE_FLAG_SAFETY_ARMED if any(motors) else 0
    ref = mav.hil_actuator_controls_encode(5000, [m / 500.0 for m in motors] + [0.0] * 12, armed, 0).pack(mav)
    assert bytes(out[:n]) == ref


def test_sensor_frame_reads_back_as_odometry_and_measurement():
    data = np.frombuffer(reference_sensor_frame(3, 9_995_000, sonar=True), np.uint8).copy()
    odo = np.zeros(hc.ODOMETRY_VEC_LEN)
    t_us = hc.unpack_sensor_frame(data, len(data), hc.new_scratch(), odo)
    assert t_us == 9_995_000
    assert odo[hc.O_POS:hc.O_POS + 3].tolist() == [f32(v) for v in STATE[0:3]]
    assert odo[hc.O_VEL:hc.O_VEL + 3].tolist() == [f32(v) for v in STATE[3:6]]
    assert odo[hc.O_RATES:hc.O_RATES + 3].tolist() == [f32(v) for v in STATE[9:12]]
    assert odo[hc.O_SONAR_M] == pytest.approx(1.02)
    m = measurement_from_odometry(odo)
    np.testing.assert_allclose(m[6:9], STATE[6:9], atol=1e-6)     # float32 on the wire
    # the general parser's path gives the same measurement
    msg = [x for x in parse_datagram(reference_mav(), bytes(data))[0] if x.get_type() == "ODOMETRY"][0]
    assert measurement_from_odometry(odometry_vector(msg)).tolist() == m.tolist()


def corrupt(data: bytes, index: int) -> np.ndarray:
    a = np.frombuffer(data, np.uint8).copy()
    a[index] ^= 0x55
    return a


@pytest.mark.parametrize("case", ["bad crc", "cut short", "other message", "signed", "empty", "no odometry"])
def test_sensor_frames_it_cannot_read_in_full_go_to_the_general_parser(case):
    good = reference_sensor_frame(0, 5000, sonar=False)
    mav = reference_mav()
    data = {
        "bad crc": corrupt(good, len(good) - 1),
        "cut short": np.frombuffer(good[:-3], np.uint8),
        "other message": np.frombuffer(good + mav.heartbeat_encode(6, 12, 0, 0, 0).pack(mav), np.uint8),
        "signed": corrupt(good, 2),       # incompat flags 0x55 has the signed bit
        "empty": np.zeros(0, np.uint8),
        "no odometry": np.frombuffer(good[:good.index(b"\xfd", 1)], np.uint8),
    }[case]
    odo = np.zeros(hc.ODOMETRY_VEC_LEN)
    assert hc.unpack_sensor_frame(data, len(data), hc.new_scratch(), odo) == hc.NOT_A_FRAME


def actuator_bytes(controls, t_us=5000) -> bytes:
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=mavlink.MAV_COMP_ID_AUTOPILOT1)
    return mav.hil_actuator_controls_encode(t_us, list(controls) + [0.0] * 12, 128, 0).pack(mav)


def test_actuator_frame_reads_back():
    data = np.frombuffer(actuator_bytes([0.51, 0.02, 1.0, 0.0]), np.uint8)
    ctl = np.zeros(4)
    assert hc.unpack_actuator_frame(data, len(data), hc.new_scratch(), ctl) == 5000
    assert ctl.tolist() == [f32(0.51), f32(0.02), 1.0, 0.0]


@pytest.mark.parametrize("case", ["nan", "above 1", "negative", "bad crc", "second frame bad", "command"])
def test_an_actuator_datagram_with_anything_wrong_is_not_applied_halfway(case):
    good = actuator_bytes([0.5] * 4)
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    raw = {
        "nan": actuator_bytes([0.5, math.nan, 0.5, 0.5]),
        "above 1": actuator_bytes([0.5, 0.5, 1.5, 0.5]),
        "negative": actuator_bytes([-0.1, 0.5, 0.5, 0.5]),
        "bad crc": bytes(corrupt(good, len(good) - 2)),
        "second frame bad": actuator_bytes([0.7] * 4) + actuator_bytes([0.5, 0.5, 0.5, math.nan], 10000),
        "command": good + mav.command_long_encode(1, 0, 31010, 0, 0, 0, 0.1, 1, 0, 0, 0).pack(mav),
    }[case]
    data = np.frombuffer(raw, np.uint8)
    ctl = np.full(4, 0.25)
    assert hc.unpack_actuator_frame(data, len(data), hc.new_scratch(), ctl) == hc.NOT_A_FRAME
    assert ctl.tolist() == [0.25] * 4


def test_crc_is_pymavlinks():
    from pymavlink.generator.mavcrc import x25crc
    buf = np.frombuffer(bytes(range(200)), np.uint8)
    ref = x25crc(bytes(range(3, 150)))
    ref.accumulate(bytes((91,)))
    assert hc.crc_mcrf4xx(buf, 3, 150, 91) == ref.crc


@pytest.mark.parametrize("cls", [*HIL_MESSAGES, *STREAM_MESSAGES])
def test_fastlink_packs_and_reads_what_pymavlink_does(cls):
    rng = np.random.default_rng(cls.id)
    values = []
    for name, fmt, n in zip(cls.fieldnames, cls.fieldtypes, [cls.array_lengths[cls.ordered_fieldnames.index(f)]
                                                             for f in cls.fieldnames]):
        def one():
            return float(np.float32(rng.normal())) if fmt in ("float", "double") else int(rng.integers(0, 100))
        values.append([one() for _ in range(n)] if n else one())
    fast = FastLink(SYS, COMP, [cls])
    fast.seq = 9
    mav = reference_mav(9)
    ref = cls(*values).pack(mav)
    assert fast.pack(cls, *values) == ref
    known, rest = fast.unpack(ref)
    assert rest == b"" and len(known) == 1
    rec = known[0][3]
    for name, v in zip(cls.fieldnames, values):
        got = getattr(rec, name)
        assert (list(got) if isinstance(v, list) else got) == v, name


def test_sensor_vector_at_rest_level_on_the_ground_and_in_hover():
    out = np.empty(SENSOR_LEN)
    x = np.zeros(16)
    sensor_values(x, np.zeros(3), np.zeros(6), np.zeros(8), out)
    assert out[0:3].tolist() == [0.0, 0.0, 0.0]
    assert out[3:6].tolist() == pytest.approx([0.0, 0.0, -GRAVITY_M_S2])   # specific force FRD
    assert out[hc.S_PRESSURE_HPA] == pytest.approx(1013.25)
    assert math.isnan(out[hc.S_SONAR_M])                                   # below 0.44 m
    x[2] = -1.0
    sensor_values(x, np.zeros(3), np.zeros(6), np.zeros(8), out)
    assert out[hc.S_BARO_ALT_M] == 1.0 and out[hc.S_SONAR_M] == pytest.approx(1.0)
    assert out[hc.S_PRESSURE_HPA] == pytest.approx(1013.25 - 0.12, abs=0.01)   # ~12 Pa per metre
    frame = Sensors().sample(x, np.zeros(3))
    assert frame.sonar_m == pytest.approx(1.0) and frame.baro_alt_m == 1.0


def test_seeded_sensor_noise_is_reproducible_and_present():
    from sitl.sensors import SensorNoise
    noise = SensorNoise(0.005, 0.002, 0.05, 0.02, 0.05, 0.01)
    x = np.zeros(16)
    x[2] = -1.0
    a = [Sensors(noise, seed=4).sample_into(x, np.zeros(3), np.empty(SENSOR_LEN)).copy() for _ in range(2)]
    assert a[0].tolist() == a[1].tolist()
    clean = Sensors().sample_into(x, np.zeros(3), np.empty(SENSOR_LEN))
    assert not np.allclose(a[0], clean)
