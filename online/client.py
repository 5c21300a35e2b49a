"""``gtmms online``: the soft sensor and the MPC against a plant over OPC UA (issue 23 item 2).

Each plant sample (a new value of the ``[clock] sample`` node, polled):

1. read the measured tags (value, status code, source timestamp), the set-points in force and
   the plant's enable (``read`` time);
2. :meth:`online.controller.OnlineController.step`: screen, estimate, MPC (``estimate``,
   ``mpc`` times), in a worker thread so that the session keeps answering;
3. write the estimates, the advised set-points, status, reason and the heartbeat; in
   closed loop, the set-points while the enable is set and the move was decided from this
   sample (a solve that ends after the plant's next sample is *late*: held, not written)
   (``write`` time); acknowledge the sample (``[control] ack``, for ``gtmms plant --sync``);
4. commit the sample to the historian (``historian`` time, in the next row).

Bumpless transfer: the MPC always starts from the set-points read back from the plant (the
operator's while the enable is off), within the rate limits from them.  Hand-back: the enable
is written false with the reason.  Lost connection: reconnect with backoff (0.5 s doubling to
10 s), nothing written until a sample with every measurement's source timestamp after the
reconnection.  Ctrl-C: the enable is dropped (closed loop, if it was set), the session
closed, the historian left intact; exit 130.  Only nodes of TAGS.toml are ever written
(:class:`TagWriter` refuses any other).
"""

from __future__ import annotations

import asyncio
import math
import time
from dataclasses import dataclass

from gtmms_casadi.errors import InputError

from .controller import Reading, Sample

NUMERIC = ("Double", "Float", "Int16", "Int32", "Int64", "UInt16", "UInt32", "UInt64", "Byte",
           "SByte")


def expected_types(tags) -> dict:
    """node id -> (key, allowed data type names) of every node in the tag file."""
    out = {}
    for sec in ("measured", "setpoints", "advisory"):
        for t in getattr(tags, sec).values():
            out[t.node] = (t.key, NUMERIC)
    for name, t in tags.estimates.items():
        out[t.node] = (t.key, ("String",) if name == "binding" else
                       ("Boolean",) if name == "drift_alarm" else NUMERIC)
    kinds = {"enable": ("Boolean",), "heartbeat": NUMERIC, "ack": NUMERIC,
             "status": ("String",), "reason": ("String",), "mode": ("String",)}
    for name, node in tags.control.items():
        out[node] = (f"tags.control.{name}", kinds[name])
    for name, node in tags.clock.items():
        out[node] = (f"tags.clock.{name}", NUMERIC)
    return out


async def validate_nodes(client, tags) -> dict:
    """Every node exists with an allowed data type; {node id: variant type}.  InputError
    naming the key and the node otherwise (before anything is written)."""
    from asyncua import ua

    vtypes = {}
    for node_id, (key, allowed) in expected_types(tags).items():
        node = client.get_node(node_id)
        try:
            dt = await node.read_data_type_as_variant_type()
        except ua.UaStatusCodeError as exc:
            raise InputError(f"{key}.node {node_id!r}: not on the server ({exc.__class__.__name__})"
                             ) from None
        except ValueError:
            raise InputError(f"{key}.node {node_id!r}: its data type is not a built-in "
                             f"type; allowed {allowed}") from None
        if dt.name not in allowed:
            raise InputError(f"{key}.node {node_id!r}: data type {dt.name}, expected one of "
                             f"{list(allowed)}")
        vtypes[node_id] = dt
    return vtypes


