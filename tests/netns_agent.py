"""A bus session inside a network namespace for tests/test_netns.py, driven over stdin.

    ip netns exec <ns> python tests/netns_agent.py --connect ... [--zenoh-config F]
           [--zenoh-credentials F] [--allow-remote]

One JSON command per line on stdin, one JSON answer per line on stdout (``ok`` true or
false with ``error``); times are ``time.monotonic()`` (one clock for every namespace of
the machine). Commands:

- ``watch key``: subscribe (every sample is kept with its receive time);
- ``count key raw``: samples received on ``key`` whose payload is the text ``raw``;
- ``put key (raw | msg fields) [n period]``: put ``n`` times (a message gets a fresh
  stamp); answers the time of the first put;
- ``stream vx [hz]``: Control(teleop) and a teleop CmdVel(vx) for robot 0 at ``hz``,
  ``unstream``: stop it (answers the time of the last put);
- ``wheels since above|below timeout``: the receive time of the first wheel state of
  robot 0 after ``since`` whose every |speed| is below ``below`` (or whose largest is
  above ``above``);
- ``alive``: the liveliness tokens seen; ``quit``.
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time

from services.common import msgs
from services.common.bus import add_bus_args, bus_from_args, open_session


class Agent:
    def __init__(self, session):
        self.session = session
        self.lock = threading.Lock()
        self.samples: dict[str, list[tuple[float, bytes]]] = {}
        self.wheel_states: list[tuple[float, tuple[float, ...]]] = []
        self.handles: list = [session.declare_subscriber(msgs.key("0", "wheel_state"), self._on_wheels)]
        self.pubs: dict[str, object] = {}
        self.streaming = threading.Event()
        self.vx = 0.0
        self.last_stream_put = 0.0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def _on_wheels(self, sample) -> None:
        w = msgs.decode(msgs.WheelState, sample.payload.to_bytes())
        with self.lock:
            self.wheel_states.append((time.monotonic(), w.speed))

    def _pub(self, key: str):
        pub = self.pubs.get(key)
        if pub is None:
            pub = self.pubs[key] = self.session.declare_publisher(key)
        return pub

    def watch(self, key: str) -> dict:
        def on(sample, key=key):
            with self.lock:
                self.samples.setdefault(key, []).append((time.monotonic(), sample.payload.to_bytes()))
        self.handles.append(self.session.declare_subscriber(key, on))
        return {}

    def count(self, key: str, raw: str) -> dict:
        with self.lock:
            return {"n": sum(1 for _, p in self.samples.get(key, []) if p == raw.encode())}

    def put(self, key: str, raw: str | None = None, msg: str | None = None, fields: dict | None = None,
            n: int = 1, period: float = 0.02) -> dict:
        first = None
        for i in range(n):
            if raw is not None:
                payload = raw.encode()
            else:
                payload = msgs.encode(msgs.MESSAGES[msg](stamp=time.time(), **(fields or {})))
            t = time.monotonic()
            self._pub(key).put(payload)
            first = t if first is None else first
            if i + 1 < n:
                time.sleep(period)
        return {"t": first}

    def stream(self, vx: float, hz: float = 20.0) -> dict:
        self.vx = vx
        if self._thread is None:
            self._thread = threading.Thread(target=self._stream, args=(1.0 / hz,), daemon=True)
            self._thread.start()
        self.streaming.set()
        return {}

    def _stream(self, period: float) -> None:
        while not self._stop.wait(period):
            if self.streaming.is_set():
                self._pub(msgs.key("0", "control")).put(msgs.encode(msgs.Control(time.time(), "teleop")))
                self._pub(msgs.key("0", "teleop")).put(msgs.encode(msgs.CmdVel(time.time(), self.vx, 0.0, 0.0,
                                                                               "teleop")))
                self.last_stream_put = time.monotonic()

    def unstream(self) -> dict:
        self.streaming.clear()
        time.sleep(0.1)  # a put under way finishes
        return {"t": self.last_stream_put}

    def wheels(self, since: float, timeout: float, above: float | None = None, below: float | None = None) -> dict:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            with self.lock:
                for t, speed in self.wheel_states:
                    if t > since and ((above is not None and max(map(abs, speed)) > above)
                                      or (below is not None and max(map(abs, speed)) < below)):
                        return {"t": t, "speed": max(map(abs, speed))}
            time.sleep(0.005)
        raise TimeoutError(f"no wheel state {'above ' + str(above) if above is not None else 'below ' + str(below)} "
                           f"within {timeout:g} s")

    def alive(self) -> dict:
        replies = self.session.liveliness().get(msgs.alive_key("*"), timeout=2.0)
        return {"alive": sorted(str(r.ok.key_expr) for r in replies if r.ok is not None)}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__)
    add_bus_args(p)
    args = p.parse_args()
    try:
        session = open_session(bus_from_args(args))
    except Exception as exc:  # the test reads why
        print(json.dumps({"ok": False, "error": f"{type(exc).__name__}: {exc}"}), flush=True)
        return 1
    agent = Agent(session)
    print(json.dumps({"ok": True, "ready": str(session.zid())}), flush=True)
    for line in sys.stdin:
        cmd = json.loads(line)
        name = cmd.pop("cmd")
        if name == "quit":
            break
        try:
            answer = {"ok": True, **getattr(agent, name)(**cmd)}
        except Exception as exc:  # noqa: BLE001 - reported to the test
            answer = {"ok": False, "error": f"{type(exc).__name__}: {exc}"}
        print(json.dumps(answer), flush=True)
    agent._stop.set()
    session.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
