"""A zenoh router for the deploy tests, standing in for `zenohd -c deploy/zenoh/router.json5`
(zenohd is not a pip package; the Python binding runs the same router mode of the same core).
    python tests/zenoh_router.py CONFIG LISTEN_ENDPOINT
Prints READY once listening; exits on SIGTERM."""

from __future__ import annotations

import json
import signal
import sys
import threading

import zenoh

if __name__ == "__main__":
    config = zenoh.Config.from_file(sys.argv[1])
    config.insert_json5("listen/endpoints", json.dumps([sys.argv[2]]))
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    with zenoh.open(config):
        print("READY", flush=True)
        stop.wait()