class TagWriter:
    """Writes only the nodes TAGS.toml names as written ones (anything else: InputError).
    Between :meth:`begin` and :meth:`flush` the writes go out as one Write request, in order
    (the acknowledgement last)."""

    def __init__(self, client, tags, vtypes: dict):
        self.client, self.allowed, self.vtypes = client, tags.writable_nodes(), vtypes
        self.log = []           # (node, value) written, for the tests
        self._pending = None

    def _datavalue(self, node_id: str, value):
        from asyncua import ua

        if node_id not in self.allowed:
            raise InputError(f"refused to write node {node_id!r}: it is not a written node of "
                             "the tag file (setpoints, advisory, estimates, control)")
        vt = self.vtypes[node_id]
        if vt.name in NUMERIC and vt.name not in ("Double", "Float"):
            value = int(round(value))
        elif vt.name in ("Double", "Float"):
            value = float(value)
        return value, ua.DataValue(ua.Variant(value, vt))

    async def write(self, node_id: str, value) -> None:
        value, dv = self._datavalue(node_id, value)
        if self._pending is not None:
            self._pending.append((node_id, value, dv))
            return
        await self.client.get_node(node_id).write_value(dv)
        self.log.append((node_id, value))

    def begin(self) -> None:
        self._pending = []

    async def flush(self) -> None:
        pending, self._pending = self._pending or [], None
        if pending:
            await self.client.write_values([self.client.get_node(n) for n, _, _ in pending],
                                           [dv for _, _, dv in pending])
            self.log.extend((n, v) for n, v, _ in pending)


@dataclass
class Endpoint:
    url: str
    timeout_s: float = 4.0
    security: object = None         # online.security.ClientSecurity


async def open_client(ep: Endpoint):
    """A connected asyncua Client (ConnectionError/OSError/TimeoutError if it does not
    answer)."""
    from asyncua import Client

    client = Client(ep.url, timeout=ep.timeout_s)
    client.session_timeout = 30000
    if ep.security is not None:
        await ep.security.apply_to_client(client)
    await asyncio.wait_for(client.connect(), timeout=ep.timeout_s * 2)
    return client


def _status_name(code) -> str:
    try:
        return code.name
    except Exception:   # an unknown status code
        return str(code)


