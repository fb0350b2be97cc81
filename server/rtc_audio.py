"""The stream's sound as a WebRTC audio track (docs/AUDIO.md "WebRTC viewers"): the audio
records of one viewer's audio path (server/hub.py ``Viewer.audio``), decoded here (PyAV's
Opus decoder, viewer_py/codec/audio.py) onto a timeline of 20 ms slots, and each slot encoded
again (libopus, at the stream's bit rate and channels) into an ``av.Packet`` that aiortc's
sender puts into Opus RTP as it is (a track may return packets: aiortc packs them, it encodes
only frames, at 96 kbit/s stereo, over the stream's 64 kbit/s budget). A WebRTC viewer whose
offer has an audio transceiver gets this track and no audio records on its data channel
(server/webrtc.py); one without gets the records, as a WebSocket viewer does.

- **Time.** A packet's pts (1/48000) is its capture timestamp counted from the first packet
  this track saw, and aiortc makes it the RTP timestamp: a hole in the stream's sound stays a
  hole of that length (a slot that no sound fell into is not sent, but for one of silence on
  each side, so that the packets straddling the edges do not carry sound across; the
  browser's jitter buffer conceals the rest), and every sample keeps its capture time. Decoded packets are added
  into the slots they cover, to the sample, so an overlap (a recording's loop re-stamped
  live: the last packet holds the encoder's flush, the seam moves by tens of ms) is mixed, as
  the browser's records path sums overlapping buffers. A packet that starts within
  ``JOIN_SAMPLES`` of where the sound so far ended is put back to back (re-stamping jitters
  by a few samples, docs/AUDIO.md "One clock"); one that starts more than
  ``STEP_BACK_SAMPLES`` before it (a seek back, a restarted producer) goes on from there, on
  a clock moved back by the step: RTP time never goes backwards. Sound for a slot already
  sent is cut (counted).
- **Pace.** aiortc's sender sends whatever ``recv`` returns at once, so ``recv`` releases
  each slot at its own time: ``anchor + pts / 48000`` on the event loop's clock, the anchor
  ``START_DELAY_S`` after the first sound came. A slot is complete once the packets covering
  it are in: sound that comes for a slot already sent (cut) makes the rest wait that much
  longer, up to ``MAX_DELAY_S`` (a jitter buffer that learns the source's lateness, as the
  browser's records path does). A slot past its time goes at once (the browser's jitter
  buffer takes up the burst); one more than ``MAX_AHEAD_S`` early (the source jumped: a pause resumed, a seek
  forward) re-anchors. At the start (and at a re-anchor) only the newest ``START_KEEP_S`` of
  what waits is kept: a late joiner's second of sound (hub ``AUDIO_JOIN_S``) would otherwise
  put the track a second behind the picture for good.
- **Bounds.** At most ``MAX_SLOTS`` slots wait (the oldest go first, counted); a packet that
  does not decode is silence of its length; ``recv`` wakes and raises ``MediaStreamError``
  when the track is stopped (the peer left), so nothing waits forever.
"""
from __future__ import annotations

import asyncio
import fractions

import numpy as np

from aiortc.mediastreams import MediaStreamError, MediaStreamTrack

from viewer_py.codec.audio import DEFAULT_AUDIO_BITRATE, MAX_AUDIO_BITRATE, PACKET_SAMPLES, OpusDecoder
from viewer_py.format.records import AUDIO_SAMPLE_RATE, AudioRecord, RecordError, parse_record

TIME_BASE = fractions.Fraction(1, AUDIO_SAMPLE_RATE)
SLOT = PACKET_SAMPLES  # 20 ms: one Opus packet per slot
MAX_SLOTS = 250  # 5 s waiting for the sender: a stalled sender loses its oldest sound
JOIN_SAMPLES = 240  # 5 ms: closer than this to where the sound ended is back to back (as web/app/audio.js)
STEP_BACK_SAMPLES = 9600  # 0.2 s: starting further back than this is a step back (seek, restart), not jitter
START_DELAY_S = 0.01  # the first slot goes this long after the first sound came
MAX_DELAY_S = 0.2  # sound that comes for a slot already sent delays the rest by its lateness, up to this
MAX_AHEAD_S = 0.5  # a slot due further ahead than this means the source jumped: re-anchor
START_KEEP_S = 0.1  # what is kept of the waiting sound when the track (re)starts its clock


