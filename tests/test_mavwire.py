"""mavwire's fast path gives exactly what pymavlink gives: the same bytes, the same message objects, the
same parser state — for every message type it covers, and on streams of good, damaged and foreign frames."""

from __future__ import annotations

import random
import struct

import pytest
from pymavlink.dialects.v20 import ardupilotmega as M

import mavwire

FAST = sorted((t for t in M.mavlink_map.values() if mavwire.eligible(t)), key=lambda t: t.id)
_INT_RANGES = {"uint8_t": (0, 2**8 - 1), "int8_t": (-2**7, 2**7 - 1), "uint16_t": (0, 2**16 - 1),
               "int16_t": (-2**15, 2**15 - 1), "uint32_t": (0, 2**32 - 1), "int32_t": (-2**31, 2**31 - 1),
               "uint64_t": (0, 2**64 - 1), "int64_t": (-2**63, 2**63 - 1)}
# state a parser keeps between frames (the struct helpers and the signing object are compared apart)
_PARSER_STATE = ("buf", "buf_index", "expected_length", "have_prefix_error", "total_packets_received",
                 "total_bytes_received", "total_receive_errors", "seq", "total_packets_sent", "total_bytes_sent")


def _value(ftype: str, rng: random.Random, zero: bool) -> float | int:
    if zero:
        return 0.0 if ftype in ("float", "double") else 0
    if ftype == "float":  # a float32 value, as it comes back from the wire
        return struct.unpack("<f", struct.pack("<f", rng.uniform(-1e6, 1e6)))[0]
    if ftype == "double":
        return rng.uniform(-1e9, 1e9)
    lo, hi = _INT_RANGES[ftype]
    return rng.choice((lo, hi, rng.randint(lo, hi)))


def _message(t: type, rng: random.Random, p_zero: float = 0.3):
    # zeros at random, trailing ones included: MAVLink 2 cuts trailing zero bytes off the payload
    return t(*[_value(ft, rng, rng.random() < p_zero) for ft in t.fieldtypes])


def _state(obj) -> dict:
    """An object's attributes, the header's as a dict, in their order (values with their types)."""
    out = {}
    for k, v in obj.__dict__.items():
        out[k] = ("header", tuple(v.__dict__.items())) if isinstance(v, M.MAVLink_header) else (type(v), v)
    return out


def _pair(srcsys=7, srccomp=42):
    slow, fast = M.MAVLink(None, srcsys, srccomp), mavwire.MAVLink(None, srcsys, srccomp)
    return slow, fast


def test_the_fast_path_covers_the_hot_messages_and_only_plain_types():
    ids = mavwire.MAVLink(None).fast_types
    for name in ("HEARTBEAT", "GLOBAL_POSITION_INT", "SET_POSITION_TARGET_LOCAL_NED", "SYS_STATUS",
                 "GPS_RAW_INT", "EKF_STATUS_REPORT", "COMMAND_LONG", "COMMAND_ACK"):
        assert getattr(M, f"MAVLINK_MSG_ID_{name}") in ids, name
    for name in ("STATUSTEXT", "PARAM_VALUE", "AUTOPILOT_VERSION"):  # strings or arrays: pymavlink's path
        assert getattr(M, f"MAVLINK_MSG_ID_{name}") not in ids, name
    assert len(ids) == len(FAST) > 100


@pytest.mark.parametrize("t", FAST, ids=lambda t: t.msgname)
def test_encode_and_decode_match_pymavlink_for_every_covered_type(t):
    rng = random.Random(t.id)
    slow, fast = _pair()
    slow.seq = fast.seq = rng.randrange(256)
    for k in range(6):
        a, b = _message(t, rng, p_zero=(0.0, 1.0, 0.3)[k % 3]), None
        b = t(*[getattr(a, n) for n in t.fieldnames])
        wire = a.pack(slow)
        assert fast.pack(b) == wire
        assert _state(b) == _state(a)  # _header, _payload, _msgbuf, _crc as pymavlink sets them
        slow.seq = fast.seq = (slow.seq + 1) % 256
        # decode: the same objects, the same parser state, byte stream split anywhere
        ps, pf = M.MAVLink(None), mavwire.MAVLink(None)
        cut = rng.randrange(len(wire) + 1)
        got_s = [m for part in (wire[:cut], wire[cut:]) for m in (ps.parse_buffer(part) or [])]
        got_f = [m for part in (wire[:cut], wire[cut:]) for m in (pf.parse_buffer(part) or [])]
        assert [_state(m) for m in got_f] == [_state(m) for m in got_s]
        assert len(got_f) == 1 and got_f[0].get_type() == t.msgname
        assert {k: getattr(pf, k) for k in _PARSER_STATE} == {k: getattr(ps, k) for k in _PARSER_STATE}


