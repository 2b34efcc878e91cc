"""The controller's values over an OPC UA subscription (asyncua's client), in a thread with its own event loop.

``ControllerStream.start()`` connects (each request answered within ``REQUEST_TIMEOUT_S``, the whole set-up
within ``CONNECT_TIMEOUT_S``; an endpoint that does not answer or refuses is a ``DataError`` naming the URL),
checks every node of the node map (``check_nodes``: it exists and is a variable of
type Double or Float, else a ``DataError`` naming the column and the node id) and subscribes: one monitored item
per column, sampling interval 0 (the server's fastest: every write), queue ``QUEUE_SIZE`` with the oldest
discarded, and a DataChangeFilter whose trigger is StatusValueTimestamp (with OPC UA's default trigger,
StatusValue, an unchanged value written with a new timestamp, a held length or a constant payload, is never
notified and its samples would be lost). Then values flow to ``out`` as batches of (column, SourceTimestamp
[µs since 1970], StatusCode, value) until ``stop()``.

A connection that is lost (the server closed it, or the keep-alive probe every ``WATCHDOG_S`` failed) is
reported on ``out`` and connected again with a bounded backoff: ``BACKOFF_START_S`` doubled per failed attempt up
to ``reconnect_max_s``; the caller decides how long to keep trying (``--idle-s``) and calls ``stop()``. A node
map that no longer fits the server after a reconnection is fatal as at the start.

``out`` items: ("connected", attempt), ("values", [(column, ts_us, status, value), …]), ("lost", reason),
("retry", reason, delay_s), ("fatal", DataError).
"""
from __future__ import annotations

import asyncio
import datetime as _dt
import queue
import threading

from ..inputs.data import DataError
from .endpoint import Security, apply_client_security
from .nodemap import NodeMap

#: the first connection (and each reconnection attempt) must be made within this [s]
CONNECT_TIMEOUT_S = 20.0
#: each request must be answered within this [s]
REQUEST_TIMEOUT_S = 3.0
#: the keep-alive probe of the connection: every WATCHDOG_S, answered within WATCHDOG_S [s]
WATCHDOG_S = 2.0
BACKOFF_START_S = 0.1
#: the subscription's publishing interval [ms]: the latency it adds to a value
PUBLISHING_INTERVAL_MS = 20.0
#: values a server keeps per monitored item between two publications (1 s at 1 kHz)
QUEUE_SIZE = 1000
#: values are handed on once none came for this long [s], or in batches of MAX_BATCH
FLUSH_S = 0.002
MAX_BATCH = 4096
IDLE_WAIT_S = 0.2
_DOUBLE, _FLOAT = 11, 10          # the DataType node ids of Double and Float (namespace 0)
_EPOCH_UTC = _dt.datetime(1970, 1, 1, tzinfo=_dt.timezone.utc)
_EPOCH = _dt.datetime(1970, 1, 1)
_US = _dt.timedelta(microseconds=1)



def ts_us(dt) -> int:
    """A SourceTimestamp as integer µs since 1970 (asyncua's datetimes: µs resolution, UTC)."""
    return (dt - (_EPOCH_UTC if dt.tzinfo is not None else _EPOCH)) // _US


async def resolve_nodes(client, nodemap: NodeMap) -> list:
    """The asyncua NodeIds of the node map (``nsu=`` URIs looked up in the server's namespace array)."""
    from asyncua import ua

    spaces = None
    out = []
    for ref in nodemap.nodes:
        ns = ref.namespace_index
        if ns is None:
            if spaces is None:
                spaces = await client.get_namespace_array()
            if ref.namespace_uri not in spaces:
                raise DataError(f"{nodemap.source}: nodes.{ref.column}: {ref.text}: the server has no namespace "
                                f"{ref.namespace_uri!r} (its namespaces: {', '.join(spaces)})")
            ns = spaces.index(ref.namespace_uri)
        try:
            out.append(ua.NodeId.from_string(f"ns={ns};{ref.kind}={ref.identifier}"))
        except Exception as exc:       # asyncua's parser: a GUID or base64 identifier that does not decode
            raise DataError(f"{nodemap.source}: nodes.{ref.column}: {ref.text}: not a node id ({exc})") from None
    return out


