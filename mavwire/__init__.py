"""mavwire — pymavlink's MAVLink 2 codec with a fast path: the same bytes, the same message objects.

pymavlink encodes and decodes every message through generic Python code: a
header object, a CRC object, per-field loops, a parser that re-reads its buffer
state byte count by byte count. About 12 µs per message on our machines — a
third of a dry run, where four vehicles and the bridge exchange ~150 messages
per simulated second. :class:`MAVLink` here is a drop-in subclass of a
dialect's ``MAVLink`` class that takes a shorter path for the common case and
leaves everything else to pymavlink, unchanged:

* **decode** (``parse_char``, ``parse_buffer``, and :meth:`parse_fast` for callers with a
  parsing loop of their own): a complete, unsigned MAVLink 2
  frame with no incompatibility flags, of a message without arrays or strings,
  whose CRC checks, on a parser without a signing key. Its message object is
  built by code generated per type from a template: the same class, the same attributes in the
  same order, the same header, ``_msgbuf``, ``_payload`` and ``_crc`` as
  pymavlink's ``decode`` gives, and the parser is left in the same state
  (buffer index, expected length, counters, callbacks). Any other frame, and any
  frame that fails a check, goes to pymavlink's own parser, which reports it
  exactly as before (a bad CRC is still a ``BAD_DATA`` with pymavlink's reason).
* **encode** (``send`` and :meth:`MAVLink.pack`): a message of such a type, not
  signed and not forced to MAVLink 1: the payload packed with the type's own
  ``struct``, trailing zeros cut as MAVLink 2 requires, header and CRC packed
  in one go. The message object gets the same ``_header``, ``_payload``,
  ``_msgbuf`` and ``_crc`` that pymavlink's ``pack`` gives it. A caller that
  only wants the bytes sent (a set-point stream) can skip the object:
  :meth:`send_fields` ``(msgtype, *args)`` writes what ``send(msgtype(*args))`` writes.

Both are checked against pymavlink for every eligible message of the dialect
(``tests/test_mavwire.py``). It is shared by ``mavswarm`` and ``sitl_mock``
(which must not import each other's code) and imports only pymavlink and
fastcrc.
"""

from __future__ import annotations

import copy
import keyword
import operator
import struct
from types import ModuleType
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as _ardupilotmega

try:  # the CRC pymavlink itself uses when it is installed
    from fastcrc.crc16 import mcrf4xx as _mcrf4xx
except Exception:  # noqa: BLE001 - pymavlink's own fallback applies then
    _mcrf4xx = None

__all__ = ["MAVLink", "fast_class", "eligible"]

_STX2 = 0xFD
_HDR = struct.Struct("<BBBBBBBHB")
_CRC = struct.Struct("<H")
_X25_INIT = 0xFFFF


def eligible(msgtype: type) -> bool:
    """Whether the fast path covers this message class: no array fields, no strings, field names that can be
    attribute names in generated code (every type of the common and ArduPilot dialects)."""
    return (all(n == 1 for n in msgtype.lengths) and "char" not in msgtype.fieldtypes
            and all(n.isidentifier() and not keyword.iskeyword(n) for n in msgtype.fieldnames))


class _Spec:
    """What the fast path needs of one message type, worked out once."""

    __slots__ = ("cls", "msgid", "id_lo", "id_hi", "size", "unpack", "unpack_from", "pack", "names", "template",
                 "values", "extra", "zeros", "build", "header", "order")

    def __init__(self, msgtype: type) -> None:
        self.cls = msgtype
        self.msgid = msgtype.id
        self.id_lo, self.id_hi = msgtype.id & 0xFFFF, msgtype.id >> 16
        self.size = msgtype.unpacker.size
        self.unpack = msgtype.unpacker.unpack
        self.unpack_from = msgtype.unpacker.unpack_from
        self.pack = msgtype.unpacker.pack
        self.names = tuple(msgtype.ordered_fieldnames)  # wire order, the unpacker's order
        # wire order as indices into the constructor's arguments (fieldnames order): send_fields
        order = operator.itemgetter(*[list(msgtype.fieldnames).index(n) for n in self.names])
        self.order = order if len(self.names) > 1 else (lambda a, _o=order: (_o(a),))
        get = operator.attrgetter(*self.names)
        self.values = get if len(self.names) > 1 else (lambda m, _g=get: (_g(m),))
        # what a decoded object of this type holds: build one as pymavlink does, keep its attribute
        # dictionary (in pymavlink's order) as the template that field values and framing overwrite
        self.template = dict(msgtype(*[0] * len(msgtype.fieldnames)).__dict__)
        self.extra = bytes((msgtype.crc_extra,))
        self.zeros = bytes(self.size)
        self.build = None  # set by fast_class: (buf, idx, end, mlen, crc, values) -> the decoded message
        self.header = None  # set by fast_class: (mlen, seq, sysid, compid, compat_flags) -> its MAVLink_header


def _header_of(spec: _Spec, header_cls: type) -> Any:
    """``(mlen, seq, sysid, compid, compat_flags) -> MAVLink_header`` of an encoded message of ``spec``'s type."""
    def header(mlen, seq, sysid, compid, compat, _h=header_cls, _id=spec.msgid):
        return _h(_id, 0, compat, mlen, seq, sysid, compid)
    return header