def _reframe(frame: bytes, payload: bytes, crc_extra: int) -> bytes:
    """A MAVLink 2 frame with another payload (length and CRC made right)."""
    hdr = bytes([frame[0], len(payload)]) + frame[2:10]
    crc = M.x25crc(hdr[1:] + payload + bytes([crc_extra])).crc
    return hdr + payload + struct.pack("<H", crc)


def test_longer_and_shorter_payloads_decode_like_pymavlink():
    """A newer sender's extension fields (longer payload) are cut; an older one's (shorter) are zero."""
    rng = random.Random(3)
    for t in (M.MAVLink_sys_status_message, M.MAVLink_global_position_int_message,
              M.MAVLink_set_position_target_local_ned_message, M.MAVLink_heartbeat_message):
        enc = M.MAVLink(None, 1, 1)
        wire = _message(t, rng, 0.0).pack(enc)
        payload = wire[10:-2]
        for p in (payload + bytes([9, 8, 7]), payload[:max(1, len(payload) - 5)], payload[:1]):
            frame = _reframe(wire, p, t.crc_extra)
            ps, pf = M.MAVLink(None), mavwire.MAVLink(None)
            ms, mf = ps.parse_buffer(frame), pf.parse_buffer(frame)
            assert [_state(m) for m in mf] == [_state(m) for m in ms]
            assert ms[0].get_type() == t.msgname


def _stream(rng: random.Random) -> bytes:
    """Good frames of covered and uncovered types, MAVLink 1, damaged and truncated frames, garbage."""
    enc = M.MAVLink(None, rng.randrange(1, 255), 1)
    out = bytearray()
    for _ in range(rng.randrange(5, 40)):
        r = rng.random()
        if r < 0.55:
            out += _message(rng.choice(FAST), rng).pack(enc)
        elif r < 0.65:
            out += enc.statustext_encode(4, b"PreArm: fast path").pack(enc)
        elif r < 0.7:
            out += enc.heartbeat_encode(2, 3, 0, 0, 4).pack(enc, force_mavlink1=True)
        elif r < 0.85:  # one byte damaged (CRC fails, or the header lies)
            f = bytearray(_message(rng.choice(FAST), rng).pack(enc))
            f[rng.randrange(len(f))] ^= 1 << rng.randrange(8)
            out += f
        elif r < 0.92:  # truncated
            f = _message(rng.choice(FAST), rng).pack(enc)
            out += f[:rng.randrange(1, len(f))]
        else:
            out += bytes(rng.randrange(256) for _ in range(rng.randrange(1, 30)))
        enc.seq = (enc.seq + 1) % 256
    return bytes(out)


def _summary(m) -> tuple:
    if m.get_type() == "BAD_DATA":
        return ("BAD_DATA", bytes(m.data), str(m.reason))
    return (m.get_type(), tuple(_state(m).items()))


@pytest.mark.parametrize("robust", [True, False])
def test_streams_of_good_damaged_and_foreign_frames_parse_exactly_like_pymavlink(robust):
    rng = random.Random(11 + robust)
    n_fast = 0
    for _ in range(150):
        data = _stream(rng)
        ps, pf = M.MAVLink(None), mavwire.MAVLink(None)
        ps.robust_parsing = pf.robust_parsing = robust
        out_s, out_f = [], []
        i = 0
        while i < len(data):
            n = rng.randrange(1, 64)
            for p, out in ((ps, out_s), (pf, out_f)):
                try:
                    out.extend(_summary(m) for m in (p.parse_buffer(data[i:i + n]) or []))
                except M.MAVError as e:  # non-robust pymavlink raises on a bad prefix: so must we
                    out.append(("MAVError", str(e)))
            i += n
        assert out_f == out_s
        assert {k: getattr(pf, k) for k in _PARSER_STATE} == {k: getattr(ps, k) for k in _PARSER_STATE}
        n_fast += sum(1 for s in out_s if s[0] not in ("BAD_DATA", "MAVError", "STATUSTEXT"))
    assert n_fast > (1000 if robust else 300)  # without robust parsing a bad prefix ends a chunk


