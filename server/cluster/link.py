"""The NATS connection of an origin or an edge, and the names everything uses on it.

Subjects (one hierarchy per stream; ``KIND`` is ``s`` for the records producers send and
``d`` for server-decoded records, docs/FORMAT.md 5.1):

    t360.KIND.STREAM.h    the stream header (also re-sent before every keyframe)
    t360.KIND.STREAM.k    keyframe records
    t360.KIND.STREAM.p    the other frame records
    t360.KIND.STREAM.a    audio records (docs/AUDIO.md; ``s`` only)
    t360.ctl.decode.STREAM  an edge with decoded viewers asks the origin to decode (core NATS)

One record is one NATS message, byte for byte (no split and reassembly): the shipped
nats-server config (deploy/nats/) raises ``max_payload`` to 8 MB, above a paper-profile
keyframe. Splitting would make a record depend on several messages, any of which a node
failure can lose, and would break "the last header message starts a keyframe-aligned
replay" below. Record headers (NATS message headers, not record bytes):

    T360-Origin      the publishing origin's instance id (changes when the origin restarts)
    T360-N           1, 2, 3 ... per origin and subject hierarchy: an edge sees a gap
    T360-Ingest-Ns   wall-clock ns when the origin's hub received the record (latency)

JetStream stream ``T360`` (memory, ``max_age`` a few seconds, ``allow_direct``) captures
``t360.s.>`` and ``t360.d.>``: a late-joining edge reads the last ``.h`` message of its
stream (always right before a keyframe) and every message after it (direct gets), so its
first viewer starts at a keyframe at most one GOP old. Live records reach edges through
core NATS subscriptions (no consumer state on the servers: a node failure costs only the
clients' reconnect).

Key-value buckets (memory, TTL): ``t360_streams`` (key = stream id: source, header,
producer_connected, origin, updated) and ``t360_edges`` (key = edge id: url, viewers per
stream, decoded viewers per stream, updated).
"""
from __future__ import annotations

import asyncio
import json
import logging
import time
import uuid
from collections.abc import Awaitable, Callable

from ..nats_urls import parse_servers, redact  # noqa: F401  (re-exported: the cluster's URL rules)

log = logging.getLogger("tele360.cluster")

JS_STREAM = "T360"
KV_STREAMS = "t360_streams"
KV_EDGES = "t360_edges"
H_ORIGIN = "T360-Origin"
H_N = "T360-N"
H_INGEST = "T360-Ingest-Ns"
KV_TTL_S = 15.0  # an entry not refreshed for this long disappears (a dead origin or edge)
REFRESH_S = 1.0  # origins and edges rewrite their entries this often
STALE_S = 3.5  # an origin entry older than this: the origin is gone
CONNECT_TIMEOUT_S = 5.0
JS_READY_S = 20.0  # a restarted cluster may take this long to elect its JetStream leader
OUTAGE_REPORT_S = 10.0  # while NATS stays unreachable, a warning this often
JS_RETRY_REPORT_S = 5.0  # a recovery still failing after this long says so (then every 20 s)
ERR_STREAM_NOT_FOUND = 10059  # JetStream API error codes (nats-server)
ERR_NO_PEERS = 10005  # "no suitable peers for placement": fewer nodes joined than the replicas asked (so far)
JS_NOT_ENABLED = (10039, 10076)  # "jetstream not enabled for account", "jetstream not enabled"


class ClusterError(RuntimeError):
    """NATS cannot be used (unreachable, credentials refused, no JetStream): says what to do."""


def subject(kind: str, stream_id: str, part: str = ">") -> str:
    return f"t360.{kind}.{stream_id}.{part}"


def decode_demand_subject(stream_id: str) -> str:
    return f"t360.ctl.decode.{stream_id}"