class RecordsAudioTrack(MediaStreamTrack):
    """An aiortc audio track fed with the bytes of audio records (:meth:`push`); ``recv``
    gives Opus packets (``av.Packet``, pts on 1/48000)."""

    kind = "audio"

    def __init__(self, channels: int = 1, bitrate: int = DEFAULT_AUDIO_BITRATE, max_slots: int = MAX_SLOTS,
                 start_delay_s: float = START_DELAY_S):
        """``start_delay_s``: the jitter buffer's first size (it grows with lateness, up to
        MAX_DELAY_S)."""
        super().__init__()
        self.channels = channels if channels in (1, 2) else 1
        self.bitrate = int(min(max(int(bitrate or DEFAULT_AUDIO_BITRATE), 6000), MAX_AUDIO_BITRATE))
        self.max_slots = max_slots
        self._decoder = OpusDecoder(self.channels)
        self._encoder = self._new_encoder()
        self._slots: dict[int, np.ndarray] = {}  # slot index -> float32 (SLOT, channels)
        self._out: list = []  # encoded packets not returned yet
        self._event = asyncio.Event()
        self._t0: float | None = None  # capture time of pts 0
        self._end: int | None = None  # pts where the sound pushed so far ends
        self._sent = -1  # the last slot sent (sound for it or before it comes too late)
        self._anchor: float | None = None  # loop time at which pts 0 is due
        self._delay = min(max(start_delay_s, 0.0), MAX_DELAY_S)  # how long after it came the sound goes out (grows with lateness)
        self.st = {"packets": 0, "slots_out": 0, "packets_out": 0, "bytes_out": 0, "dropped": 0, "bad": 0,
                   "decode_errors": 0, "holes": 0, "overlaps": 0, "rebased": 0, "cut_samples": 0, "anchors": 0,
                   "late": 0}

    def _new_encoder(self):
        import av

        ctx = av.CodecContext.create("libopus", "w")
        ctx.sample_rate = AUDIO_SAMPLE_RATE
        ctx.layout = "mono" if self.channels == 1 else "stereo"
        ctx.format = "flt"
        ctx.bit_rate = self.bitrate
        ctx.time_base = TIME_BASE
        ctx.options = {"application": "audio", "frame_duration": "20", "vbr": "constrained"}  # (as codec/audio.py)
        ctx.open()
        return ctx

    # ---- in ------------------------------------------------------------------------------------
    def push(self, data: bytes) -> None:
        """One audio record (its bytes, as the hub fans it out). Never blocks."""
        if self.readyState != "live":
            return
        try:
            rec, _ = parse_record(data)
        except RecordError:
            self.st["bad"] += 1
            return
        if not isinstance(rec, AudioRecord):
            self.st["bad"] += 1
            return
        self.st["packets"] += 1
        if rec.channels != self.channels:  # (the producer changed its layout: a decoder for it)
            self.channels = rec.channels
            self._decoder = OpusDecoder(self.channels)
            self._encoder = self._new_encoder()
            self._slots.clear()
        errors = self._decoder.errors
        _, pcm = self._decoder.decode(rec)
        self.st["decode_errors"] += self._decoder.errors - errors
        if len(pcm) == 0:
            return
        if self._t0 is None:
            self._t0 = rec.timestamp
        pts = int(round((rec.timestamp - self._t0) * AUDIO_SAMPLE_RATE))
        end = self._end
        if end is not None:
            if abs(pts - end) <= JOIN_SAMPLES:
                pts = end  # back to back
            elif pts < end - STEP_BACK_SAMPLES:
                self._t0 += (pts - end) / AUDIO_SAMPLE_RATE  # a step back: on from where the sound ended
                pts = end
                self.st["rebased"] += 1
            elif pts < end:
                self.st["overlaps"] += 1  # mixed into what it overlaps
            else:
                self.st["holes"] += 1  # a hole in the stream's sound: it stays one
        self._end = max(end or 0, pts + len(pcm))
        self._add(pts, pcm)
        self._event.set()

    def _add(self, pts: int, pcm: np.ndarray) -> None:
        """Add ``pcm`` (from ``pts``) into the slots it covers."""
        k, stop = pts // SLOT, pts + len(pcm)
        while k * SLOT < stop:
            lo, hi = max(k * SLOT, pts), min((k + 1) * SLOT, stop)
            if k <= self._sent:
                self.st["cut_samples"] += hi - lo  # (that slot went out already: later slots wait longer)
                self._wait_longer((self._sent - k + 1) * SLOT / AUDIO_SAMPLE_RATE)
            else:
                slot = self._slots.get(k)
                if slot is None:
                    if len(self._slots) >= self.max_slots:
                        del self._slots[min(self._slots)]
                        self.st["dropped"] += 1
                    slot = self._slots[k] = np.zeros((SLOT, self.channels), np.float32)
                slot[lo - k * SLOT:hi - k * SLOT] += pcm[lo - pts:hi - pts]
            k += 1

    def _wait_longer(self, s: float) -> None:
        grow = min(s, MAX_DELAY_S - self._delay)
        if grow > 0 and self._anchor is not None:
            self._delay += grow
            self._anchor += grow

    # ---- out -----------------------------------------------------------------------------------
    async def recv(self):
        """The next Opus packet, at its time (aiortc's sender calls this in a loop)."""
        loop = asyncio.get_running_loop()
        while True:
            if self.readyState != "live":
                raise MediaStreamError
            if self._out:
                return self._out.pop(0)
            if not self._slots:
                self._event.clear()
                await self._event.wait()
                continue
            now = loop.time()
            if self._anchor is None:
                self._restart(now)
            k = min(self._slots)
            due = self._anchor + k * SLOT / AUDIO_SAMPLE_RATE
            if due - now > MAX_AHEAD_S + self._delay:
                self._restart(now)
                continue
            if due > now:
                await asyncio.sleep(due - now)
                continue  # (the slots may have changed meanwhile: look again)
            if now - due > 0.02:
                self.st["late"] += 1
            pcm = self._slots.pop(k)
            if 0 <= self._sent < k - 1:
                # a hole: silence on both of its sides, so that the packets straddling its
                # edges (libopus looks 312 samples ahead) carry silence, not sound from across it
                self._encode(self._sent + 1, None)
                if k - 1 > self._sent:
                    self._encode(k - 1, None)
            self._encode(k, pcm)

    def _encode(self, k: int, pcm: np.ndarray | None) -> None:
        import av

        if pcm is None:
            pcm = np.zeros((SLOT, self.channels), np.float32)
        self._sent = max(self._sent, k)
        self.st["slots_out"] += 1
        frame = av.AudioFrame.from_ndarray(np.ascontiguousarray(pcm.reshape(1, -1)), format="flt",
                                           layout="mono" if self.channels == 1 else "stereo")
        frame.sample_rate = AUDIO_SAMPLE_RATE
        frame.pts = k * SLOT
        frame.time_base = TIME_BASE
        for p in self._encoder.encode(frame):
            data = bytes(p)
            if not data:
                continue
            out = av.Packet(data)
            out.pts = p.pts
            out.time_base = TIME_BASE
            self._out.append(out)
            self.st["packets_out"] += 1
            self.st["bytes_out"] += len(data)

    def _restart(self, now: float) -> None:
        """Start the clock at the newest waiting sound (less ``START_KEEP_S``)."""
        slots = self._slots
        keep_from = max(slots) - int(START_KEEP_S * AUDIO_SAMPLE_RATE) // SLOT
        for k in [k for k in slots if k < keep_from]:
            del slots[k]
            self.st["dropped"] += 1
        self._anchor = now + self._delay - min(slots) * SLOT / AUDIO_SAMPLE_RATE
        self.st["anchors"] += 1

    def stop(self) -> None:
        super().stop()
        self._slots.clear()
        self._out.clear()
        self._event.set()  # (a recv waiting for sound ends now)

    def stats(self) -> dict:
        return {**self.st, "queued": len(self._slots), "channels": self.channels, "bitrate": self.bitrate,
                "delay_ms": round(self._delay * 1000, 1),
                "state": self.readyState}


def offer_has_audio(sdp: str) -> bool:
    """Whether an offer has an audio section the server may send on (recvonly or sendrecv)."""
    from aiortc.sdp import SessionDescription

    try:
        desc = SessionDescription.parse(sdp)
    except Exception:  # noqa: BLE001 - check_offer_sdp reports a bad SDP
        return False
    return any(m.kind == "audio" and m.port != 0 and m.direction in ("recvonly", "sendrecv") for m in desc.media)

