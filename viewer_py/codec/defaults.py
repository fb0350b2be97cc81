"""Encoder defaults every entry point shares (no heavy imports: the CLI reads them to build
its --help)."""

# The default LSB quantizer (every command, the server's demo and the Python API): QP 24, not
# the paper's 28. With the data tuning (codec/backends.py) and the padding (format/padding.py)
# QP 24 brings every colour and opacity code back within 32 of what was encoded for all but
# 0.3 in 100,000 Gaussians (max error 34; QP 28: 8.8 per 100,000, max 60: specks a viewer sees
# on white clothing), and it still spends 10% fewer bits than the first release's default QP
# 28 did (1.43 vs 1.59 bit per map pixel, default profile) at 51.8 instead of 44.1 dB against
# the raw render (docs/RATE_DISTORTION.md "Defaults"). The encode is no slower than the first
# release's at QP 28 on the 2-core reference machine (5.06 vs 4.93 frames/s over a GOP).
DEFAULT_QP = 24
