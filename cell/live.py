"""The live Foxglove view of a running cell: what the recorder writes, served over WebSocket by
Foxglove's own SDK (``foxglove-sdk``; no protocol code of ours), plus the robot and commands.

* **Same channels as the record.** The in-process recorder hands every message it has just
  written to ``LiveServer.feed`` (``Recorder(tap=...)``) with the log time the segment holds; the
  server logs the same ``cell.record.codec`` bytes on a channel of the same topic and schema
  (``cell.record.recorder.channel_schema``). A layout made on a recording works live and back.
* **Off the cell's path.** ``feed`` only queues; one thread of the server's encodes, remembers
  and logs, in the order fed, so the recorder (and the robot waiting on its acks) never waits on
  a viewer; it wakes every ``SERVE_EVERY_S`` at most and serves what came meanwhile in one
  pass, so the cell's threads are not switched away from once per message
  (tools/bench_live.py measures what is left on the path).
* **The present at once.** A client that subscribes to a channel gets that channel's state first:
  the latest frames and joints, every scene update and reading of the campaign so far, the latest
  progress, the recent events and log lines. The SDK's server is one sink for all its clients, so
  the replay reaches the clients already subscribed too; every replayed message is one the record
  holds, and frames and scene updates replace by frame and entity id, so it changes no view.
* **The robot.** The asset handler serves the URDF of the campaign's robot, with simple link
  visuals, as ``package://kincell/robot.urdf`` (and ``package://kincell/<name>.urdf``); the
  sequencer publishes a frame per URDF link on ``tf`` (``cell.record.foxglove.link_frames``).
* **Commands.** With a ``handler`` (the daemon's, the one ``cell ctl`` reaches over Zenoh), the
  daemon's commands are Foxglove services named as their Zenoh keys (``kincell/<cell>/cmd/start``
  ...), answered by ``cell.record.bus.answer``: the same checks and replies. A request's JSON
  object is the same as ``cell ctl``'s; a refusal is a service-call failure with the reason.
  Foxglove's protocol has no authentication: a server bound beyond loopback is view-only (status
  only) unless the config says ``live.commands: exposed`` (docs/live.md).
"""
from __future__ import annotations

import logging
import threading
import time
from collections import deque
from typing import Any, Callable

import foxglove

from cell.config import LiveAddress
from cell.record import messages as msg
from cell.record.bus import KEY_ROOT, Throttle, answer
from cell.record.codec import decode_object, encode_json
from cell.record.recorder import FOXGLOVE_TOPICS, channel_schema

log = logging.getLogger(__name__)

# every topic the recorder writes (acks are not data, commands are not data)
LIVE_TOPICS = (msg.JOINTS, msg.MEASUREMENT, msg.EVENT, msg.PROGRESS, *FOXGLOVE_TOPICS)
# what a new subscriber is replayed: the latest message ("latest"), the latest per set of
# child frames ("frames"), all of the campaign's ("all"), or the last N
REPLAY: dict[str, str | int] = {msg.JOINTS: "latest", msg.PROGRESS: "latest", msg.TF: "frames",
                                msg.SCENE: "all", msg.MEASUREMENT: "all", msg.EVENT: 100, msg.LOG: 200}
# messages the SDK queues per client before it drops the oldest: room for the replay of a long
# campaign (a reading and a scene update per SMR and configuration) on top of the live stream
BACKLOG = 32768
# The server's thread wakes at most this often: what was fed meanwhile goes out in one pass, so
# a campaign's ~9 messages per configuration cost the cell's threads a few thread switches, not
# one each. A viewer sees a message at most this much later: about one frame of a 60 Hz display.
# tools/bench_live.py, same run: waking per message cost the cell 20 % more time per
# configuration, 5 ms 11 %, 15 ms 6 %.
SERVE_EVERY_S = 0.015
VIEW_COMMANDS = frozenset({"status"})     # what a view-only server still answers: it changes nothing
URDF_URI = "package://kincell/robot.urdf"
Handler = Callable[[str, "dict | None"], dict]


class CommandRefused(Exception):
    """A Foxglove service call refused (the SDK sends the client ``CommandRefused: <reason>``)."""


