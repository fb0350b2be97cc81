"""Link samples for the rung controller (server/adaptation.py), one meter per viewer
connection: what the last send says about the path to the viewer.

- :class:`TcpMeter` reads TCP_INFO (server/tcp_link.py): the kernel's delivery-rate sample,
  whether it was app-limited, the round trip (and the lowest seen: their difference is the
  queue standing in the network), and the bytes still unsent in the socket.
- :class:`SendTimingMeter`, where the kernel's view is not available (WebRTC data channels,
  or a server run without our uvicorn protocol): a send that had to wait for room (the
  transport's flow control, the channel's buffered amount) measured the path, at the bytes
  that went on meanwhile / time waited (a data channel's: what its buffer drained, given
  its level before the send; else the send's own bytes); a send that did not wait only
  says the path kept up.
"""
from __future__ import annotations

import socket
from dataclasses import dataclass

from .tcp_link import read_tcp_info

BLOCKED_S = 0.002  # a send that took longer than this waited for the path


@dataclass(frozen=True)
class LinkSample:
    delivery_bps: float | None
    app_limited: bool
    rtt_s: float | None
    backlog_bytes: int  # sent by us, not yet on the wire (kernel or channel buffer)
    min_rtt_s: float | None = None  # the lowest round trip seen (None: unknown)

    @property
    def network_queue_s(self) -> float:
        """How long the path's own queue (the bottleneck's buffer) holds a packet now: the
        round trip above the lowest seen (0 where unknown)."""
        if self.rtt_s is None or not self.min_rtt_s:
            return 0.0
        return max(0.0, self.rtt_s - self.min_rtt_s)


class SendTimingMeter:
    def sample(self, nbytes: int, send_s: float, backlog_bytes: int = 0,
               backlog_before: int | None = None) -> LinkSample:
        """``backlog_bytes``: what the sender still holds after the send; ``backlog_before``:
        before it (None: unknown). A data channel's send waits until its buffer drained from
        the high to the low water mark, far more than the record: those bytes are the sample."""
        if send_s > BLOCKED_S and nbytes > 0:
            went = nbytes if backlog_before is None else backlog_before + nbytes - backlog_bytes
            if went > 0:
                return LinkSample(8.0 * went / send_s, False, None, backlog_bytes)
        return LinkSample(None, True, None, backlog_bytes)


class TcpMeter:
    """TCP_INFO after each send. The kernel updates its delivery-rate sample when an ACK
    arrives; a send with no ACK since the previous one reads the same sample again, so it is
    reported once (``delivery_bps`` None until bytes_acked moves): a controller averaging
    samples would otherwise weigh each by how many sends happened to read it."""

    def __init__(self, sock: socket.socket):
        self.sock = sock
        self._fallback = SendTimingMeter()
        self._acked = -1

    def sample(self, nbytes: int, send_s: float, backlog_bytes: int = 0) -> LinkSample:
        info = read_tcp_info(self.sock)
        if info is None:
            return self._fallback.sample(nbytes, send_s, backlog_bytes)
        fresh = info.bytes_acked != self._acked
        self._acked = info.bytes_acked
        return LinkSample((info.delivery_bps or None) if fresh else None, info.app_limited, info.rtt_s or None,
                          backlog_bytes + info.notsent_bytes, info.min_rtt_s or None)


def meter_for(sock: socket.socket | None) -> TcpMeter | SendTimingMeter:
    return TcpMeter(sock) if sock is not None else SendTimingMeter()
