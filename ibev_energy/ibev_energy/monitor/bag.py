"""rosbag2 recording and streaming reading (rosbags, mcap storage, metadata version 9).

Writing (:class:`BagRecorder`)
------------------------------
* ``rosbags.rosbag2.Writer`` with the mcap storage plugin, metadata version 9, and
  ``CompressionMode.STORAGE`` + zstd, i.e. compressed mcap *chunks* (the bag stays an
  ordinary mcap file that any mcap reader opens, not a compressed file).
* Serialized bytes are written exactly as received (``raw=True`` subscriptions): no
  re-serialisation.
* Per message, :meth:`BagRecorder.write` appends the mcap Message record to the rosbags
  mcap writer's pending chunk itself (one ``struct.pack`` and two writes; measured 1.3
  instead of 3.3 us per message, ``benchmarks/monitor_path.py``), keeping every counter
  the writer's ``close`` reads; the file is byte for byte what ``Writer.write`` writes
  (``test_wire_reference.py`` compares them). A rosbags whose writer does not look like 0.11's
  falls back to ``Writer.write``; so does ``BagRecorder(direct=False)``.
* Streaming: rosbags holds one pending chunk in memory (closed at 1 MiB); :meth:`flush`
  closes the pending chunk and flushes the file, and the monitor calls it once a second,
  so memory does not grow with the run and a killed recorder loses at most the last
  second. A bag whose writer never closed has no ``metadata.yaml`` and no mcap summary;
  :func:`iter_messages` then falls back to a linear mcap record scan and stops at the
  last complete chunk.
* Log time: the receive order is kept by giving each message a strictly increasing log
  time (receive wall time, bumped by 1 ns on ties), because readers return messages in
  log-time order and the monitor's duplicate/out-of-order counting depends on arrival
  order.
* QoS: every connection carries its contract QoS as ``offered_qos_profiles``
  (:func:`bag_qos`; ``run_meta`` is latched), so a replay re-offers ``reference/end`` latched.
* Scenario metadata: both in ``metadata.yaml`` ``custom_data`` (key ``ibev.run_meta``,
  a JSON object; rosbags supports custom_data) **and** as one ``run_meta``
  ``std_msgs/msg/String`` message written first, because custom_data is only written when
  the bag is closed and a killed recorder's bag must still describe itself.

Reading (:func:`iter_messages`, :func:`read_run_meta`, :func:`topic_counts`)
---------------------------------------------------------------------------
Streaming generators over ``(topic, msgtype, log_time_ns, rawdata)``; nothing is
accumulated. Topic names in the bag are the resolved names (``/car1/plant/motor``);
:func:`contract_name` maps them back to the contract's relative names.

Recovery (:func:`recover`)
--------------------------
A killed recorder's bag (no ``metadata.yaml``, mcap without summary) is read by
:func:`iter_messages` but not by rosbags' ``Reader`` or other rosbag2 tools.
:func:`recover` copies it, message by message with the same log times, into a new closed
bag at the same path (moving the original to ``<bag>.partial``), so every tool opens it;
``custom_data`` then also holds ``ibev.recovered`` (what was copied, and that the source was
truncated).
"""

from __future__ import annotations

import json
import struct
import time
from pathlib import Path
from typing import Any, Dict, Iterator, Mapping, Optional, Sequence, Tuple

from ibev_msgs_py import contract

#: Topic (relative) of the scenario metadata message.
RUN_META_TOPIC = "run_meta"
RUN_META_TYPE = "std_msgs/msg/String"
#: custom_data key of the scenario metadata (JSON object).
CUSTOM_DATA_KEY = "ibev.run_meta"
#: custom_data key written by :func:`recover` (JSON object).
RECOVERED_KEY = "ibev.recovered"

#: mcap Message record head: opcode 0x05, record length, channel id, sequence 0, log
#: time, publish time (rosbags ``McapWriter.write``).
_MSG_HEAD = struct.Struct("<BQHIQQ").pack
#: Pending chunk size above which rosbags' mcap writer closes the chunk.
_CHUNK_BYTES = 2 ** 20

_TYPESTORE = None
_MSGDEFS: Dict[str, Any] = {}


def typestore():
    """The rosbags typestore of ROS 2 Jazzy (cached)."""
    global _TYPESTORE
    if _TYPESTORE is None:
        from rosbags.typesys import Stores, get_typestore

        _TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
    return _TYPESTORE