class OnlineSession:
    """The online loop against one endpoint (see the module docstring)."""

    RECONNECT = (0.5, 10.0)

    def __init__(self, ctrl, tags, ep: Endpoint, historian, *, hours=None, samples=None,
                 log=print, delay_at=None):
        self.ctrl, self.tags, self.ep, self.hist = ctrl, tags, ep, historian
        self.hours, self.samples = hours, samples
        self.log = log
        self.delay_at = delay_at or {}          # cycle number -> extra seconds (fault tests)
        self.client = self.writer = None
        self.heartbeat = 0
        self.last_k = None
        self.done_samples = 0
        self.cycles = 0
        self._predict_s = None
        self._inputs_seen = {}
        self.fresh_after = None
        self.enable_held = False
        self._last_t = -math.inf

    # ------------------------------------------------------------ connection
    async def connect(self, first: bool) -> None:
        try:
            client = await open_client(self.ep)
        except (OSError, asyncio.TimeoutError, ConnectionError) as exc:
            if first:
                raise InputError(f"--connect {self.ep.url}: the endpoint does not answer "
                                 f"({exc.__class__.__name__}: {exc})") from None
            raise
        except InputError:
            raise                       # a certificate that does not load, named
        except Exception as exc:        # asyncua's refusals (security, identity)
            if first:
                raise InputError(f"--connect {self.ep.url}: refused ({exc.__class__.__name__}: "
                                 f"{exc})") from None
            raise ConnectionError(str(exc)) from exc
        try:
            vtypes = await validate_nodes(client, self.tags)
        except BaseException:
            await _quiet_disconnect(client)
            raise
        self.client, self.writer = client, TagWriter(client, self.tags, vtypes)

    async def reconnect(self) -> None:
        delay = self.RECONNECT[0]
        while True:
            try:
                await self.connect(first=False)
            except (OSError, asyncio.TimeoutError, ConnectionError) as exc:
                self.log(f"gtmms online: reconnecting to {self.ep.url} in {delay:.1f} s "
                         f"({exc.__class__.__name__})")
                await asyncio.sleep(delay)
                delay = min(2 * delay, self.RECONNECT[1])
                continue
            self.hist.event("connected", f"reconnected to {self.ep.url}")
            self.fresh_after = time.time()      # after the event: its time is before it
            self.log(f"gtmms online: reconnected to {self.ep.url}")
            return

    # ------------------------------------------------------------ reading
    async def read_sample(self) -> Sample:
        from asyncua import ua

        t = self.tags
        names = list(t.measured) + [f"sp:{n}" for n in t.setpoints]
        nodes = [t.measured[n].node for n in t.measured] + [x.node for x in t.setpoints.values()]
        extra = [t.clock["sample"], t.clock.get("hours"), t.control.get("enable")]
        ids = nodes + [e for e in extra if e]
        dvs = await self.client.read_attributes([self.client.get_node(i) for i in ids],
                                                ua.AttributeIds.Value)
        by = dict(zip(ids, dvs))
        measured, inputs, bad_inputs = {}, {}, []
        for name, node in zip(names, nodes):
            dv = by[node]
            good = dv.StatusCode is None or dv.StatusCode.is_good()
            raw = dv.Value.Value if dv.Value is not None else None
            if name.startswith("sp:"):
                mv, tag = name[3:], t.setpoints[name[3:]]
                if good and isinstance(raw, (int, float)) and math.isfinite(raw):
                    inputs[mv] = self._inputs_seen[mv] = tag.to_model(raw)
                else:       # the last one read stands in; the sample is held
                    bad_inputs.append(f"{tag.key} reads {raw!r} ({_status_name(dv.StatusCode)})")
                    if mv in self._inputs_seen:
                        inputs[mv] = self._inputs_seen[mv]
                continue
            tag = t.measured[name]
            value = tag.to_model(raw) if isinstance(raw, (int, float)) else None
            ts = dv.SourceTimestamp.timestamp() if dv.SourceTimestamp else None
            measured[name] = Reading(value, good, _status_name(dv.StatusCode), ts)
        k = int(by[t.clock["sample"]].Value.Value)
        hours = (float(by[t.clock["hours"]].Value.Value) if "hours" in t.clock
                 else k * self.ctrl.sc.sample_min / 60.0)
        enabled = bool(by[t.control["enable"]].Value.Value) if "enable" in t.control else False
        for mv, v in self._defaults().items():
            inputs.setdefault(mv, v)
        return Sample(k=k, t_h=hours, measured=measured, inputs=inputs, enabled=enabled,
                      bad_inputs=bad_inputs)

    def _defaults(self) -> dict:
        """Inputs the plant does not publish: the config's (the controller does not move
        them without a set-point tag)."""
        loop = self.ctrl.loop
        return {"feed_rate": loop.feed0, "share": self.ctrl.sc.share_start,
                "speed": loop.speed, "water": loop.water_ratio}

    async def wait_for_sample(self, stall_s: float):
        """The next sample's number once the clock node moves on (polled), or None after
        ``stall_s`` (heartbeat written every second meanwhile)."""
        node = self.client.get_node(self.tags.clock["sample"])
        t_end = time.monotonic() + stall_s
        t_beat = time.monotonic() + 1.0
        while time.monotonic() < t_end:
            k = int(await node.read_value())
            if self.last_k is None or k != self.last_k:
                return k
            if time.monotonic() > t_beat:
                await self.beat()
                t_beat = time.monotonic() + 1.0
            await asyncio.sleep(0.01)
        return None

    # ------------------------------------------------------------ writing
    async def beat(self):
        if "heartbeat" in self.tags.control:
            self.heartbeat += 1
            await self.writer.write(self.tags.control["heartbeat"], self.heartbeat)

    async def _write_text(self, name: str, text: str):
        if name in self.tags.control:
            await self.writer.write(self.tags.control[name], text)

    async def write_decision(self, d, s: Sample, allow_setpoints: bool) -> bool:
        """The sample's writes in one request (the acknowledgement last); whether set-points
        were written."""
        self.writer.begin()
        try:
            written = await self._queue_decision(d, s, allow_setpoints)
            await self.writer.flush()
        finally:
            self.writer._pending = None
        if d.handback:
            self.hist.event("handback", d.reason)
            self.log(f"gtmms online: control handed back to the operator: {d.reason}")
        self.enable_held = s.enabled and self.ctrl.mode == "closed-loop" and not d.handback
        return written

    async def _queue_decision(self, d, s: Sample, allow_setpoints: bool) -> bool:
        t, w = self.tags, self.writer
        for name, tag in t.estimates.items():
            if name == "drift":
                v = d.drift
            elif name == "drift_alarm":
                v = d.drift_alarm
            else:
                v = d.estimates.get(name)
            if v is None or (isinstance(v, float) and not math.isfinite(v)):
                continue
            await w.write(tag.node, v if name in ("binding", "drift_alarm") else tag.to_node(v))
        for name, tag in t.advisory.items():
            await w.write(tag.node, tag.to_node(d.move[name]))
        written = False
        if d.write and allow_setpoints:
            for name in self.ctrl.sc.manipulated_variables:
                if name in t.setpoints:
                    await w.write(t.setpoints[name].node, t.setpoints[name].to_node(d.move[name]))
                    written = True
        if d.handback and "enable" in t.control:
            await w.write(t.control["enable"], False)
        await self._write_text("status", d.status)
        await self._write_text("reason", d.reason)
        await self._write_text("mode", self.ctrl.mode)
        await self.beat()
        if "ack" in t.control:
            await w.write(t.control["ack"], s.k)
        return written

    # ------------------------------------------------------------ the loop
    def finished(self) -> bool:
        if self.samples is not None and self.done_samples >= self.samples:
            return True
        return (self.hours is not None and self.last_k is not None
                and self._last_t >= self.hours - 1e-9)

    async def cycle(self, stall_s: float) -> None:
        """One sample (module docstring)."""
        k = await self.wait_for_sample(stall_s)
        if k is None:
            self.log(f"gtmms online: the plant's clock did not move for {stall_s:.0f} s")
            return
        t0 = time.perf_counter()
        s = await self.read_sample()
        if self.last_k is not None and s.k < self.last_k:
            self.hist.event("clock", f"plant clock went back from sample {self.last_k} to "
                                     f"{s.k}: a new plant session, the estimator restarts "
                                     "its update")
            self.ctrl.last_k = None
        elif self.last_k is not None and s.k > self.last_k + 1:
            self._missed(self.last_k + 1, s.k)
        if self.ctrl.last_k == s.k:
            # estimated before the connection was lost, its row not committed: recorded as
            # missed, not estimated twice on the same measurement
            self._missed(s.k, s.k + 1)
            self.last_k, self._last_t = s.k, s.t_h
            return
        t1 = time.perf_counter()
        delay = self.delay_at.get(self.cycles, 0.0)
        self.cycles += 1
        d = await asyncio.to_thread(self._step_with_delay, s, delay)
        t2 = time.perf_counter()
        fresh = self._fresh(s)
        late = int(await self.client.get_node(self.tags.clock["sample"]).read_value()) != s.k
        if late and d.write:
            d.write, d.status = False, "held (late)"
            d.reason = "the solve ended after the plant's next sample: move not written"
        if not fresh and d.write:
            d.write, d.status = False, "held (waiting for fresh data)"
            d.reason = "reconnected: no set-point until every measurement is newer"
        written = await self.write_decision(d, s, allow_setpoints=True)
        t3 = time.perf_counter()
        d.timings.update(read_s=t1 - t0, write_s=t3 - t2)
        row = history_row(d, s, self.ctrl.mode, written)
        row["time_predict_s"] = self._predict_s
        self.hist.append(row)
        self.last_k, self._last_t = s.k, s.t_h
        self.done_samples += 1
        # the inputs in force over the coming sample: the move if written, else those read
        ahead = dict(d.move) if written else dict(s.inputs)
        self._predict_s = await asyncio.to_thread(self.ctrl.prepare, ahead)

    def _missed(self, k0: int, k1: int) -> None:
        """Rows for the plant samples k0..k1-1 the client did not see (the solve or the
        connection was slower than the plant): the historian has a row for every sample."""
        dt = self.ctrl.sc.sample_min / 60.0
        for k in range(k0, k1):
            self.hist.append({"wall_time": time.time(), "sample": k, "t_h": k * dt,
                              "mode": self.ctrl.mode, "written": False, "status": "missed",
                              "reason": "sample not read (the client was busy or "
                                        "disconnected); the estimator predicts through it"})

    def _step_with_delay(self, s, delay):
        d = self.ctrl.step(s)
        if delay > 0:                    # a solve made slower than the sample (tests)
            time.sleep(delay)
        return d

    def _fresh(self, s: Sample) -> bool:
        if self.fresh_after is None:
            return True
        if all(r.source_ts is not None and r.source_ts > self.fresh_after
               for r in s.measured.values()):
            self.fresh_after = None
            return True
        return False

    async def run(self, stall_s: float = 120.0) -> None:
        """Until ``hours`` of plant time or ``samples`` samples; reconnecting on a lost
        connection; on cancellation (Ctrl-C) the enable is dropped and the session closed.
        Connects first unless :meth:`connect` was called (then the historian may be set
        after the checks of the connection)."""
        from asyncua import ua

        if self.client is None:
            await self.connect(first=True)
        self.hist.event("connected", f"connected to {self.ep.url}")
        try:
            while not self.finished():
                try:
                    if self.client is None:
                        await self.reconnect()
                    await self.cycle(stall_s)
                except asyncio.CancelledError as exc:
                    if asyncio.current_task().cancelling():
                        raise           # this task was cancelled: Ctrl-C or SIGTERM
                    await self._lost(exc)   # a request the library cancelled
                except (OSError, asyncio.TimeoutError, ConnectionError,
                        ua.UaError) as exc:
                    await self._lost(exc)
        except asyncio.CancelledError:
            await self.stop("stopped (Ctrl-C or SIGTERM)")
            raise
        except InputError as exc:     # a tag's unit the first sample contradicts: exit 2
            await self.stop(f"refused: {exc}")
            raise
        await self.stop("finished")

    async def _lost(self, exc) -> None:
        self.hist.event("lost", f"{exc.__class__.__name__}: {exc}")
        self.log(f"gtmms online: connection lost ({exc.__class__.__name__})")
        await _quiet_disconnect(self.client)
        self.client = None

    async def stop(self, why: str) -> None:
        if self.client is not None:
            try:
                if self.enable_held and "enable" in self.tags.control:
                    await asyncio.wait_for(self.writer.write(self.tags.control["enable"], False),
                                           5.0)
                    await self._write_text("reason", f"APC {why}: enable dropped")
                await self._write_text("status", "stopped")
            except Exception as exc:     # the plant is gone: nothing to hand back
                self.log(f"gtmms online: could not drop the enable ({exc.__class__.__name__})")
            await _quiet_disconnect(self.client)
            self.client = None
        self.hist.event("stopped", why)


