"""The synthetic performer's sound (docs/AUDIO.md): events tied to its motion, so that
audio/video sync can be measured, not guessed.

- **Footfalls**: a foot lands every half march cycle (``performer.CYCLE_SECONDS / 2`` =
  0.6 s: a leg's lift ``max(0, +-sin(2 pi t / CYCLE))`` returns to 0 at t = 0.6 k), and each
  landing is a click: a 4 ms burst of a 2 kHz tone, loud, starting exactly on the sample of
  the landing. At 30 fps a landing falls on frame 18 k, so the frame that shows it is known.
- **The arm's height**: under the clicks a quiet tone whose pitch follows the left hand's
  height (it swings up as ``-sin``): 330 Hz at rest, +-110 Hz at the extremes, phase-continuous.

Deterministic: a pure function of the frame count and rate (the demo's cache key includes
this file's source).
"""
from __future__ import annotations

import math

import numpy as np

from .performer import CYCLE_SECONDS

SAMPLE_RATE = 48000
FOOTFALL_PERIOD = CYCLE_SECONDS / 2  # seconds between landings (left, right, left, ...)
CLICK_SECONDS = 0.004
CLICK_HZ = 2000.0
CLICK_LEVEL = 0.8
TONE_LEVEL = 0.12  # (the clicks stand 16 dB above it: an onset detector finds them)
TONE_HZ, TONE_SWING_HZ = 330.0, 110.0


def footfall_times(seconds: float) -> np.ndarray:
    """The landings in [0, seconds), in seconds from the first frame."""
    n = int(math.ceil(seconds / FOOTFALL_PERIOD - 1e-9))
    t = np.arange(n) * FOOTFALL_PERIOD
    return t[t < seconds - 1e-9]


def soundtrack(n_frames: int, fps: float) -> np.ndarray:
    """Float32 PCM (samples, 1) at 48 kHz for ``n_frames`` frames at ``fps``: sample ``s``
    is the sound at ``s / 48000`` seconds from the first frame."""
    seconds = n_frames / fps
    n = int(round(seconds * SAMPLE_RATE))
    t = np.arange(n) / SAMPLE_RATE
    w = 2 * math.pi / CYCLE_SECONDS
    # pitch f(t) = TONE_HZ - TONE_SWING_HZ sin(w t) (the hand rises as -sin); phase = 2 pi int f
    phase = 2 * math.pi * (TONE_HZ * t + TONE_SWING_HZ / w * (np.cos(w * t) - 1.0))
    pcm = TONE_LEVEL * np.sin(phase)
    k = int(round(CLICK_SECONDS * SAMPLE_RATE))
    tc = np.arange(k) / SAMPLE_RATE
    click = CLICK_LEVEL * np.sin(2 * math.pi * CLICK_HZ * tc) * np.hanning(2 * k)[k:] ** 0.25
    for at in footfall_times(seconds):
        i = int(round(at * SAMPLE_RATE))
        m = min(k, n - i)
        pcm[i:i + m] = click[:m]
    return pcm.astype(np.float32)[:, None]


def click_onsets(pcm: np.ndarray, threshold: float = 0.45, hold_s: float = 0.2) -> np.ndarray:
    """The sample positions where decoded sound first rises above ``threshold`` after
    ``hold_s`` of quiet: the clicks' onsets (what sync measurements compare with frames)."""
    x = np.abs(np.asarray(pcm, np.float32).reshape(len(pcm), -1)[:, 0])
    above = np.flatnonzero(x > threshold)
    if len(above) == 0:
        return above
    keep = np.concatenate([[True], np.diff(above) > hold_s * SAMPLE_RATE])
    return above[keep]