def deserialize(raw, msgtype: str):
    """CDR bytes -> rosbags message object, tolerant of trailing padding.

    rclpy's serializer (Fast-CDR) may append up to 8 bytes of alignment padding after
    empty float64 sequences (measured: a JointState with empty velocity/effort is 8 bytes
    longer than the rosbags encoding), which ``Typestore.deserialize_cdr`` rejects as a
    size mismatch (it allows 3). The payload is identical, so this reads it with the
    typestore's own decoder and ignores the padding.
    """
    ts = typestore()
    data = memoryview(raw)
    if len(data) < 4 or bytes(data[:2]) not in (b"\x00\x00", b"\x00\x01"):
        raise ValueError(f"invalid or unsupported CDR encapsulation for {msgtype}")
    msgdef = _MSGDEFS.get(msgtype)
    if msgdef is None:  # cached: the lookup costs about as much as decoding a small message
        msgdef = _MSGDEFS[msgtype] = ts.get_msgdef(msgtype)
    func = msgdef.deserialize_cdr_le if data[1] else msgdef.deserialize_cdr_be
    message, _ = func(data[4:], 0, msgdef.cls, ts)
    return message


def recorded_topics() -> Tuple[Tuple[str, str], ...]:
    """(relative name, type) of every topic the monitor records: the loop topics of the
    contract, ``reference/end``, ``plant/start``, ``run/input_counts`` and
    ``energy/indices``."""
    names = [t.name for t in contract.loop_topics()] + [contract.PROFILE_END,
                                                        contract.PLANT_START,
                                                        contract.INPUT_COUNTS,
                                                        contract.ENERGY_INDICES]
    return tuple((n, contract.topic(n).msg_type) for n in names)


def resolve(namespace: str, name: str) -> str:
    """Fully qualified name of relative ``name`` in ``namespace`` ("/" or "/car1")."""
    ns = "/" + namespace.strip("/") if namespace.strip("/") else ""
    return f"{ns}/{name}"


def contract_name(bag_topic: str, namespace: Optional[str] = None) -> Optional[str]:
    """Contract (relative) name of a bag topic, or None if it is not a contract topic.

    With ``namespace`` the prefix is stripped exactly; without, the longest contract name
    that ``bag_topic`` ends with (after a "/") is taken.
    """
    if namespace is not None:
        prefix = resolve(namespace, "")
        if bag_topic.startswith(prefix):
            rel = bag_topic[len(prefix):]
            if rel in contract.TOPICS_BY_NAME or rel == RUN_META_TOPIC:
                return rel
    best = None
    for name in list(contract.TOPICS_BY_NAME) + [RUN_META_TOPIC]:
        if bag_topic == name or bag_topic.endswith("/" + name):
            if best is None or len(name) > len(best):
                best = name
    return best


#: QoS recorded for ``run_meta``: latched like ``reference/end`` (a replay's late joiner
#: still gets the scenario).
RUN_META_QOS = contract.LATCHED_QOS


def bag_qos(bag_topic: str):
    """The contract's QoS of ``bag_topic`` as a rosbags ``Qos`` (the bag's
    ``offered_qos_profiles``, so a replay keeps e.g. the latching of ``reference/end``).

    Topics outside the contract get the loop QoS.
    """
    from rosbags.interfaces import (Qos, QosDurability, QosHistory, QosLiveliness,
                                    QosReliability, QosTime)

    name = contract_name(bag_topic)
    if name == RUN_META_TOPIC:
        spec = RUN_META_QOS
    elif name is not None:
        spec = contract.topic(name).qos
    else:
        spec = contract.LOOP_QOS
    never = QosTime(sec=0x7FFFFFFF, nsec=0xFFFFFFFF)  # rosbag2's "infinite" duration
    return Qos(history=QosHistory.KEEP_LAST, depth=spec.depth,
               reliability=(QosReliability.RELIABLE if spec.reliability == "reliable"
                            else QosReliability.BEST_EFFORT),
               durability=(QosDurability.TRANSIENT_LOCAL
                           if spec.durability == "transient_local" else QosDurability.VOLATILE),
               deadline=never, lifespan=never, liveliness=QosLiveliness.AUTOMATIC,
               liveliness_lease_duration=never, avoid_ros_namespace_conventions=False)


