"""The virtual plant: the mill model run as a plant behind an OPC UA server (issue 23 item 1).

``gtmms plant CONFIG --scenario NAME|FILE --serve opc.tcp://127.0.0.1:PORT --speed N``.  The
plant side of the closed-loop study (:class:`ocp.closed_loop.ClosedLoop`: the same
Simulator on the full model, the same scenario disturbances, the same noise draws in the same
order from the scenario's seed), so that a controller online against it sees what the
controller of ``gtmms mpc`` sees.  Each sample (``sample_min`` of plant time,
``sample_min x 60 / speed`` seconds of wall time):

1. the measured tags are published with the scenario's noise: power (kW), mill weight (t)
   and a bearing pressure (kPa, :data:`BEARING_KPA_PER_T` x weight + :data:`BEARING_TARE_KPA`)
   and the product P80 from the particle-size analyser in micrometres (after its dead time,
   ``--p80-dead-time-min``; before the first analysis the tag is Bad, WaitingForInitialData),
   for a circuit with a sump its volume (m3, no noise), each with a status code and a source
   timestamp; the unmeasured disturbances (the hard
   ore's share, the hardness factor) and the true filling under ``Plant.Truth``;
2. the clock tags (``Plant.Clock.Sample``, ``Plant.Clock.Hours``) are advanced last, so a
   client that sees a new sample number reads that sample's values;
3. after the sample's wall time (and, with ``--sync``, once the client has acknowledged the
   sample on ``Plant.APC.Ack``, at most ``--sync-timeout-s``), the set-points in force
   (``Plant.SP.*``, writable: feed rate t/h, hard-ore share, speed fraction of critical, water
   t/t) drive the plant over the sample.

Faults for tests and operator training (``--fault TAG:KIND:FROM_H-TO_H``): TAG one of
power, weight, p80, bearing, sump; KIND ``bad`` (status BadSensorFailure), ``uncertain``
(UncertainLastUsableValue), ``nan`` (Good status, NaN value), ``frozen`` (the value at the
start of the fault, fresh timestamps), ``stale`` (not updated at all: the old timestamp).

The operator's tags: ``Plant.Control.Enable`` (Boolean: the APC may write set-points;
``--enable`` sets it at the start), ``Plant.APC.*`` (what the online client writes: heartbeat,
status, reason, estimates, advisory set-points).  Node ids are ``ns=2;s=<name>``
(:data:`NODES`); examples/online/TAGS.toml maps them.
"""

from __future__ import annotations

import asyncio
import csv
import math
import sys
import time
from dataclasses import dataclass, field
from datetime import datetime, timezone

import numpy as np

from gtmms_casadi.errors import InputError

NAMESPACE = "urn:gtmms-casadi:virtual-plant"
BEARING_KPA_PER_T = 10.0     # synthetic load cell: kPa per t of charge
BEARING_TARE_KPA = 500.0     # the empty mill's bearing pressure
FAULT_KINDS = ("bad", "uncertain", "nan", "frozen", "stale")
FAULT_TAGS = {"power": "Plant.PV.Power", "weight": "Plant.PV.Weight", "p80": "Plant.PV.P80",
              "bearing": "Plant.PV.BearingPressure", "sump": "Plant.PV.SumpVolume"}

