"""Contract messages from the bytes received to checked ``(stamp_ns, values)`` (pure).

The one fast path of every subscriber of the loop topics (the loop nodes through
``ibev_msgs_py.ros.IbevNode.sub_input``, the energy monitor and ``ibev-analyse``):
:class:`WireDecoder` reads the CDR bytes (:class:`ibev_msgs_py.cdr.Reader`) and checks
the fields by the rules of :func:`ibev_msgs_py.validate.values`, so the result, or the
rejection and its reason, is exactly that of :func:`ibev_msgs_py.validate.decode` on the
deserialized message. Bytes not exactly in the common form are *declined*: the caller
deserializes them the usual way (rclpy, rosbags) and calls ``validate.decode``.
"""

from __future__ import annotations

from typing import Callable, Dict, Optional, Tuple

from ibev_msgs_py import cdr, contract, validate

#: Contract topics :class:`WireDecoder` reads, with their message types: the loop topics
#: (``reference/end`` is not: its ``frame_id`` names the cycle, which the monitor reads
#: from the message).
TYPE_OF: Dict[str, str] = {t.name: t.msg_type for t in contract.loop_topics()}
_DECLINE = (cdr.Decline,) + cdr.MALFORMED


class WireDecoder:
    """``(topic, raw bytes) -> (stamp_ns, values)``, a :class:`~ibev_msgs_py.validate.Rejected`,
    or declined (None).

    Parameters
    ----------
    strict : bool
        The rules of :func:`ibev_msgs_py.validate.decode`: True for the loop nodes, False
        for the energy monitor and ``ibev-analyse``.

    Holds the reader's per-topic caches: one instance per subscriber, not thread-safe.
    """

    def __init__(self, strict: bool = True) -> None:
        self.strict = bool(strict)
        #: messages declined per topic (decoded the reference way by the caller)
        self.declined: Dict[str, int] = {}
        # a reader per topic: each keeps the caches of its own stream
        self._topics: Dict[str, Tuple[Callable[[bytes], Tuple], Callable]] = {
            topic: (getattr(cdr.Reader(), cdr.MSGTYPES[msgtype]), validate.rule_of(topic))
            for topic, msgtype in TYPE_OF.items()}

    def decode(self, topic: str, raw) -> Optional[Tuple[int, Dict[str, float]]]:
        """``validate.decode(topic, msg, strict)`` of the message serialized in ``raw``.

        Returns
        -------
        (stamp_ns, values) or None
            None (counted in :attr:`declined`): not decided here, because the bytes are
            not exactly in the common form or ``topic`` is not one of :data:`TYPE_OF`;
            deserialize ``raw`` and call ``validate.decode``.

        Raises
        ------
        Rejected
            Exactly the rejection (reason and text) of ``validate.decode``; its
            ``stamp_ns`` is the message's stamp.
        """
        got = self._topics.get(topic)
        if got is not None:
            read, rule = got
            try:
                fields = read(raw if type(raw) is bytes else bytes(raw))
            except _DECLINE:
                pass
            else:
                return rule(topic, fields, self.strict)
        self.declined[topic] = self.declined.get(topic, 0) + 1
        return None