async def check_nodes(client, nodemap: NodeMap, node_ids: list) -> None:
    """Every node exists, is a variable, and holds a Double or Float; DataError naming column and node id."""
    from asyncua import ua

    nodes = [client.get_node(n) for n in node_ids]
    classes = await client.read_attributes(nodes, ua.AttributeIds.NodeClass)
    types = await client.read_attributes(nodes, ua.AttributeIds.DataType)
    for ref, cls in zip(nodemap.nodes, classes):          # every node exists before any type is looked at
        where = f"{nodemap.source}: nodes.{ref.column}: node {ref.text}"
        if not cls.StatusCode.is_good():
            raise DataError(f"{where} does not exist on the server ({cls.StatusCode.name})")
        if cls.Value.Value != ua.NodeClass.Variable:
            raise DataError(f"{where} is not a variable (node class {ua.NodeClass(cls.Value.Value).name})")
    for ref, typ in zip(nodemap.nodes, types):
        where = f"{nodemap.source}: nodes.{ref.column}: node {ref.text}"
        dtype = typ.Value.Value if typ.StatusCode.is_good() else None
        if not (isinstance(dtype, ua.NodeId) and dtype.NamespaceIndex == 0 and dtype.Identifier in (_DOUBLE, _FLOAT)):
            name = await _type_name(client, dtype)
            raise DataError(f"{where} has data type {name}; a record column needs Double or Float")


async def _type_name(client, dtype) -> str:
    from asyncua import ua

    if not isinstance(dtype, ua.NodeId):
        return "unknown"
    try:
        return (await client.get_node(dtype).read_browse_name()).Name
    except Exception:
        return dtype.to_string()