#: name -> (kind, writable, description with unit)
NODES = {
    "Plant.Clock.Sample": ("int", False, "sample counter"),
    "Plant.Clock.Hours": ("double", False, "plant time, h"),
    "Plant.PV.Power": ("double", False, "mill power, kW"),
    "Plant.PV.Weight": ("double", False, "mill weight (charge), t"),
    "Plant.PV.BearingPressure": ("double", False, "bearing pressure, kPa"),
    "Plant.PV.P80": ("double", False, "product P80 (analyser), um"),
    "Plant.PV.SumpVolume": ("double", False, "sump volume, m3 (a circuit with a sump; "
                                             "else Bad, NotSupported)"),
    "Plant.SP.FeedRate": ("double", True, "fresh feed set-point, t/h"),
    "Plant.SP.HardShare": ("double", True, "hard-ore share set-point (feeder), fraction"),
    "Plant.SP.Speed": ("double", True, "mill speed set-point, fraction of critical"),
    "Plant.SP.Water": ("double", True, "feed water set-point, t water per t ore"),
    "Plant.Truth.HardShare": ("double", False, "true hard-ore share (unmeasured)"),
    "Plant.Truth.Hardness": ("double", False, "true hardness factor on E_top (unmeasured)"),
    "Plant.Truth.Filling": ("double", False, "true filling (unmeasured), fraction"),
    "Plant.Control.Enable": ("bool", True, "APC enable"),
    "Plant.APC.Ack": ("int", True, "sample acknowledged by the APC (--sync)"),
    "Plant.APC.Heartbeat": ("int", True, "APC watchdog counter"),
    "Plant.APC.Status": ("string", True, "APC status"),
    "Plant.APC.Reason": ("string", True, "why the APC holds or handed back"),
    "Plant.APC.Mode": ("string", True, "APC mode"),
    "Plant.APC.Advisory.FeedRate": ("double", True, "advised feed, t/h"),
    "Plant.APC.Advisory.HardShare": ("double", True, "advised share"),
    "Plant.APC.Advisory.Speed": ("double", True, "advised speed"),
    "Plant.APC.Advisory.Water": ("double", True, "advised water"),
    "Plant.APC.Est.Filling": ("double", True, "estimated filling"),
    "Plant.APC.Est.Holdup": ("double", True, "estimated hold-up, t"),
    "Plant.APC.Est.HardShare": ("double", True, "estimated share"),
    "Plant.APC.Est.Hardness": ("double", True, "estimated hardness factor"),
    "Plant.APC.Est.P80": ("double", True, "predicted P80, mm"),
    "Plant.APC.Est.Power": ("double", True, "predicted power, kW"),
    "Plant.APC.Est.Binding": ("string", True, "the limit that binds"),
    "Plant.APC.Est.Drift": ("double", True, "drift indicator (CUSUM / threshold)"),
    "Plant.APC.Est.DriftAlarm": ("bool", True, "recalibrate advised"),
    "Plant.APC.Limit.Filling": ("double", True, "filling limit in force"),
    "Plant.APC.Limit.P80": ("double", True, "product P80 limit in force, mm"),
    "Plant.APC.Limit.Power": ("double", True, "power limit in force, kW"),
}


def node_id(name: str) -> str:
    return f"ns=2;s={name}"


@dataclass(frozen=True)
class Fault:
    """One injected fault: tag (:data:`FAULT_TAGS`), kind (:data:`FAULT_KINDS`), [t0, t1) h."""

    tag: str
    kind: str
    t0_h: float
    t1_h: float

    def active(self, t_h: float) -> bool:
        return self.t0_h <= t_h < self.t1_h


def parse_fault(text: str) -> Fault:
    """``TAG:KIND:FROM_H-TO_H`` (InputError naming --fault)."""
    try:
        tag, kind, span = text.split(":")
        t0, t1 = (float(v) for v in span.split("-"))
    except ValueError:
        raise InputError(f"--fault {text!r}: expected TAG:KIND:FROM_H-TO_H, e.g. "
                         "power:bad:0.5-0.75") from None
    if tag not in FAULT_TAGS:
        raise InputError(f"--fault {text!r}: TAG one of {sorted(FAULT_TAGS)}, got {tag!r}")
    if kind not in FAULT_KINDS:
        raise InputError(f"--fault {text!r}: KIND one of {FAULT_KINDS}, got {kind!r}")
    if not (0 <= t0 < t1 and math.isfinite(t1)):
        raise InputError(f"--fault {text!r}: need 0 <= FROM_H < TO_H, got {t0}-{t1}")
    return Fault(tag, kind, t0, t1)


@dataclass
class PlantState:
    """The plant between samples: the state, the inputs in force and the noise generator."""

    x: np.ndarray
    k: int = 0
    t_h: float = 0.0
    rng: np.random.Generator | None = None
    frozen: dict = field(default_factory=dict)      # tag -> value held by a frozen fault
    p80_queue: list = field(default_factory=list)   # (t_h, value) awaiting the dead time


