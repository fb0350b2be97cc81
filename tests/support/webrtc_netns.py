"""WebRTC between the server and headless Chromium without leaving the machine.

Chromium offers no loopback ICE candidates (design notes section 8), so the browser runs in
a private network namespace joined to this one by a veth pair made here, and the server is
bound to the host end of the pair with its ICE restricted to that address. All traffic
stays on the pair. The ``netns_webrtc`` fixture (tests/conftest.py) wraps
:func:`chromium_in_netns`.

Chromium fails every request in flight with ERR_NETWORK_CHANGED when an address of its
namespace changes. A veth end that has just come up gains an IPv6 link-local address a
moment later (after duplicate address detection), so a Chromium started at once lost its
first page load (the first WebRTC test then waited in vain for frames). IPv6 is therefore
off on the pair, and Chromium starts only once both ends are up and a TCP connection from
the namespace reaches the server.
"""
from __future__ import annotations

import contextlib
import os
import shutil
import subprocess
import sys
import threading

import pytest

from .browser import CHROMIUM_FLAGS, Browser, require_chromium
from .servers import free_port
from .waiting import wait_for


def _sh(cmd):
    return subprocess.run(cmd, shell=True, capture_output=True, text=True)


@contextlib.contextmanager
def chromium_in_netns(browser: Browser, tmp_path_factory, recordings, **config):
    """Yield (a Browser whose Chromium runs in the namespace, the server's origin) for a
    server playing ``recordings`` (``config``: more ServerConfig fields, e.g. ``demo=True``).
    Skips where namespaces cannot be made (not root, no `ip`)."""
    import uvicorn

    from server.app import create_app
    from server.config import ServerConfig

    chromium = require_chromium()
    if os.geteuid() != 0 or shutil.which("ip") is None:
        pytest.skip("the WebRTC browser test needs root and iproute2 (a private network namespace)")
    tag = f"{os.getpid() % 10000}"
    ns, host_if, ns_if = f"t360rtc{tag}", f"t360h{tag}", f"t360n{tag}"
    octet = 16 + os.getpid() % 200
    host_ip, ns_ip = f"10.213.{octet}.1", f"10.213.{octet}.2"

    in_ns = f"ip netns exec {ns}"
    # IPv6 off before the links come up: no link-local address appears later (where the kernel
    # has no IPv6 these fail, and there is nothing to turn off)
    no_ipv6 = [f"{in_ns} sysctl -qw net.ipv6.conf.all.disable_ipv6=1",
               f"{in_ns} sysctl -qw net.ipv6.conf.default.disable_ipv6=1",
               f"sysctl -qw net.ipv6.conf.{host_if}.disable_ipv6=1",
               f"{in_ns} sysctl -qw net.ipv6.conf.{ns_if}.disable_ipv6=1"]
    steps = [f"ip netns add {ns}", f"ip link add {host_if} type veth peer name {ns_if}", f"ip link set {ns_if} netns {ns}",
             *no_ipv6, f"ip addr add {host_ip}/24 dev {host_if}", f"ip link set {host_if} up",
             f"{in_ns} ip addr add {ns_ip}/24 dev {ns_if}", f"{in_ns} ip link set {ns_if} up",
             f"{in_ns} ip link set lo up", f"{in_ns} ip route add default via {host_ip}"]
    server = thread = browser_ = None
    try:
        for cmd in steps:
            r = _sh(cmd)
            if r.returncode != 0 and cmd not in no_ipv6:
                pytest.skip(f"cannot make a network namespace here ({cmd}: {r.stderr.strip()})")
        wait_for(lambda: all(" state UP " in _sh(c).stdout for c in (f"ip -o link show dev {host_if}",
                                                                     f"{in_ns} ip -o link show dev {ns_if}")),
                 timeout=30, what="both ends of the veth pair up", interval=0.05)
        cfg = ServerConfig(**{"demo": False, "recordings": list(recordings), "data_dir": tmp_path_factory.mktemp("rtc"),
                              "progress": False, "host": host_ip, **config})
        cfg.webrtc_hosts = host_ip  # read by server/webrtc.py: ICE only on the veth address
        port = free_port()
        server = uvicorn.Server(uvicorn.Config(create_app(cfg), host=host_ip, port=port, log_level="warning",
                                               ws_per_message_deflate=False, timeout_graceful_shutdown=2))
        thread = threading.Thread(target=server.run, daemon=True)
        thread.start()
        wait_for(lambda: server.started or not thread.is_alive(), timeout=60, what="the server to start")
        assert server.started, "server did not start (its thread ended)"
        reach = (f"{in_ns} {sys.executable} -c "
                 f"'import socket; socket.create_connection((\"{host_ip}\", {port}), 2).close()'")
        wait_for(lambda: _sh(reach).returncode == 0, timeout=30, what="the server reachable from the namespace",
                 interval=0.1)
        wrapper = tmp_path_factory.mktemp("bin") / "chromium-in-netns"
        wrapper.write_text(f'#!/bin/sh\nexec ip netns exec {ns} {chromium} "$@"\n')
        wrapper.chmod(0o755)
        origin = f"http://{host_ip}:{port}"
        # not loopback, so not a secure context by itself: WebGPU and WebCodecs need one
        # a second Chromium from the same Playwright (one sync Playwright per process)
        browser_ = Browser.__new__(Browser)
        browser_._pw = browser._pw
        browser_.contexts = []
        browser_.browser = browser._pw.chromium.launch(
            executable_path=str(wrapper), headless=True,
            args=CHROMIUM_FLAGS + ["--disable-features=WebRtcHideLocalIpsWithMdns",
                                   f"--unsafely-treat-insecure-origin-as-secure={origin}"])
        yield browser_, origin
    finally:
        if browser_ is not None:
            for c in browser_.contexts:
                try:
                    c.close()
                except Exception:  # noqa: BLE001
                    pass
            browser_.browser.close()
        if server is not None:
            server.should_exit = True
            thread.join(10)
        _sh(f"ip netns del {ns}")
        _sh(f"ip link del {host_if}")
