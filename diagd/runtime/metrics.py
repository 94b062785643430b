"""Prometheus metrics of a running daemon (``diagd --metrics-port``), with prometheus_client.

Everything but the latency histogram is read from the session when Prometheus scrapes (a custom
collector, under the session lock for one consistent snapshot), so the frame path pays nothing
for it; the histogram is observed once per diagnosed sample. The registry is the daemon's own,
not prometheus_client's global one, plus the process collector (``process_*``). Names and
labels (docs/monitoring.md has the list, a scrape config and a Grafana panel):

``diagd_frames_accepted_total``, ``diagd_frames_rejected_total{reason}`` (the decoder's reasons,
and ``bad_datagram``: what the bus itself refused),
``diagd_counter_jumps_total``, ``diagd_samples_diagnosed_total``,
``diagd_diagnosis_latency_seconds`` (histogram), ``diagd_bus_errors_total``,
``diagd_bus_reconnects_total``, ``diagd_tx_errors_total``, ``diagd_events_total{event}``,
``diagd_reloads_total{result}``, ``diagd_dtc_status{code,bit}`` (0/1 for each ISO 14229-1 status
bit), ``diagd_dtc_status_byte{code}``, ``diagd_residual{channel}`` (filtered, scaled),
``diagd_residual_threshold{channel,bound}`` (``upper`` = +hi, ``lower`` = -lo),
``diagd_combined_residual``, ``diagd_combined_threshold``, ``diagd_detected``,
``diagd_warming_up``, ``diagd_communication_lost``, ``diagd_state{state}``,
``diagd_model_info{version,hash,preset}``.
"""

from __future__ import annotations

import errno
import threading
from collections.abc import Iterator
from typing import Any

from prometheus_client import CollectorRegistry, Histogram, ProcessCollector, start_http_server
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily, Metric
from prometheus_client.registry import Collector

from diagd.can.checks import DROP_REASONS
from diagd.dtc.status import Status
from diagd.dtc.table import decode_dtc
from diagd.errors import DiagdError
from diagd.schema import CHANNELS

LATENCY_BUCKETS = (0.0001, 0.00025, 0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25)
STATES = ("starting", "running", "no_communication", "stopping")
_BITS = tuple((b, str(b.name).lower()) for b in Status)


class MetricsError(DiagdError):
    """The metrics endpoint cannot be served (address in use, family not allowed, ...)."""


class DaemonMetrics:
    """The metrics of one daemon: its ``session``, its bus (``errors``/``reconnects`` counters of
    a `diagd.can.reconnect.ResilientBus`, read if present) and the running model's identity."""

    def __init__(
        self,
        session: Any,
        *,
        bus: Any = None,
        model_version: str = "",
        model_hash: str = "",
        preset: str = "",
        process: bool = True,
    ) -> None:
        self.session = session
        self.bus = bus
        self.registry = CollectorRegistry(auto_describe=True)
        self.latency = Histogram(
            "diagd_diagnosis_latency_seconds",
            "Time from a sample's second frame arriving to its verdict (decode, diagnosis, DTCs)",
            buckets=LATENCY_BUCKETS,
            registry=self.registry,
        )
        self._lock = threading.Lock()
        self.model = {"version": model_version, "hash": model_hash, "preset": preset}
        self.reloads = {"ok": 0, "refused": 0}
        self.registry.register(_SessionCollector(self))
        if process:
            ProcessCollector(registry=self.registry)
        self._server: Any = None
        self._thread: threading.Thread | None = None
        self.address: tuple[str, int] | None = None

    def observe_latency(self, seconds: float) -> None:
        self.latency.observe(seconds)

    def set_model(self, *, version: str, hash: str, preset: str) -> None:
        with self._lock:
            self.model = {"version": version, "hash": hash, "preset": preset}

    def count_reload(self, ok: bool) -> None:
        with self._lock:
            self.reloads["ok" if ok else "refused"] += 1

    def serve(self, port: int, address: str = "127.0.0.1") -> tuple[str, int]:
        """Serve ``/metrics`` over HTTP on ``address:port`` (port 0: any free port) in a daemon
        thread; returns the bound (address, port)."""
        try:
            server, thread = start_http_server(port, addr=address, registry=self.registry)
        except OSError as exc:
            hint = ""
            if exc.errno == errno.EAFNOSUPPORT:
                hint = (
                    " (the systemd unit allows AF_INET6 and AF_UNIX only: use "
                    'metrics_address = "::1")'
                )
            raise MetricsError(
                f"cannot serve metrics on {address} port {port}: {exc.strerror or exc}{hint}"
            ) from None
        self._server, self._thread = server, thread
        host, bound = server.server_address[:2]
        self.address = (str(host), int(bound))
        return self.address

    def close(self) -> None:
        if self._server is not None:
            self._server.shutdown()
            self._server.server_close()
            self._server = None
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None