async def _quiet_disconnect(client):
    if client is None:
        return
    try:
        await asyncio.wait_for(client.disconnect(), 3.0)
    except Exception:       # already gone
        pass


def history_row(d, s: Sample, mode: str, written: bool) -> dict:
    """The historian's row of one sample (:data:`online.historian.COLUMNS`)."""
    row = {"wall_time": s.wall_ts, "sample": s.k, "t_h": s.t_h, "mode": mode,
           "enabled": s.enabled, "written": written, "status": d.status, "reason": d.reason,
           "handback": d.handback, "drift": d.drift, "drift_alarm": d.drift_alarm}
    for m in ("power_kw", "weight_t", "p80_mm"):
        r = s.measured.get(m)
        row[m] = r.value if r else None
        row[f"{m}_status"] = r.status if r else "missing"
        row[f"{m}_source_ts"] = r.source_ts if r else None
        row[f"{m}_flag"] = d.flags.get(m, "")
    for v in ("feed_rate", "share", "speed", "water"):
        row[f"in_{v}"] = s.inputs.get(v)
        row[f"move_{v}"] = d.move.get(v)
    for e in ("filling", "holdup_t", "share", "hardness", "p80_mm", "power_kw"):
        row[f"est_{e}"] = d.estimates.get(e)
    row["est_binding"] = d.estimates.get("binding")
    row["step_status"] = d.step.get("status")
    row["step_iterations"] = d.step.get("iterations")
    row["step_solve_s"] = d.step.get("solve_time_s")
    row["step_applied"] = d.step.get("applied")
    for p in ("read", "estimate", "mpc", "write"):
        row[f"time_{p}_s"] = d.timings.get(f"{p}_s")
    return row