class BagRecorder:
    """Stream serialized messages into a new rosbag2 (mcap, version 9, zstd chunks).

    Parameters
    ----------
    path : path-like
        Bag directory to create; must not exist.
    topics : sequence of (bag topic name, msgtype)
        Connections to register (resolved names).
    run_meta : mapping
        Scenario metadata (JSON-serialisable); stored as custom_data and as the first
        message on ``run_meta_topic``.
    run_meta_topic : str
        Resolved name of the metadata topic.
    direct : bool
        Append messages to the mcap chunk directly when the rosbags writer allows it
        (default; see module docstring); False: every message through ``Writer.write``
        (the reference, for tests and benchmarks).
    """

    def __init__(self, path, topics: Sequence[Tuple[str, str]], run_meta: Mapping[str, Any],
                 run_meta_topic: str = "/" + RUN_META_TOPIC, direct: bool = True):
        from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin, Writer

        self.path = Path(path)
        self._writer = Writer(self.path, version=9, storage_plugin=StoragePlugin.MCAP)
        self._writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
        meta_json = json.dumps(dict(run_meta), sort_keys=True)
        self._writer.set_custom_data(CUSTOM_DATA_KEY, meta_json)
        self._writer.open()
        self._conns: Dict[str, Any] = {}
        ts = typestore()
        for name, msgtype in list(topics) + [(run_meta_topic, RUN_META_TYPE)]:
            if name not in self._conns:
                self._conns[name] = self._writer.add_connection(
                    name, msgtype, typestore=ts, offered_qos_profiles=[bag_qos(name)])
        self._last_ns = 0
        self.counts: Dict[str, int] = {name: 0 for name in self._conns}
        self.closed = False
        #: True when messages are appended to the mcap chunk directly (see module doc)
        self.direct = bool(direct) and _direct_ok(self._writer, CompressionMode)
        String = ts.types[RUN_META_TYPE]
        self.write(run_meta_topic, ts.serialize_cdr(String(data=meta_json), RUN_META_TYPE))
        self.flush()

    def write(self, topic: str, data, log_time_ns: Optional[int] = None) -> int:
        """Append one serialized message (bytes as received) to ``topic``.

        ``log_time_ns`` defaults to the wall clock; it is bumped to stay strictly
        increasing so that readers return messages in arrival order. Returns the log time
        used (ns); after :meth:`close` nothing is written and the last log time returned.
        """
        if self.closed:
            return self._last_ns
        t = time.time_ns() if log_time_ns is None else int(log_time_ns)
        if t <= self._last_ns:
            t = self._last_ns + 1
        self._last_ns = t
        conn = self._conns[topic]
        if not self.direct:
            self._writer.write(conn, t, bytes(data))
            self.counts[topic] += 1
            return t
        # direct: what rosbags 0.11 Writer.write + McapWriter.write do (CompressionMode
        # STORAGE); log times strictly increase here, so every end time is t and a start
        # time is set by the first message of the file / chunk
        cid = conn.id
        w = self._writer
        st = w.storage
        chunk = st.chunk
        if chunk.message_start_time > t:
            chunk.message_start_time = t
            if st.message_start_time > t:
                st.message_start_time = t
            if w.min_timestamp > t:
                w.min_timestamp = t
        chunk.message_end_time = st.message_end_time = w.max_timestamp = t
        st.channel_stats[cid] += 1
        w.counts[cid] += 1
        bio = chunk.bio
        chunk.msgs[cid].append((t, bio.tell()))
        bio.write(_MSG_HEAD(0x05, 22 + len(data), cid, 0, t, t))
        bio.write(data)
        if bio.tell() > _CHUNK_BYTES:
            st.close_chunk()
        self.counts[topic] += 1
        return t

    def flush(self) -> None:
        """Close the pending chunk (if any) and flush the file to the OS.

        Uses the rosbags mcap writer's ``close_chunk`` (rosbags 0.11); if a future rosbags
        drops it, flushing degrades to rosbags' own 1 MiB chunking.
        """
        if self.closed:
            return
        storage = getattr(self._writer, "storage", None)
        chunk = getattr(storage, "chunk", None)
        if (chunk is not None and hasattr(storage, "close_chunk") and chunk.bio.tell()
                and chunk.msgs):
            storage.close_chunk()
        bio = getattr(storage, "bio", None)
        if bio is not None:
            bio.flush()

    def close(self) -> None:
        """Write the summary and ``metadata.yaml``; idempotent."""
        if self.closed:
            return
        self.closed = True
        self._writer.close()


def _direct_ok(writer, compression_mode) -> bool:
    """True if ``writer`` (open) has the rosbags 0.11 mcap writer layout that
    :meth:`BagRecorder._append` relies on."""
    st = getattr(writer, "storage", None)
    chunk = getattr(st, "chunk", None)
    return (type(st).__name__ == "McapWriter"
            and getattr(writer, "compression_mode", None) == compression_mode.STORAGE
            and all(hasattr(writer, a) for a in ("counts", "min_timestamp", "max_timestamp"))
            and all(hasattr(st, a) for a in ("channel_stats", "close_chunk",
                                              "message_start_time", "message_end_time"))
            and all(hasattr(chunk, a) for a in ("bio", "msgs", "message_start_time",
                                                 "message_end_time")))