class _SessionCollector(Collector):
    def __init__(self, metrics: DaemonMetrics) -> None:
        self.m = metrics

    def collect(self) -> Iterator[Metric]:
        m = self.m
        s = m.session
        with s.lock:
            st = s.decoder.stats
            samples, tx_errors = s.stats.samples, s.stats.tx_errors
            v, state, comm_lost = s.last_verdict, s.state, s.comm_lost
            det = s.diagnoser.detector
            records = s.dtc.records()
            events = dict(s.events.counts)
        with m._lock:
            model, reloads = dict(m.model), dict(m.reloads)

        yield _counter("diagd_frames_accepted_total", "Frames that went into a sample", st.accepted)
        rej = CounterMetricFamily(
            "diagd_frames_rejected_total", "Frames dropped, by reason", labels=["reason"]
        )
        for reason in DROP_REASONS:
            rej.add_metric([reason], st.rejected_by_reason.get(reason, 0))
        # datagrams the bus refused (udp_multicast: no frame), counted toward U0401 too
        bad = getattr(m.bus, "rejected", 0)
        rej.add_metric(["bad_datagram"], bad if isinstance(bad, int) else 0)
        yield rej
        yield _counter(
            "diagd_counter_jumps_total", "Alive-counter jumps (events, not dropped frames)",
            st.counter_jumps,
        )  # fmt: skip
        yield _counter("diagd_samples_diagnosed_total", "Samples diagnosed", samples)
        yield _counter(
            "diagd_bus_errors_total", "Bus failures (each one reopens the bus)",
            getattr(m.bus, "errors", 0),
        )  # fmt: skip
        yield _counter(
            "diagd_bus_reconnects_total", "Bus reopened after a failure",
            getattr(m.bus, "reconnects", 0),
        )  # fmt: skip
        yield _counter("diagd_tx_errors_total", "DIAG frames the bus refused", tx_errors)
        ev = CounterMetricFamily("diagd_events_total", "Events emitted, by kind", labels=["event"])
        for kind, n in sorted(events.items()):
            ev.add_metric([kind], n)
        yield ev
        rl = CounterMetricFamily(
            "diagd_reloads_total", "SIGHUP reloads, by result", labels=["result"]
        )
        for result, n in reloads.items():
            rl.add_metric([result], n)
        yield rl

        bits = GaugeMetricFamily(
            "diagd_dtc_status", "ISO 14229-1 DTC status bits (1: set)", labels=["code", "bit"]
        )
        byte = GaugeMetricFamily("diagd_dtc_status_byte", "DTC status byte", labels=["code"])
        for r in records:
            code = decode_dtc(r.dtc)[0]
            byte.add_metric([code], int(r.status))
            for bit, name in _BITS:
                bits.add_metric([code, name], 1 if r.status & bit else 0)
        yield bits
        yield byte

        res = GaugeMetricFamily(
            "diagd_residual", "Filtered scaled residual of the last sample", labels=["channel"]
        )
        thr = GaugeMetricFamily(
            "diagd_residual_threshold",
            "Detection thresholds (a channel alarms outside lower..upper)",
            labels=["channel", "bound"],
        )
        for i, ch in enumerate(CHANNELS):
            if v is not None:
                res.add_metric([ch], float(v.residuals[i]))
            thr.add_metric([ch, "upper"], float(det.hi[i]))
            thr.add_metric([ch, "lower"], -float(det.lo[i]))
        yield res
        yield thr
        if v is not None:
            yield _gauge("diagd_combined_residual", "Combined residual (eq. 9)", v.combined)
            yield _gauge("diagd_detected", "1 while a fault is detected", int(v.detected))
            yield _gauge("diagd_warming_up", "1 while the model settles", int(v.warming_up))
        yield _gauge("diagd_combined_threshold", "Combined residual threshold", det.combined)
        yield _gauge("diagd_communication_lost", "1 while the engine is silent", int(comm_lost))
        sf = GaugeMetricFamily("diagd_state", "Session state (1: current)", labels=["state"])
        for name in STATES:
            sf.add_metric([name], 1 if state == name else 0)
        yield sf
        info = GaugeMetricFamily(
            "diagd_model_info", "The running model", labels=["version", "hash", "preset"]
        )
        info.add_metric([model["version"], model["hash"], model["preset"]], 1)
        yield info


def _counter(name: str, doc: str, value: float) -> CounterMetricFamily:
    return CounterMetricFamily(name.removesuffix("_total"), doc, value=value)


def _gauge(name: str, doc: str, value: float) -> GaugeMetricFamily:
    return GaugeMetricFamily(name, doc, value=value)
