"""What the kernel knows about a viewer's TCP connection, and the socket settings that keep
its latency bounded (docs/NETWORK.md "Bounded latency").

- ``TCP_NOTSENT_LOWAT``: the kernel accepts new data only while less than this is waiting
  unsent in the socket. Without it a socket's send buffer grows to megabytes (seconds of
  video on a slow link) where no queue policy can see or drop it; with it the backlog stays
  in the viewer's queue in the hub, where the latency budget and the rung choice act.
- ``TCP_CONGESTION`` = ``bbr`` where the kernel has it: a rate-based congestion control that
  keeps a lossy link full (Reno/CUBIC read each random loss as congestion: at 1% loss and a
  60 ms round trip they carry a few Mbit/s whatever the link's rate).
- ``TCP_INFO``: the delivery rate the kernel measured and whether that sample was
  app-limited (the sender had nothing to send, so the rate says nothing about the link),
  the smoothed round-trip time and the bytes not yet sent: the rung controller's inputs.

Linux only; elsewhere (or on a socket that is not TCP) everything here is a no-op and
:func:`read_tcp_info` returns None.
"""
from __future__ import annotations

import logging
import socket
import struct
from dataclasses import dataclass

log = logging.getLogger("tele360.server")

#: struct tcp_info (linux/tcp.h) up to tcpi_delivery_rate: the fields read here
_TCP_INFO = struct.Struct("=8B24I2Q2Q2I4IQ")
_APP_LIMITED_BYTE = 7  # tcpi_delivery_rate_app_limited is bit 0 of the 8th byte


@dataclass(frozen=True)
class TcpInfo:
    rtt_s: float
    delivery_bps: float
    app_limited: bool
    notsent_bytes: int
    bytes_acked: int
    cwnd: int
    retrans_total: int
    min_rtt_s: float = 0.0  # the lowest round trip seen (0: unknown)


def _available_congestion() -> set[str]:
    try:
        with open("/proc/sys/net/ipv4/tcp_available_congestion_control") as f:
            return set(f.read().split())
    except OSError:
        return set()


AVAILABLE_CONGESTION = _available_congestion()


def tune_viewer_socket(sock: socket.socket | None, notsent_lowat: int, congestion: str | None) -> None:
    """Apply the viewer socket settings (see the module docstring); errors are logged once
    and otherwise ignored (the stream still works, with less latency control)."""
    if sock is None or sock.family not in (socket.AF_INET, socket.AF_INET6):
        return
    try:
        if notsent_lowat and hasattr(socket, "TCP_NOTSENT_LOWAT"):
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NOTSENT_LOWAT, int(notsent_lowat))
        if congestion and congestion in AVAILABLE_CONGESTION and hasattr(socket, "TCP_CONGESTION"):
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_CONGESTION, congestion.encode())
    except OSError as e:
        log.debug("viewer socket options not applied: %s", e)


def read_tcp_info(sock: socket.socket | None) -> TcpInfo | None:
    """The kernel's view of ``sock`` (None where TCP_INFO is unavailable)."""
    if sock is None or not hasattr(socket, "TCP_INFO"):
        return None
    try:
        raw = sock.getsockopt(socket.IPPROTO_TCP, socket.TCP_INFO, 256)
    except OSError:
        return None
    if len(raw) < _TCP_INFO.size:
        return None
    f = _TCP_INFO.unpack_from(raw)
    u32 = f[8:32]
    # u32 fields from tcpi_rto: rto ato snd_mss rcv_mss unacked sacked lost retrans fackets
    # last_data_sent last_ack_sent last_data_recv last_ack_recv pmtu rcv_ssthresh rtt rttvar
    # snd_ssthresh snd_cwnd advmss reordering rcv_rtt rcv_space total_retrans
    rtt_us, cwnd, total_retrans = u32[15], u32[18], u32[23]
    _pacing, _max_pacing, bytes_acked, _bytes_received = f[32:36]
    _segs_out, _segs_in, notsent, min_rtt_us, _dsi, _dso = f[36:42]
    delivery_rate = f[42]
    return TcpInfo(rtt_s=rtt_us / 1e6, delivery_bps=8.0 * delivery_rate, app_limited=bool(f[_APP_LIMITED_BYTE] & 1),
                   notsent_bytes=notsent, bytes_acked=bytes_acked, cwnd=cwnd, retrans_total=total_retrans,
                   min_rtt_s=min_rtt_us / 1e6)