# --------------------------------------------------------------------------- reading
def _mcap_file(path: Path) -> Path:
    path = Path(path)
    if path.is_file():
        return path
    files = sorted(path.glob("*.mcap"))
    if not files:
        raise FileNotFoundError(f"no .mcap file in bag directory {path}")
    return files[0]


def is_closed(path) -> bool:
    """True if the bag has its metadata.yaml (the writer closed it)."""
    path = Path(path)
    return path.is_dir() and (path / "metadata.yaml").is_file()


def iter_contract_messages(path, namespace: Optional[str] = None,
                           with_status: Optional[Dict[str, Any]] = None
                           ) -> Iterator[Tuple[str, str, int, Any]]:
    """:func:`iter_messages` with each bag topic mapped to its contract name (or
    ``run_meta``); topics outside the contract are skipped. Yields
    ``(contract name, msgtype, log_time_ns, rawdata)``."""
    names: Dict[str, Optional[str]] = {}
    for topic, msgtype, t_ns, raw in iter_messages(path, with_status=with_status):
        if topic not in names:
            names[topic] = contract_name(topic, namespace)
        name = names[topic]
        if name is not None:
            yield name, msgtype, t_ns, raw


def iter_messages(path, with_status: Optional[Dict[str, Any]] = None
                  ) -> Iterator[Tuple[str, str, int, bytes]]:
    """Stream ``(bag topic, msgtype, log_time_ns, rawdata)`` in log-time order.

    A closed bag is read with ``rosbags``; an unclosed one (recorder killed) with a linear
    scan of the mcap records (``mcap`` stream reader), which ends at the last complete
    record; ``with_status`` (a dict, if given) receives ``reader`` and ``truncated``.
    """
    status = with_status if with_status is not None else {}
    path = Path(path)
    if is_closed(path):
        from rosbags.rosbag2 import Reader

        status.update(reader="rosbags", truncated=False)
        with Reader(path) as reader:
            for conn, t_ns, raw in reader.messages():
                yield conn.topic, conn.msgtype, t_ns, raw
        return
    yield from _scan_mcap(_mcap_file(path), status)


def _scan_mcap(file: Path, status: Dict[str, Any]) -> Iterator[Tuple[str, str, int, bytes]]:
    from mcap.records import Channel, Message, Schema
    from mcap.stream_reader import StreamReader

    status.update(reader="mcap-stream", truncated=False)
    schemas: Dict[int, str] = {}
    channels: Dict[int, Tuple[str, str]] = {}
    last = -1
    with open(file, "rb") as f:
        records = StreamReader(f).records
        while True:
            try:
                rec = next(records)
            except StopIteration:
                break
            except Exception:  # truncated tail of a killed recorder: stop at the last chunk
                status["truncated"] = True
                break
            if isinstance(rec, Schema):
                schemas[rec.id] = rec.name
            elif isinstance(rec, Channel):
                channels[rec.id] = (rec.topic, schemas.get(rec.schema_id, ""))
            elif isinstance(rec, Message):
                topic, msgtype = channels[rec.channel_id]
                if rec.log_time < last:
                    raise ValueError(f"{file}: unindexed messages out of log-time order")
                last = rec.log_time
                yield topic, msgtype, rec.log_time, rec.data


