"""``--audio FILE`` and ``--audio-bitrate`` for the commands that write or send recordings
(encode, import-ply and its siblings, push): docs/AUDIO.md."""
from __future__ import annotations

import sys
from pathlib import Path

from ..cli import UsageError, input_file


def add_audio_arguments(p, what: str = "the recording") -> None:
    p.add_argument("--audio", type=Path, default=None, metavar="FILE",
                   help=f"a sound track for {what}: WAV, FLAC, Ogg/Opus or anything PyAV opens; resampled to "
                        "48 kHz mono, Opus; starts with the first frame, trimmed or padded with silence to the "
                        "frames' length (docs/AUDIO.md)")
    p.add_argument("--audio-bitrate", type=int, default=None, metavar="BIT/S",
                   help="Opus bit rate (default 32000; 6000..48000, so the stream's audio stays within 64 kbit/s)")


def load_audio_option(args):
    """The PCM of ``--audio`` (None without it), loaded before any work starts so that a file
    that is not audio fails at once. Raises AudioError (one line, exit code 1)."""
    from ..codec.audio import DEFAULT_AUDIO_BITRATE, MAX_AUDIO_BITRATE, load_audio

    if args.audio is None:
        if args.audio_bitrate is not None:
            raise UsageError("--audio-bitrate needs --audio FILE")
        return None
    rate = args.audio_bitrate or DEFAULT_AUDIO_BITRATE
    if not 6000 <= rate <= MAX_AUDIO_BITRATE:
        raise UsageError(f"--audio-bitrate {rate}: use 6000..{MAX_AUDIO_BITRATE} bit/s "
                         "(the stream's audio must stay within 64 kbit/s, records included)")
    pcm, _ = load_audio(input_file(args.audio))
    return pcm


def apply_audio(args, pcm, files, command: str) -> None:
    """Put ``pcm`` into every recording of ``files`` (the renditions of one stream), saying
    on stderr when it was trimmed or padded."""
    from ..codec.audio import DEFAULT_AUDIO_BITRATE, add_audio

    if pcm is None:
        return
    for f in files:
        r = add_audio(f, pcm, args.audio_bitrate or DEFAULT_AUDIO_BITRATE, name=f"the audio ({args.audio.name})")
        print(f"{f}: audio {r['seconds']:.2f} s, Opus {r['packets']} packets, {r['kbit_per_s']:.1f} kbit/s"
              + (" (frames re-stamped at the header's fps: they had no advancing timestamps)" if r["restamped"] else ""))
        if r["note"]:
            print(f"tele360 {command}: {r['note']}", file=sys.stderr)