class VirtualPlant:
    """The plant model stepped by sample (no OPC UA here; :func:`serve` publishes it).

    ``loop``: the closed-loop study's machinery (:class:`ocp.closed_loop.ClosedLoop`) whose
    plant side is reused: :meth:`ClosedLoop.truth`, :meth:`ClosedLoop.p_at`, its simulator
    step and initial steady state ``x0`` at ``feed0`` and the scenario's starting share."""

    def __init__(self, loop, *, p80_dead_time_min: float = 0.0, faults=()):
        self.loop = loop
        self.sc = sc = loop.sc
        if p80_dead_time_min < 0 or not math.isfinite(p80_dead_time_min):
            raise InputError(f"--p80-dead-time-min must be a finite number >= 0, got "
                             f"{p80_dead_time_min}")
        self.dead_h = p80_dead_time_min / 60.0
        self.faults = list(faults)
        self.sig = np.array([sc.sigmas[k] for k in ("power_kw", "weight_t", "p80_mm")])
        self.state = PlantState(x=loop.x0.copy(), rng=np.random.default_rng(sc.seed))
        #: the set-points in force (model units)
        self.setpoints = {"feed_rate": loop.feed0, "share": sc.share_start,
                          "speed": loop.speed, "water": loop.water_ratio}
        o = loop.plant.evaluate_outputs(loop.x0, loop.inputs(loop.feed0, sc.share_start), loop.p)
        self.has_sump = "sump_volume_m3" in o and np.size(o["sump_volume_m3"]) > 0

    def true_share(self, t_h: float) -> float:
        sc = self.sc
        return sc.share_at(t_h) if sc.mode == "disturbance" else self.setpoints["share"]

    def measure(self) -> dict:
        """This sample's truth and measurements (the closed loop's draw: 3 normals)."""
        st, sp = self.state, self.setpoints
        t = st.t_h
        truth = self.loop.truth(st.x, sp["feed_rate"], self.true_share(t), sp["speed"],
                                sp["water"], self.loop.p_at(t))
        y = np.array([truth["power_kw"], truth["weight_t"], truth["p80_mm"]])
        y_meas = y + self.sig * st.rng.standard_normal(3)
        st.p80_queue.append((t, float(y_meas[2])))
        p80 = None
        while st.p80_queue and st.p80_queue[0][0] <= t - self.dead_h + 1e-9:
            p80 = st.p80_queue.pop(0)[1]
        if p80 is None and self.dead_h == 0:
            p80 = float(y_meas[2])
        self._p80_last = p80 if p80 is not None else getattr(self, "_p80_last", None)
        return {"truth": truth, "power_kw": float(y_meas[0]), "weight_t": float(y_meas[1]),
                "p80_mm": self._p80_last, "share": self.true_share(t),
                "hardness": float(self.sc.hardness_at(t)), "sump_m3": self._sump(t)}

    def _sump(self, t: float) -> float | None:
        """The circuit's sump volume (m3; the model's output, no noise: the scenario gives
        none), None for a mill alone.  Outside the closed loop's noise draws."""
        if not self.has_sump:
            return None
        st, sp = self.state, self.setpoints
        o = self.loop.plant.evaluate_outputs(
            st.x, self.loop.inputs(sp["feed_rate"], self.true_share(t), speed=sp["speed"],
                               water=sp["water"]), self.loop.p_at(t))
        return float(np.sum(o["sump_volume_m3"]))

    def advance(self) -> None:
        """The plant over one sample at the set-points in force (the closed loop's step)."""
        st, sp = self.state, self.setpoints
        t = st.t_h
        u = self.loop.inputs(sp["feed_rate"], self.true_share(t), speed=sp["speed"],
                         water=sp["water"])
        st.x = self.loop.plant_step(st.x, u, t, "virtual plant", self.loop.p_at(t))
        st.k += 1
        st.t_h = st.k * self.loop.dt_h

    def fault(self, tag: str) -> str | None:
        for f in self.faults:
            if f.tag == tag and f.active(self.state.t_h):
                return f.kind
        return None


# ------------------------------------------------------------------ the OPC UA side
async def build_server(endpoint: str, security=None):
    """An asyncua Server at ``endpoint`` with the :data:`NODES` (namespace index 2); returns
    (server, {name: node})."""
    from asyncua import Server, ua

    server = Server(user_manager=security.user_manager() if security else None)
    await server.init()
    server.set_endpoint(endpoint)
    server.set_server_name("gtmms virtual plant")
    if security is not None:
        await security.apply_to_server(server)
    else:
        server.set_security_policy([ua.SecurityPolicyType.NoSecurity])
    idx = await server.register_namespace(NAMESPACE)
    if idx != 2:
        raise RuntimeError(f"namespace index {idx}, expected 2")
    folder = await server.nodes.objects.add_folder(ua.NodeId("Plant", idx), "Plant")
    nodes = {}
    vt = {"int": (0, ua.VariantType.Int64), "double": (0.0, ua.VariantType.Double),
          "bool": (False, ua.VariantType.Boolean), "string": ("", ua.VariantType.String)}
    for name, (kind, writable, desc) in NODES.items():
        value, vtype = vt[kind]
        var = await folder.add_variable(ua.NodeId(name, idx), name, ua.Variant(value, vtype))
        if writable:
            await var.set_writable()
        nodes[name] = var
    return server, nodes