class LiveServer:
    """A Foxglove WebSocket server of cell ``cell`` at ``address``; ``close()`` stops it.

    ``handler(command, request)``: the daemon's command handler (None: no services, as for
    ``cell run``); ``commands``: whether it may run the commands that change something.
    """

    def __init__(self, cell: str, address: LiveAddress, handler: Handler | None = None,
                 commands: bool = True) -> None:
        self.address, self.commands = address, commands
        self._prefix = f"{KEY_ROOT}/{cell}/"
        self._lock = threading.Lock()        # the cache and the order of what is logged
        self._cache: dict[str, Any] = {}
        self._urdf: dict[str, bytes] = {}
        self._throttle = Throttle(log, 10.0)
        self._following: list[Any] = []       # bus subscriptions of follow()
        self._context = foxglove.Context()
        self._channels = {self._prefix + topic: self._channel(topic) for topic in LIVE_TOPICS}
        self._topic_of = {key: key[len(self._prefix):] for key in self._channels}
        self._reset()
        # fed and not yet served: a message, a marker of ``wait_served``, or None (close); a deque,
        # not a queue.Queue, whose lock and condition cost each of the cell's ~9 messages per
        # configuration more than the rest of ``feed``; the event wakes the thread only when idle
        self._fed: deque[tuple[str, str, dict, int, bytes | None] | threading.Event | None] = deque()
        self._wake = threading.Event()
        self._idle = False
        self._worker = threading.Thread(target=self._serve_fed, name="kincell-live", daemon=True)
        self._worker.start()
        services = [] if handler is None else [self._service(name, handler) for name in msg.COMMANDS]
        capabilities = [foxglove.Capability.Services] if services else []
        self._server = foxglove.start_server(
            name=f"kincell {cell}", host=address.host, port=address.port, context=self._context,
            server_listener=_Listener(self), capabilities=capabilities, services=services or None,
            supported_encodings=["json"], asset_handler=self._asset, message_backlog_size=BACKLOG)
        self.port = self._server.port
        exposure = "" if address.loopback else (" (beyond loopback: commands " + (
            "enabled by the config)" if commands else "refused, view-only)"))
        log.info("live view on ws://%s%s", LiveAddress(address.host, self.port), exposure)

    def close(self) -> None:
        self._fed.append(None)                # what was fed before is still served
        self._wake.set()
        self._worker.join(timeout=5.0)
        for subscription in self._following:
            try:
                subscription.undeclare()
            except Exception:                 # the bus may be closed already
                pass
        self._server.stop()

    def __enter__(self) -> LiveServer:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------------ the recorder's tap
    def feed(self, key: str, topic: str, message: dict, log_time_ns: int, data: bytes | None = None) -> None:
        """Serve ``message``, just written on ``key`` at ``log_time_ns`` as ``data`` (its
        ``encode_json`` bytes; encoded here when not given), and remember it for clients to come
        (``REPLAY``). Only queues (the caller never builds ``message`` again):
        the server's thread does the rest; the SDK queues per client, dropping the oldest data
        for a client that cannot keep up."""
        if key in self._channels:             # else another cell's key: not ours to serve
            self._fed.append((key, topic, message, log_time_ns, data))
            if self._idle:                    # else the thread looks again after its pause
                self._wake.set()

    def _serve_fed(self) -> None:
        """The server's thread: serve what was fed, in order, then pause ``SERVE_EVERY_S``; wait
        for the next feed only when nothing is left. (``_idle`` is set before the deque is found
        empty, and ``feed`` appends before it reads ``_idle``: no feed is left unseen.)"""
        fed = self._fed
        while True:
            self._idle = True
            if not fed:
                self._wake.wait()
            self._idle = False
            self._wake.clear()
            while fed:
                item = fed.popleft()
                if item is None:
                    return
                if isinstance(item, threading.Event):
                    item.set()                # a wait_served: everything before it is served
                    continue
                try:
                    self._serve(*item)
                except Exception:             # a viewer's trouble is never the cell's
                    self._throttle.warning("serve", "the live view failed on a message on %s", item[1],
                                           exc_info=True)
            time.sleep(SERVE_EVERY_S)

    def wait_served(self) -> None:
        """Return once everything fed so far is served (and remembered for newcomers)."""
        served = threading.Event()
        self._fed.append(served)
        self._wake.set()
        served.wait()

    def _serve(self, key: str, topic: str, message: dict, log_time_ns: int, data: bytes | None) -> None:
        channel = self._channels[key]
        if data is None:
            data = encode_json(message)
        with self._lock:
            if topic == msg.EVENT and message.get("kind") in (msg.EventKind.STARTED, msg.EventKind.RESUMED):
                self._reset()                 # a new run: the previous one's scene is not its
            self._remember(topic, message, data, log_time_ns)
            channel.log(data, log_time=log_time_ns)

    def follow(self, bus: Any) -> None:
        """Feed from ``bus`` itself, for a cell whose record a separate recorder writes (no tap
        here): the same topics, schemas and bytes (``cell.record.codec`` both ways), log times
        of this process. Until ``close()``."""
        prefix = bus.prefix + "/"

        def on_sample(key: str, message: dict) -> None:
            topic = key[len(prefix):] if key.startswith(prefix) else ""
            if topic in LIVE_TOPICS:
                self.feed(key, topic, message, time.time_ns())
        self._following.append(bus.subscribe("**", on_sample))

    def set_robot(self, robot: Any) -> None:
        """Serve ``robot``'s URDF (a ``solver.model.RobotModel``) from now on."""
        from solver.urdf import robot_to_urdf
        text = robot_to_urdf(robot, visuals=True).encode("utf-8")
        self._urdf = {URDF_URI: text, f"package://kincell/{robot.name}.urdf": text}

    # ------------------------------------------------------------------------ state for newcomers
    def _reset(self) -> None:
        self._cache = {topic: ({} if REPLAY[topic] == "frames" else
                               deque(maxlen=1 if REPLAY[topic] == "latest" else
                                     None if REPLAY[topic] == "all" else int(REPLAY[topic])))
                       for topic in LIVE_TOPICS}

    def _remember(self, topic: str, message: dict, data: bytes, log_time_ns: int) -> None:
        cache = self._cache[topic]
        if isinstance(cache, dict):           # frames: the latest of each set of child frames
            children = frozenset(str(t.get("child_frame_id")) for t in message.get("transforms", ()))
            cache[children] = (data, log_time_ns)
            return
        if topic == msg.SCENE and any(d.get("type") == 1 for d in message.get("deletions", ())):
            cache.clear()                     # a deletion of everything: what came before is gone
        cache.append((data, log_time_ns))

    def replay(self, key: str) -> int:
        """Log ``key``'s remembered messages again (for a client that just subscribed); how many."""
        channel, topic = self._channels.get(key), self._topic_of.get(key)
        if channel is None or topic is None:
            return 0
        with self._lock:
            cache = self._cache[topic]
            items = sorted(cache.values(), key=lambda item: item[1]) if isinstance(cache, dict) else list(cache)
            for data, log_time_ns in items:
                channel.log(data, log_time=log_time_ns)
        return len(items)

    # ------------------------------------------------------------------------ SDK plumbing
    def _channel(self, topic: str) -> foxglove.Channel:
        name, schema = channel_schema(topic)
        return foxglove.Channel(self._prefix + topic, message_encoding="json", context=self._context,
                                schema=foxglove.Schema(name=name, encoding="jsonschema",
                                                       data=encode_json(schema)))

    def _service(self, command: str, handler: Handler) -> foxglove.Service:
        key = self._prefix + f"{msg.CMD}/{command}"
        allowed = self.commands or command in VIEW_COMMANDS

        def call(request: foxglove.ServiceRequest) -> bytes:
            if not allowed:
                self._throttle.warning("view-only", "refused %s from a Foxglove client: view-only", key)
                raise CommandRefused(f"{command} refused: this live server listens beyond loopback "
                                     "and is view-only (set live.commands: exposed in the cell config "
                                     "to allow commands, after reading docs/live.md)")
            ok, reply = answer(key, lambda payload: handler(command, payload),
                               bytes(request.payload) or None, self._throttle)
            if not ok:
                raise CommandRefused(str(_error_of(reply)))
            return reply

        schema = foxglove.Schema(name="kincell.Command", encoding="jsonschema",
                                 data=b'{"type":"object"}')
        return foxglove.Service(key, handler=call, schema=foxglove.ServiceSchema(
            f"kincell.cmd.{command}", request=foxglove.MessageSchema(encoding="json", schema=schema),
            response=foxglove.MessageSchema(encoding="json", schema=schema)))

    def _asset(self, uri: str) -> bytes | None:
        return self._urdf.get(uri)


def _error_of(reply: bytes) -> str:
    """The reason of an ``answer`` refusal (``{"error": reason}``)."""
    try:
        return str(decode_object(reply).get("error"))
    except ValueError:
        return reply.decode("utf-8", "replace")


class _Listener:
    """The SDK's callbacks: a new subscription gets its channel's state first."""

    def __init__(self, server: LiveServer) -> None:
        self._server = server

    def on_subscribe(self, client: Any, channel: Any) -> None:
        try:
            self._server.replay(channel.topic)
        except Exception:
            log.exception("replaying %s to a new client", channel.topic)

    def on_unsubscribe(self, client: Any, channel: Any) -> None:
        return None
