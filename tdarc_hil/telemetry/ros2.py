"""ROS 2 over Zenoh: the run as rmw_zenoh publishes it, for ROS 2 nodes and tools.

With ``[telemetry] ros2 = true`` (or ``--ros2``) the telemetry worker's Zenoh session also
speaks rmw_zenoh's wire format (``ros2/rmw_zenoh``'s ``docs/design.md``), so that a ROS 2
machine with ``RMW_IMPLEMENTATION=rmw_zenoh_cpp`` sees a node and its topics::

    /<ns>/joint_states    sensor_msgs/msg/JointState        the config's joints: q, dq, tau
    /<ns>/adaptive_gains  tdarc_msgs/msg/AdaptiveGains      every leg's adaptive gains
    /<ns>/loop_timing     tdarc_msgs/msg/LoopTiming         lateness, compute, end-to-end
    /diagnostics          diagnostic_msgs/msg/DiagnosticArray  the daemon's state, each leg

What rmw_zenoh needs, and where it is made here:

- a key expression per topic, ``<domain_id>/<fully qualified name without its leading
  slash>/<DDS type name>/<type hash>`` (:func:`topic_key`), e.g.
  ``0/ccub/joint_states/sensor_msgs::msg::dds_::JointState_/RIHS01_a13e...``;
- the type hash RIHS01 as ROS 2 computes it (REP-2016, ``rosidl_generator_type_description``):
  SHA-256 of the JSON of the type's description (its fields' names and type ids, and those of
  every type it refers to, default values left out), :func:`type_hash`;
- liveliness tokens for the node and each publisher, ``@ros2_lv/<domain_id>/<session id>/
  <node id>/<node id>/NN/<enclave>/<namespace>/<node>`` and ``@ros2_lv/<domain_id>/<session
  id>/<node id>/<entity id>/MP/<enclave>/<namespace>/<node>/<topic>/<type>/<hash>/<qos>``,
  every ``/`` inside a part written ``%`` (:func:`node_token`, :func:`publisher_token`);
  without them ``ros2 topic list`` does not show the topics;
- an attachment on every sample (:func:`attachment`): the publisher's int64 sequence number,
  an int64 timestamp (ns), a length byte 16 and the publisher's 16-byte GID, as the Zenoh
  serializer writes them (little-endian; LEB128 length); a sample without it is dropped;
- the payload in CDR (little-endian, XCDR1, the 4-byte encapsulation header ``00 01 00 00``),
  :func:`encode`.

The messages are parsed from ``.msg`` text (:data:`STANDARD_MSGS` for the ROS 2 ones this
module publishes, ``msg/*.msg`` beside it for ``tdarc_msgs``): one definition gives the type
hash, the CDR layout and the ``.msg`` files a ROS 2 machine builds to decode the project's own
types. Nothing here opens a session: :class:`Ros2Bridge` takes the worker's.
"""

from __future__ import annotations

import hashlib
import json
import math
import re
import struct
import time
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final

from tdarc_hil.base.errors import TelemetryError

#: The ROS 2 message definitions this module publishes or refers to (Jazzy's, fields only:
#: the comments and constants of the originals change nothing in the hash or the layout).
STANDARD_MSGS: Final = {
    "builtin_interfaces/msg/Time": "int32 sec\nuint32 nanosec\n",
    "std_msgs/msg/Header": "builtin_interfaces/Time stamp\nstring frame_id\n",
    "std_msgs/msg/String": "string data\n",
    "sensor_msgs/msg/JointState": ("std_msgs/Header header\nstring[] name\nfloat64[] position\n"
                                   "float64[] velocity\nfloat64[] effort\n"),
    "diagnostic_msgs/msg/KeyValue": "string key\nstring value\n",
    "diagnostic_msgs/msg/DiagnosticStatus": (
        "byte OK=0\nbyte WARN=1\nbyte ERROR=2\nbyte STALE=3\nbyte level\nstring name\n"
        "string message\nstring hardware_id\nKeyValue[] values\n"),
    "diagnostic_msgs/msg/DiagnosticArray": ("std_msgs/Header header\n"
                                            "DiagnosticStatus[] status\n"),
}
#: The project's own types, as ``tdarc_msgs`` (``msg/<Name>.msg`` beside this module).
OWN_PACKAGE: Final = "tdarc_msgs"
MSG_DIR: Final = Path(__file__).parent / "msg"

