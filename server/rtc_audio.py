"""The stream's sound as a WebRTC audio track (docs/AUDIO.md "WebRTC viewers"): the audio
records of one viewer's audio path (server/hub.py ``Viewer.audio``), decoded here (PyAV's
Opus decoder, viewer_py/codec/audio.py) into ``av.AudioFrame`` s that aiortc's sender
re-encodes as Opus RTP. A WebRTC viewer whose offer has an audio transceiver gets this
track and no audio records on its data channel (server/webrtc.py); one without gets the
records, as a WebSocket viewer does.

- **Time.** Each frame's ``pts`` (1/48000) is its packet's capture timestamp, counted from
  the first packet this track saw: aiortc turns it into the RTP timestamp, so a hole in the
  stream's sound stays a hole of that length (the browser's jitter buffer conceals it) and
  is not closed up. A packet that starts within ``JOIN_SAMPLES`` of where the previous one
  ended is put back to back (a re-stamping source jitters by a few samples, docs/AUDIO.md
  "One clock"). One that overlaps the sound before it by up to ``STEP_BACK_SAMPLES`` (a
  recording's loop re-stamped live: the last packet holds the encoder's flush, and the seam
  moves by up to a few tens of ms) is added into the queued sound it overlaps, as the
  browser's records path sums overlapping buffers; what overlaps sound already sent is cut.
  So RTP time never goes backwards and every sample keeps its capture time. A larger step
  back (a seek back, a restarted producer) continues from where the sound ended, on a clock
  moved back by the step.
- **Pace.** aiortc's sender sends whatever ``recv`` returns at once, so ``recv`` releases each
  frame at its own time: ``anchor + pts / 48000`` on the event loop's clock. A frame past its
  time (the source was late) goes at once, the browser's jitter buffer takes up the burst;
  one more than ``MAX_AHEAD_S`` early (the source jumped: a pause resumed, a seek forward)
  re-anchors. At the start (and at a re-anchor) only the last ``START_KEEP_S`` of what is
  queued is kept: a late joiner's second of sound (hub ``AUDIO_JOIN_S``) would otherwise
  put the track a second behind the picture for good.
- **Bounds.** At most ``MAX_FRAMES`` decoded frames wait (the oldest go first, counted); a
  packet that does not decode is silence of its length; ``recv`` wakes and raises
  ``MediaStreamError`` when the track is stopped (the peer left), so nothing waits forever.
"""
from __future__ import annotations

import asyncio
import collections
import fractions

import numpy as np

from aiortc.mediastreams import MediaStreamError, MediaStreamTrack

from viewer_py.codec.audio import OpusDecoder
from viewer_py.format.records import AUDIO_SAMPLE_RATE, AudioRecord, RecordError, parse_record

TIME_BASE = fractions.Fraction(1, AUDIO_SAMPLE_RATE)
MAX_FRAMES = 250  # 5 s of 20 ms packets queued for the sender: a stalled sender loses its oldest sound
JOIN_SAMPLES = 240  # 5 ms: closer than this to the previous packet's end is back to back (as web/app/audio.js)
STEP_BACK_SAMPLES = 9600  # 0.2 s: an overlap larger than this is a step back (seek, restart), not jitter
MAX_AHEAD_S = 0.5  # a frame due further ahead than this means the source jumped: re-anchor
START_KEEP_S = 0.1  # what is kept of the queue when the track (re)starts its clock