def _dv(value, vtype, status=None, ts=None):
    from asyncua import ua

    return ua.DataValue(ua.Variant(value, vtype),
                        StatusCode=ua.StatusCode(status if status is not None
                                                  else ua.StatusCodes.Good),
                        SourceTimestamp=ts or datetime.now(timezone.utc))


class PlantServer:
    """The virtual plant on its server: :meth:`publish`, :meth:`read_setpoints`, :meth:`run`."""

    SP_NODES = {"feed_rate": "Plant.SP.FeedRate", "share": "Plant.SP.HardShare",
                "speed": "Plant.SP.Speed", "water": "Plant.SP.Water"}

    def __init__(self, plant: VirtualPlant, server, nodes, *, speed: float, sync: bool,
                 sync_timeout_s: float, record=None, log=print):
        self.plant, self.server, self.nodes = plant, server, nodes
        self.period_s = plant.sc.sample_min * 60.0 / speed
        self.sync, self.sync_timeout_s = sync, sync_timeout_s
        self.record, self.log = record, log

    async def write(self, name, value, vtype, status=None):
        await self.server.write_attribute_value(self.nodes[name].nodeid,
                                                _dv(value, vtype, status))

    async def init_setpoints(self, enable: bool):
        from asyncua import ua

        for key, name in self.SP_NODES.items():
            await self.write(name, float(self.plant.setpoints[key]), ua.VariantType.Double)
        await self.write("Plant.Control.Enable", bool(enable), ua.VariantType.Boolean)
        await self.write("Plant.APC.Ack", -1, ua.VariantType.Int64)     # nothing acknowledged

    async def _publish_pv(self, tag: str, value):
        """One measured tag with its fault (if any) applied."""
        from asyncua import ua

        name = FAULT_TAGS[tag]
        kind = self.plant.fault(tag)
        frozen = self.plant.state.frozen
        if kind != "frozen":
            frozen.pop(tag, None)
        if kind == "stale":
            return
        if value is None:
            await self.write(name, float("nan"), ua.VariantType.Double,
                             ua.StatusCodes.BadWaitingForInitialData)
            return
        status = None
        if kind == "bad":
            status = ua.StatusCodes.BadSensorFailure
        elif kind == "uncertain":
            status = ua.StatusCodes.UncertainLastUsableValue
        elif kind == "nan":
            value = float("nan")
        elif kind == "frozen":
            value = frozen.setdefault(tag, value)
        await self.write(name, float(value), ua.VariantType.Double, status)

    async def publish(self, m: dict):
        """The sample's measurements and truth, then its clock (see the module docstring)."""
        from asyncua import ua

        st = self.plant.state
        await self._publish_pv("power", m["power_kw"])
        await self._publish_pv("weight", m["weight_t"])
        await self._publish_pv("bearing", BEARING_TARE_KPA + BEARING_KPA_PER_T * m["weight_t"])
        await self._publish_pv("p80", None if m["p80_mm"] is None else 1000.0 * m["p80_mm"])
        if m["sump_m3"] is None:
            await self.write("Plant.PV.SumpVolume", float("nan"), ua.VariantType.Double,
                             ua.StatusCodes.BadNotSupported)
        else:
            await self._publish_pv("sump", m["sump_m3"])
        D = ua.VariantType.Double
        await self.write("Plant.Truth.HardShare", float(m["share"]), D)
        await self.write("Plant.Truth.Hardness", float(m["hardness"]), D)
        await self.write("Plant.Truth.Filling", float(m["truth"]["filling"]), D)
        await self.write("Plant.Clock.Hours", float(st.t_h), D)
        await self.write("Plant.Clock.Sample", int(st.k), ua.VariantType.Int64)

    async def read_setpoints(self):
        """The set-points in force; a non-finite one (a bad write) is refused: the last kept."""
        for key, name in self.SP_NODES.items():
            v = self.server.read_attribute_value(self.nodes[name].nodeid).Value.Value
            if isinstance(v, (int, float)) and math.isfinite(v):
                self.plant.setpoints[key] = float(v)
            else:
                self.log(f"gtmms plant: set-point {name} = {v!r} refused (kept "
                         f"{self.plant.setpoints[key]})")

    async def _wait_for_ack(self, k: int):
        t_end = time.monotonic() + self.sync_timeout_s
        node = self.nodes["Plant.APC.Ack"].nodeid
        while time.monotonic() < t_end:
            if self.server.read_attribute_value(node).Value.Value >= k:
                return True
            await asyncio.sleep(0.005)
        self.log(f"gtmms plant: sample {k} not acknowledged within {self.sync_timeout_s} s "
                 "(--sync-timeout-s): advancing")
        return False

    async def run(self, hours: float):
        """Samples until ``hours`` of plant time, then keep serving the last values."""
        plant = self.plant
        n = int(round(hours * 60.0 / plant.sc.sample_min))
        while True:
            t_wall = time.monotonic()
            m = plant.measure()
            await self.publish(m)
            self._record(m)
            if plant.state.k >= n:
                break
            await asyncio.sleep(max(0.0, self.period_s - (time.monotonic() - t_wall)))
            if self.sync:
                await self._wait_for_ack(plant.state.k)
            await self.read_setpoints()
            await asyncio.to_thread(plant.advance)
        self.log(f"gtmms plant: scenario ended at {plant.state.t_h:.3f} h; serving the last "
                 "values until stopped")
        while True:
            await asyncio.sleep(3600)

    def _record(self, m):
        if self.record is None:
            return
        st, sp = self.plant.state, self.plant.setpoints
        row = [st.k, st.t_h, sp["feed_rate"], sp["share"], sp["speed"], sp["water"],
               m["share"], m["hardness"], m["truth"]["filling"], m["truth"]["power_kw"],
               m["truth"]["weight_t"], m["truth"]["p80_mm"]]
        self.record.writerow(row)
        self._record_file.flush()

    def open_record(self, path):
        self._record_file = open(path, "w", newline="")
        self.record = csv.writer(self._record_file)
        self.record.writerow(["sample", "t_h", "feed_tph", "share_setpoint", "speed", "water",
                              "share", "hardness", "filling", "power_kw", "weight_t",
                              "p80_mm"])