# -- .msg definitions ----------------------------------------------------------------------

#: rosidl's type_description_interfaces/FieldType ids of the primitive types (``char`` is
#: uint8 and ``byte`` is octet in ROS 2's .msg-to-IDL mapping).
FIELD_TYPE_ID: Final = {
    "int8": 2, "uint8": 3, "char": 3, "int16": 4, "uint16": 5, "int32": 6, "uint32": 7,
    "int64": 8, "uint64": 9, "float32": 10, "float64": 11, "bool": 15, "byte": 16,
    "string": 17, "wstring": 18,
}
FIELD_TYPE_NESTED: Final = 1
FIELD_TYPE_BOUNDED_STRING: Final = 21
#: added to a type id for a fixed array, a bounded sequence, an unbounded sequence
ARRAY_OFFSET, BOUNDED_SEQUENCE_OFFSET, UNBOUNDED_SEQUENCE_OFFSET = 48, 96, 144

#: CDR: primitive -> (struct format, size = alignment)
_CDR: Final = {
    "int8": ("b", 1), "uint8": ("B", 1), "char": ("B", 1), "byte": ("B", 1), "bool": ("?", 1),
    "int16": ("h", 2), "uint16": ("H", 2), "int32": ("i", 4), "uint32": ("I", 4),
    "int64": ("q", 8), "uint64": ("Q", 8), "float32": ("f", 4), "float64": ("d", 8),
}
_FIELD_RE = re.compile(
    r"^(?P<base>[A-Za-z][A-Za-z0-9_]*(?:/[A-Za-z][A-Za-z0-9_]*)?)(?:<=(?P<strcap>\d+))?"
    r"(?:\[(?P<bounded><=)?(?P<size>\d*)\])?$")


@dataclass(frozen=True, slots=True)
class Field:
    """One field of a message: its name and type (``base`` a primitive or a type name)."""

    name: str
    base: str
    nested: bool
    array: str = ""  # "", "fixed", "bounded", "unbounded"
    size: int = 0  # a fixed array's length or a bounded sequence's capacity
    string_capacity: int = 0


@dataclass(frozen=True, slots=True)
class MsgType:
    """A parsed message type: ``pkg/msg/Name`` and its fields, in order."""

    name: str
    fields: tuple[Field, ...]

    @property
    def dds_name(self) -> str:
        """``pkg::msg::dds_::Name_``: the type name rmw_zenoh puts in keys and tokens."""
        pkg, kind, base = self.name.split("/")
        return f"{pkg}::{kind}::dds_::{base}_"