class NatsLink:
    """One NATS connection with JetStream, the T360 stream and the two key-value buckets.

    Recovery: nats-py reconnects by itself and restores core subscriptions, but a restarted
    nats-server has lost the memory stream and buckets (a lone node loses them outright; a
    cluster restarted whole keeps their definitions, empty, once it has elected leaders).
    After every reconnect, and whenever a call finds the stream or a bucket missing, the
    link sets JetStream up again (idempotent: create what is missing, bind what is there)
    and then calls ``on_recovered`` (the origin re-puts its stream entries, an edge re-reads
    the list at once)."""

    def __init__(self, servers: list[str], instance: str, cfg):
        self.nc = None
        self.js = None
        self.servers = servers
        self.shown = ", ".join(redact(s) for s in servers)
        self.instance = instance  # unique per process start
        self.replay_s = float(cfg.nats_replay_s)
        self.replicas = int(cfg.nats_replicas)
        self.owner = not cfg.edge  # the origin's settings (replay window, replicas) win; edges take what is there
        self.kv_streams = None
        self.kv_edges = None
        self.on_recovered: list[Callable[[], Awaitable[None]]] = []
        self.connect_errors: list[BaseException] = []  # before the first connect: for _explain
        self.reconnects = 0
        self.disconnects = 0
        self.recoveries = 0  # JetStream set up again after a reconnect or a missing stream
        self.recreated = 0  # ... of which the stream or a bucket had been lost and was created again
        self.down_since: float | None = None
        self.last_outage_s: float | None = None
        self.ready_since: float | None = None  # JetStream set up (monotonic); None while recovering
        self.last_error: str | None = None
        self._recovery: asyncio.Task | None = None
        self._next_down_report = 0.0
        self.closing = False

    @property
    def max_payload(self) -> int:
        return int(self.nc.max_payload)

    @classmethod
    async def connect(cls, cfg, name: str | None = None) -> "NatsLink":
        import nats

        link = cls(parse_servers(cfg.nats), uuid.uuid4().hex[:12], cfg)
        kw = {}
        if getattr(cfg, "nats_creds", None):
            kw["user_credentials"] = str(cfg.nats_creds)
        try:
            nc = await asyncio.wait_for(nats.connect(
                link.servers, name=name or f"tele360-{'edge' if cfg.edge else 'origin'}-{link.instance}",
                connect_timeout=2, reconnect_time_wait=0.25, max_reconnect_attempts=1,
                ping_interval=5, max_outstanding_pings=2,
                pending_size=64 * 1024 * 1024,  # the origin's records buffer here while reconnecting
                error_cb=link._on_error, disconnected_cb=link._on_disconnect, reconnected_cb=link._on_reconnect, **kw),
                timeout=CONNECT_TIMEOUT_S)
        except (asyncio.TimeoutError, Exception) as e:  # noqa: BLE001 - every failure gets one clear message
            raise ClusterError(_explain(link.shown, e, link.connect_errors)) from None
        nc.options["max_reconnect_attempts"] = -1  # connected once: from now on never give up
        link.nc = nc
        link.js = nc.jetstream(timeout=3.0)
        try:
            await link._ensure_jetstream()
        except ClusterError:
            link.closing = True
            await nc.close()
            raise
        log.info("nats connected", extra={"kv": {"server": redact(nc.connected_url.geturl()), "max_payload": link.max_payload,
                                                 "role": "edge" if cfg.edge else "origin", "instance": link.instance}})
        return link

    # ---- connection events (nats-py awaits these in its reader and reconnect loops: no blocking) ----
    async def _on_error(self, e: BaseException) -> None:
        from nats.errors import StaleConnectionError

        if self.nc is None:  # the first connect: _explain turns these into one sentence
            self.connect_errors.append(e)
            return
        self.last_error = f"{type(e).__name__}: {e}"
        if isinstance(e, (OSError, StaleConnectionError)) or self.down_since is not None:
            # the connection dropping and the reconnect attempts (every 0.25 s): the disconnect
            # warning and a reminder every OUTAGE_REPORT_S say it once
            log.debug("nats error: %s", self.last_error)
            now = time.monotonic()
            if self.down_since is not None and now >= self._next_down_report:
                self._next_down_report = now + OUTAGE_REPORT_S
                log.warning("nats still disconnected", extra={"kv": {
                    "servers": self.shown, "down_s": round(now - self.down_since, 1), "error": self.last_error}})
            return
        log.warning("nats error", extra={"kv": {"error": self.last_error}})

    async def _on_disconnect(self) -> None:
        if self.closing:
            return
        self.disconnects += 1
        self.down_since = time.monotonic()
        self._next_down_report = self.down_since + OUTAGE_REPORT_S
        log.warning("nats disconnected; reconnecting", extra={"kv": {"servers": self.shown, "error": self.last_error}})

    async def _on_reconnect(self) -> None:
        self.reconnects += 1
        outage = None if self.down_since is None else round(time.monotonic() - self.down_since, 2)
        self.down_since = None
        self.last_outage_s = outage
        log.info("nats reconnected", extra={"kv": {"server": redact(self.nc.connected_url.geturl()), "outage_s": outage}})
        self.recover("reconnected")  # a restarted server has lost the memory stream and buckets

    # ---- JetStream set-up and recovery ------------------------------------------------------
    async def _ensure_jetstream(self) -> None:
        """At connect: create (or bind) the T360 stream and the buckets; every server does the
        same, so the first to start creates them and the others find them. Raises
        ClusterError at once when JetStream is off, after JS_READY_S when it does not answer."""
        from nats.errors import TimeoutError as NatsTimeout
        from nats.js.errors import APIError, ServiceUnavailableError

        deadline = time.monotonic() + JS_READY_S
        while True:
            try:
                await self._setup_once()
                self.ready_since = time.monotonic()
                return
            except JetStreamOff as e:
                raise ClusterError(str(e)) from None
            except (NatsTimeout, ServiceUnavailableError) as e:  # a cluster electing its JetStream leader
                if time.monotonic() > deadline:
                    raise ClusterError(f"NATS JetStream at {self.shown} did not answer within {JS_READY_S:g} s "
                                       f"({type(e).__name__}): is the cluster up (a majority of its nodes)?") from None
                await asyncio.sleep(0.5)
            except APIError as e:
                if e.err_code == ERR_NO_PEERS and time.monotonic() < deadline:
                    await asyncio.sleep(0.5)  # a cluster starting: its nodes have not all joined yet
                    continue
                hint = (f": the stream asks for {self.replicas} replicas; a cluster of fewer JetStream nodes "
                        "needs --nats-replicas N (1 on a lone node)") if e.err_code == ERR_NO_PEERS else ""
                raise ClusterError(f"NATS JetStream refused the {JS_STREAM} stream or buckets: {e}{hint}") from None

    def recover(self, reason: str) -> None:
        """Set JetStream up again in the background (one recovery at a time)."""
        if self.closing or self.nc is None or (self._recovery is not None and not self._recovery.done()):
            return
        self.ready_since = None
        self._recovery = asyncio.get_running_loop().create_task(self._recover(reason), name="nats-recover")

    async def _recover(self, reason: str) -> None:
        t0 = time.monotonic()
        next_report = t0 + JS_RETRY_REPORT_S
        while not self.closing:
            try:
                created = await self._setup_once()
                break
            except Exception as e:  # noqa: BLE001 - a cluster electing leaders, or the connection down again: retry
                if time.monotonic() >= next_report:
                    next_report = time.monotonic() + 4 * JS_RETRY_REPORT_S
                    log.warning("nats: JetStream not available yet; retrying",
                                extra={"kv": {"after": reason, "waited_s": round(time.monotonic() - t0, 1),
                                              "error": str(e) if isinstance(e, JetStreamOff) else f"{type(e).__name__}: {e}"}})
                await asyncio.sleep(0.5)
        else:
            return
        self.ready_since = time.monotonic()
        self.recoveries += 1
        if created:
            self.recreated += 1
        log.info("nats: JetStream ready again", extra={"kv": {"after": reason, "recreated": ",".join(created) or "none",
                                                              "took_s": round(self.ready_since - t0, 2)}})
        for cb in list(self.on_recovered):
            try:
                await cb()
            except Exception as e:  # noqa: BLE001 - the role's next refresh round does the same
                log.warning("nats: after recovery", extra={"kv": {"step": getattr(cb, "__qualname__", str(cb)),
                                                                 "error": f"{type(e).__name__}: {e}"}})

    def check_failure(self, e: BaseException) -> None:
        """Called with a failed JetStream or key-value call: a missing stream or bucket (a
        restarted server, or someone deleted it) starts a recovery."""
        if missing_stream(e):
            self.recover(f"missing: {e}")

    async def _setup_once(self) -> list[str]:
        """One attempt: the T360 stream and both buckets exist (created where missing) and are
        bound. Returns the names that had to be created. Raises JetStreamOff, or the NATS
        error of a JetStream that does not answer yet."""
        from nats.js.api import KeyValueConfig, StorageType, StreamConfig
        from nats.js.errors import APIError, ServiceUnavailableError

        try:
            await self.js.account_info()
        except ServiceUnavailableError as e:
            # no responder at all (e.code is None) or "not enabled": a cluster electing its
            # leader answers 503 with err_code 10008 instead (waited for)
            if e.code is None or e.err_code in JS_NOT_ENABLED:
                raise JetStreamOff(f"NATS at {self.shown} has JetStream off: start nats-server with -js, or give its "
                                   "config a jetstream {} block (deploy/nats/cluster-node.conf)") from None
            raise
        while True:
            try:
                created = []
                sc = StreamConfig(name=JS_STREAM, subjects=["t360.s.>", "t360.d.>"], storage=StorageType.MEMORY,
                                  max_age=self.replay_s, num_replicas=self.replicas, allow_direct=True,
                                  max_msg_size=self.max_payload, duplicate_window=min(self.replay_s, 120.0))
                if await self._add_or_update(sc):
                    created.append(JS_STREAM)
                for bucket in (KV_STREAMS, KV_EDGES):
                    if await self._ensure_bucket(KeyValueConfig(bucket=bucket, ttl=KV_TTL_S, storage=StorageType.MEMORY,
                                                                replicas=self.replicas, history=1)):
                        created.append(bucket)
                break
            except APIError as e:
                text = str(e).lower()
                if self.replicas > 1 and ("replica" in text or "insufficient resources" in text or "cluster" in text):
                    log.info("nats: %d replicas refused (%s); using 1", self.replicas, e)  # a single node
                    self.replicas = 1
                    continue
                raise
        self.kv_streams = await self.js.key_value(KV_STREAMS)
        self.kv_edges = await self.js.key_value(KV_EDGES)
        return created

    async def _add_or_update(self, sc) -> bool:
        """The stream exists afterwards; True when this call created it."""
        from nats.js.errors import APIError, NotFoundError

        try:
            await self.js.stream_info(sc.name)
        except NotFoundError:
            try:
                await self.js.add_stream(sc)
                return True
            except APIError as e:
                if "already in use" not in str(e):  # another server created it just now
                    raise
        if self.owner:
            await self.js.update_stream(sc)
        return False

    async def _ensure_bucket(self, kc) -> bool:
        """The bucket exists afterwards; True when this call created it."""
        from nats.js.errors import APIError, NotFoundError

        try:
            await self.js.stream_info(f"KV_{kc.bucket}")
            return False
        except NotFoundError:
            pass
        try:
            await self.js.create_key_value(kc)
            return True
        except APIError as e:
            if "already in use" not in str(e):
                raise
            return False

    # ---- key-value --------------------------------------------------------------------------
    async def put_json(self, kv, key: str, value: dict) -> None:
        try:
            await kv.put(key, json.dumps(value, separators=(",", ":")).encode())
        except Exception as e:
            self.check_failure(e)
            raise

    async def entries(self, kv, keys: list[str] | None = None) -> dict[str, dict]:
        """Live entries of a bucket ({key: value}). Listing the keys creates a consumer on the
        servers; a caller polling every second passes the keys it knows and lists them only
        now and then (``keys``). Raises when the bucket itself is missing (not: empty)."""
        from nats.js.errors import KeyNotFoundError, NoKeysError

        try:
            if keys is None:
                try:
                    keys = await kv.keys()
                except NoKeysError:
                    return {}
            out = {}
            for k in keys:
                try:
                    e = await kv.get(k)
                except KeyNotFoundError as err:
                    if missing_stream(err.__context__):  # nats-py reports a missing bucket as a missing key
                        raise err.__context__ from None
                    continue
                if e.value:
                    try:
                        out[k] = json.loads(e.value)
                    except ValueError:
                        continue
            return out
        except Exception as e:
            self.check_failure(e)
            raise

    async def close(self) -> None:
        self.closing = True
        if self._recovery is not None:
            self._recovery.cancel()
        try:
            await asyncio.wait_for(self.nc.drain(), 2.0)
        except Exception:  # noqa: BLE001 - closing anyway
            pass
        if not self.nc.is_closed:
            await self.nc.close()

    def stats(self) -> dict:
        url = self.nc.connected_url
        now = time.monotonic()
        return {"connected": self.nc.is_connected, "server": redact(url.geturl()) if url else None,
                "reconnects": self.reconnects, "disconnects": self.disconnects,
                "down_s": None if self.down_since is None else round(now - self.down_since, 1),
                "last_outage_s": self.last_outage_s, "jetstream_ready": self.ready_since is not None,
                "recoveries": self.recoveries, "recreated": self.recreated, "max_payload": self.max_payload,
                "instance": self.instance, "replicas": self.replicas}