def _first_build(spec: _Spec, header_cls: type) -> Any:
    """``spec.build`` until the type's first frame is decoded: generates the real one (``_builders``) then,
    so that importing mavwire compiles nothing (most of the dialect's types are never received)."""
    def build(*args):
        _builders(spec, header_cls)
        return spec.build(*args)
    return build


def _builders(spec: _Spec, header_cls: type) -> None:
    """Give ``spec`` the function that builds a decoded message the way pymavlink does.

    A decoded message gets its attributes set one by one in the template's order (the order pymavlink's
    constructor sets them, so the object's dictionary is the one a constructed message has), in code
    generated once per type: half the work of copying the template and updating it field by field.
    """
    index = {n: i for i, n in enumerate(spec.names)}
    consts: list = []
    lines = []
    for k, v in spec.template.items():
        if k in index:
            val = f"t[{index[k]}]"
        elif k == "_header":
            val = f"_H({spec.msgid}, 0, buf[idx + 3], mlen, buf[idx + 4], buf[idx + 5], buf[idx + 6])"
        elif k == "_payload":
            val = "msgbuf[6:-2]"
        elif k == "_msgbuf":
            val = "msgbuf"
        elif k == "_crc":
            val = "crc"
        elif k == "_signed":
            val = "False"
        else:  # what every message of the type shares with the template (its type name, field names ...)
            val = f"_K[{len(consts)}]"
            consts.append(v)
        lines.append(f"    m.{k} = {val}\n")
    ns = {"_new": object.__new__, "_C": spec.cls, "_K": tuple(consts), "_H": header_cls}
    exec("def build(buf, idx, end, mlen, crc, t):\n"  # noqa: S102 - generated from the dialect's own names
         "    msgbuf = buf[idx:end]\n"
         "    m = _new(_C)\n" + "".join(lines) + "    return m\n", ns)
    spec.build = ns["build"]


def _pymavlink_crc16(dialect: ModuleType) -> Any:
    """CRC-16/MCRF4XX continued from ``crc`` over ``data``, by pymavlink's ``x25crc`` (without fastcrc)."""
    def crc16(data: Any, crc: int) -> int:
        c = dialect.x25crc()
        c.crc = crc
        c.accumulate(bytes(data))
        return c.crc
    return crc16


_classes: dict[str, type] = {}