def parse_msg(name: str, text: str) -> MsgType:
    """A ``.msg`` definition (``name`` is ``pkg/msg/Name``); constants and comments skipped."""
    pkg = name.partition("/")[0]
    fields = []
    for number, raw in enumerate(text.splitlines(), start=1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        parts = line.split(None, 2)
        if len(parts) >= 2 and ("=" in parts[1] or parts[-1].startswith("=")):
            continue  # a constant: TYPE NAME=VALUE
        if len(parts) < 2:
            raise TelemetryError(f"{name} line {number}: {raw.strip()!r} is not a field")
        m = _FIELD_RE.match(parts[0])
        if m is None:
            raise TelemetryError(f"{name} line {number}: type {parts[0]!r} not understood")
        base = m["base"]
        nested = base not in FIELD_TYPE_ID
        if nested:
            tpkg, _, tname = base.rpartition("/")
            base = f"{tpkg or pkg}/msg/{tname}"
        array = "" if "[" not in parts[0] else (
            "bounded" if m["bounded"] else "fixed" if m["size"] else "unbounded")
        fields.append(Field(parts[1], base, nested, array, int(m["size"] or 0),
                            int(m["strcap"] or 0)))
    return MsgType(name, tuple(fields))


@dataclass
class Registry:
    """Message types by name; :func:`registry` holds the standard and the project's."""

    types: dict[str, MsgType] = field(default_factory=dict)

    def add(self, name: str, text: str) -> MsgType:
        self.types[name] = parse_msg(name, text)
        return self.types[name]

    def __getitem__(self, name: str) -> MsgType:
        try:
            return self.types[name]
        except KeyError:
            raise TelemetryError(f"message type {name!r} is not defined here") from None

    def referenced(self, name: str) -> list[str]:
        """Every type ``name`` refers to, directly or not, sorted (``name`` left out)."""
        seen: set[str] = set()
        todo = [name]
        while todo:
            for f in self[todo.pop()].fields:
                if f.nested and f.base not in seen:
                    seen.add(f.base)
                    todo.append(f.base)
        seen.discard(name)
        return sorted(seen)


def registry() -> Registry:
    """The standard types (:data:`STANDARD_MSGS`) and ``tdarc_msgs`` (``msg/*.msg``)."""
    reg = Registry()
    for name, text in STANDARD_MSGS.items():
        reg.add(name, text)
    for path in sorted(MSG_DIR.glob("*.msg")):
        reg.add(f"{OWN_PACKAGE}/msg/{path.stem}", path.read_text())
    return reg


# -- the type hash (REP-2016) ----------------------------------------------------------------

def _field_type(f: Field) -> dict[str, Any]:
    if f.nested:
        type_id = FIELD_TYPE_NESTED
    elif f.base == "string" and f.string_capacity:
        type_id = FIELD_TYPE_BOUNDED_STRING
    else:
        type_id = FIELD_TYPE_ID[f.base]
    type_id += {"": 0, "fixed": ARRAY_OFFSET, "bounded": BOUNDED_SEQUENCE_OFFSET,
                "unbounded": UNBOUNDED_SEQUENCE_OFFSET}[f.array]
    return {"type_id": type_id, "capacity": f.size, "string_capacity": f.string_capacity,
            "nested_type_name": f.base if f.nested else ""}


def _description(t: MsgType) -> dict[str, Any]:
    return {"type_name": t.name,
            "fields": [{"name": f.name, "type": _field_type(f)} for f in t.fields]}


def type_description(reg: Registry, name: str) -> dict[str, Any]:
    """The hashed part of ``type_description_interfaces/TypeDescription``, as rosidl makes it."""
    return {"type_description": _description(reg[name]),
            "referenced_type_descriptions": [_description(reg[n])
                                             for n in reg.referenced(name)]}


def type_hash(reg: Registry, name: str) -> str:
    """``RIHS01_<sha256>`` of the type's description: JSON with ``", "`` and ``": "``
    separators, keys in rosidl's order, as ``rosidl_generator_type_description`` writes it."""
    text = json.dumps(type_description(reg, name), ensure_ascii=True, allow_nan=False)
    return "RIHS01_" + hashlib.sha256(text.encode()).hexdigest()


# -- CDR -------------------------------------------------------------------------------------

#: The encapsulation header of little-endian plain CDR (what ROS 2 writes).
CDR_HEADER: Final = b"\x00\x01\x00\x00"


class _Writer:
    def __init__(self) -> None:
        self.buf = bytearray(CDR_HEADER)

    def align(self, n: int) -> None:
        pad = -(len(self.buf) - len(CDR_HEADER)) % n
        if pad:
            self.buf += bytes(pad)

    def prim(self, kind: str, value: Any) -> None:
        fmt, size = _CDR[kind]
        self.align(size)
        self.buf += struct.pack("<" + fmt, value)

    def string(self, value: str) -> None:
        data = value.encode()
        self.prim("uint32", len(data) + 1)
        self.buf += data + b"\x00"


def _write(reg: Registry, w: _Writer, t: MsgType, value: Mapping[str, Any]) -> None:
    for f in t.fields:
        try:
            v = value[f.name]
        except KeyError:
            raise TelemetryError(f"{t.name}: no value for field {f.name!r}") from None
        if f.array:
            items = list(v)
            if f.array == "fixed" and len(items) != f.size:
                raise TelemetryError(f"{t.name}.{f.name}: {len(items)} values for an array"
                                     f" of {f.size}")
            if f.array != "fixed":
                w.prim("uint32", len(items))
            for item in items:
                _write_one(reg, w, f, item)
        else:
            _write_one(reg, w, f, v)


def _write_one(reg: Registry, w: _Writer, f: Field, v: Any) -> None:
    if f.nested:
        _write(reg, w, reg[f.base], v)
    elif f.base in ("string", "wstring"):
        w.string(str(v))
    else:
        w.prim(f.base, v)


def encode(reg: Registry, name: str, value: Mapping[str, Any]) -> bytes:
    """A message (nested mappings, sequences as iterables) in ROS 2's CDR."""
    w = _Writer()
    _write(reg, w, reg[name], value)
    return bytes(w.buf)


# -- keys, tokens, attachment ------------------------------------------------------------------

#: The QoS rmw_zenoh writes in a token for RELIABLE, VOLATILE, KEEP_LAST depth 10 (its
#: defaults are left empty: reliability, durability, history; deadline, lifespan and
#: liveliness at their defaults): what ``ros2 topic echo`` subscribes with.
QOS_RELIABLE_DEPTH_10: Final = "::,10:,:,:,,"
#: The Zenoh serializer's bytes for (int64 sequence number, int64 timestamp, 16-byte GID).
ATTACHMENT: Final = struct.Struct("<qqB16s")
GID_BYTES: Final = 16
_NAME_RE = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")


def mangle(name: str) -> str:
    """A name in a token: every ``/`` as ``%`` (an empty name, the root namespace, is ``%``)."""
    return name.replace("/", "%") or "%"


def check_namespace(ns: str) -> str:
    """A ROS 2 namespace, ``/`` first (``ccub`` -> ``/ccub``); TelemetryError if not one."""
    full = ns if ns.startswith("/") else "/" + ns
    if full != "/" and not all(_NAME_RE.fullmatch(p) for p in full[1:].split("/")):
        raise TelemetryError(f"ROS 2 namespace {ns!r} is not a ROS 2 name: tokens of letters,"
                             " digits and _ (not first a digit) between single slashes")
    return full


def fully_qualified(namespace: str, topic: str) -> str:
    """``/ccub`` + ``joint_states`` -> ``/ccub/joint_states``; an absolute topic stays."""
    if topic.startswith("/"):
        return topic
    return f"{namespace.rstrip('/')}/{topic}"


def topic_key(domain_id: int, topic: str, dds_type: str, hash_: str) -> str:
    """rmw_zenoh's key expression of a topic's samples (``topic`` fully qualified)."""
    return f"{domain_id}/{topic.strip('/')}/{dds_type}/{hash_}"


def node_token(domain_id: int, zid: str, node_id: int, namespace: str, node: str,
               enclave: str = "") -> str:
    """The liveliness token of a node (entity kind ``NN``)."""
    return (f"@ros2_lv/{domain_id}/{zid}/{node_id}/{node_id}/NN/{mangle(enclave)}/"
            f"{mangle(namespace if namespace != '/' else '')}/{node}")


def publisher_token(domain_id: int, zid: str, node_id: int, entity_id: int, namespace: str,
                    node: str, topic: str, dds_type: str, hash_: str,
                    qos: str = QOS_RELIABLE_DEPTH_10, enclave: str = "") -> str:
    """The liveliness token of a message publisher (entity kind ``MP``)."""
    return (f"@ros2_lv/{domain_id}/{zid}/{node_id}/{entity_id}/MP/{mangle(enclave)}/"
            f"{mangle(namespace if namespace != '/' else '')}/{node}/{mangle(topic)}/"
            f"{dds_type}/{hash_}/{qos}")


def gid_of(token: str) -> bytes:
    """A publisher's 16-byte GID, derived from its token (rmw_zenoh hashes the token too,
    with XXH3-128; a subscriber takes the attachment's GID as it is)."""
    return hashlib.blake2b(token.encode(), digest_size=GID_BYTES).digest()


def attachment(sequence: int, timestamp_ns: int, gid: bytes) -> bytes:
    """The attachment rmw_zenoh reads from every sample (33 bytes)."""
    return ATTACHMENT.pack(sequence, timestamp_ns, GID_BYTES, gid)


def parse_attachment(data: bytes) -> tuple[int, int, bytes]:
    """(sequence number, timestamp ns, GID) of an attachment; TelemetryError if not one."""
    if len(data) != ATTACHMENT.size or data[16] != GID_BYTES:
        raise TelemetryError(f"not an rmw_zenoh attachment: {len(data)} bytes {data[:20]!r}")
    seq, ts, _, gid = ATTACHMENT.unpack(data)
    return seq, ts, gid


def stamp(unix_ns: int) -> dict[str, int]:
    """A ``builtin_interfaces/Time`` of Unix nanoseconds."""
    sec, nanosec = divmod(max(0, int(unix_ns)), 1_000_000_000)
    return {"sec": sec, "nanosec": nanosec}


# -- the options and the publisher ---------------------------------------------------------------

@dataclass(frozen=True, slots=True)
class Ros2Options:
    """What ``[telemetry] ros2`` publishes (validated by the config; see docs/telemetry.md).

    ``joint_states_every`` and ``gains_every``: publish every N-th cycle (cycle % N == 0).
    """

    domain_id: int = 0
    namespace: str = "/"
    node: str = "tdarc_hil"
    joint_states_every: int = 10
    gains_every: int = 20

    def __post_init__(self) -> None:
        if not 0 <= self.domain_id <= 232:
            raise TelemetryError(f"ROS 2 domain id {self.domain_id} must be in 0..232")
        object.__setattr__(self, "namespace", check_namespace(self.namespace))
        if not _NAME_RE.fullmatch(self.node):
            raise TelemetryError(f"ROS 2 node name {self.node!r} is not a ROS 2 name")
        for what in ("joint_states_every", "gains_every"):
            if getattr(self, what) < 1:
                raise TelemetryError(f"ROS 2 {what} = {getattr(self, what)} must be >= 1")


#: topic (relative to the namespace, or absolute) -> message type
TOPICS: Final = {
    "joint_states": "sensor_msgs/msg/JointState",
    "adaptive_gains": f"{OWN_PACKAGE}/msg/AdaptiveGains",
    "loop_timing": f"{OWN_PACKAGE}/msg/LoopTiming",
    "/diagnostics": "diagnostic_msgs/msg/DiagnosticArray",
}
#: diagnostic_msgs/DiagnosticStatus levels
DIAG_OK, DIAG_WARN, DIAG_ERROR = 0, 1, 2


@dataclass(frozen=True, slots=True)
class Ros2Topic:
    """One published topic: its names, key and token, as computed once."""

    topic: str
    msg_type: str
    dds_type: str
    type_hash: str
    key: str
    token: str
    gid: bytes


def ros2_topics(opts: Ros2Options, zid: str, reg: Registry | None = None) -> list[Ros2Topic]:
    """Every topic of :data:`TOPICS` with its key expression and liveliness token."""
    reg = reg or registry()
    out = []
    for entity_id, (topic, msg_type) in enumerate(TOPICS.items(), start=1):
        fq = fully_qualified(opts.namespace, topic)
        t = reg[msg_type]
        h = type_hash(reg, msg_type)
        token = publisher_token(opts.domain_id, zid, 0, entity_id, opts.namespace, opts.node,
                                fq, t.dds_name, h)
        out.append(Ros2Topic(fq, msg_type, t.dds_name, h,
                             topic_key(opts.domain_id, fq, t.dds_name, h), token, gid_of(token)))
    return out


def own_key_patterns(opts: Ros2Options) -> list[str]:
    """The key expressions of the namespace's topics, of any type: only the daemon publishes
    there (the worker's access control refuses them from other sessions). ``/diagnostics``
    is every node's and stays open."""
    return [f"{opts.domain_id}/{fully_qualified(opts.namespace, topic).strip('/')}/*/*"
            for topic in TOPICS if not topic.startswith("/")]


class Ros2Bridge:
    """Publishes the run's ROS 2 topics on an open Zenoh session (the worker's).

    Declares the node's and each publisher's liveliness token and one Zenoh publisher per
    topic (congestion control DROP, as the worker's other publishers: a slow subscriber costs
    samples, never a stall); :meth:`publish` encodes, numbers and attaches.
    """

    def __init__(self, session: Any, opts: Ros2Options) -> None:
        import zenoh

        self.opts = opts
        self.reg = registry()
        self.zid = str(session.zid())
        self.topics = {t.topic: t for t in ros2_topics(opts, self.zid, self.reg)}
        self.node_token = node_token(opts.domain_id, self.zid, 0, opts.namespace, opts.node)
        self.seq = dict.fromkeys(self.topics, 0)
        self.counts = dict.fromkeys(self.topics, 0)
        self._tokens = [session.liveliness().declare_token(self.node_token)]
        self._pubs: dict[str, Any] = {}
        for t in self.topics.values():
            self._pubs[t.topic] = session.declare_publisher(
                t.key, congestion_control=zenoh.CongestionControl.DROP)
            self._tokens.append(session.liveliness().declare_token(t.token))

    def topic(self, relative: str) -> Ros2Topic:
        return self.topics[fully_qualified(self.opts.namespace, relative)]

    def publish(self, relative: str, value: Mapping[str, Any]) -> None:
        t = self.topic(relative)
        payload = encode(self.reg, t.msg_type, value)
        self.seq[t.topic] += 1
        self._pubs[t.topic].put(payload, attachment=attachment(self.seq[t.topic],
                                                               time.time_ns(), t.gid))
        self.counts[t.topic] += 1

    # -- the messages ------------------------------------------------------------------------

    def joint_states(self, unix_ns: int, names: Sequence[str], q: Iterable[float],
                     dq: Iterable[float], tau: Iterable[float]) -> None:
        self.publish("joint_states", {
            "header": {"stamp": stamp(unix_ns), "frame_id": ""}, "name": list(names),
            "position": list(q), "velocity": list(dq), "effort": list(tau)})

    def adaptive_gains(self, unix_ns: int, cycle: int, legs: Sequence[str],
                       gains: Sequence[Sequence[float]]) -> None:
        """``gains``: per leg, (beta0_hat, beta1_hat, c, s_norm, xi_norm, at_upper)."""
        cols = list(zip(*gains, strict=True)) if gains else [()] * 6
        self.publish("adaptive_gains", {
            "header": {"stamp": stamp(unix_ns), "frame_id": ""}, "cycle": cycle,
            "legs": list(legs), "beta0_hat": cols[0], "beta1_hat": cols[1], "c": cols[2],
            "s_norm": cols[3], "xi_norm": cols[4],
            "at_upper": [int(v) & 0xFF if math.isfinite(v) else 0 for v in cols[5]]})

    def loop_timing(self, unix_ns: int, loop: Mapping[str, Any]) -> None:
        """From the worker's ``tdarc.loop/1`` payload."""
        value: dict[str, Any] = {
            "header": {"stamp": stamp(unix_ns), "frame_id": ""},
            "cycle": loop["cycle"] or 0, "window_cycles": loop["window_cycles"],
            "overruns": loop["overruns"] or 0, "skipped_periods": loop["skipped_periods"] or 0,
            "cycles_per_s": float(loop["cycles_per_s"]),
            "ring_dropped": int(loop["telemetry"]["ring_dropped"])}
        for kind in ("lateness", "compute", "end_to_end"):
            for stat in ("p50", "p99", "max"):
                v = loop[f"{kind}_us"][stat]
                value[f"{kind}_{stat}_us"] = math.nan if v is None else float(v)
        self.publish("loop_timing", value)

    def diagnostics(self, unix_ns: int, status: Mapping[str, Any]) -> None:
        """From the worker's ``tdarc.status/1`` payload: the daemon, then each leg."""
        state = status["state"] or "UNKNOWN"
        fault = status.get("fault")
        level = DIAG_ERROR if state == "FAULT" else DIAG_OK
        message = state if not fault else f"{state}: {fault.get('message', '')}"
        robot = str(status["robot"])
        daemon = {"level": level, "name": f"{self.opts.node}: {robot} daemon",
                  "message": message, "hardware_id": robot,
                  "values": _key_values({
                      "state": state, "cycle": status["cycle"],
                      "scenario": status.get("scenario"), "lockstep": status.get("lockstep"),
                      "period_s": status.get("period_s"),
                      "state_changes": len(status.get("state_changes", [])),
                      "faults": len(status.get("faults", [])),
                      "ring_dropped": status.get("telemetry", {}).get("ring_dropped")})}
        legs = [{"level": level, "name": f"{self.opts.node}: {robot} leg {name}",
                 "message": f"{leg['controller']} on {leg['channel']}",
                 "hardware_id": f"{robot}/{leg['channel']}",
                 "values": _key_values({"joints": ",".join(leg["joints"]),
                                        **leg.get("counters", {})})}
                for name, leg in status.get("legs", {}).items()]
        self.publish("/diagnostics", {"header": {"stamp": stamp(unix_ns), "frame_id": ""},
                                      "status": [daemon, *legs]})

    def close(self) -> None:
        """Undeclare the publishers and the tokens; safe twice."""
        for pub in self._pubs.values():
            pub.undeclare()
        self._pubs.clear()
        for token in self._tokens:
            token.undeclare()
        self._tokens.clear()


def _key_values(values: Mapping[str, Any]) -> list[dict[str, str]]:
    return [{"key": str(k), "value": "" if v is None else str(v)} for k, v in values.items()]