async def serve(loop, endpoint: str, *, speed: float, hours: float, sync: bool = False,
                sync_timeout_s: float = 120.0, enable: bool = False, faults=(),
                p80_dead_time_min: float = 0.0, record=None, security=None, ready=None):
    """Run the virtual plant on ``endpoint`` until cancelled; ``ready(url)`` once serving."""
    plant = VirtualPlant(loop, p80_dead_time_min=p80_dead_time_min, faults=faults)
    server, nodes = await build_server(endpoint, security)
    ps = PlantServer(plant, server, nodes, speed=speed, sync=sync,
                     sync_timeout_s=sync_timeout_s,
                     log=lambda s: print(s, file=sys.stderr, flush=True))
    if record:
        ps.open_record(record)
    async with server:
        await ps.init_setpoints(enable)
        url = endpoint
        try:   # the port actually bound (endpoint port 0: the system's choice)
            port = server.bserver._server.sockets[0].getsockname()[1]
            url = endpoint.rsplit(":", 1)[0] + f":{port}"
        except (AttributeError, IndexError):
            pass
        if ready:
            ready(url)
        await ps.run(hours)


def run_in_process(plant: VirtualPlant, ctrl, samples: int, enabled: bool = True) -> list:
    """The virtual plant and an :class:`online.controller.OnlineController` in one process,
    no network: each sample's measurements as Good readings, the decision's move applied
    when it is written.  The decisions, for studies and tests of the controller's logic."""
    from .controller import Reading, Sample

    out = []
    for _ in range(samples):
        m = plant.measure()
        now = time.time()
        readings = {k: Reading(m[k], True, "Good", now) for k in ("power_kw", "weight_t",
                                                                   "p80_mm")}
        s = Sample(plant.state.k, plant.state.t_h, readings, dict(plant.setpoints), enabled,
                   wall_ts=now)
        d = ctrl.step(s)
        d.truth = {**m["truth"], "hardness": m["hardness"], "share": m["share"]}
        out.append(d)
        if d.write:
            plant.setpoints.update(d.move)
        if d.handback:
            enabled = False
        plant.advance()
    return out