def fast_class(dialect: ModuleType) -> type:
    """The fast ``MAVLink`` subclass for a pymavlink dialect module (built once per dialect)."""
    cls = _classes.get(dialect.__name__)
    if cls is not None:
        return cls
    specs: dict[int, _Spec] = {}
    if getattr(dialect, "WIRE_PROTOCOL_VERSION", "") == "2.0":
        for msgid, msgtype in dialect.mavlink_map.items():
            if eligible(msgtype):
                specs[msgid] = _Spec(msgtype)
    header_cls = dialect.MAVLink_header
    for spec in specs.values():
        spec.build = _first_build(spec, header_cls)
        spec.header = _header_of(spec, header_cls)
    crc16 = _mcrf4xx if _mcrf4xx is not None else _pymavlink_crc16(dialect)
    v2_idle_length = dialect.HEADER_LEN_V2 + 2
    ignore_crc = bool(dialect.MAVLINK_IGNORE_CRC)
    base = dialect.MAVLink
    legacy = base._MAVLink__parse_char_legacy  # noqa: SLF001 - the parser pymavlink's parse_char wraps

    def _fast_frame(self: Any) -> Any:
        """Decode the frame at the buffer's index if the fast path covers it, else None (nothing consumed)."""
        buf = self.buf
        idx = self.buf_index
        avail = len(buf) - idx
        if avail < 12 or buf[idx] != _STX2 or buf[idx + 2] or ignore_crc or self.signing.secret_key is not None:
            return None
        mlen = buf[idx + 1]
        end = idx + mlen + 12
        if avail < mlen + 12:
            return None
        spec = specs.get(buf[idx + 7] | buf[idx + 8] << 8 | buf[idx + 9] << 16)
        if spec is None:
            return None
        crc = buf[end - 2] | buf[end - 1] << 8
        if crc16(spec.extra, crc16(buf[idx + 1:end - 2], _X25_INIT)) != crc:
            return None  # pymavlink reports it
        if mlen >= spec.size:
            t = spec.unpack_from(buf, idx + 10)
        else:
            t = spec.unpack(buf[idx + 10:end - 2] + spec.zeros[mlen:])  # trailing zeros cut: put back
        m = spec.build(buf, idx, end, mlen, crc, t)
        self.buf_index = end
        self.expected_length = v2_idle_length
        self.have_prefix_error = False
        return m

    def _done(self: Any, m: Any) -> Any:
        """What pymavlink's ``parse_char`` does after its parser: count, call back, free a consumed buffer."""
        if m is not None:
            self.total_packets_received += 1
            if self.callback is not None and self.callback_args is not None and self.callback_kwargs is not None:
                self.callback(m, *self.callback_args, **self.callback_kwargs)
        if self.buf_index != 0 and len(self.buf) == self.buf_index:
            self.buf = bytearray()
            self.buf_index = 0
        return m

    def parse_char(self: Any, c: Any) -> Any:
        """pymavlink's ``parse_char``, trying the fast path before its own parser."""
        self.buf.extend(c)
        self.total_bytes_received += len(c)
        m = _fast_frame(self)
        return _done(self, legacy(self) if m is None else m)

    def parse_fast(self: Any) -> Any:
        """The next message in the buffer if the fast path covers it (as ``parse_char(b"")`` would give
        it), else None with nothing consumed: the caller then goes on with ``parse_char``."""
        m = _fast_frame(self)
        return None if m is None else _done(self, m)

    def parse_buffer(self: Any, s: Any) -> Any:
        """pymavlink's ``parse_buffer``; an empty buffer ends it without another pass through the parser."""
        m = parse_char(self, s)
        if m is None:
            return None
        ret = [m]
        while True:
            if not self.buf:  # what pymavlink's parser does on an empty buffer, and all it does
                self.have_prefix_error = False
                return ret
            m = parse_char(self, b"")
            if m is None:
                return ret
            ret.append(m)

    def pack(self: Any, mavmsg: Any, force_mavlink1: bool = False) -> bytes:
        """``mavmsg.pack(self)``, the fast way where it applies (and with the same side effects on ``mavmsg``)."""
        spec = specs.get(mavmsg.id)
        if spec is None or force_mavlink1 or self.signing.sign_outgoing or type(mavmsg) is not spec.cls:
            return mavmsg.pack(self, force_mavlink1=force_mavlink1)
        payload = spec.pack(*spec.values(mavmsg))
        p = payload.rstrip(b"\x00") or payload[:1]  # MAVLink 2 drops trailing zeros, keeps one byte
        seq, sysid, compid = self.seq, self.srcSystem, self.srcComponent
        n = len(p)
        frame = _HDR.pack(_STX2, n, 0, 0, seq, sysid, compid, spec.id_lo, spec.id_hi) + p
        crc = crc16(spec.extra, crc16(frame[1:], _X25_INIT))
        frame += _CRC.pack(crc)
        mavmsg._payload = p
        mavmsg._header = spec.header(n, seq, sysid, compid, 0)
        mavmsg._msgbuf = bytearray(frame)
        mavmsg._crc = crc
        return frame

    def send_fields(self: Any, msgtype: type, *args: Any) -> None:
        """``send(msgtype(*args))`` — the same bytes on the same file, the same counters — without building
        the message object where nothing would see it (a covered type, not signed, no send callback)."""
        spec = specs.get(msgtype.id)
        if spec is None or spec.cls is not msgtype or self.signing.sign_outgoing or self.send_callback is not None:
            send(self, msgtype(*args))
            return
        payload = spec.pack(*spec.order(args))
        p = payload.rstrip(b"\x00") or payload[:1]  # MAVLink 2 drops trailing zeros, keeps one byte
        frame = _HDR.pack(_STX2, len(p), 0, 0, self.seq, self.srcSystem, self.srcComponent, spec.id_lo,
                          spec.id_hi) + p
        frame += _CRC.pack(crc16(spec.extra, crc16(frame[1:], _X25_INIT)))
        self.file.write(frame)
        self.seq = (self.seq + 1) % 256
        self.total_packets_sent += 1
        self.total_bytes_sent += len(frame)

    def send(self: Any, mavmsg: Any, force_mavlink1: bool = False) -> None:
        """pymavlink's ``send`` through :meth:`pack`."""
        buf = pack(self, mavmsg, force_mavlink1)
        self.file.write(buf)
        self.seq = (self.seq + 1) % 256
        self.total_packets_sent += 1
        self.total_bytes_sent += len(buf)
        if self.send_callback is not None and self.send_callback_args is not None \
                and self.send_callback_kwargs is not None:
            self.send_callback(mavmsg, *self.send_callback_args, **self.send_callback_kwargs)

    def __deepcopy__(self: Any, memo: dict) -> Any:
        """A copy with its own parser and signing state; the ``struct.Struct`` helpers (immutable, and
        not copyable) are shared."""
        new = object.__new__(type(self))
        memo[id(self)] = new
        for k, v in self.__dict__.items():
            new.__dict__[k] = v if isinstance(v, struct.Struct) else copy.deepcopy(v, memo)
        return new

    cls = type("MAVLink", (base,), {
        "__module__": __name__,
        "__doc__": f"{base.__module__}.MAVLink with mavwire's fast path for {len(specs)} message types.",
        "fast_types": frozenset(specs),
        "parse_char": parse_char, "parse_buffer": parse_buffer, "parse_fast": parse_fast, "pack": pack,
        "send": send, "send_fields": send_fields, "_fast_frame": _fast_frame, "__deepcopy__": __deepcopy__,
    })
    _classes[dialect.__name__] = cls
    return cls


#: The fast class for ArduPilot's MAVLink 2 dialect (``ardupilotmega``), the one both sides use.
MAVLink = fast_class(_ardupilotmega)
