"""Bad input at the command line, as a user would type it (subprocesses): every error is ONE
line on stderr, with the exit code of the table in viewer_py/cli.py (docs/VIEWER.md), and a
traceback only with --debug."""
import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from tests.support.servers import free_port
from viewer_py.cli import EXIT_FILE, EXIT_NETWORK, EXIT_USAGE, EXIT_ERROR

ROOT = Path(__file__).resolve().parents[1]


def tele360(*args, cwd, env=None, timeout=120):
    e = {**os.environ, "PYTHONPATH": str(ROOT), **(env or {})}
    return subprocess.run([sys.executable, "-m", "tele360", *args], cwd=cwd, capture_output=True, text=True,
                          timeout=timeout, env=e)


def fails(r, code: int, *words: str) -> str:
    """The run failed with ``code`` and exactly one stderr line (ignoring log lines) naming ``words``."""
    lines = [ln for ln in r.stderr.splitlines() if ln.strip() and " INFO " not in ln and " DEBUG " not in ln]
    assert r.returncode == code, (r.returncode, r.stdout, r.stderr)
    assert "Traceback" not in r.stderr, r.stderr
    assert len(lines) == 1 and ": error: " in lines[0], r.stderr
    for w in words:
        assert w in lines[0], (w, lines[0])
    return lines[0]


@pytest.fixture(scope="module")
def work(tmp_path_factory):
    d = tmp_path_factory.mktemp("cli_errors")
    assert tele360("synth", "-o", "maps", "--frames", "2", cwd=d).returncode == 0
    assert tele360("encode", "maps", "-o", "rec.t360", "--no-progress", cwd=d).returncode == 0
    return d


def test_snapshot_nothing_listening(work):
    port = free_port()
    r = tele360("snapshot", f"ws://127.0.0.1:{port}/ws/demo", "-o", "x.png", "--timeout", "2", cwd=work)
    fails(r, EXIT_NETWORK, "no frame within 2 s", "tele360 serve")
    assert not (work / "x.png").exists()


def test_snapshot_no_such_stream(work, tmp_path):
    from tests.support.servers import ServerThread
    from server.config import ServerConfig

    srv = ServerThread(ServerConfig(demo=False, progress=False, data_dir=tmp_path)).start()
    try:
        r = tele360("snapshot", f"ws://127.0.0.1:{srv.port}/ws/nosuch", "-o", "x.png", cwd=work)
        fails(r, EXIT_NETWORK, "no stream named nosuch")
        # --debug: the traceback is there for whoever needs it
        r = tele360("--debug", "snapshot", f"ws://127.0.0.1:{srv.port}/ws/nosuch", "-o", "x.png", cwd=work)
        assert r.returncode != 0 and "Traceback" in r.stderr
    finally:
        srv.stop()


def test_decode_refuses_to_overwrite(work):
    fails(tele360("decode", "rec.t360", "-o", "rec.t360", "--no-progress", cwd=work), EXIT_FILE, "is a file")
    before = sorted(p.name for p in (work / "maps").iterdir())
    mtimes = [p.stat().st_mtime_ns for p in sorted((work / "maps").iterdir())]
    fails(tele360("decode", "rec.t360", "-o", "maps", "--no-progress", cwd=work), EXIT_FILE, "not empty", "--force")
    assert [p.stat().st_mtime_ns for p in sorted((work / "maps").iterdir())] == mtimes
    r = tele360("decode", "rec.t360", "-o", "maps", "--no-progress", "--force", cwd=work)
    assert r.returncode == 0 and sorted(p.name for p in (work / "maps").iterdir()) == before


def test_encode_refuses_to_overwrite_unless_forced(work):
    size = (work / "rec.t360").stat().st_size
    fails(tele360("encode", "maps", "-o", "rec.t360", "--no-progress", cwd=work), EXIT_FILE, "exists", "--force")
    assert (work / "rec.t360").stat().st_size == size
    r = tele360("encode", "maps", "-o", "again.t360", "--no-progress", cwd=work)
    assert r.returncode == 0
    r = tele360("encode", "maps", "-o", "again.t360", "--no-progress", "--force", cwd=work)
    assert r.returncode == 0
    r = tele360("inspect", "again.t360", "--json", cwd=work)
    assert '"frames": 2' in r.stdout  # replaced, not appended to


def test_output_in_missing_folder_names_the_file(work):
    for args in (("snapshot", "rec.t360"), ("export-ply", "rec.t360"), ("render", "rec.t360", "--no-progress")):
        out = "/nonexistent/dir/x.png"
        line = fails(tele360(*args, "-o", out, cwd=work), EXIT_FILE, out, "does not exist")
        assert ".tmp" not in line


