"""Seeded fuzz harness for the untrusted inputs: ingest records, recording files, scene files.

    python benchmarks/fuzz.py                       # full run: 100,000 records, 20,000 files, 10,000 scenes
    python benchmarks/fuzz.py --records 2000 --files 200 --scenes 500 --seed 7 --json out.json
    python benchmarks/fuzz.py --records 0 --files 0 --scenes 0 --memory 40 59   # the memory probe only

**Ingest.** A real server (``create_app`` under uvicorn on 127.0.0.1, in this process) with an
ingest token. One producer sends mutated records to ``/ingest/fuzz``; meanwhile a second
producer sends a real stream (tiny profile) to ``/ingest/steady`` at 30 fps and a viewer of
it counts what it receives. Every mutated record is also parsed here with ``parse_record``.
Outcomes per record: ``accepted`` (parses; the server published it), ``refused`` (a
RecordError: the server answered with a JSON refusal), ``untyped`` (any other exception
here: a bug), and for the connection: ``closed`` (the server dropped the producer; a 1009
for a message over the size limit is expected and counted apart). Every 500 records a text
message probes the server (it must answer with a refusal within 10 s, else ``hang``), and
the server's log is watched for tracebacks (``server_errors``).

**Recordings.** A real recording (tiny profile, 30 frames, GOP 10) is mutated (bit flips,
overwritten spans, truncation, inserted or deleted bytes, patched length fields) and opened
the way the server opens one (``RecordingPlayer``: index load or rebuild, then every record
read, verified and re-stamped), once with its (now stale or mutated) index and once without.
Outcomes: ``played`` (with how many records were refused when played, and how many damaged
spans the reader's scans skipped: a rebuilt index leaves them out), ``refused`` (a
RecordError at open: the file is not playable), ``untyped`` (anything else), ``hang`` (a
file taking over 10 s). Then (``index_lies``, a tenth as many) the intact recording under an
index that lies plausibly (a row shifted into its record, rows dropped, a keyframe flag
flipped, frames renumbered, lengths exchanged between neighbours; claiming the file's size
and passing the structural checks): every record must play, none taken for damaged.

**Scene files.** Valid seeds of 256 Gaussians (tests/scene_seeds.py) in every format
``tele360 import`` reads: GLB, glTF with an external buffer, glTF with a data: URI, PLY
(read here), and .spz, .sog, .splat, .compressed.ply, .ksplat (through splat-transform, when
installed; 6% of the inputs: each costs a node start). Mutations: lies in the glTF JSON
(counts, offsets, strides, indices and types set to hostile values, buffer URIs pointing
outside the folder, at /dev/zero, a FIFO, other schemes; primitives instanced thousands of
times), PLY header lies (element counts, properties), .ksplat / .spz header fields, random
bytes under a converter's name, and the byte mutations above. The scene's folder also holds
a symbolic link to a valid buffer outside it, one to /dev/zero and a FIFO. Each file is read
by ``read_scene`` (what the import runs) in a worker process with a memory limit (its data
segment; the converter's own) and a time limit (60 s, else ``hang``, the worker is
restarted). Outcomes: ``imported``, ``refused`` (GltfError, PlyError, SceneError,
ConversionError), ``untyped`` (anything else), ``memory`` (MemoryError), ``crash`` (the
worker died); per input, the peak memory Python and numpy allocated (tracemalloc) against
the bytes read, and every file opened outside the scene's folder (an audit hook), which
must be none.

Mutations come from ``random.Random(seed)``: the same seed gives the same inputs.
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import random
import resource
import shutil
import struct
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from viewer_py.format.records import (  # noqa: E402
    ENVELOPE_SIZE, KIND_DECODED, KIND_FRAME, KIND_HEADER, RecordError, envelope, parse_record,
)

TOKEN = "fuzz-token"
JSON_VALUES = [None, True, False, 0, -1, 1, 2 ** 31, 2 ** 64, 10 ** 400, 1e-300, 1e300, -0.0, 0.5, "", "x" * 70,
               "hevc", "keyframe", [], [1, [2, [3]]], {}, {"a": {"b": {"c": 1}}}, "\u0000\uffff", "1"]


# ---- mutations ---------------------------------------------------------------------------------
def base_records() -> tuple[bytes, list[bytes]]:
    from tests.support.servers import tiny_sequence

    header, recs = tiny_sequence(20, 10)
    return header.to_bytes(), list(recs)


def reenvelope(data: bytes) -> bytes:
    """The same kind and payload under a correct envelope (so the payload parsers run)."""
    kind = data[4] if len(data) > 4 and data[4] in (KIND_HEADER, KIND_FRAME, KIND_DECODED) else KIND_FRAME
    return envelope(kind, data[ENVELOPE_SIZE:])


def mutate_bytes(rng: random.Random, data: bytes) -> bytes:
    b = bytearray(data)
    op = rng.randrange(8)
    if op == 0 and b:  # bit flips
        for _ in range(rng.randint(1, 8)):
            i = rng.randrange(len(b))
            b[i] ^= 1 << rng.randrange(8)
    elif op == 1 and b:  # overwrite a span
        i = rng.randrange(len(b))
        n = rng.choice((1, 2, 4, 8, 64, 4096))
        b[i:i + n] = rng.randbytes(min(n, len(b) - i))
    elif op == 2:  # truncate
        b = b[:rng.randrange(len(b) + 1)]
    elif op == 3:  # insert junk
        i = rng.randrange(len(b) + 1)
        b[i:i] = rng.randbytes(rng.choice((1, 3, 16, 100)))
    elif op == 4 and len(b) >= ENVELOPE_SIZE:  # patch an envelope field
        field = rng.choice(((4, "<B"), (5, "<B"), (6, "<H"), (8, "<I"), (12, "<I")))
        struct.pack_into(field[1], b, field[0], rng.choice((0, 1, 0x44, 0x46, 0x48, 0xFF, 0xFFFF, 2 ** 31, 2 ** 32 - 1))
                         % (256 if field[1] == "<B" else 65536 if field[1] == "<H" else 2 ** 32))
    elif op == 5 and len(b) > ENVELOPE_SIZE + 20:  # patch a frame payload field
        off = ENVELOPE_SIZE + rng.choice((0, 4, 8, 16, 18, 20, 36, 52))
        width = rng.choice((2, 4, 8))
        if off + width <= len(b):
            b[off:off + width] = rng.randbytes(width)
    elif op == 6:  # delete a span
        if b:
            i = rng.randrange(len(b))
            del b[i:i + rng.choice((1, 4, 100))]
    else:  # duplicate a span
        if b:
            i = rng.randrange(len(b))
            b[i:i] = b[i:i + rng.choice((4, 64))]
    return bytes(b)


def mutate_header_json(rng: random.Random, header: bytes) -> bytes:
    d = json.loads(header[ENVELOPE_SIZE:])
    for _ in range(rng.randint(1, 3)):
        key = rng.choice(list(d) + ["extra", "future"])
        v = rng.choice(JSON_VALUES)
        if rng.random() < 0.1:
            v = {"deep": json.loads("[" * 40 + "]" * 40)}
        d[key] = v
    payload = json.dumps(d).encode()
    if rng.random() < 0.05:
        payload = payload[:-1] + b', "n": ' + b"9" * rng.choice((400, 5000)) + b"}"
    return envelope(KIND_HEADER, payload)


def mutated_record(rng: random.Random, header: bytes, frames: list[bytes]) -> bytes:
    r = rng.random()
    if r < 0.15:
        return mutate_header_json(rng, header)
    data = mutate_bytes(rng, header if r < 0.25 else rng.choice(frames))
    if rng.random() < 0.5:
        data = reenvelope(data)  # a valid CRC around the mutated payload
    return data


def classify(data: bytes) -> str:
    try:
        parse_record(data)
        return "accepted"
    except RecordError:
        return "refused"
    except Exception:  # noqa: BLE001 - exactly what the harness looks for
        return "untyped"


# ---- ingest -------------------------------------------------------------------------------------
class ErrorLog(logging.Handler):
    """Counts log records carrying a traceback or at ERROR level (the server's own failures)."""

    def __init__(self):
        super().__init__(logging.ERROR)
        self.count = 0
        self.samples: list[str] = []

    def emit(self, record):
        self.count += 1
        if len(self.samples) < 5:
            self.samples.append(f"{record.name}: {record.getMessage()[:200]}")


def fuzz_ingest(n_records: int, seed: int, data_dir: Path) -> dict:
    from websockets.exceptions import ConnectionClosed

    from server.config import ServerConfig
    from tests.support.servers import ServerThread, open_producer, open_viewer

    rng = random.Random(seed)
    header, frames = base_records()
    errors = ErrorLog()
    logging.getLogger().addHandler(errors)
    srv = ServerThread(ServerConfig(data_dir=data_dir, ingest_token=TOKEN, demo=False, progress=False,
                                    ingest_idle_timeout_s=60, max_record_bytes=1 << 20)).start()
    out = {"records": 0, "accepted": 0, "refused": 0, "untyped": 0, "closed": 0, "closed_1009": 0, "hang": 0,
           "probes": 0, "untyped_samples": []}
    stop = threading.Event()
    steady = {"frames": 0, "t0": None, "t1": None}

    def steady_producer():
        p = open_producer(f"{srv.ws}/ingest/steady", token=TOKEN)
        p.send(header)
        i, t_next = 0, time.monotonic()
        try:
            while not stop.is_set():
                data = bytearray(frames[i % len(frames)])
                if i and i % len(frames) == 0:
                    p.send(header)  # frame numbers start over: the same header continues the stream
                p.send(bytes(data))
                i += 1
                t_next += 1 / 30
                time.sleep(max(0.0, t_next - time.monotonic()))
        finally:
            p.close()

    def steady_viewer():
        import time as _t

        from tests.support.waiting import wait_for

        wait_for(lambda: srv.app.state.server.hub.get("steady") is not None, what="steady stream")
        v = open_viewer(f"{srv.ws}/ws/steady")
        try:
            while not stop.is_set():
                try:
                    m = v.recv(timeout=0.5)
                except TimeoutError:
                    continue
                if isinstance(m, bytes) and len(m) > 4 and m[4] == KIND_FRAME:
                    now = _t.monotonic()
                    if steady["t0"] is None:
                        steady["t0"] = now
                    steady["frames"] += 1
                    steady["t1"] = now
        finally:
            v.close()

    threads = [threading.Thread(target=steady_producer, daemon=True), threading.Thread(target=steady_viewer, daemon=True)]
    for t in threads:
        t.start()
    t0 = time.monotonic()

    def connect():
        return open_producer(f"{srv.ws}/ingest/fuzz", token=TOKEN)

    p = connect()
    try:
        for i in range(n_records):
            data = mutated_record(rng, header, frames)
            c = classify(data)
            out[c] += 1
            out["records"] += 1
            if c == "untyped" and len(out["untyped_samples"]) < 5:
                out["untyped_samples"].append(data[:64].hex())
            try:
                p.send(data)
                if i % 500 == 499:  # liveness probe: a text message always gets a refusal back
                    p.send("probe")
                    deadline = time.monotonic() + 10
                    while True:
                        m = p.recv(timeout=max(0.01, deadline - time.monotonic()))
                        if isinstance(m, str) and "text messages" in m:
                            break
                    out["probes"] += 1
            except TimeoutError:
                out["hang"] += 1
                p.close()
                p = connect()
            except ConnectionClosed as e:
                code = e.rcvd.code if e.rcvd else None
                out["closed_1009" if code == 1009 else "closed"] += 1
                p = connect()
        # drain the refusals still on their way
        try:
            while True:
                p.recv(timeout=0.5)
        except (TimeoutError, ConnectionClosed):
            pass
    finally:
        p.close()
        stop.set()
        for t in threads:
            t.join(5)
        elapsed = time.monotonic() - t0
        healthz = srv.get("/healthz")[0]
        srv.stop()
        logging.getLogger().removeHandler(errors)
    span = (steady["t1"] or 0) - (steady["t0"] or 0)
    out.update(seconds=round(elapsed, 1), records_per_s=round(out["records"] / max(elapsed, 1e-9)),
               server_errors=errors.count, server_error_samples=errors.samples, healthz_after=healthz,
               steady_viewer_fps=round((steady["frames"] - 1) / span, 2) if span > 0 else 0.0)
    return out


# ---- recordings ------------------------------------------------------------------------------------
def play_file(path: Path) -> tuple[str, int, list[int], int]:
    """Open and play ``path`` as the server does: ('played', records refused when played,
    frame indices played and verified, damaged spans the reader's scans skipped) |
    ('refused', 0, [], 0)."""
    from server.sources import RecordingPlayer

    try:
        player = RecordingPlayer("fuzz", path, loop=False)
    except RecordError:
        return "refused", 0, [], 0
    try:
        entries = player._load(range(len(player.reader)))
        damaged = sum(1 for _, recs, _ in entries for data, _ in recs if data is None)
        played = [meta.frame_index for _, recs, _ in entries for data, meta in recs if data is not None]
        return "played", damaged, played, len(player.reader.report.damaged)
    finally:
        player._close(player.readers)


def plausible_lie(rng: random.Random, rows):
    """An index that lies plausibly (rows in order, inside the file, not overlapping, known
    flags: what index_problem lets through), and the lie's name."""
    import numpy as np

    rows = rows.copy()
    i = rng.randrange(1, len(rows) - 1)
    lie = rng.choice(("shift", "drop", "drop_tail", "keyframe", "renumber", "swap_numbers", "lengths"))
    if lie == "shift":  # a row starts k bytes into its record
        k = rng.choice((1, 4, 8, 16, 64))
        rows[i]["offset"] += k
        rows[i]["length"] -= k
    elif lie == "drop":
        rows = np.delete(rows, sorted(rng.sample(range(len(rows)), rng.randint(1, 5))))
    elif lie == "drop_tail":
        rows = rows[:-rng.randint(1, 5)]
    elif lie == "keyframe":
        rows[i]["flags"] ^= 1
    elif lie == "renumber":
        rows["frame_index"][i:] += rng.choice((1, 7, 1000))
    elif lie == "swap_numbers":
        rows[i]["frame_index"], rows[i + 1]["frame_index"] = int(rows[i + 1]["frame_index"]), int(rows[i]["frame_index"])
    else:  # two neighbours exchange lengths: the rows still tile the file
        a, b = int(rows[i]["length"]), int(rows[i + 1]["length"])
        if a == b:
            rows[i]["flags"] ^= 1
        rows[i]["length"], rows[i + 1]["length"] = b, a
        rows[i + 1]["offset"] = rows[i]["offset"] + b
    return rows, lie


def fuzz_recordings(n_files: int, seed: int, work: Path) -> dict:
    from tests.support.servers import write_tiny_recording
    from viewer_py.format.recording import index_path

    rng = random.Random(seed + 1)
    logging.getLogger("viewer_py.format.recording").setLevel(logging.ERROR)  # damage is expected here
    logging.getLogger("tele360.server").setLevel(logging.ERROR)
    base = write_tiny_recording(work / "base.t360", frames=30, gop=10)
    data = base.read_bytes()
    idx = index_path(base).read_bytes()
    out = {"files": 0, "with_index": 0, "without_index": 0, "played": 0, "refused": 0, "untyped": 0, "hang": 0,
           "damaged_records_skipped": 0, "damaged_spans_skipped_by_scan": 0, "untyped_samples": []}
    path = work / "m.t360"
    t0 = time.monotonic()
    for i in range(n_files):
        mutated = data
        for _ in range(rng.randint(1, 3)):
            mutated = mutate_bytes(rng, mutated)
        with_index = i % 2 == 0
        path.write_bytes(mutated)
        ip = index_path(path)
        if with_index:
            ip.write_bytes(idx if rng.random() < 0.7 else mutate_bytes(rng, idx))
            if rng.random() < 0.5:  # an index that claims to describe this very file
                b = bytearray(ip.read_bytes())
                if len(b) >= 16:
                    struct.pack_into("<Q", b, 8, len(mutated))
                ip.write_bytes(bytes(b))
        else:
            ip.unlink(missing_ok=True)
        t = time.monotonic()
        try:
            outcome, damaged, _, scanned = play_file(path)
        except Exception as e:  # noqa: BLE001
            outcome, damaged, scanned = "untyped", 0, 0
            if len(out["untyped_samples"]) < 5:
                out["untyped_samples"].append(f"{type(e).__name__}: {e}"[:200])
        if time.monotonic() - t > 10:
            out["hang"] += 1
        out[outcome] += 1
        out["damaged_records_skipped"] += damaged
        out["damaged_spans_skipped_by_scan"] += scanned
        out["files"] += 1
        out["with_index" if with_index else "without_index"] += 1
    out["seconds"] = round(time.monotonic() - t0, 1)
    out["index_lies"] = fuzz_index_lies(max(1, n_files // 10), rng, base, work)
    return out


def fuzz_index_lies(n: int, rng: random.Random, base: Path, work: Path) -> dict:
    """The intact recording under ``n`` indexes that lie plausibly (claiming its size):
    every record must still play, none taken for damaged, in file order."""
    import numpy as np

    from viewer_py.format.recording import INDEX_DTYPE, index_path, write_index

    rows = np.frombuffer(index_path(base).read_bytes(), INDEX_DTYPE, offset=20).copy()
    want = [int(f) for f in rows["frame_index"]]
    path = work / "lie.t360"
    shutil.copyfile(base, path)
    out = {"files": n, "every_record_played": 0, "missed": 0, "missed_samples": [], "by_lie": {}}
    for _ in range(n):
        lied, lie = plausible_lie(rng, rows)
        write_index(path, lied, path.stat().st_size)
        outcome, damaged, played, _ = play_file(path)
        ok = outcome == "played" and damaged == 0 and played == want
        out["every_record_played" if ok else "missed"] += 1
        out["by_lie"][lie] = out["by_lie"].get(lie, 0) + 1
        if not ok and len(out["missed_samples"]) < 5:
            out["missed_samples"].append({"lie": lie, "outcome": outcome, "damaged": damaged, "played": len(played)})
    return out


# ---- memory: unauthenticated viewers offering huge messages ------------------------------------
def memory_probe(sockets: int, mib: int, work: Path) -> dict:
    """``tele360 serve`` in a subprocess; ``sockets`` viewer WebSockets each offer one message
    of ``mib`` MiB at once (the issue's probe: 40 x 59 MB). Server RSS before, peak, after."""
    from tests.support.servers import (
        ServerProcess, close_code_of, http_json, proc_mem_kib, raw_handshake, send_message_of, wait_for,
        write_tiny_recording,
    )

    rec = write_tiny_recording(work / "clip.t360", frames=20, gop=10)
    srv = ServerProcess("--no-demo", "--recording", str(rec), "--data-dir", str(work / "mem"))
    try:
        wait_for(lambda: "recording source ready" in "".join(srv.lines), what="recording ready")
        before = proc_mem_kib(srv.proc.pid)
        socks = [raw_handshake(srv.port, "/ws/clip")[0] for _ in range(sockets)]
        threads = [threading.Thread(target=send_message_of, args=(s, mib << 20)) for s in socks]
        t0 = time.monotonic()
        for t in threads:
            t.start()
        for t in threads:
            t.join(120)
        codes = [close_code_of(s) for s in socks]
        peak = proc_mem_kib(srv.proc.pid)["VmHWM"]
        for s in socks:
            s.close()
        time.sleep(1.0)
        after = proc_mem_kib(srv.proc.pid)["VmRSS"]
        healthz = http_json(srv.http + "/healthz")[0]
    finally:
        srv.kill()
    return {"sockets": sockets, "offered_mib_each": mib, "seconds": round(time.monotonic() - t0, 1),
            "server_rss_before_mib": round(before["VmRSS"] / 1024, 1), "server_peak_rss_mib": round(peak / 1024, 1),
            "server_rss_after_close_mib": round(after / 1024, 1), "closed_1009": codes.count(1009),
            "healthz_after": healthz}


# ---- scene files: GLB / glTF, PLY and the converter's formats --------------------------------------
SCENE_KINDS = ("glb", "gltf", "gltf_data", "ply", "spz", "sog", "splat", "compressed.ply", "ksplat")
SCENE_SUFFIX = {"gltf_data": ".gltf", "compressed.ply": ".compressed.ply"}
# the converter's formats are 6% of the inputs: each costs a node start (about 1 s on a loaded machine)
SCENE_WEIGHTS = {"glb": 40, "gltf": 12, "gltf_data": 12, "ply": 30, "spz": 1.2, "sog": 1.2, "splat": 1.2,
                 "compressed.ply": 1.2, "ksplat": 1.2}
SCENE_TIMEOUT_S = 60  # per input; beyond it: a hang
WORKER_MEMORY_BYTES = 3 << 30  # the worker's data segment (RLIMIT_DATA): an allocation past it is MemoryError
CONVERTER_FUZZ_MEMORY = 1 << 30
HOSTILE_URIS = ["../outside.bin", "%2e%2e/outside.bin", "sub/../../outside.bin", "link-out.bin", "/dev/zero",
                "zero.bin", "fifo.bin", "file:///etc/passwd", "http://127.0.0.1:1/x.bin", "//host/share/x.bin",
                "seed.bin?x=1", "seed.bin#frag", "", "C:/x.bin", "missing.bin", "data:application/octet-stream;base64,@@",
                "data:,abc", "seed.bin"]
HOSTILE_INTS = [0, 1, -1, 3, 4, 7, 255, 256, 2 ** 16, 2 ** 31 - 1, 2 ** 31, 2 ** 32, 2 ** 53, 2 ** 64, 10 ** 30]
HOSTILE_VALUES = HOSTILE_INTS + [None, True, False, 0.5, 1e300, float("nan"), "0", "", [], [0], {}, "VEC3", 5126]
GLB_FIELDS = {  # JSON array -> fields worth lying in
    "accessors": ["count", "byteOffset", "bufferView", "componentType", "type", "normalized", "sparse"],
    "bufferViews": ["byteOffset", "byteLength", "byteStride", "buffer"],
    "buffers": ["byteLength", "uri"],
    "nodes": ["mesh", "children", "matrix", "translation", "rotation", "scale"],
    "meshes": ["primitives"],
    "scenes": ["nodes"],
}


def mutate_gltf_json(rng: random.Random, doc: dict) -> dict:
    """1-3 lies in the glTF JSON: a field of an array item set to a hostile value, a buffer
    uri pointing elsewhere, an attribute index changed, nodes instanced many times."""
    doc = json.loads(json.dumps(doc))
    for _ in range(rng.randint(1, 3)):
        try:
            _lie_in_gltf(rng, doc)
        except (TypeError, KeyError, IndexError, AttributeError):  # an earlier lie broke the path to it
            pass
    return doc


def _lie_in_gltf(rng: random.Random, doc: dict) -> None:
    if True:
        r = rng.random()
        if r < 0.15:  # where the bytes come from
            doc["buffers"][0]["uri"] = rng.choice(HOSTILE_URIS)
        elif r < 0.25:  # attribute -> accessor index
            attrs = doc["meshes"][0]["primitives"][0]["attributes"]
            attrs[rng.choice(list(attrs))] = rng.choice(HOSTILE_VALUES)
        elif r < 0.30:  # instancing
            k = rng.choice((2, 50, 5000))
            doc["nodes"] = [{"mesh": 0} for _ in range(k)]
            doc["scenes"][0]["nodes"] = list(range(k))
        elif r < 0.35:
            doc[rng.choice(("scene", "asset", "extensionsUsed"))] = rng.choice(HOSTILE_VALUES)
        elif r < 0.40:  # the mode, the extension object
            prim = doc["meshes"][0]["primitives"][0]
            key = rng.choice(("mode", "extensions", "attributes"))
            prim[key] = rng.choice(HOSTILE_VALUES + [{"KHR_gaussian_splatting": None}])
        else:
            array = rng.choice(list(GLB_FIELDS))
            items = doc.get(array) or [{}]
            item = rng.choice(items)
            key = rng.choice(GLB_FIELDS[array])
            if key in ("count", "byteOffset", "byteLength") and isinstance(item.get(key), int) and rng.random() < 0.5:
                item[key] = item[key] * rng.choice((2, 1000, 2 ** 20)) + rng.choice((0, 1, 4))
            elif rng.random() < 0.1:
                item.pop(key, None)
            else:
                item[key] = rng.choice(HOSTILE_VALUES)


def mutate_ply_header(rng: random.Random, data: bytes) -> bytes:
    end = data.index(b"end_header\n")
    head, body = data[:end].decode().split("\n"), data[end:]
    i = rng.randrange(1, len(head))
    r = rng.random()
    if r < 0.4:
        head = [f"element vertex {rng.choice(HOSTILE_INTS[:-1] + [10 ** 12, 10 ** 19])}"
                if ln.startswith("element vertex") else ln for ln in head]
    elif r < 0.55:
        head.insert(i, rng.choice(["element junk 99999999999", "element junk 3", "property list uchar int f",
                                   "property float x", "property char a", "comment \xff", "format ascii 1.0"]))
    elif r < 0.7:
        head[i] = head[i].replace("float", rng.choice(("double", "uchar", "short", "int", "half")))
    elif r < 0.8:
        del head[i]
    else:
        head[i] = head[i].replace(" ", rng.choice(("  ", "\t", "")), 1)
    return "\n".join(head).encode("latin-1") + body


def mutate_ksplat_header(rng: random.Random, data: bytes) -> bytes:
    b = bytearray(data)
    off = rng.choice((0, 1, 4, 8, 12, 16, 20, 36, 4096, 4100, 4104, 4108, 4112, 4116, 4120, 4128, 4132, 4136))
    struct.pack_into("<I", b, off, rng.choice(HOSTILE_INTS[:11]) % 2 ** 32)
    return bytes(b)


def mutate_spz_header(rng: random.Random, data: bytes) -> bytes:
    """The SPZ header (magic, version, point count, SH degree...), gzipped or not."""
    import gzip

    zipped = data[:2] == b"\x1f\x8b"
    raw = bytearray(gzip.decompress(data) if zipped else data)
    struct.pack_into("<I", raw, rng.choice((4, 8, 12)), rng.choice(HOSTILE_INTS[:11]) % 2 ** 32)
    return gzip.compress(bytes(raw), mtime=0) if zipped else bytes(raw)


def mutated_scene(rng: random.Random, kind: str, seed: bytes) -> tuple[bytes, str]:
    """(a mutation of ``seed``, how: "json" | "header" | "random" | "bytes")."""
    r = rng.random()
    if kind in ("glb", "gltf", "gltf_data") and r < 0.6:
        if kind == "glb":
            from tests.scene_seeds import glb_bytes

            n = struct.unpack_from("<I", seed, 12)[0]
            doc, blob_off = json.loads(seed[20:20 + n]), 20 + n + (-n % 4)
            blob = seed[blob_off + 8:]
            out = glb_bytes(mutate_gltf_json(rng, doc), blob)
        else:
            out = json.dumps(mutate_gltf_json(rng, json.loads(seed))).encode()
        return (out, "json") if rng.random() < 0.7 else (mutate_bytes(rng, out), "json")
    if kind == "ply" and r < 0.4:
        return mutate_ply_header(rng, seed), "header"
    if kind == "ksplat" and r < 0.4:
        return mutate_ksplat_header(rng, seed), "header"
    if kind == "spz" and r < 0.4:
        return mutate_spz_header(rng, seed), "header"
    if kind in ("splat", "spz", "sog", "ksplat", "compressed.ply") and r < 0.5:
        return rng.randbytes(rng.choice((32, 96, 32 * 100, len(seed)))), "random"  # random bytes under that name
    data = seed
    for _ in range(rng.randint(1, 3)):
        data = mutate_bytes(rng, data)
    return data, "bytes"


def scene_worker(folder: Path) -> None:
    """The child process: one JSON line in (a file name in ``folder``), one out (outcome,
    peak memory traced, bytes read, files opened outside ``folder``)."""
    import tracemalloc
    import warnings

    from viewer_py.format.gltf import GltfError
    from viewer_py.format.ply import PlyError
    from viewer_py.interop import SceneError, read_scene
    from viewer_py.node_tools import ConversionError

    resource.setrlimit(resource.RLIMIT_DATA, (WORKER_MEMORY_BYTES, WORKER_MEMORY_BYTES))
    typed = (GltfError, PlyError, SceneError, ConversionError)
    folder = Path(os.path.realpath(folder))
    temp = os.path.join(os.path.realpath(tempfile.gettempdir()), "tele360-import-")
    state = {"active": False, "outside": [], "inside_bytes": 0}

    def audit(event, args):
        if event != "open" or not state["active"] or not isinstance(args[0], (str, bytes, os.PathLike)):
            return
        state["active"] = False  # (the hook's own calls are not audited)
        try:
            real = os.path.realpath(os.fsdecode(args[0]))
            if real.startswith(str(folder) + os.sep):
                try:
                    state["inside_bytes"] += os.stat(real).st_size
                except OSError:
                    pass
            elif not (real == os.devnull or real.startswith(temp) or real.endswith((".py", ".pyc", ".so"))):
                state["outside"].append(real)  # (module files: a late import, not a read of the scene)
        finally:
            state["active"] = True

    sys.addaudithook(audit)
    from viewer_py import node_tools

    splat_transform = node_tools.splat_transform

    def limited(src, dst, *a, **kw):  # the converter under the fuzz's memory and time limits
        return splat_transform(src, dst, *a, **{**kw, "memory_bytes": CONVERTER_FUZZ_MEMORY, "timeout": 30})

    node_tools.splat_transform = limited
    warnings.simplefilter("ignore")
    tracemalloc.start()
    for line in sys.stdin:
        name = json.loads(line)["file"]
        state.update(outside=[], inside_bytes=0)
        tracemalloc.reset_peak()
        base = tracemalloc.get_traced_memory()[0]
        t0 = time.monotonic()
        reply = {}
        state["active"] = True
        try:
            g = read_scene(folder / name)
            reply.update(outcome="imported", gaussians=len(g))
            del g
        except typed as e:
            reply.update(outcome="refused", error=f"{type(e).__name__}: {e}"[:300])
        except MemoryError:
            reply.update(outcome="memory")
        except Exception as e:  # noqa: BLE001 - exactly what the harness looks for
            reply.update(outcome="untyped", error=f"{type(e).__name__}: {e}"[:300])
        finally:
            state["active"] = False
        reply.update(peak=tracemalloc.get_traced_memory()[1] - base, bytes=state["inside_bytes"],
                     outside=state["outside"][:3], seconds=round(time.monotonic() - t0, 3),
                     rss_kib=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss,
                     children_rss_kib=resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss)
        print(json.dumps(reply), flush=True)


class SceneWorker:
    """The parent's handle on a scene_worker child: a file name in, its reply out within
    SCENE_TIMEOUT_S (else the child is killed and a fresh one started)."""

    def __init__(self, folder: Path):
        import subprocess

        self.folder = folder
        self.proc = subprocess.Popen([sys.executable, str(Path(__file__).resolve()), "--scene-worker", str(folder)],
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, bufsize=1)

    def ask(self, name: str, timeout: float = SCENE_TIMEOUT_S) -> dict | None:
        import select

        try:
            self.proc.stdin.write(json.dumps({"file": name}) + "\n")
            self.proc.stdin.flush()
        except BrokenPipeError:
            return {"outcome": "crash", "error": f"worker gone (exit {self.proc.poll()})"}
        ready, _, _ = select.select([self.proc.stdout], [], [], timeout)
        if not ready:
            return None
        line = self.proc.stdout.readline()
        if not line:
            return {"outcome": "crash", "error": f"worker died (exit {self.proc.wait()})"}
        return json.loads(line)

    def close(self) -> None:
        self.proc.kill()
        self.proc.wait()


def _reason_key(error: str, path: str) -> str:
    """A refusal's reason without the file and the numbers: what to count."""
    import re

    text = error.replace(path, "FILE").split(": ", 1)[-1]
    return re.sub(r"\d+", "N", text)[:90]


def fuzz_scenes(n_inputs: int, seed: int, work: Path) -> dict:
    """Mutated scene files of every imported format, each read by ``read_scene`` (what
    ``tele360 import`` runs) in a worker process under a memory limit and a time limit."""
    import collections

    from tests.scene_seeds import write_seeds
    from viewer_py.node_tools import NodeToolMissing, splat_transform_command

    rng = random.Random(seed + 2)
    try:
        splat_transform_command()
        converter = True
    except NodeToolMissing:
        converter = False
    seeds = write_seeds(work / "seeds", converter=converter)
    kinds = [k for k in SCENE_KINDS if k in seeds]
    seed_bytes = {k: seeds[k].read_bytes() for k in kinds}
    folder = work / "scene"
    (folder / "sub").mkdir(parents=True)
    (folder / "seed.bin").write_bytes((work / "seeds" / "seed.bin").read_bytes())
    (work / "outside.bin").write_bytes((work / "seeds" / "seed.bin").read_bytes())  # a valid buffer, outside
    (folder / "link-out.bin").symlink_to(work / "outside.bin")
    (folder / "zero.bin").symlink_to("/dev/zero")
    os.mkfifo(folder / "fifo.bin")
    worker = SceneWorker(folder)
    for k in kinds:  # warm up: imports done, the seeds themselves import
        name = "seed" + SCENE_SUFFIX.get(k, "." + k)
        (folder / name).write_bytes(seed_bytes[k])
        reply = worker.ask(name, timeout=300)
        assert reply and reply["outcome"] == "imported", (k, reply)
        (folder / name).unlink()
    per = {k: collections.Counter() for k in kinds}
    by_how = collections.defaultdict(collections.Counter)  # (imported_empty: no Gaussian left, the import refuses it)
    out = {"inputs": 0, "imported": 0, "refused": 0, "untyped": 0, "memory": 0, "hang": 0, "crash": 0,
           "outside_reads": 0, "untyped_samples": [], "outside_samples": [], "converter": converter}
    reasons = collections.Counter()
    worst = {"ratio": 0.0}
    peak_max = seconds_max = 0
    slowest: dict = {}
    weights = [SCENE_WEIGHTS[k] for k in kinds]
    t0 = time.monotonic()
    for i in range(n_inputs):
        kind = rng.choices(kinds, weights)[0]
        name = f"m{i % 2}" + SCENE_SUFFIX.get(kind, "." + kind)
        data, how = mutated_scene(rng, kind, seed_bytes[kind])
        path = folder / name
        path.write_bytes(data)
        reply = worker.ask(name)
        if reply is None:
            reply = {"outcome": "hang"}
            worker.close()
            worker = SceneWorker(folder)
        outcome = reply["outcome"]
        out[outcome] += 1
        out["inputs"] += 1
        per[kind][outcome] += 1
        per[kind]["seconds"] += reply.get("seconds", 0.0)
        by_how[how + (f" {kind}" if how == "random" else "")][
            outcome if outcome != "imported" or reply.get("gaussians") else "imported_empty"] += 1
        if outcome in ("untyped", "crash", "memory") and len(out["untyped_samples"]) < 10:
            out["untyped_samples"].append({"kind": kind, "error": reply.get("error"), "input": data[:200].hex()})
        if outcome == "refused":
            reasons[f"{kind}: {_reason_key(reply['error'], str(path))}"] += 1
        if reply.get("outside"):
            out["outside_reads"] += 1
            if len(out["outside_samples"]) < 5:
                out["outside_samples"].append({"kind": kind, "files": reply["outside"]})
        if "peak" in reply:
            size = max(len(data), reply["bytes"])
            peak_max = max(peak_max, reply["peak"])
            if reply["seconds"] > seconds_max:
                seconds_max, slowest = reply["seconds"], {"kind": kind, "outcome": outcome, "input_bytes": size,
                                                          "error": reply.get("error", "")[-120:]}
            ratio = reply["peak"] / size if size >= 4096 else 0.0  # (tiny inputs: fixed costs dominate)
            if ratio > worst["ratio"]:
                worst = {"ratio": round(ratio, 1), "kind": kind, "input_bytes": size, "peak_bytes": reply["peak"],
                         "outcome": outcome}
        last = reply
    worker.close()
    out.update(
        seconds=round(time.monotonic() - t0, 1),
        by_kind={k: {**v, "seconds": round(v["seconds"], 1)} for k, v in per.items()},
        by_mutation={k: dict(v) for k, v in by_how.items()},
        peak_traced_max_mib=round(peak_max / 2 ** 20, 2), worst_peak_per_input_byte=worst,
        slowest_input_s=seconds_max, slowest_input=slowest, worker_peak_rss_mib=round(last.get("rss_kib", 0) / 1024, 1),
        converter_peak_rss_mib=round(last.get("children_rss_kib", 0) / 1024, 1),
        top_refusals=reasons.most_common(25))
    return out


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--records", type=int, default=100_000, help="mutated ingest records (default: %(default)s)")
    ap.add_argument("--files", type=int, default=20_000, help="mutated recording files (default: %(default)s)")
    ap.add_argument("--seed", type=int, default=1360)
    ap.add_argument("--memory", type=int, nargs=2, default=None, metavar=("SOCKETS", "MIB"),
                    help="also the memory probe: SOCKETS viewers each offering a MIB MiB message (the issue: 40 59)")
    ap.add_argument("--scenes", type=int, default=10_000,
                    help="mutated scene files: GLB/glTF, PLY and the converter's formats (default: %(default)s)")
    ap.add_argument("--scene-worker", type=Path, default=None, help=argparse.SUPPRESS)
    ap.add_argument("--json", type=Path, default=None, help="write the results here")
    args = ap.parse_args(argv)
    if args.scene_worker:
        scene_worker(args.scene_worker)
        return {}
    work = Path(tempfile.mkdtemp(prefix="tele360-fuzz-"))
    try:
        res = {"seed": args.seed}
        if args.records:
            res["ingest"] = fuzz_ingest(args.records, args.seed, work / "data")
        if args.files:
            res["recordings"] = fuzz_recordings(args.files, args.seed, work)
        if args.scenes:
            res["scenes"] = fuzz_scenes(args.scenes, args.seed, work)
        if args.memory:
            res["memory"] = memory_probe(args.memory[0], args.memory[1], work)
        res["peak_rss_mib"] = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    try:
        sys.path.insert(0, str(ROOT / "benchmarks"))
        from machine import describe

        res["machine"] = describe()
    except Exception:  # noqa: BLE001 - the description is a nicety
        pass
    text = json.dumps(res, indent=2, default=str)
    print(text)
    if args.json:
        args.json.write_text(text)
    return res


if __name__ == "__main__":
    main()
