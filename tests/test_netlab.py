"""The shaped-link lab (tests/support/netlab.py) shapes what it says: rate, loss, delay, a
live rate step, a real server reachable through it, and nothing left behind afterwards.
Needs root and network namespaces; skips with the reason elsewhere. docs/NETWORK.md."""
from __future__ import annotations

import json
import math
import os
import signal
import socket
import subprocess
import sys
import textwrap
from contextlib import contextmanager
from pathlib import Path

import pytest

from tests.support.servers import ServerProcess
from tests.support.waiting import wait_for
from tests.support import linkprobe
from tests.support.netlab import (PROFILES, LinkProfile, NetlabUnavailable, ShapedLink, check_available,
                                  lab_objects, profile_of, remove_stale, tbf_params)

ROOT = Path(__file__).resolve().parents[1]
GOLDEN = ROOT / "tests" / "golden"
pytestmark = pytest.mark.serial  # network namespaces; rates
TCP_PAYLOAD_PER_PACKET = 1448 / 1500  # rates count IP packets; TCP's payload (timestamps on) is 1448 of 1500


@pytest.fixture
def lab():
    """lab(profile, **kw): a context manager giving an open ShapedLink, or a skip saying why
    this machine cannot make one."""
    try:
        check_available()
    except NetlabUnavailable as e:
        pytest.skip(str(e))

    @contextmanager
    def shaped(profile="loopback", **kw):
        link = ShapedLink(profile, **kw)
        try:
            link.__enter__()
        except NetlabUnavailable as e:
            pytest.skip(str(e))
        try:
            yield link
        finally:
            link.close()

    yield shaped
    # every link of the test was closed by its with block: nothing of this process is left
    pid = os.getpid()
    mine = [n for names in lab_objects().values() for n in names if n.startswith((f"t3nl{pid}x", f"t3nl-{pid}-"))]
    assert not mine, f"left behind: {mine}"


def exited(pid: int) -> bool:
    """Gone, or a zombie nobody reaped yet (an orphan whose new parent has not waited)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] == "Z"
    except (FileNotFoundError, ProcessLookupError):
        return True


def binomial_ok(k: int, n: int, p: float, sigmas: float = 4.5) -> bool:
    return abs(k - n * p) <= sigmas * math.sqrt(n * p * (1 - p))


# ---- parameters (no root needed) ------------------------------------------------------------
def test_profiles_are_the_issues_links():
    assert (PROFILES["wifi"].down_mbit, PROFILES["wifi"].rtt_ms, PROFILES["wifi"].down_loss) == (40, 30, 0.005)
    assert (PROFILES["lte"].down_mbit, PROFILES["lte"].rtt_ms, PROFILES["lte"].down_loss) == (12, 60, 0.01)
    step = PROFILES["step"]
    assert step.rtt_ms == 20 and [m for _, m in step.schedule] == [100, 8, 100]
    assert step.schedule[2][0] - step.schedule[1][0] == 10
    assert PROFILES["loopback"].down_mbit is None and PROFILES["loopback"].rtt_ms == 0


def test_bad_parameters_are_named():
    with pytest.raises(ValueError, match="unknown link profile 'dsl'"):
        profile_of("dsl")
    with pytest.raises(ValueError, match="down_loss is a fraction"):
        LinkProfile(down_loss=1.5)
    with pytest.raises(ValueError, match="rtt_ms must be"):
        profile_of("lte", rtt_ms=-1)
    with pytest.raises(ValueError, match="unknown LinkProfile fields"):
        profile_of("lte", rate=3)
    with pytest.raises(ValueError, match="non-decreasing"):
        LinkProfile(schedule=((5, 10), (1, 20)))
    with pytest.raises(ValueError, match="delay_priority"):
        ShapedLink("lte", delay_priority=0)


def test_tbf_burst_and_queue_follow_the_rate():
    slow, fast = tbf_params(8, 20), tbf_params(100, 20)
    assert slow["burst"] == 2 * 1500 and fast["burst"] == 25_000  # two packets / 2 ms of tokens
    assert slow["limit"] == 20_000 + slow["burst"] and fast["limit"] == 250_000 + fast["burst"]
    assert slow["rate"] == "8000000bit"


# ---- the link ----------------------------------------------------------------------------------
def test_rate_tcp_download_at_12_mbit(lab):
    """lte's 12 Mbit/s (its loss off, so that the rate alone is measured)."""
    with lab("lte", down_loss=0, up_loss=0) as link:
        r = linkprobe.tcp_transfer(link, 4 << 20, timeout_s=20)
        steady = linkprobe.goodput_mbit(r["timeline"], 0.6, r["seconds"])  # after slow start
        expected = 12 * TCP_PAYLOAD_PER_PACKET
        assert abs(steady - expected) <= 0.1 * expected, (steady, r["mbit"])
        shaper = link.stats()["down"]["shaper"]
        assert shaper["kind"] == "tbf" and shaper["bytes"] >= 4 << 20


