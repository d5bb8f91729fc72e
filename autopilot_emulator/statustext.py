"""What an endpoint says: the STATUSTEXT queue, rate-limited and chunked, and the bad-input
counters it summarises.

Commander and endpoint texts go out on every link, at most ``STATUSTEXT_MAX_PER_S`` a second;
a longer text goes out as MAVLink 2 chunks (one id, ``chunk_seq`` 0, 1, ...). Bad input is
counted by cause in ``RejectCounters`` and reported as one "Rejected N msgs" text at most every
``REJECT_REPORT_PERIOD_S``, ahead of the queue so that a flood cannot hide it.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from pymavlink.dialects.v20 import common as mavlink

if TYPE_CHECKING:
    from autopilot_emulator.link import Link

STATUSTEXT_MAX_PER_S = 10
"""STATUSTEXT messages sent per second at most; the rest are counted and summarised."""
STATUSTEXT_QUEUE_MAX = 100
"""STATUSTEXT messages waiting at most; older ones are dropped (and counted) beyond this."""
REJECT_REPORT_PERIOD_S = 1.0
"""Bad-input summaries (STATUSTEXT) go out at most this often."""
STATUSTEXT_CHUNK = 50
"""Bytes of text per STATUSTEXT message."""
STATUSTEXT_MAX_BYTES = 200
"""Longer texts (an exception's message, say) are cut here: four chunks at most."""


@dataclass
class RejectCounters:
    """Bad input by cause; ``total`` is their sum."""

    counts: dict[str, int] = field(default_factory=dict)
    total: int = 0
    reported_total: int = 0

    def add(self, cause: str, n: int = 1) -> None:
        self.counts[cause] = self.counts.get(cause, 0) + n
        self.total += n


def bad_data_cause(reason: str) -> str:
    """The ``RejectCounters`` cause of a frame pymavlink decoded as BAD_DATA."""
    r = reason.lower()
    if "crc" in r:
        return "bad_crc"
    if "prefix" in r:
        return "bad_prefix"
    if "signature" in r:
        return "bad_signature"
    if "length" in r:
        return "bad_length"
    return "malformed"


def statustext_chunks(text: str) -> list[bytes]:
    """A text cut into STATUSTEXT chunks; a text filling its last chunk exactly gets an empty
    terminating chunk (the receiver reassembles until a chunk shorter than 50 bytes)."""
    raw = text.encode("utf-8", "replace")[:STATUSTEXT_MAX_BYTES]
    if len(raw) <= STATUSTEXT_CHUNK:
        return [raw]
    chunks = [raw[i:i + STATUSTEXT_CHUNK] for i in range(0, len(raw), STATUSTEXT_CHUNK)]
    if len(chunks[-1]) == STATUSTEXT_CHUNK:
        chunks.append(b"")
    return chunks


class StatusTextQueue:
    """The endpoint's STATUSTEXT messages waiting to go out, and the rate limit's state."""

    def __init__(self, rejected: RejectCounters) -> None:
        self.queue: deque[tuple[int, str]] = deque()
        """(severity, text) in the order they go out."""
        self.rejected = rejected
        self._window_start = -math.inf
        self._sent_in_window = 0
        self._suppressed = 0
        self._id = 0
        self._last_reject_report = -math.inf

    def drain(self, now: float, pending: list[tuple[int, str]], links: list[Link],
              send: Callable[[Link, Any], None]) -> None:
        """Commander (``pending``, emptied) and endpoint STATUSTEXT out on every link, at most
        STATUSTEXT_MAX_PER_S."""
        rej = self.rejected
        if not pending and not self.queue and rej.total == rej.reported_total:
            return  # the common case, kept cheap: this runs at every poll
        if pending:
            self.queue.extend(pending)
            pending.clear()
        if rej.total != rej.reported_total and now - self._last_reject_report \
                >= REJECT_REPORT_PERIOD_S:
            self._last_reject_report = now
            new = rej.total - rej.reported_total
            rej.reported_total = rej.total
            worst = max(rej.counts.items(), key=lambda kv: kv[1])
            self.queue.appendleft(  # first in line: a flood must not hide it
                (mavlink.MAV_SEVERITY_WARNING,
                 f"Rejected {new} msgs ({rej.total} total, most {worst[0]})"))
        queue = self.queue
        if not queue:
            return
        if now - self._window_start >= 1.0:
            self._window_start = now
            self._sent_in_window = 0
            if self._suppressed:
                queue.appendleft((mavlink.MAV_SEVERITY_WARNING,
                                  f"{self._suppressed} statustexts dropped"))
                self._suppressed = 0
        while queue and self._sent_in_window < STATUSTEXT_MAX_PER_S:
            severity, text = queue.popleft()
            self._sent_in_window += 1
            chunks = statustext_chunks(text)
            text_id = 0
            if len(chunks) > 1:  # MAVLink 2 chunked STATUSTEXT: same id, chunk_seq 0, 1, ...
                self._id = self._id % 65535 + 1
                text_id = self._id
            for link in links:
                link.now = now
                for seq, chunk in enumerate(chunks):
                    send(link, link.codec.statustext_encode(severity, chunk, text_id, seq))
        while len(queue) > STATUSTEXT_QUEUE_MAX:  # a flood: keep the newest, count the rest
            queue.popleft()
            self._suppressed += 1