def test_synth_bad_profile_leaves_nothing(work):
    fails(tele360("synth", "-o", "huge_maps", "--profile", "huge", cwd=work), EXIT_USAGE, "huge", "tiny")
    assert not (work / "huge_maps").exists()


def test_serve_port_in_use_fails_fast(tmp_path):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        r = tele360("serve", "--port", str(port), "--demo-profile", "tiny", "--demo-frames", "3", cwd=tmp_path,
                    env={"XDG_CACHE_HOME": str(tmp_path / "xdg")}, timeout=60)
    fails(r, EXIT_NETWORK, f"127.0.0.1:{port}", "--port")
    assert "demo encode" not in r.stderr + r.stdout  # nothing started before the bind failed
    assert not (tmp_path / "cache").exists() and not (tmp_path / "xdg").exists()


def test_serve_keeps_its_cache_in_the_user_cache_dir(tmp_path):
    from server.config import ServerConfig, default_data_dir

    assert default_data_dir({"XDG_CACHE_HOME": "/x/y"}) == Path("/x/y/tele360")
    assert default_data_dir({"XDG_CACHE_HOME": "relative"}) == Path.home() / ".cache" / "tele360"
    assert ServerConfig.from_env({"XDG_CACHE_HOME": str(tmp_path)}).data_dir == tmp_path / "tele360"
    assert ServerConfig.from_env({"XDG_CACHE_HOME": "/x", "TELE360_DATA_DIR": str(tmp_path)}).data_dir == tmp_path
    assert ServerConfig.from_env({}, data_dir=tmp_path / "d").data_dir == tmp_path / "d"


@pytest.mark.parametrize("args,code,words", [
    (("inspect", "maps"), EXIT_FILE, ("is a folder",)),
    (("inspect", "none.t360"), EXIT_FILE, ("no such recording file",)),
    (("decode", "none.t360", "-o", "d"), EXIT_FILE, ("no such recording file",)),
    (("encode", "nofolder", "-o", "b.t360"), EXIT_FILE, ("not a folder",)),
    (("encode", "synth:tiny:x", "-o", "b.t360"), EXIT_USAGE, ("FRAMES",)),
    (("snapshot", "none.t360", "-o", "x.png"), EXIT_FILE, ("none.t360",)),
    (("snapshot", "rec.t360", "-o", "x.png", "--size", "0x4"), EXIT_USAGE, ("size",)),
    (("snapshot", "rec.t360", "-o", "x.png", "--camera", "bogus"), EXIT_USAGE, ("view:I",)),
    (("snapshot", "rec.t360", "-o", "x.png", "--frame", "99"), EXIT_ERROR, ("no frame 99",)),
    (("snapshot", "http://127.0.0.1:1/x", "-o", "x.png"), EXIT_ERROR, ("unsupported URL scheme",)),
    (("export-mp4", "none.t360", "-o", "e"), EXIT_FILE, ("no such recording file",)),
    (("import-mp4", "nofolder", "-o", "rec.t360"), EXIT_FILE, ("exists",)),
    (("push", "none.t360", "ws://127.0.0.1:1/ingest/x"), EXIT_FILE, ("no such recording file",)),
    (("push", "rec.t360", "ws://127.0.0.1:1/ingest/x"), EXIT_NETWORK, ("tele360 serve",)),
    (("serve", "--host", "0.0.0.0", "--insecure-local-ingest"), EXIT_USAGE, ("loopback",)),
    (("serve", "--demo-profile", "huge"), EXIT_USAGE, ("huge", "tiny")),
    (("serve", "--demo-codec", "av1"), EXIT_USAGE, ("demo codec",)),
    (("serve", "--recording", "none.t360"), EXIT_FILE, ("none.t360",)),
    (("encode", "maps", "-o", "/nonexistent/a.t360"), EXIT_FILE, ("/nonexistent", "does not exist")),
    (("encode", "maps", "-o", "b.t360", "--codec", "hevc,xx"), EXIT_USAGE, ("xx", "--help")),
    (("snapshot",), EXIT_USAGE, ("required", "--help")),
    (("nosuchcommand",), EXIT_USAGE, ("invalid choice",)),
])
def test_bad_input_one_line(work, args, code, words):
    fails(tele360(*args, cwd=work, timeout=60), code, *words)
    assert not (work / "x.png").exists()


def test_snapshot_of_small_tiles_defaults_to_a_viewable_size(work):
    r = tele360("snapshot", "rec.t360", "-o", "big.png", cwd=work)  # tiny profile: 64x64 tiles
    assert r.returncode == 0 and "512x512" in r.stdout, r.stdout + r.stderr
    r = tele360("snapshot", "rec.t360", "-o", "small.png", "--size", "64", cwd=work)
    assert r.returncode == 0 and "64x64" in r.stdout
    assert "at least 512" in " ".join(tele360("snapshot", "--help", cwd=work).stdout.split())