def test_rate_without_a_delay_line_counts_the_same_bytes(lab):
    """No RTT: tbf sits on the router's veth (Ethernet frames), its size table makes the
    rate count IP bytes as on the delay line's TUN device."""
    with lab(LinkProfile(down_mbit=12, queue_ms=20)) as link:
        r = linkprobe.tcp_transfer(link, 3 << 20, timeout_s=20)
        steady = linkprobe.goodput_mbit(r["timeline"], 0.3, r["seconds"])
        assert abs(steady - 12 * TCP_PAYLOAD_PER_PACKET) <= 0.1 * 12, steady
        assert link.stats()["down"]["delay"] is None


def test_uplink_is_shaped_separately(lab):
    with lab(LinkProfile(down_mbit=40, up_mbit=4, rtt_ms=10, queue_ms=20)) as link:
        up = linkprobe.tcp_transfer(link, 1 << 20, direction="up", timeout_s=20)
        assert abs(up["mbit"] - 4 * TCP_PAYLOAD_PER_PACKET) <= 0.25 * 4, up["mbit"]
        down = linkprobe.tcp_transfer(link, 4 << 20, timeout_s=20)
        assert down["mbit"] > 3 * up["mbit"], (down["mbit"], up["mbit"])


def test_loss_matches_in_both_directions(lab):
    with lab(LinkProfile(rtt_ms=10, down_loss=0.01, up_loss=0.03)) as link:
        # 5,000 packets a second: a receiver starved by a busy CI machine must not lose any in
        # its own socket buffer (the test checks that every loss is the emulated one)
        n = 10_000
        down = linkprobe.udp_flow(link, 8, n, size=200)
        up = linkprobe.udp_flow(link, 8, n, size=200, direction="up")
        assert binomial_ok(down["lost"], n, 0.01), down
        assert binomial_ok(up["lost"], n, 0.03), up
        st = link.stats()
        # all loss is the emulated loss: what nft dropped is what the receiver missed
        assert st["down"]["loss_counters"]["dropped"] == down["lost"], (st["down"], "other loss: receiver buffer?")
        assert st["up"]["loss_counters"]["dropped"] == up["lost"], (st["up"], "other loss: receiver buffer?")
        assert st["down"]["loss_counters"]["seen"] >= n and st["down"]["delay"]["dropped"] == 0
        assert down["reordered"] == up["reordered"] == 0


@pytest.mark.parametrize("profile", ["wifi", "lte"])
def test_delay_is_the_profiles_rtt(lab, profile):
    rtt = PROFILES[profile].rtt_ms
    with lab(profile, down_loss=0, up_loss=0) as link:
        r = linkprobe.udp_rtts(link, count=40, interval_s=0.002)
        assert r["lost"] == 0
        # on the wire: never less than the configured RTT, the median within 2 ms of it
        assert rtt - 0.1 <= r["network_min_ms"] and r["network_p50_ms"] <= rtt + 2, r
        srv = socket.socket()
        srv.bind((link.server_addr, 0))
        srv.listen(1)
        try:
            connect = linkprobe.tcp_connect_ms(link, srv.getsockname()[1])
        finally:
            srv.close()
        assert rtt - 0.1 <= connect <= rtt + 30, connect  # (this process's wake-ups included)


def test_rtt_changes_live(lab):
    with lab(LinkProfile(rtt_ms=20)) as link:
        assert 20 <= linkprobe.udp_rtts(link, 10, 0)["network_p50_ms"] <= 22
        link.set_rtt(80)
        r = linkprobe.udp_rtts(link, 10, 0)
        assert 80 - 0.1 <= r["network_min_ms"] and r["network_p50_ms"] <= 82, r
        assert link.stats()["down"]["delay"]["delay_ms"] == 40


def test_rate_step_down_and_back(lab):
    """The step profile's shape, compressed: 40 -> 5 Mbit/s for 2 s -> 40."""
    with lab("step", down_mbit=40, up_mbit=40, schedule=((0, 40), (1.5, 5), (3.5, 40))) as link:
        with link.schedule() as sched:
            r = linkprobe.tcp_transfer(link, 14 << 20, timeout_s=30)
            sched.wait(10)
        t_low, t_high = (at - r["first_byte_at"] for at, _ in sched.applied[1:])
        assert [m for _, m in sched.applied] == [40, 5, 40] and 1.9 <= t_high - t_low <= 2.2
        low = linkprobe.goodput_mbit(r["timeline"], t_low + 0.5, t_high)
        high_before = linkprobe.goodput_mbit(r["timeline"], 0.4, t_low)
        high_after = linkprobe.goodput_mbit(r["timeline"], t_high + 0.5, r["seconds"])
        assert abs(low - 5 * TCP_PAYLOAD_PER_PACKET) <= 0.25 * 5, (low, high_before, high_after)
        assert high_before > 0.7 * 40 and high_after > 0.7 * 40, (low, high_before, high_after)
        assert link.down_mbit == 40


