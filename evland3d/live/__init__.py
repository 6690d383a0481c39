"""The live view: what the vehicle believes, as Foxglove channels over a WebSocket and/or MCAP.

``LiveView`` (evland3d/live/publisher.py) is a run observer (see evland3d/observers.py):
the loops call its hooks, it copies what is due at the configured rates
(``live`` config section) and hands it to its own thread, which encodes and logs
it with the Foxglove SDK (``pip install evland3d[live]``). The loop never waits
for it: a full hand-over queue drops the frame's messages, and the SDK drops the
oldest queued message of a viewer that does not keep up.
"""

from evland3d.live.messages import CHANNELS
from evland3d.live.publisher import LiveView, parse_listen

__all__ = ["CHANNELS", "LiveView", "parse_listen"]
