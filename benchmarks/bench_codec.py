"""Codec benchmark: speed, bitrate and rate-distortion of the split-byte format.

    python benchmarks/bench_codec.py [--quick] [--out benchmarks/results/codec.json]

Part 1, for the default (4 x 512^2) and paper (6 x 1024^2) profiles: encode fps, decode
fps (PyAV planes only) versus decode + reassembly + instantiation of the Gaussians (the
target: reassembly adds at most 15% to the decode time), bits per frame per stream, Mbit/s
at 30 fps. Each measurement pair runs side by side on the same frames in one process.

Part 2, a rate-distortion table in the form of the paper's (H.265 with the encoder's
current default settings, LSB QP 24..40, MSB lossless; benchmarks/bench_rd.py compares
settings, presets and codecs) on the default profile: total bitrate, and rendering PSNR of the decoded
Gaussians against the raw ones and against the ground-truth images (a held-out orbit
camera between input views), for folded versus plain low bytes and keyframe versus
per-frame ranges. Rendering: viewer_py's moderngl SplatRenderer (the headless viewer).

Part 3, a bitrate ladder (docs/FORMAT.md 5.3) against one rung: the same frames through a
StreamEncoder at the top rung's QP and a LadderEncoder of ``--rungs`` (one MSB encode, one
LSB encode per rung), alternated frame by frame in one process: CPU seconds (the process's,
all threads) and wall seconds per frame, and the bit rate of the MSB stream and of each
rung's LSB stream. ``--ladder-only`` runs just this part.

Part 4, specks on a real capture (tests/support/real_capture.py): tests/assets/donut_3dgs.ply
turned and shifted a little per frame, imported as a sequence with a ladder whose top rung is
QP 24 (and, for the scale, with QP 28 on top), against a lossless import of the same files:
colour and opacity codes off by more than 8, 16, 32. ``--specks-only`` runs just this part
(results/codec_specks.json).
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from viewer_py.codec.decoder import StreamDecoder  # noqa: E402
from viewer_py.codec.encoder import StreamEncoder  # noqa: E402
from viewer_py.codec.ladder import LadderEncoder  # noqa: E402
from viewer_py.decode.reassemble import reassemble  # noqa: E402
from viewer_py.format.gaussians import Gaussians  # noqa: E402
from viewer_py.format.records import parse_record  # noqa: E402
from viewer_py.render.camera import Camera  # noqa: E402
from viewer_py.synth.performer import SyntheticPerformer  # noqa: E402
from viewer_py.render.reference import psnr  # noqa: E402
from viewer_py.synth.profiles import get_profile  # noqa: E402

from benchmarks.support import describe  # noqa: E402


def speed(profile: str, frames: int, codec: str) -> dict:
    perf = SyntheticPerformer(profile)
    prof = get_profile(profile)
    maps = [perf.frame(i) for i in range(frames)]
    enc = StreamEncoder(prof.views, prof.width, prof.height, prof.fps, codec=codec, qp=28, gop=30)
    t0 = time.perf_counter()
    recs = [parse_record(b)[0] for m in maps for b in enc.encode(m)]
    t_enc = time.perf_counter() - t0
    # decode only vs decode + reassembly + instantiation, alternated frame by frame
    dec_only, dec_full = StreamDecoder(enc.header), StreamDecoder(enc.header)
    t_only = t_full = t_reasm = 0.0
    counts = []
    for rec in recs:
        t = time.perf_counter()
        dec_only.decode(rec)
        t_only += time.perf_counter() - t
        t = time.perf_counter()
        planes = dec_full.decode(rec)
        t1 = time.perf_counter()
        for p in planes:
            g = reassemble(p, enc.header).gaussians()
            counts.append(len(g))
        t2 = time.perf_counter()
        t_full += t2 - t
        t_reasm += t2 - t1
    n = len(recs)
    msb = np.array([len(r.msb) for r in recs])
    lsb = np.array([len(r.lsb) for r in recs])
    return {
        "profile": profile, "codec": codec, "encoder": enc.header.encoder, "frames": n,
        "gaussians_per_frame": int(np.mean(counts)),
        "encode_fps": n / t_enc, "decode_only_fps": n / t_only, "decode_reassemble_fps": n / t_full,
        "reassembly_ms": 1000 * t_reasm / n, "reassembly_overhead": t_reasm / t_only,
        "bits_per_frame": {"msb": float(8 * msb.mean()), "lsb": float(8 * lsb.mean())},
        "mbit_s_at_fps": {"msb": 8 * msb.mean() * prof.fps / 1e6, "lsb": 8 * lsb.mean() * prof.fps / 1e6,
                          "total": 8 * (msb.mean() + lsb.mean()) * prof.fps / 1e6},
    }


def ladder_cost(profile: str, frames: int, codec: str, rungs: list[int]) -> dict:
    """One rung (StreamEncoder at rungs[0]) against the ladder, frame by frame alternated."""
    perf = SyntheticPerformer(profile)
    prof = get_profile(profile)
    maps = [perf.frame(i) for i in range(frames)]
    encoders = {"1 rung": StreamEncoder(prof.views, prof.width, prof.height, prof.fps, codec=codec, qp=rungs[0], gop=30),
                f"{len(rungs)} rungs": LadderEncoder(prof.views, prof.width, prof.height, prof.fps, codec=codec,
                                                     rungs=rungs, gop=30)}
    cpu = {k: 0.0 for k in encoders}
    wall = {k: 0.0 for k in encoders}
    recs = {k: [] for k in encoders}
    for m in maps:
        for k, enc in encoders.items():
            c, t = time.process_time(), time.perf_counter()
            out = enc.encode(m)
            wall[k] += time.perf_counter() - t
            cpu[k] += time.process_time() - c
            recs[k] += [parse_record(b)[0] for b in out]
    for k, enc in encoders.items():
        recs[k] += [parse_record(b)[0] for b in enc.flush()]
    ladder = recs[f"{len(rungs)} rungs"]
    n = len(ladder)
    to_mbit = 8 * prof.fps / 1e6 / n
    msb = sum(len(r.msb) for r in ladder) * to_mbit
    lsb = [sum(len(r.lsbs[i]) for r in ladder) * to_mbit for i in range(len(rungs))]
    return {
        "profile": profile, "codec": codec, "frames": n, "rungs": rungs,
        "cpu_s_per_frame": {k: v / n for k, v in cpu.items()}, "wall_s_per_frame": {k: v / n for k, v in wall.items()},
        "mbit_s": {"msb": msb, "lsb": dict(zip(map(str, rungs), lsb)),
                   "rung_total": dict(zip(map(str, rungs), [msb + x for x in lsb])), "uplink": msb + sum(lsb)},
    }


def print_ladder(s: dict) -> None:
    one, many = s["cpu_s_per_frame"], s["wall_s_per_frame"]
    for k in one:
        print(f"  {k:8s}: {1000 * one[k]:7.1f} ms CPU, {1000 * many[k]:7.1f} ms wall per frame", flush=True)
    m = s["mbit_s"]
    print(f"  MSB {m['msb']:.2f} Mbit/s; LSB " + ", ".join(f"QP {q} {v:.2f}" for q, v in m["lsb"].items())
          + f" Mbit/s; uplink {m['uplink']:.2f} Mbit/s", flush=True)


def real_capture_specks(frames: int, tops: list[int]) -> list[dict]:
    """Part 4: the speck count of a ladder's top rung on the real capture, per top QP."""
    import tempfile

    from tests.support.real_capture import import_ladder, top_rung_specks, write_donut_sequence
    from viewer_py.interop import import_scenes

    out = []
    with tempfile.TemporaryDirectory(prefix="t360specks") as tmp:
        d = Path(tmp)
        files = write_donut_sequence(d / "frames", frames)
        import_scenes(files, d / "lossless.t360", qp=0)
        for top in tops:
            rungs = [top, 38, 51]
            t = time.perf_counter()
            s = import_ladder(files, d / f"lad{top}.t360", rungs)
            sp = top_rung_specks(d / f"lad{top}.t360", d / "lossless.t360")
            out.append({"rungs": rungs, "tile": s["tile"], "views": s["views"], "gaussians_per_frame": s["gaussians"],
                        "import_s": round(time.perf_counter() - t, 1), **sp})
            print(f"  top rung QP {top}: {sp['gaussians']} Gaussians ({frames} frames), over 32: {sp['over_32']} "
                  f"({sp['per_100k_over_32']:.2f} per 100k), over 16: {sp['over_16']}, over 8: {sp['over_8']}, "
                  f"max {sp['max']}", flush=True)
    return out


