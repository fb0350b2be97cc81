"""Static file hosts for a published folder (docs/PUBLISH.md): a real nginx (Debian's
package; Range and caching headers on, its access log counting the bytes of every answer)
and ``python -m http.server`` (no Range support: it answers 200 with the whole file), each a
subprocess on a free port of 127.0.0.1 (or of ``bind``: e.g. a ShapedLink's ``server_addr``,
which a client behind the link can reach and loopback it cannot), stopped by ``close()``."""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tempfile
import time
import urllib.error
import urllib.request
from pathlib import Path

from .servers import free_port
from .waiting import wait_for

NGINX_CONF = """
daemon off;
{user}
worker_processes 1;
pid {tmp}/nginx.pid;
error_log {tmp}/error.log warn;
events {{ worker_connections 64; }}
http {{
  types {{ text/html html; application/json json; text/javascript js; text/css css; image/png png;
          image/svg+xml svg; text/plain wgsl; application/octet-stream t360 idx; }}
  default_type application/octet-stream;
  log_format bytes '$msec $request_uri $status $http_range $body_bytes_sent $bytes_sent';
  access_log {tmp}/access.log bytes;
  client_body_temp_path {tmp}/body; proxy_temp_path {tmp}/proxy; fastcgi_temp_path {tmp}/fastcgi;
  uwsgi_temp_path {tmp}/uwsgi; scgi_temp_path {tmp}/scgi;
  sendfile on;
  server {{
    listen {bind}:{port};
    root {root};
    etag on;
    add_header Cache-Control "public, max-age=3600";
    {cors}
  }}
}}
"""
CORS = ('add_header Access-Control-Allow-Origin "*"; '
        'add_header Access-Control-Expose-Headers "Content-Range, Content-Length";')


def nginx_path() -> str | None:
    return shutil.which("nginx") or next((p for p in ("/usr/sbin/nginx",) if Path(p).exists()), None)


class _Host:
    proc: subprocess.Popen
    port: int
    bind: str = "127.0.0.1"

    @property
    def url(self) -> str:
        return f"http://{self.bind}:{self.port}"

    def _wait_up(self, what: str) -> None:
        def up():
            if self.proc.poll() is not None:
                raise AssertionError(f"{what} exited with {self.proc.returncode}: {self._log()}")
            try:
                urllib.request.urlopen(self.url + "/", timeout=2).read()
                return True
            except urllib.error.HTTPError:
                return True  # it answers (a folder listing may be off)
            except OSError:
                return False
        wait_for(up, timeout=20, what=f"{what} answering on {self.url}", interval=0.05)

    def _log(self) -> str:
        return ""

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)


class Nginx(_Host):
    """nginx serving ``root`` on ``bind`` (``cors``: answer every origin)."""

    def __init__(self, root: Path, cors: bool = False, bind: str = "127.0.0.1"):
        exe = nginx_path()
        if exe is None:
            raise AssertionError("nginx is not installed: scripts/install.sh --tests installs it (apt-get install nginx)")
        self.tmp = Path(tempfile.mkdtemp(prefix="t360-nginx-"))
        self.bind, self.port = bind, free_port()
        conf = self.tmp / "nginx.conf"
        # started as root, nginx's workers drop to nobody, who cannot read pytest's private tmp dirs
        user = "user root;" if os.geteuid() == 0 else ""
        conf.write_text(NGINX_CONF.format(user=user, tmp=self.tmp, bind=bind, port=self.port, root=Path(root).resolve(), cors=CORS if cors else ""))
        self.proc = subprocess.Popen([exe, "-c", str(conf), "-p", str(self.tmp), "-e", str(self.tmp / "error.log")],
                                     stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        self._wait_up("nginx")

    def _log(self) -> str:
        p = self.tmp / "error.log"
        return p.read_text()[-2000:] if p.exists() else ""

    def access(self) -> list[dict]:
        """Every answer so far: {at (s, epoch), uri, status, range, bytes (the body), sent (with
        the status line and headers)}."""
        rows = []
        p = self.tmp / "access.log"
        for line in (p.read_text().splitlines() if p.exists() else []):
            at, uri, status, rng, body, sent = line.split(" ")
            rows.append({"at": float(at), "uri": uri, "status": int(status), "range": None if rng == "-" else rng,
                         "bytes": int(body), "sent": int(sent)})
        return rows

    def wait_logged(self, n: int, timeout: float = 10.0) -> list[dict]:
        """The access log once it holds at least ``n`` lines (nginx writes a line per answer,
        after the answer)."""
        wait_for(lambda: len(self.access()) >= n, timeout=timeout, what=f"{n} lines in nginx's access log", interval=0.05)
        return self.access()

    def close(self) -> None:
        super().close()
        shutil.rmtree(self.tmp, ignore_errors=True)


class PythonHttpServer(_Host):
    """``python -m http.server`` serving ``root`` (it ignores Range headers)."""

    def __init__(self, root: Path, bind: str = "127.0.0.1"):
        self.bind, self.port = bind, free_port()
        self.proc = subprocess.Popen([sys.executable, "-m", "http.server", str(self.port), "--bind", bind,
                                      "--directory", str(root)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        self._wait_up("python -m http.server")


def wait_quiet(host: Nginx, quiet_s: float = 0.5, timeout: float = 30.0) -> list[dict]:
    """nginx's access log once no line was added for ``quiet_s``."""
    seen, since, deadline = -1, time.monotonic(), time.monotonic() + timeout
    while True:
        n = len(host.access())
        if n != seen:
            seen, since = n, time.monotonic()
        elif time.monotonic() - since >= quiet_s:
            return host.access()
        if time.monotonic() > deadline:
            raise AssertionError(f"nginx kept answering requests for {timeout:g} s")
        time.sleep(0.05)
