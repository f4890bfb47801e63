"""foxglove: the live instrument in the Foxglove app, through the Foxglove SDK's WebSocket
server (Foxglove -> Open connection -> Foxglove WebSocket -> ws://localhost:8765).

python -m services.foxglove --help     (or: afm foxglove --help)

Channels (topic: "/" + the Zenoh key it comes from, and a view name where it is one; <i>
is the instrument):

- /afm/<i>/raw/envelope, afm.view.DeflectionEnvelope (JSON): min/max/mean deflection per
  1 ms of sample time, of at most 250 chunks a second
- /afm/<i>/periods/response, afm.view.FrequencyResponse (JSON): amplitude, minimum,
  harmonics averaged over one drive frequency, at most one point per 10 ms of sample time
  (and per sweep step)
- /afm/<i>/modes/flags, afm.view.ModeFlags (JSON): the last window of each Modes batch,
  at most 20 a second
- /afm/<i>/maps/<map>, foxglove.RawImage (protobuf, rgb8): while a sample is scanned,
  per-pixel maps (amplitude, h6, h17, drive, mode2) about once a second, from the truth
  and the periods; /afm/<i>/maps/legend, afm.view.MapLegend (JSON): their value ranges
- /afm/<i>/alerts, afm.Alert (JSON, bytes as published): every alert
- /afm/<i>/log, foxglove.Log (protobuf, for the Log panel): alerts, run start and stop,
  service state changes
- /afm/<i>/status/<service>, afm.Status (JSON, bytes as published): every service's beat

It never slows the instrument: Zenoh's threads only count a payload and put it in a
bounded queue of its stream (past a stream's rate cap it is thinned, past the queue's
size dropped; nothing is decoded there); this process's main thread decodes, reduces
(afm_core/foxglove_views.py) and logs to the SDK, whose server drops a slow client's
oldest data itself. A view no Foxglove client subscribes to is not even received: the
bridge subscribes to its Zenoh stream only while a client watches it (:data:`FOLLOWED`);
a payload that still arrives unwatched is counted ``<stream>_unwatched`` and left. A bad
payload is counted ``rejected_<stream>_<reason>`` and skipped. Every count is in
status/foxglove; docs/foxglove.md has the measured costs.
"""

from __future__ import annotations

import argparse
import logging
import sys
import threading
import time
from collections import Counter, deque
from collections.abc import Callable
from pathlib import Path
from typing import Annotated

import foxglove
from foxglove.channels import LogChannel, RawImageChannel
from foxglove.messages import Log, LogLevel, RawImage, Timestamp
from foxglove.websocket import ServerListener
from pydantic import BaseModel, ConfigDict, Field

from afm_core import foxglove_views as views
from afm_core import keys
from afm_core import messages as m
from afm_core.transport import Session, TransportConfig, port_holder
from services._runner import RejectLog, StatusBeat, Stopper, add_transport_args, service_cli
from services._settings import add_settings, settings_of
from services.alerts import alert_line

log = logging.getLogger("afm.foxglove")
SERVICE = "foxglove"
EXIT_CONFIG = 2

MIB = 1 << 20
#: stream -> the key names it takes, and the bytes its queue holds at most (raw: 1/4 s
#: of the 25 MS/s test stream, 64 ms of 250 MS/s; what the bridge's thread could not
#: take by then is dropped)
STREAMS: dict[str, tuple[tuple[str, ...], int]] = {
    "raw": ((keys.RAW,), 32 * MIB),
    "periods": ((keys.PERIODS,), 8 * MIB),
    "truth": ((keys.TRUTH,), 1 * MIB),
    "modes": ((keys.MODES,), 4 * MIB),
    "alerts": ((keys.ALERTS,), 1 * MIB),
    "run": ((keys.RUN_START, keys.RUN_STOP), 1 * MIB),
    "status": ((f"{keys.STATUS}/*",), 1 * MIB),
}


#: the streams reduced to views: subscribed to only while a client watches the view
#: (periods: the frequency response or a map). The truth is taken always (one a pixel or
#: sweep step): a map watched later still knows the pixel under the tip
FOLLOWED = ("raw", "periods", "modes")
#: seconds after a run stops that its maps may still change (the featurizer's last periods)
MAPS_LINGER_S = 2.0