class JetStreamOff(Exception):
    """The NATS server (or our account on it) has no JetStream."""


def missing_stream(e: BaseException | None) -> bool:
    """Is this the error of a JetStream call whose stream (or bucket) does not exist?"""
    from nats.js.errors import BucketNotFoundError, NoStreamResponseError, NotFoundError

    if isinstance(e, (NoStreamResponseError, BucketNotFoundError)):  # a kv.put / js.publish: no stream took it
        return True
    return isinstance(e, NotFoundError) and e.err_code == ERR_STREAM_NOT_FOUND


def _explain(shown: str, e: BaseException, errors: list[BaseException]) -> str:
    """One sentence for a failed first connect."""
    texts = [f"{type(x).__name__}: {x}" for x in errors] + [f"{type(e).__name__}: {e}"]
    if any("authorization" in t.lower() or "authentication" in t.lower() or "user credentials" in t.lower()
           for t in texts):
        return (f"NATS at {shown} refused our credentials (Authorization Violation): check USER:PASS in the "
                "--nats URL (or --nats-creds)")
    last = next((x for x in reversed(errors) if isinstance(x, OSError)), None)
    if last is not None or "NoServers" in type(e).__name__:
        why = f"{type(last).__name__}: {last}" if last is not None else "no server answered"
        return f"cannot reach NATS at {shown} ({why}): is nats-server running there? (deploy/nats/README.md)"
    if isinstance(e, asyncio.TimeoutError):
        return f"no answer from NATS at {shown} within {CONNECT_TIMEOUT_S:g} s: is that a NATS server?"
    return f"cannot use NATS at {shown}: {texts[-1]}"


async def probe(cfg) -> None:
    """Connect once and set up JetStream (raises ClusterError), then disconnect."""
    link = await NatsLink.connect(cfg)
    link.closing = True
    await link.nc.close()