class RecordsAudioTrack(MediaStreamTrack):
    """An aiortc audio track fed with the bytes of audio records (:meth:`push`)."""

    kind = "audio"

    def __init__(self, channels: int = 1, max_frames: int = MAX_FRAMES):
        super().__init__()
        self.channels = channels if channels in (1, 2) else 1
        self._decoder = OpusDecoder(self.channels)
        self._frames: collections.deque = collections.deque(maxlen=max_frames)  # [pts, float32 (n, ch)]
        self._event = asyncio.Event()
        self._t0: float | None = None  # capture time of pts 0
        self._end: int | None = None  # pts where the last pushed frame ends
        self._anchor: float | None = None  # loop time at which pts 0 is due
        self.st = {"packets": 0, "frames_out": 0, "dropped": 0, "bad": 0, "decode_errors": 0, "holes": 0,
                   "rebased": 0, "mixed": 0, "cut": 0, "anchors": 0, "late": 0}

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
                # a step back (a seek back, a new producer): go on from where the sound ended,
                # on a clock moved back by the step
                self._t0 += (pts - end) / AUDIO_SAMPLE_RATE
                pts = end
                self.st["rebased"] += 1
            elif pts < end:
                over = min(end - pts, len(pcm))  # overlaps what came before: mixed in where still queued
                mixed = self._mix(pts, pcm[:over])
                self.st["mixed" if mixed == over else "cut"] += 1
                pcm, pts = pcm[over:], end
            else:
                self.st["holes"] += 1  # a hole in the stream's sound: it stays one
        if len(pcm) == 0:
            return
        self._end = pts + len(pcm)
        if len(self._frames) == self._frames.maxlen:
            self.st["dropped"] += 1
        self._frames.append([pts, pcm])
        self._event.set()

    def _mix(self, pts: int, pcm: np.ndarray) -> int:
        """Add ``pcm`` (starting at ``pts``) into the queued sound it overlaps; returns how
        many samples found a queued sample to go into (the rest was sent already)."""
        done, a1 = 0, pts + len(pcm)
        for q0, q in reversed(self._frames):
            q1 = q0 + len(q)
            if q1 <= pts:
                break
            lo, hi = max(q0, pts), min(q1, a1)
            if hi > lo:
                q[lo - q0:hi - q0] += pcm[lo - pts:hi - pts]
                done += hi - lo
        return done

    # ---- out -----------------------------------------------------------------------------------
    async def recv(self):
        """The next frame, at its time (aiortc's sender calls this in a loop)."""
        loop = asyncio.get_running_loop()
        while True:
            if self.readyState != "live":
                raise MediaStreamError
            if not self._frames:
                self._event.clear()
                await self._event.wait()
                continue
            now = loop.time()
            if self._anchor is None:
                self._restart(now)
            pts, pcm = self._frames[0]
            due = self._anchor + pts / AUDIO_SAMPLE_RATE
            if due - now > MAX_AHEAD_S:
                self._restart(now)
                continue
            if due > now:
                await asyncio.sleep(due - now)
                continue  # (the queue may have changed meanwhile: look again)
            if now - due > 0.02:
                self.st["late"] += 1
            self._frames.popleft()
            self.st["frames_out"] += 1
            return _audio_frame(pcm, pts)

    def _restart(self, now: float) -> None:
        """Start the clock at the newest queued sound (less ``START_KEEP_S``)."""
        frames = self._frames
        keep_from = frames[-1][0] - int(START_KEEP_S * AUDIO_SAMPLE_RATE)
        while len(frames) > 1 and frames[0][0] < keep_from:
            frames.popleft()
            self.st["dropped"] += 1
        self._anchor = now - frames[0][0] / AUDIO_SAMPLE_RATE
        self.st["anchors"] += 1

    def stop(self) -> None:
        super().stop()
        self._frames.clear()
        self._event.set()  # (a recv waiting for sound ends now)

    def stats(self) -> dict:
        return {**self.st, "queued": len(self._frames), "channels": self.channels, "state": self.readyState}


def _audio_frame(pcm: np.ndarray, pts: int):
    """Float PCM (n, channels) -> an s16 frame (what aiortc's Opus encoder takes)."""
    import av

    s16 = np.clip(np.round(pcm * 32767.0), -32768, 32767).astype(np.int16)
    layout = "mono" if s16.shape[1] == 1 else "stereo"
    frame = av.AudioFrame.from_ndarray(np.ascontiguousarray(s16.reshape(1, -1)), format="s16", layout=layout)
    frame.sample_rate = AUDIO_SAMPLE_RATE
    frame.pts = pts
    frame.time_base = TIME_BASE
    return frame


def offer_has_audio(sdp: str) -> bool:
    """Whether an offer has an audio section the server may send on (recvonly or sendrecv)."""
    from aiortc.sdp import SessionDescription

    try:
        desc = SessionDescription.parse(sdp)
    except Exception:  # noqa: BLE001 - check_offer_sdp reports a bad SDP
        return False
    return any(m.kind == "audio" and m.port != 0 and m.direction in ("recvonly", "sendrecv") for m in desc.media)