def test_a_real_server_is_reachable_from_the_client_namespace(lab, tmp_path):
    """`tele360 serve` on server_addr; a viewer process inside the client namespace gets
    the stream's records through the lte link (with its loss)."""
    with lab("lte") as link:
        srv = ServerProcess("--no-demo", "--recording", str(GOLDEN / "tiny_vp9.t360"), "--data-dir", str(tmp_path),
                            "--no-progress", host=link.server_addr)
        try:
            client = textwrap.dedent(f"""
                import json, time, urllib.request
                from websockets.sync.client import connect
                opener = urllib.request.build_opener(urllib.request.ProxyHandler({{}}))
                t0 = time.monotonic()
                health = opener.open("{srv.http}/healthz", timeout=10).status
                with connect("{srv.ws}/ws/tiny_vp9", open_timeout=10, proxy=None) as ws:
                    sizes = [len(ws.recv(timeout=10)) for _ in range(5)]
                print(json.dumps({{"health": health, "sizes": sizes, "seconds": time.monotonic() - t0}}))
                """)
            p = link.run_in_client([sys.executable, "-c", client], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                   text=True, env={**os.environ, "PYTHONPATH": str(ROOT)})
            out, err = p.communicate(timeout=60)
            assert p.returncode == 0, err
            got = json.loads(out)
            assert got["health"] == 200 and len(got["sizes"]) == 5
            assert got["seconds"] >= 4 * 0.060  # HTTP: connect, request; WebSocket: connect, upgrade
        finally:
            srv.kill(signal.SIGTERM)


def test_without_its_delay_line_the_link_drops_rather_than_skips_the_delay(lab):
    with lab(LinkProfile(rtt_ms=40)) as link:
        assert linkprobe.udp_rtts(link, 3, 0)["lost"] == 0
        link._delayline.kill()
        link._delayline.wait(5)
        r = linkprobe.udp_rtts(link, 3, 0, timeout_s=0.3)
        assert r["lost"] == 3, r


def test_client_wrapper_runs_a_program_in_the_client_namespace(lab, tmp_path):
    with lab("loopback") as link:
        wrapper = link.write_client_wrapper(tmp_path / "python-in-client", sys.executable)
        out = subprocess.run([str(wrapper), "-c", "print(open('/proc/net/dev').read())"], capture_output=True,
                             text=True, timeout=30)
        assert link.CLIENT_DEV in out.stdout and link.host_if not in out.stdout, out


# ---- nothing left behind ---------------------------------------------------------------------
def test_cleanup_after_exit_and_after_an_exception(lab):
    link = ShapedLink("wifi")  # ShapedLink's own with block, not the fixture's
    with link:
        names = {link.router_ns, link.client_ns, link.host_if}
        objs = lab_objects()
        assert names <= set(objs["namespaces"]) | set(objs["links"])
        delayline = link._delayline
    assert delayline.poll() is not None
    objs = lab_objects()
    assert not names & (set(objs["namespaces"]) | set(objs["links"])), objs

    link = ShapedLink("lte")
    with pytest.raises(RuntimeError, match="inside the link"):
        with link:
            names = {link.router_ns, link.client_ns, link.host_if}
            p = link.run_in_client(["sleep", "30"])
            raise RuntimeError("inside the link")
    assert p.poll() is not None and link._delayline.poll() is not None
    objs = lab_objects()
    assert not names & (set(objs["namespaces"]) | set(objs["links"])), objs
    routes = subprocess.run(["ip", "-4", "route", "show"], capture_output=True, text=True).stdout
    assert link.client_net not in routes and link.server_addr not in routes, routes


def test_stale_names_of_a_killed_process_are_removed(lab):
    """SIGKILL skips every finally: the next link (remove_stale) clears what was left."""
    script = ("import sys, time; sys.path.insert(0, %r)\n"
              "from tests.support.netlab import ShapedLink\n"
              "link = ShapedLink('lte').__enter__()\n"
              "print(link.router_ns, link.client_ns, link.host_if, link._delayline.pid, flush=True)\n"
              "time.sleep(60)\n") % str(ROOT)
    p = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    try:
        line = p.stdout.readline().split()
        assert len(line) == 4, "the child did not make its link"
        names, delay_pid = set(line[:3]), int(line[3])
    finally:
        p.kill()
        p.wait(10)
    objs = lab_objects()
    assert names <= set(objs["namespaces"]) | set(objs["links"])  # left behind by the kill
    # its delay line saw its stdin close and exited by itself
    wait_for(lambda: exited(delay_pid), timeout=10, what="the orphaned delay line to exit")
    removed = remove_stale()
    assert names <= set(removed), removed
    objs = lab_objects()
    assert not names & (set(objs["namespaces"]) | set(objs["links"])), objs