class ControllerStream:
    """Values of the node map's nodes from ``url``; see the module docstring."""

    def __init__(self, url: str, nodemap: NodeMap, security: Security, reconnect_max_s: float = 2.0,
                 connect_timeout_s: float = CONNECT_TIMEOUT_S):
        self.url, self.nodemap, self.security = url, nodemap, security
        self.reconnect_max_s, self.connect_timeout_s = reconnect_max_s, connect_timeout_s
        self.out: queue.SimpleQueue = queue.SimpleQueue()
        self._stop = threading.Event()
        self._thread = None
        self._loop = None
        self._wake = None

    def start(self, should_stop=None) -> None:
        """Connect, check the nodes and subscribe; DataError when the first attempt fails (URL, node);
        KeyboardInterrupt when ``should_stop()`` (a signal flag) turns true meanwhile."""
        self._thread = threading.Thread(target=lambda: asyncio.run(self._main()), name="opcua-client", daemon=True)
        self._thread.start()
        while True:                   # the first attempt always reports: connected or fatal
            try:
                first = self.out.get(timeout=0.1)
                break
            except queue.Empty:
                if should_stop is not None and should_stop():
                    self.stop(1.0)
                    raise KeyboardInterrupt from None
        if first[0] == "fatal":
            raise first[1]            # the thread (a daemon) ends on its own

    def stop(self, timeout_s: float = 5.0) -> None:
        self._stop.set()
        loop, wake = self._loop, self._wake
        if loop is not None and wake is not None:
            try:
                loop.call_soon_threadsafe(wake.set)
            except RuntimeError:       # the loop has ended already
                pass
        if self._thread is not None:
            self._thread.join(timeout_s)

    async def _main(self) -> None:
        self._loop = asyncio.get_running_loop()
        self._wake = asyncio.Event()
        attempt, delay, first = 0, BACKOFF_START_S, True
        while not self._stop.is_set():
            attempt += 1
            client = None
            try:
                client, sub = await asyncio.wait_for(self._connect(), self.connect_timeout_s)
                self.out.put(("connected", attempt))
                first, delay = False, BACKOFF_START_S
                reason = await self._receive(client, sub)
                if reason is not None:
                    self.out.put(("lost", reason))
                    continue
            except DataError as exc:
                self.out.put(("fatal", exc))
                return
            except (asyncio.TimeoutError, TimeoutError):
                if first:
                    self.out.put(("fatal", DataError(f"{self.url}: no OPC UA server answered within "
                                                     f"{self.connect_timeout_s:g} s")))
                    return
                self.out.put(("retry", f"no answer within {self.connect_timeout_s:g} s", delay))
            except Exception as exc:    # refused, reset, a service error: the server is not (yet) there
                if first:
                    self.out.put(("fatal", DataError(f"{self.url}: cannot connect: {_reason(exc)}")))
                    return
                self.out.put(("retry", _reason(exc), delay))
            finally:
                if client is not None:
                    await _quiet_disconnect(client)
            if self._stop.is_set():
                break
            try:
                await asyncio.wait_for(self._wake.wait(), delay)
            except asyncio.TimeoutError:
                pass
            delay = min(2.0 * delay, self.reconnect_max_s)

    async def _connect(self):
        from asyncua import Client, ua

        client = Client(self.url, timeout=REQUEST_TIMEOUT_S, watchdog_intervall=WATCHDOG_S)
        client.session_timeout = 30000
        try:
            await apply_client_security(client, self.security)
            await client.connect()
            node_ids = await resolve_nodes(client, self.nodemap)
            await check_nodes(client, self.nodemap, node_ids)
            params = ua.CreateSubscriptionParameters()
            params.RequestedPublishingInterval = PUBLISHING_INTERVAL_MS
            params.RequestedLifetimeCount = 3000
            params.RequestedMaxKeepAliveCount = 50
            params.MaxNotificationsPerPublish = 0          # no limit
            params.PublishingEnabled = True
            params.Priority = 0
            sub = await client.create_subscription(params, None, queue_maxsize=0)
            flt = ua.DataChangeFilter()
            flt.Trigger = ua.DataChangeTrigger.StatusValueTimestamp
            requests = []
            for j, nid in enumerate(node_ids):
                rv = ua.ReadValueId()
                rv.NodeId, rv.AttributeId = nid, ua.AttributeIds.Value
                mp = ua.MonitoringParameters()
                mp.ClientHandle, mp.SamplingInterval, mp.QueueSize, mp.DiscardOldest = j + 1, 0.0, QUEUE_SIZE, True
                mp.Filter = flt
                mir = ua.MonitoredItemCreateRequest()
                mir.ItemToMonitor, mir.MonitoringMode, mir.RequestedParameters = rv, ua.MonitoringMode.Reporting, mp
                requests.append(mir)
            results = await sub.create_monitored_items(requests)
            for ref, res in zip(self.nodemap.nodes, results):
                if isinstance(res, ua.StatusCode):
                    raise DataError(f"{self.nodemap.source}: nodes.{ref.column}: node {ref.text}: the server refused "
                                    f"to monitor it ({res.name})")
        except BaseException:
            await _quiet_disconnect(client, 0.5)
            raise
        return client, sub

    async def _receive(self, client, sub) -> str | None:
        """Values to ``out`` until stopped (None) or the connection is lost (the reason). Values go in batches:
        what arrived until the subscription's queue has been empty for ``FLUSH_S``."""

        from asyncua.common.subscription import DataChangeEvent, StatusChangeEvent

        lost = []

        async def on_lost(exc):
            lost.append(_reason(exc) if exc is not None else "connection lost")

        client.connection_lost_callback = on_lost
        batch = []
        get = None      # one waiting get, kept across timeouts: Python 3.11's wait_for can drop an item it times out on
        while not self._stop.is_set() and not lost:
            if get is None:
                get = asyncio.ensure_future(sub.next_event())
            done, _ = await asyncio.wait({get}, timeout=FLUSH_S if batch else IDLE_WAIT_S)
            ev = None
            if done:
                ev, get = get.result(), None
            if ev is None:
                if batch:
                    self.out.put(("values", batch))
                    batch = []
                elif client.uaclient.state.name != "CONNECTED":
                    lost.append(f"client {client.uaclient.state.name.lower()}")
                continue
            if isinstance(ev, DataChangeEvent):
                mi = ev.data.monitored_item
                dv = mi.Value
                st = dv.StatusCode.value if dv.StatusCode is not None else 0
                v = dv.Value.Value if dv.Value is not None else None
                ts = dv.SourceTimestamp
                batch.append((mi.ClientHandle - 1, ts_us(ts) if ts is not None else None, st, v))
                if len(batch) >= MAX_BATCH:
                    self.out.put(("values", batch))
                    batch = []
            elif isinstance(ev, StatusChangeEvent):
                code = ev.notification.Status
                if code is not None and not code.is_good():
                    lost.append(f"the server ended the subscription ({code.name})")
        if get is not None:
            get.cancel()
        if batch:
            self.out.put(("values", batch))
        return lost[0] if lost else None


def _reason(exc: BaseException) -> str:
    text = str(exc) or type(exc).__name__
    return text if len(text) <= 200 else text[:197] + "..."


async def _quiet_disconnect(client, timeout_s: float = 2.0) -> None:
    try:
        await asyncio.wait_for(client.disconnect(), timeout_s)
    except BaseException:
        pass