def test_signing_keeps_to_pymavlinks_path_both_ways():
    key = bytes(range(32))
    out = []
    for cls in (M.MAVLink, mavwire.MAVLink):
        enc = cls(None, 1, 1)
        enc.signing.secret_key, enc.signing.sign_outgoing, enc.signing.timestamp = key, True, 1000
        pack = enc.pack if cls is mavwire.MAVLink else (lambda m, e=enc: m.pack(e))
        frames = [pack(M.MAVLink_heartbeat_message(2, 3, 0, 0, 4, 3)),
                  pack(M.MAVLink_global_position_int_message(1, 2, 3, 4, 5, 6, 7, 8, 9))]
        unsigned = M.MAVLink_heartbeat_message(2, 3, 0, 0, 4, 3).pack(M.MAVLink(None, 1, 1))
        dec = cls(None)
        dec.signing.secret_key, dec.signing.timestamp = key, 900
        dec.signing.allow_unsigned_callback = lambda _mav, _msgid: False
        dec.robust_parsing = True
        msgs = dec.parse_buffer(b"".join(frames) + unsigned)
        out.append((frames, [_summary(m) for m in msgs], dec.signing.goodsig_count, dec.signing.reject_count))
    assert out[1] == out[0]
    frames, msgs, good, rejected = out[0]
    assert all(f[2] & M.MAVLINK_IFLAG_SIGNED for f in frames)
    assert good == 2 and rejected == 1 and msgs[2][0] == "BAD_DATA"


def test_send_counts_and_callbacks_like_pymavlink():
    class File:
        def __init__(self):
            self.data = []

        def write(self, b):
            self.data.append(bytes(b))

    got = []
    for cls in (M.MAVLink, mavwire.MAVLink):
        f, seen = File(), []
        mav = cls(f, 3, 1)
        mav.set_send_callback(lambda m, tag: seen.append((tag, m.get_type(), m.get_header().seq)), "t")
        mav.seq = 254
        for _ in range(3):
            mav.heartbeat_send(2, 3, 0, 0, 4)
            mav.statustext_send(6, b"hello")
        got.append((f.data, seen, mav.seq, mav.total_packets_sent, mav.total_bytes_sent))
    assert got[1] == got[0]
    assert got[0][2] == 4  # the sequence number wrapped


def test_send_fields_writes_what_send_writes_for_every_covered_type():
    """send_fields(type, *args) (no message object) puts the bytes send(type(*args)) puts on the file, with
    the same sequence numbers and counters; signed, or with a send callback, it takes send's own path."""
    class File:
        def __init__(self):
            self.data = []

        def write(self, b):
            self.data.append(bytes(b))

    rng = random.Random(11)
    for t in FAST:
        args = [[_value(ft, rng, rng.random() < 0.3) for ft in t.fieldtypes] for _ in range(3)]
        got = []
        for fields in (False, True):
            f = File()
            mav = mavwire.MAVLink(f, 9, 3)
            mav.seq = 254
            for a in args:
                mav.send_fields(t, *a) if fields else mav.send(t(*a))
            got.append((f.data, mav.seq, mav.total_packets_sent, mav.total_bytes_sent))
        assert got[1] == got[0], t.msgname
    # the paths that need the object: a send callback sees it, a signed link signs it
    spt = M.MAVLink_set_position_target_local_ned_message
    args = (1000, 2, 1, M.MAV_FRAME_LOCAL_NED, 0x0DC7, 0, 0, 0, 1.5, -2.0, 0.25, 0, 0, 0, 0, 0)
    for setup in ("callback", "signed"):
        out = []
        for fields in (False, True):
            f, seen = File(), []
            mav = mavwire.MAVLink(f, 9, 3)
            if setup == "callback":
                mav.set_send_callback(lambda m: seen.append((m.get_type(), m.vx)))
            else:
                mav.signing.secret_key, mav.signing.sign_outgoing, mav.signing.timestamp = bytes(range(32)), True, 7
            mav.send_fields(spt, *args) if fields else mav.send(spt(*args))
            out.append((f.data, seen))
        assert out[1] == out[0] and (out[0][1] or out[0][0][0][2] & M.MAVLINK_IFLAG_SIGNED), setup


def test_the_crc_without_fastcrc_is_the_same():
    rng = random.Random(5)
    slow = mavwire._pymavlink_crc16(M)
    for _ in range(200):
        data, init = bytes(rng.randrange(256) for _ in range(rng.randrange(1, 300))), rng.randrange(1 << 16)
        assert slow(data, init) == mavwire._mcrf4xx(data, init)
        assert slow(bytearray(data), 0xFFFF) == M.x25crc(data).crc