def rd_table(frames: int, qps: list[int], eval_every: int, size: int) -> list[dict]:
    from viewer_py.render.gl_renderer import SplatRenderer

    profile = "default"
    perf = SyntheticPerformer(profile)
    prof = get_profile(profile)
    # a held-out camera: between input views 0 and 1, slightly above
    cam = Camera.orbit(45, 10, 3.0, target=perf.center(), fov_y=math.radians(40), width=size, height=size)
    renderer = SplatRenderer(size, size, background=(0, 0, 0))
    eval_frames = list(range(0, frames, eval_every))
    raw_imgs, gt_imgs = {}, {}
    for i in eval_frames:
        m = perf.frame(i)
        raw_imgs[i] = renderer.render(Gaussians.from_maps(m), cam)
        gt_imgs[i] = perf.ground_truth(i, cam)
    raw_vs_gt = float(np.mean([psnr(raw_imgs[i], gt_imgs[i]) for i in eval_frames]))

    configs = [("lossless (quantization only)", 0, True, "keyframe")]
    configs += [(f"QP {qp}", qp, True, "keyframe") for qp in qps]
    configs += [("QP 28, plain low bytes", 28, False, "keyframe"), ("QP 28, per-frame ranges", 28, True, "frame")]
    rows = []
    for label, qp, fold, mode in configs:
        enc = StreamEncoder(prof.views, prof.width, prof.height, prof.fps, codec="hevc", qp=qp, gop=30, fold=fold,
                            range_mode=mode)
        dec = StreamDecoder(enc.header)
        bits = []
        p_raw, p_gt = [], []
        for i in range(frames):
            (b,) = enc.encode(perf.frame(i))
            rec, _ = parse_record(b)
            bits.append(8 * (len(rec.msb) + len(rec.lsb)))
            for pl in dec.decode(rec):
                if pl.record.frame_index in raw_imgs:
                    img = renderer.render(reassemble(pl, enc.header).gaussians(), cam)
                    p_raw.append(psnr(img, raw_imgs[pl.record.frame_index]))
                    p_gt.append(psnr(img, gt_imgs[pl.record.frame_index]))
        rows.append({
            "config": label, "lsb_qp": qp, "fold": fold, "range_mode": mode,
            "mbit_s": float(np.mean(bits)) * prof.fps / 1e6,
            "psnr_vs_raw_db": float(np.mean(p_raw)), "psnr_vs_gt_db": float(np.mean(p_gt)),
            "loss_vs_gt_db": raw_vs_gt - float(np.mean(p_gt)), "forced_keyframes": enc.forced_keyframes,
        })
        print(f"  {label:32s} {rows[-1]['mbit_s']:8.2f} Mbit/s  vs raw {rows[-1]['psnr_vs_raw_db']:6.2f} dB  "
              f"vs GT {rows[-1]['psnr_vs_gt_db']:6.2f} dB (loss {rows[-1]['loss_vs_gt_db']:.2f} dB)", flush=True)
    renderer.release()
    return [{"config": "raw Gaussians (no quantization)", "psnr_vs_gt_db": raw_vs_gt}] + rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="fewer frames (a smoke run)")
    ap.add_argument("--out", default=None,
                    help="results JSON (default benchmarks/results/codec.json; --ladder-only: codec_ladder.json)")
    ap.add_argument("--skip-paper", action="store_true")
    ap.add_argument("--rungs", default="24,32,44", help="the ladder of part 3: LSB QPs, best first (default 24,32,44)")
    ap.add_argument("--ladder-only", action="store_true", help="only part 3 (the ladder against one rung)")
    ap.add_argument("--specks-only", action="store_true", help="only part 4 (specks on a real capture)")
    args = ap.parse_args()
    suffix = "_ladder" if args.ladder_only else "_specks" if args.specks_only else ""
    args.out = args.out or f"benchmarks/results/codec{suffix}.json"
    res = {"machine": describe(), "date": time.strftime("%Y-%m-%d"), "speed": [], "rd": None, "ladder": [],
           "real_capture_specks": []}
    n_default, n_paper, n_rd = (6, 3, 10) if args.quick else (30, 8, 30)
    n_specks = 6 if args.quick else 30
    if args.specks_only:
        print(f"specks: the real capture, {n_specks} frames", flush=True)
        res["real_capture_specks"] = real_capture_specks(n_specks, [24, 28])
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(res, indent=2))
        print(f"wrote {args.out}")
        return
    rungs = [int(q) for q in args.rungs.split(",")]
    for codec in ("hevc", "vp9"):
        print(f"ladder: default {codec}, {n_default} frames, rungs {rungs} against one rung", flush=True)
        res["ladder"].append(ladder_cost("default", n_default, codec, rungs))
        print_ladder(res["ladder"][-1])
    if args.ladder_only:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(res, indent=2))
        print(f"wrote {args.out}")
        return
    for codec in ("hevc", "vp9"):
        for profile, n in (("default", n_default), ("paper", n_paper)):
            if profile == "paper" and args.skip_paper:
                continue
            print(f"speed: {profile} {codec} ({n} frames)", flush=True)
            s = speed(profile, n, codec)
            res["speed"].append(s)
            print(f"  encode {s['encode_fps']:.2f} fps, decode {s['decode_only_fps']:.2f} fps, decode+reassembly "
                  f"{s['decode_reassemble_fps']:.2f} fps, reassembly {s['reassembly_ms']:.1f} ms "
                  f"(+{100 * s['reassembly_overhead']:.1f}%), {s['mbit_s_at_fps']['total']:.2f} Mbit/s", flush=True)
    print(f"specks: the real capture, {n_specks} frames", flush=True)
    res["real_capture_specks"] = real_capture_specks(n_specks, [24, 28])
    print(f"rate-distortion: default profile, {n_rd} frames, H.265", flush=True)
    res["rd"] = rd_table(n_rd, [24, 28, 32, 36, 40], eval_every=5, size=512)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(res, indent=2))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