class BridgeSettings(BaseModel):
    """What the bridge serves and how much it takes of each stream."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    host: Annotated[str, Field(description="Address the WebSocket server binds")] = "127.0.0.1"
    port: Annotated[int, Field(description="WebSocket port (0: any free one)", ge=0, le=65535)] = (
        8765
    )
    envelope_hz: Annotated[
        float, Field(description="Deflection buckets per second of sample time", gt=0, le=1e5)
    ] = 1000.0
    raw_max_hz: Annotated[
        float, Field(description="Raw chunks decoded per second at most", gt=0)
    ] = 250.0
    response_hz: Annotated[
        float, Field(description="Frequency-response points per second of sample time", gt=0)
    ] = 100.0
    periods_max_hz: Annotated[
        float, Field(description="Periods messages decoded per second at most", gt=0)
    ] = 250.0
    modes_max_hz: Annotated[
        float, Field(description="Modes messages shown per second at most", gt=0)
    ] = 20.0
    maps_hz: Annotated[
        float, Field(description="Map frames per second while a sample is scanned", gt=0, le=10)
    ] = 1.0
    max_services: Annotated[
        int, Field(description="Status channels at most (one per service name heard)", ge=1)
    ] = 32

    def gates(self) -> dict[str, float]:
        """stream -> its rate cap, payloads per second (the others are not thinned)."""
        return {"raw": self.raw_max_hz, "periods": self.periods_max_hz, "modes": self.modes_max_hz}


class Intake:
    """Where Zenoh's threads leave payloads: one queue a stream, bounded in bytes. ``put``
    never blocks and never decodes: it counts each payload once as ``unwatched`` (no
    client looks at its view), ``thinned`` (over the stream's rate cap), ``dropped`` (its
    queue full: the bridge's thread fell behind) or ``queued``."""

    def __init__(self, settings: BridgeSettings) -> None:
        self.lock = threading.Lock()
        self.counters: Counter[str] = Counter()
        self.queues: dict[str, deque[tuple[str, bytes]]] = {s: deque() for s in STREAMS}
        self.caps = {s: cap for s, (_, cap) in STREAMS.items()}
        self.queued_bytes = dict.fromkeys(STREAMS, 0)
        self.gates = {s: views.RateGate(rate) for s, rate in settings.gates().items()}
        #: streams whose view some client subscribes to (the bridge's thread sets them)
        self.watched = dict.fromkeys(STREAMS, True)

    def taker(self, stream: str) -> Callable[[str, bytes], None]:
        def put(key: str, payload: bytes) -> None:
            self.put(stream, key, payload)

        return put

    def put(self, stream: str, key: str, payload: bytes) -> None:
        with self.lock:
            c = self.counters
            c[f"{stream}_received"] += 1
            if not self.watched[stream]:
                c[f"{stream}_unwatched"] += 1
                return
            gate = self.gates.get(stream)
            if gate is not None and not gate.take(time.monotonic()):
                c[f"{stream}_thinned"] += 1
                return
            if self.queued_bytes[stream] + len(payload) > self.caps[stream]:
                c[f"{stream}_dropped"] += 1
                return
            c[f"{stream}_queued"] += 1
            self.queues[stream].append((key, payload))
            self.queued_bytes[stream] += len(payload)

    def take(self, stream: str) -> list[tuple[str, bytes]]:
        with self.lock:
            q = self.queues[stream]
            out = list(q)
            q.clear()
            self.queued_bytes[stream] = 0
            return out

    def snapshot(self) -> tuple[dict[str, int], dict[str, float]]:
        """(counters, gauges: each queue's depth now)."""
        with self.lock:
            depth = {f"queue_{s}": float(len(q)) for s, q in self.queues.items()}
            return dict(self.counters), depth


class Watchers(ServerListener):
    """Which Foxglove clients subscribe to what (the SDK calls it from its threads)."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.subs: set[tuple[int, int]] = set()  # (client id, channel id)

    def on_subscribe(self, client, channel) -> None:
        with self.lock:
            self.subs.add((client.id, channel.id))

    def on_unsubscribe(self, client, channel) -> None:
        with self.lock:
            self.subs.discard((client.id, channel.id))

    def gauges(self) -> dict[str, float]:
        with self.lock:
            return {
                "clients": float(len({c for c, _ in self.subs})),
                "subscriptions": float(len(self.subs)),
            }


def topic(instrument: str, name: str) -> str:
    """A Foxglove topic: "/" + the Zenoh key of ``name`` (a key name, and a view's)."""
    return "/" + keys.key(instrument, name)


def json_schema(cls: type[m.Message]) -> dict:
    """A message type's JSON Schema, titled with its schema name."""
    return {**cls.model_json_schema(), "title": cls.SCHEMA}


def sweep_text(sweep) -> str:
    """A RunStart's sweep in words (its config is the network's: any shape)."""
    try:
        return (
            f", sweep {sweep['start_hz']:.0f}-{sweep['stop_hz']:.0f} Hz in steps of "
            f"{sweep['step_hz']:g} Hz, {1e3 * sweep['dwell_s']:g} ms each, {sweep['direction']}"
        )
    except (TypeError, KeyError, ValueError):
        return ""


def _stamp(t_ns: int) -> Timestamp:
    return Timestamp(sec=t_ns // 1_000_000_000, nsec=t_ns % 1_000_000_000)


class Bridge:
    """The bridge's thread: decode what the intake holds, reduce it to the views, log
    them to the SDK's channels. One ``step`` empties every queue."""

    def __init__(
        self,
        settings: BridgeSettings,
        instrument: str,
        intake: Intake,
        context: foxglove.Context,
    ) -> None:
        self.settings = settings
        self.instrument = instrument
        #: set by the service: subscribe to a view's stream (True) or let it go (False)
        self.follow: Callable[[str, bool], None] | None = None
        self.intake = intake
        self.context = context
        self.lock = threading.Lock()
        self.counters: Counter[str] = Counter()
        self.envelope = views.Envelope(settings.envelope_hz)
        self.response = views.Response(settings.response_hz)
        self.reducers = {"raw": self.envelope, "periods": self.response}
        self.maps = views.ScanMaps()
        #: whether a client watches each followed stream's own view (raw, periods, modes)
        self.shown = dict.fromkeys(FOLLOWED, True)
        self.maps_watched = True
        self._now = 0.0  # the step's monotonic time
        self._maps_next = 0.0  # no map frame before (monotonic s)
        self._maps_until = 0.0  # a stopped run's maps are sent until then

        def channel(name: str, schema: dict, source: str, what: str) -> foxglove.Channel:
            meta = {"zenoh_key": keys.key(instrument, source), "view": what}
            return foxglove.Channel(name, schema=schema, context=context, metadata=meta)

        self.channels = {
            "raw": channel(
                views.view_topic(instrument, keys.RAW),
                views.DeflectionEnvelope.json_schema(),
                keys.RAW,
                f"min/max per {1e3 / settings.envelope_hz:g} ms of sample time, of at most "
                f"{settings.raw_max_hz:g} chunks/s",
            ),
            "periods": channel(
                views.view_topic(instrument, keys.PERIODS),
                views.FrequencyResponse.json_schema(),
                keys.PERIODS,
                f"means over one drive frequency, per {1e3 / settings.response_hz:g} ms of "
                "sample time at most",
            ),
            "modes": channel(
                views.view_topic(instrument, keys.MODES),
                views.ModeFlagsView.json_schema(),
                keys.MODES,
                f"last window of each batch, at most {settings.modes_max_hz:g}/s",
            ),
            "alerts": channel(
                topic(instrument, keys.ALERTS), json_schema(m.Alert), keys.ALERTS, "as published"
            ),
        }
        maps_source = f"{keys.key(instrument, keys.TRUTH)}, {keys.key(instrument, keys.PERIODS)}"
        self.map_channels = {
            name: RawImageChannel(
                views.map_topic(instrument, name),
                context=context,
                metadata={
                    "zenoh_key": maps_source,
                    "view": f"{what} ({unit}); rgb8 viridis, grey: no data; its range in "
                    "the frame id and maps/legend",
                },
            )
            for name, (what, unit) in views.MAP_NAMES.items()
        }
        self.legend_channel = channel(
            views.map_topic(instrument, "legend"),
            views.MapLegend.json_schema(),
            keys.TRUTH,
            "the maps' value ranges, with each frame",
        )
        self.log_channel = LogChannel(
            topic(instrument, "log"),
            context=context,
            metadata={"view": "alerts, run start/stop, service state changes"},
        )
        self.status: dict[str, foxglove.Channel] = {}
        self.states: dict[str, str] = {}
        self.rejects = RejectLog(log, "payload")

    # --- counting ---------------------------------------------------------------------

    def count(self, name: str, n: int = 1) -> None:
        with self.lock:
            self.counters[name] += n

    def reject(self, stream: str, reason: str, detail: str = "") -> None:
        self.count(f"rejected_{stream}_{reason}")
        self.rejects(f"{stream} {reason}", detail)

    def snapshot(self) -> dict[str, int]:
        with self.lock:
            return dict(self.counters)

    # --- the loop ---------------------------------------------------------------------

    def watch(self) -> None:
        """Tell the intake which reduced streams a client looks at now; a view nobody
        looks at any more forgets its open point (it would be stale when looked at).
        Periods are taken while the frequency response or a map is watched."""
        self.maps_watched = self.legend_channel.has_sinks() or any(
            ch.has_sinks() for ch in self.map_channels.values()
        )
        for stream in FOLLOWED:
            shown = self.channels[stream].has_sinks()
            view = self.reducers.get(stream)
            if view is not None and self.shown[stream] and not shown:
                view.flush()
            self.shown[stream] = shown
            now = shown or (stream == "periods" and self.maps_watched)
            self.intake.watched[stream] = now
            if self.follow is not None:
                self.follow(stream, now)

    def step(self, now: float | None = None) -> int:
        """Handle everything queued; the number of payloads handled. ``now``: monotonic
        seconds (the maps' clock; None: time.monotonic())."""
        self._now = time.monotonic() if now is None else now
        self.watch()
        done = 0
        for stream, handle in (
            ("status", self.on_status),
            ("alerts", self.on_alert),
            ("modes", self.on_modes),
            ("truth", self.on_truth),  # before the periods: their pixels' spans
            ("periods", self.on_periods),
            ("raw", self.on_raw),
            ("run", self.on_run),  # last: a run/stop sends the points its data completed
        ):
            for key, payload in self.intake.take(stream):
                done += 1
                try:
                    handle(key, payload)
                except m.MessageError as exc:
                    self.reject(stream, exc.reason, str(exc))
                except ValueError as exc:  # a view that cannot be made of it (pydantic)
                    self.reject(stream, "unshowable", str(exc))
                except Exception as exc:  # one payload never ends the bridge
                    log.exception("%s payload on %s", stream, key)
                    self.reject(stream, "error", repr(exc))
        for name, n in self.maps.take_counts().items():
            self.count(f"maps_{name}", n)
        self.publish_maps()
        return done

    def serve(self, stopper: Stopper, every_s: float = 0.02) -> None:
        """Step every ``every_s`` until stopped: payloads in batches, not a wake-up for
        each (20 ms later on a screen is not seen)."""
        while not stopper.wait(every_s):
            self.step()
        self.step()

    # --- publishing -------------------------------------------------------------------

    def publish(self, stream: str, points: list[views.Point]) -> None:
        ch = self.channels[stream]
        for t_ns, point in points:
            ch.log(point.model_dump_json().encode(), log_time=t_ns)
        if points:
            self.count(f"published_{stream}", len(points))

    def publish_maps(self, final: bool = False) -> None:
        """A frame of every map and its legend: about ``maps_hz`` a second while a sample
        is scanned and the maps changed (``final``: now, at a run's stop), for
        MAPS_LINGER_S after its stop; never when no sample is scanned or nobody watches."""
        maps, now = self.maps, self._now
        if not (maps.is_scan and maps.dirty and self.maps_watched):
            return
        if maps.stopped and not final and now > self._maps_until:
            return
        if not final and now < self._maps_next:
            return
        self._maps_next = now + 1.0 / self.settings.maps_hz
        images, legend = maps.frames()
        t_ns = time.time_ns()
        for img in images:
            frame = RawImage(
                timestamp=_stamp(t_ns),
                frame_id=img.caption,
                width=img.width,
                height=img.height,
                encoding="rgb8",
                step=3 * img.width,
                data=img.data,
            )
            self.map_channels[img.name].log(frame, log_time=t_ns)
        if legend is not None:
            self.legend_channel.log(legend.model_dump_json().encode(), log_time=t_ns)
        maps.dirty = False
        self.count("published_maps")

    def log_line(self, t_ns: int, level: LogLevel, name: str, text: str) -> None:
        self.log_channel.log(
            Log(timestamp=_stamp(t_ns), level=level, message=text, name=name), log_time=t_ns
        )
        self.count("published_log")

    # --- the streams ------------------------------------------------------------------

    def on_raw(self, key: str, payload: bytes) -> None:
        d = m.decode(payload, expect=m.RawChunk)
        self.publish("raw", self.envelope.add(d.msg, d.arrays["samples"]))

    def on_periods(self, key: str, payload: bytes) -> None:
        d = m.decode(payload, expect=m.PeriodScalars)
        if self.shown["periods"]:
            self.publish("periods", self.response.add(d.msg, d.arrays))
        if self.maps_watched:
            self.maps.add_periods(d.msg, d.arrays)

    def on_truth(self, key: str, payload: bytes) -> None:
        self.maps.add_truth(m.decode(payload, expect=m.Truth).msg)

    def on_modes(self, key: str, payload: bytes) -> None:
        msg = m.decode(payload, expect=m.Modes).msg
        self.publish("modes", [views.mode_flags(msg)])

    def on_alert(self, key: str, payload: bytes) -> None:
        a = m.decode(payload, expect=m.Alert).msg
        self.channels["alerts"].log(payload, log_time=a.t_ns)
        self.count("published_alerts")
        level = LogLevel.Warning if a.transition == "onset" else LogLevel.Info
        self.log_line(a.t_ns, level, "inference", alert_line(a))

    def on_run(self, key: str, payload: bytes) -> None:
        msg = m.decode(payload).msg
        if isinstance(msg, m.RunStart):
            text = (
                f"run {msg.run_id} started: {msg.sample_rate_hz / 1e6:g} MS/s, chunks of "
                f"{msg.chunk_samples}{sweep_text(msg.config.get('sweep'))}"
            )
            self.log_line(msg.t_ns, LogLevel.Info, "fpga_sim", text)
            self.maps.start(msg)  # last: its bad pixels are a rejection, the line is out
        elif isinstance(msg, m.RunStop):
            # the run's last buckets: nothing more will complete them
            self.publish("raw", self.envelope.flush())
            self.publish("periods", self.response.flush())
            self.maps.stop(msg)
            self.publish_maps(final=True)
            self._maps_until = self._now + MAPS_LINGER_S
            text = (
                f"run {msg.run_id} {msg.status}{': ' + msg.reason if msg.reason else ''}: "
                f"{msg.chunks} chunks, {msg.samples} samples, {msg.overrun_samples} overrun"
            )
            level = LogLevel.Error if msg.status == "error" else LogLevel.Info
            self.log_line(msg.t_ns, level, "fpga_sim", text)
        else:
            raise m.MessageError("unexpected_type", f"{msg.SCHEMA} on {key}")

    def on_status(self, key: str, payload: bytes) -> None:
        st = m.decode(payload, expect=m.Status).msg
        _, name = keys.name_of(key)
        if name != f"{keys.STATUS}/{st.service}":
            raise m.MessageError("key_mismatch", f"status of {st.service!r} on {key}")
        ch = self.status.get(st.service)
        if ch is None:
            if len(self.status) >= self.settings.max_services:
                raise m.MessageError("too_many_services", f"{st.service!r} past the cap")
            ch = self.status[st.service] = foxglove.Channel(
                topic(self.instrument, name),
                schema=json_schema(m.Status),
                context=self.context,
                metadata={"zenoh_key": key, "view": "as published"},
            )
        ch.log(payload, log_time=st.t_ns)
        self.count("published_status")
        if self.states.get(st.service) != st.state:
            self.states[st.service] = st.state
            self.log_line(st.t_ns, LogLevel.Info, st.service, f"{st.service}: {st.state}")


def layout(instrument: str):
    """A Foxglove layout of every channel: envelope and flags against time, the frequency
    response against drive frequency, the log, the services' status; below them the
    maps of a scanned sample, one Image panel each, and their legend."""
    import foxglove.layouts as fl

    def t(name: str) -> str:
        return topic(instrument, name)

    env, resp, flags = (
        t(f"{keys.RAW}/envelope"),
        t(f"{keys.PERIODS}/response"),
        t(f"{keys.MODES}/flags"),
    )

    def plot(title: str, series: list[tuple[str, str]], **config) -> fl.PlotPanel:
        paths = [fl.PlotSeries(value=v, label=label) for v, label in series]
        return fl.PlotPanel(title=title, config=fl.PlotConfig(paths=paths, **config))

    envelope = plot(
        "Deflection envelope (nm)",
        [(f"{env}.max_nm", "max"), (f"{env}.min_nm", "min"), (f"{env}.mean_nm", "mean")],
        time_window_mode="sliding",
        following_view_width=10.0,
    )
    against_f = {
        "x_axis_val": "custom",
        "x_axis_path": fl.PlotXAxisPath(value=f"{resp}.drive_frequency_hz"),
        "time_range": "all",
    }
    response = plot(
        "Amplitude and minimum deflection (nm) against drive frequency (Hz)",
        [(f"{resp}.amplitude_nm", "amplitude"), (f"{resp}.min_deflection_nm", "min deflection")],
        **against_f,
    )
    # a hundredth of the amplitude and less: an axis of their own
    harmonics = plot(
        "Harmonics (nm) against drive frequency (Hz)",
        [(f"{resp}.harmonics_nm.h{n}", f"{n}. harmonic") for n in (2, 6, 17)],
        **against_f,
    )
    probability = plot(
        "Mode probability (alert source)",
        [(f"{flags}.mode2_probability", "mode 2"), (f"{flags}.mode3_probability", "mode 3")],
        time_window_mode="sliding",
        following_view_width=30.0,
        min_y_value=0.0,
        max_y_value=1.0,
    )
    active = fl.StateTransitionsPanel(
        title="Mode flags",
        config=fl.StateTransitionsConfig(
            paths=[
                fl.StateTransitionsSeries(value=f"{flags}.mode2_active", label="mode 2"),
                fl.StateTransitionsSeries(value=f"{flags}.mode3_active", label="mode 3"),
            ]
        ),
    )
    logs = fl.LogPanel(title="Alerts and runs", config=fl.LogConfig(topic_to_render=t("log")))
    status = fl.RawMessagesPanel(
        config=fl.RawMessagesConfig(topic_path=t(f"{keys.STATUS}/inference"))
    )

    def col(*items) -> fl.SplitContainer:
        return fl.SplitContainer(direction="column", items=[fl.SplitItem(content=c) for c in items])

    def image(name: str) -> fl.ImagePanel:
        what, unit = views.MAP_NAMES[name]
        mode = fl.ImageModeConfig(image_topic=views.map_topic(instrument, name))
        return fl.ImagePanel(
            title=f"{name}: {what} ({unit})", config=fl.ImageConfig(image_mode=mode)
        )

    legend = fl.RawMessagesPanel(
        config=fl.RawMessagesConfig(topic_path=views.map_topic(instrument, "legend"))
    )
    maps = fl.SplitContainer(
        direction="row",
        items=[fl.SplitItem(content=image(n)) for n in views.MAP_NAMES]
        + [fl.SplitItem(content=legend)],
    )
    live = fl.SplitContainer(
        direction="row",
        items=[
            fl.SplitItem(proportion=2, content=col(envelope, response, harmonics)),
            fl.SplitItem(proportion=1, content=col(probability, active)),
            fl.SplitItem(proportion=1, content=col(logs, status)),
        ],
    )
    return fl.Layout(
        content=fl.SplitContainer(
            direction="column",
            items=[
                fl.SplitItem(proportion=2, content=live),
                fl.SplitItem(proportion=1, content=maps),
            ],
        )
    )


def state(watchers: Watchers, server: foxglove.WebSocketServer, host: str) -> str:
    clients = int(watchers.gauges()["clients"])
    return f"serving ws://{host}:{server.port} ({clients} client{'s' * (clients != 1)})"


def main(settings: BridgeSettings, instrument: str, transport: TransportConfig) -> int:
    stopper = Stopper()
    context = foxglove.Context()
    watchers = Watchers()
    try:
        server = foxglove.start_server(
            name=f"ModeWatch {instrument}",
            host=settings.host,
            port=settings.port,
            context=context,
            server_listener=watchers,
        )
    except RuntimeError as exc:  # the port taken, an address not of this host
        holder = port_holder(settings.port) if settings.port else None
        print(
            f"foxglove: error: cannot serve on {settings.host}:{settings.port}: {exc}"
            + (f" (held by {holder})" if holder else ""),
            file=sys.stderr,
        )
        return EXIT_CONFIG
    intake = Intake(settings)
    bridge = Bridge(settings, instrument, intake, context)
    log.info("serving ws://%s:%d", settings.host, server.port)
    try:

        def counters() -> dict[str, int]:
            return {**intake.snapshot()[0], **bridge.snapshot()}

        def gauges() -> dict[str, float]:
            return {**intake.snapshot()[1], **watchers.gauges(), "port": float(server.port)}

        with (
            Session(transport) as session,
            StatusBeat(
                session,
                instrument,
                SERVICE,
                counters,
                lambda: state(watchers, server, settings.host),
                gauges=gauges,
            ),
        ):
            for stream, (names, _) in STREAMS.items():
                if stream in FOLLOWED:
                    continue  # taken only while a client watches its view
                for name in names:
                    session.subscribe(keys.key(instrument, name), intake.taker(stream))
            subs: dict[str, list] = {stream: [] for stream in FOLLOWED}

            def follow(stream: str, watched: bool) -> None:
                """Receiving what nobody looks at costs the instrument's cores (raw: 500
                MB/s): subscribe to a view's stream only while it is watched."""
                held = subs[stream]
                if watched and not held:
                    for name in STREAMS[stream][0]:
                        key = keys.key(instrument, name)
                        held.append(session.subscribe(key, intake.taker(stream)))
                elif not watched and held:
                    while held:
                        held.pop().close()

            bridge.follow = follow
            bridge.serve(stopper)
    finally:
        server.stop()
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="afm foxglove",
        description="Show the live instrument in Foxglove: a Foxglove WebSocket server with "
        "the deflection envelope, the frequency response (amplitude, harmonics), the mode "
        "flags, alerts, every service's status and, while a sample is scanned, its maps "
        "(amplitude, 6th and 17th harmonic, drive, mode 2). Open it in Foxglove: Open "
        "connection -> Foxglove WebSocket -> ws://localhost:PORT.",
    )
    add_settings(p, BridgeSettings, SERVICE)
    p.add_argument(
        "--write-layout",
        metavar="FILE.json",
        help="write a Foxglove layout of these channels to FILE.json (import it in "
        "Foxglove: Layouts -> Import from file) and exit",
    )
    add_transport_args(p)
    return p


def run(args: argparse.Namespace, settings: BridgeSettings, transport: TransportConfig) -> int:
    if args.write_layout:
        keys.check_instrument(args.instrument)
        Path(args.write_layout).write_text(layout(args.instrument).to_json() + "\n")
        print(f"wrote {args.write_layout}")
        return 0
    return main(settings, args.instrument, transport)


def cli(argv: list[str] | None = None) -> int:
    return service_cli(
        SERVICE, build_parser(), argv, lambda a: settings_of(a, BridgeSettings, SERVICE), run
    )


if __name__ == "__main__":
    sys.exit(cli())