def read_run_meta(path) -> Dict[str, Any]:
    """Scenario metadata of a bag: custom_data if closed, else the ``run_meta`` message."""
    path = Path(path)
    if is_closed(path):
        import yaml

        info = yaml.safe_load((path / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
        custom = info.get("custom_data") or {}
        if CUSTOM_DATA_KEY in custom:
            return json.loads(custom[CUSTOM_DATA_KEY])
    for topic, msgtype, _, raw in iter_messages(path):
        if contract_name(topic) == RUN_META_TOPIC and msgtype == RUN_META_TYPE:
            return json.loads(deserialize(raw, msgtype).data)
    return {}


def topic_counts(path, reader: str = "rosbags") -> Dict[str, int]:
    """Per-topic message counts of a bag.

    ``reader="rosbags"``: from the rosbags Reader's connection counts (metadata);
    ``reader="mcap"``: counted independently by iterating the messages with the ``mcap``
    package's reader (summary-less files are scanned).
    """
    path = Path(path)
    counts: Dict[str, int] = {}
    if reader == "rosbags":
        from rosbags.rosbag2 import Reader

        with Reader(path) as r:
            for c in r.connections:
                counts[c.topic] = counts.get(c.topic, 0) + c.msgcount
        return counts
    if reader == "mcap":
        from mcap.reader import make_reader

        with open(_mcap_file(path), "rb") as f:
            for _, channel, _ in make_reader(f).iter_messages():
                counts[channel.topic] = counts.get(channel.topic, 0) + 1
        return counts
    raise ValueError(f"reader must be 'rosbags' or 'mcap', got {reader!r}")


def recover(path, partial_suffix: str = ".partial") -> Dict[str, Any]:
    """Turn a killed recorder's bag into a closed one that every rosbag2 reader opens.

    The messages up to the last complete mcap record are copied (same topics, types and log
    times) into a new bag written with the recorder's settings (mcap, version 9, zstd
    chunks); the original directory is kept as ``<path><partial_suffix>``.

    Parameters
    ----------
    path : path-like
        Bag directory left unclosed (no ``metadata.yaml``).
    partial_suffix : str
        Suffix of the kept original.

    Returns
    -------
    dict
        ``messages`` (copied), ``counts`` (per topic), ``truncated`` (the source ended in a
        partial record), ``source`` (the kept original).

    Raises
    ------
    ValueError
        If the bag is closed already, or ``<path><partial_suffix>`` exists.
    """
    from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin, Writer

    path = Path(path)
    if is_closed(path):
        raise ValueError(f"{path} is a closed bag (it has metadata.yaml); nothing to recover")
    source = path.with_name(path.name + partial_suffix)
    if source.exists():
        raise ValueError(f"{source} exists; move it away to recover {path} again")
    tmp_root = path.with_name(path.name + ".recovering")
    if tmp_root.exists():
        raise ValueError(f"{tmp_root} exists (an interrupted recovery?); remove it first")
    tmp_root.mkdir()
    tmp = tmp_root / path.name  # rosbags names the mcap file after the bag directory
    ts = typestore()
    status: Dict[str, Any] = {}
    counts: Dict[str, int] = {}
    meta_json = None
    writer = Writer(tmp, version=9, storage_plugin=StoragePlugin.MCAP)
    writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
    conns: Dict[str, Any] = {}
    try:
        # custom_data must be set before open(): read the run_meta message first (it is the
        # recorder's first message)
        for topic, msgtype, _, raw in iter_messages(path):
            if contract_name(topic) == RUN_META_TOPIC and msgtype == RUN_META_TYPE:
                meta_json = deserialize(raw, msgtype).data
            break
        if meta_json is not None:
            writer.set_custom_data(CUSTOM_DATA_KEY, meta_json)
        writer.open()
        for topic, msgtype, t_ns, raw in iter_messages(path, with_status=status):
            if topic not in conns:
                conns[topic] = writer.add_connection(topic, msgtype, typestore=ts)
                counts[topic] = 0
            writer.write(conns[topic], t_ns, bytes(raw))
            counts[topic] += 1
        info = {"source": str(source), "messages": int(sum(counts.values())),
                "truncated": bool(status.get("truncated")), "reader": status.get("reader")}
        writer.set_custom_data(RECOVERED_KEY, json.dumps(info, sort_keys=True))
        writer.close()
    except BaseException:
        try:
            writer.close()
        finally:
            import shutil
            shutil.rmtree(tmp_root, ignore_errors=True)
        raise
    path.rename(source)
    tmp.rename(path)
    tmp_root.rmdir()
    return dict(info, counts=counts)


def recovered_info(path) -> Optional[Dict[str, Any]]:
    """What :func:`recover` wrote into a bag's custom_data, or None (not a recovered bag)."""
    path = Path(path)
    if not is_closed(path):
        return None
    import yaml

    info = yaml.safe_load((path / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    raw = (info.get("custom_data") or {}).get(RECOVERED_KEY)
    return json.loads(raw) if raw else None


def recover_main(argv: Optional[Sequence[str]] = None) -> int:
    """``BAG``: :func:`recover` a killed recorder's bag in place; prints one summary line."""
    import argparse
    import sys

    p = argparse.ArgumentParser(prog="ibev-recover-bag", description=recover_main.__doc__)
    p.add_argument("bag", type=Path)
    a = p.parse_args(argv)
    try:
        info = recover(a.bag)
    except (OSError, ValueError) as exc:
        print(f"ibev-recover-bag: {exc}", file=sys.stderr)
        return 1
    print(f"ibev-recover-bag: {a.bag}: {info['messages']} messages copied into a closed bag "
          f"(source truncated: {info['truncated']}; original kept as {info['source']})",
          file=sys.stderr)
    return 0
