"""The nodes' input counters on ``run/input_counts`` and their report fields (pure).

Each loop node (profile, plant, estimator, controller) publishes one record, latched,
when it finishes or fails (a node stopped by a signal sends none): a ``DiagnosticStatus``
named after the node whose key :data:`RECORD_KEY` holds, as JSON::

    {"node": "/plant", "rejected": {"control/command": {"nonfinite": 2}},
     "rejected_total": 2, "dropped": {"reference/speed": 1}, "stand_in": {}}

(``dropped``: accepted messages a bounded buffer dropped unused; ``stand_in``: realtime
steps computed with an older motor sample; both optional.)

The energy monitor records the topic in the bag and merges the records into
``report.json`` (:func:`report_fields`), so ``ibev-analyse`` gets the same fields from the
bag. A record is the node's total: a newer one of the same node replaces the older.
"""

from __future__ import annotations

import json
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple

#: The key of a status's value that holds the record.
RECORD_KEY = "inputs_json"


def _count(n: Any) -> bool:
    return isinstance(n, int) and not isinstance(n, bool) and n >= 0


def parse_record(text: str) -> Optional[Dict[str, Any]]:
    """The record in ``text`` with sorted keys, or None if it is not a valid record.

    Invalid: not JSON, not an object, no node name, counts that are not integers >= 0, or
    per-reason counts that do not add up to ``rejected_total`` (a truncated record).
    """
    try:
        obj = json.loads(text)
    except (TypeError, ValueError):
        return None
    if not isinstance(obj, dict) or not isinstance(obj.get("node"), str) or not obj["node"]:
        return None
    rejected, total = obj.get("rejected"), obj.get("rejected_total")
    if not isinstance(rejected, dict) or not _count(total):
        return None
    out: Dict[str, Dict[str, int]] = {}
    for topic, reasons in rejected.items():
        if not isinstance(reasons, dict) or not all(_count(n) for n in reasons.values()):
            return None
        out[str(topic)] = {str(r): n for r, n in sorted(reasons.items())}
    if sum(sum(r.values()) for r in out.values()) != total:
        return None
    extra = {}
    for key in ("dropped", "stand_in"):
        per_topic = obj.get(key, {})
        if not isinstance(per_topic, dict) or not all(_count(n) for n in per_topic.values()):
            return None
        extra[key] = {str(t): n for t, n in sorted(per_topic.items())}
    return {"node": obj["node"], "rejected": dict(sorted(out.items())),
            "rejected_total": total, **extra}


def records_from_msg(msg: Any) -> Tuple[List[Dict[str, Any]], int]:
    """The valid records of a ``run/input_counts`` message and the number of malformed ones.

    ``msg`` is a ``diagnostic_msgs/DiagnosticArray`` of rclpy or rosbags. A status is
    malformed without :data:`RECORD_KEY`, with an invalid record, or when its name is not
    the record's node.
    """
    good, bad = [], 0
    for status in getattr(msg, "status", ()):
        texts = [kv.value for kv in status.values if kv.key == RECORD_KEY]
        rec = parse_record(texts[0]) if len(texts) == 1 else None
        if rec is None or rec["node"] != status.name:
            bad += 1
        else:
            good.append(rec)
    return good, bad


def report_fields(records: Mapping[str, Dict[str, Any]], malformed: int,
                  expected: Sequence[str] = ()) -> Dict[str, Any]:
    """The report's input fields from the records by node name.

    Returns
    -------
    dict
        ``input_rejections`` ``{node: {topic: {reason: n}}}`` (every node that reported, also
        those without a rejection), ``input_rejections_total``,
        ``input_rejections_malformed`` (records that could not be read), ``input_dropped``
        ``{node: {topic: n}}`` (nodes that dropped any), ``input_dropped_total``,
        ``input_stand_ins`` ``{node: {topic: n}}`` (nodes that used any); with ``expected``
        also ``input_counts_missing``: the expected nodes without a record.
    """
    nodes = sorted(records)
    rejections = {n: records[n]["rejected"] for n in nodes}
    dropped = {n: records[n]["dropped"] for n in nodes if records[n]["dropped"]}
    stand_ins = {n: records[n]["stand_in"] for n in nodes if records[n].get("stand_in")}
    out: Dict[str, Any] = {
        "input_rejections": rejections,
        "input_rejections_total": int(sum(records[n]["rejected_total"] for n in nodes)),
        "input_rejections_malformed": int(malformed),
        "input_dropped": dropped,
        "input_dropped_total": int(sum(sum(t.values()) for t in dropped.values())),
        "input_stand_ins": stand_ins,
    }
    if expected:
        out["input_counts_missing"] = sorted(n for n in expected if n not in records)
    return out
