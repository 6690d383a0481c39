"""A minimal Foxglove WebSocket viewer: subscribes to every channel and keeps what arrives.

For the tests and scripts/bench_live.py (what a viewer on the far end of the link
receives, and how many bytes). Protocol: the Foxglove WebSocket protocol
(subprotocol ``foxglove.sdk.v1``): the server sends ``serverInfo`` and
``advertise`` (JSON text frames), the client sends ``subscribe``, the server sends
binary frames ``[opcode 0x01][u32 subscription id][u64 log time ns][payload]``.
"""

from __future__ import annotations

import json
import struct
import threading
import time

from evland3d.inputs import loads_json

SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]
OP_MESSAGE_DATA = 0x01


class LiveClient:
    """Connects to ``url`` in a thread; ``channels`` (topic -> advertised channel dict) and
    ``messages`` (topic -> [(log_time_ns, payload bytes)]) fill as data arrives.

    ``read=False`` connects and subscribes but then stops reading (a stalled viewer).
    """

    def __init__(self, url: str, read: bool = True):
        from websockets.sync.client import connect

        self.url = url
        self.channels: dict[str, dict] = {}
        self.messages: dict[str, list[tuple[int, bytes]]] = {}
        self.bytes_received = 0
        self._subs: dict[int, str] = {}
        self._subscribed = threading.Event()
        self._stop = threading.Event()
        self._read = read
        self._connection = connect(url, subprotocols=SUBPROTOCOLS, max_size=None, open_timeout=10, close_timeout=1)
        self._ws = self._connection.__enter__()
        self._thread = threading.Thread(target=self._run, name="live-client", daemon=True)
        self._thread.start()

    def wait_subscribed(self, n_channels: int, timeout_s: float = 10.0) -> bool:
        """Block until at least ``n_channels`` advertised channels are subscribed."""
        t_end = time.monotonic() + timeout_s
        while time.monotonic() < t_end:
            if len(self._subs) >= n_channels:
                return True
            time.sleep(0.02)
        return False

    def _run(self) -> None:
        from websockets.exceptions import ConnectionClosed

        next_id = 1
        try:
            while not self._stop.is_set():
                try:
                    msg = self._ws.recv(timeout=0.1)
                except TimeoutError:
                    continue
                if isinstance(msg, str):
                    op = loads_json(msg)
                    if op.get("op") == "advertise":
                        subs = []
                        for c in op["channels"]:
                            self.channels[c["topic"]] = c
                            subs.append({"id": next_id, "channelId": c["id"]})
                            next_id += 1
                        self._ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
                        for s, c in zip(subs, op["channels"]):
                            self._subs[s["id"]] = c["topic"]
                        if not self._read:
                            self._stop.wait()
                            return
                    continue
                self.bytes_received += len(msg)
                if msg[0] == OP_MESSAGE_DATA:
                    sub_id, log_time = struct.unpack_from("<IQ", msg, 1)
                    topic = self._subs.get(sub_id)
                    if topic is not None:
                        self.messages.setdefault(topic, []).append((log_time, bytes(msg[13:])))
        except ConnectionClosed:
            return

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5.0)
        self._connection.__exit__(None, None, None)


def main(argv: list[str] | None = None) -> int:
    """``python -m evland3d.live.client URL``: subscribe to everything until stdin closes (or a
    line arrives), then print one JSON line: per topic the message count and payload bytes, and
    the bytes of all binary frames. For measuring from a separate process."""
    import sys

    url = (argv if argv is not None else sys.argv[1:])[0]
    client = LiveClient(url)
    client.wait_subscribed(1)
    print(json.dumps({"subscribed": len(client._subs)}), flush=True)
    sys.stdin.readline()
    time.sleep(0.3)
    client.close()
    print(
        json.dumps(
            {
                "bytes_received": client.bytes_received,
                "topics": {t: [len(m), sum(len(d) for _, d in m)] for t, m in client.messages.items()},
            }
        ),
        flush=True,
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
