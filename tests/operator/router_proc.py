"""Run as a separate process: a Zenoh router on loopback (zenohd is not installed).

Usage: python router_proc.py ENDPOINT [CONFIG_JSON5 [DICTIONARY]]
The optional configuration (e.g. deploy/zenoh/router.json5) is the base; the listen
endpoint, router mode and scouting off are applied on top, and DICTIONARY replaces its
user/password dictionary file. Prints {"ready": <zid>} once listening, then runs until
its standard input closes or SIGTERM.
"""

from __future__ import annotations

import json
import signal
import sys
import threading

import zenoh


def main() -> int:
    endpoint = sys.argv[1]
    config = zenoh.Config.from_file(sys.argv[2]) if len(sys.argv) > 2 else zenoh.Config()
    entries: dict[str, object] = {
        "mode": "router",
        "listen/endpoints": [endpoint],
        "connect/endpoints": [],
        "scouting/multicast/enabled": False,
        "scouting/gossip/enabled": False,
    }
    if len(sys.argv) > 3:
        entries["transport/auth/usrpwd/dictionary_file"] = sys.argv[3]
    for key, value in entries.items():
        config.insert_json5(key, json.dumps(value))
    done = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: done.set())
    threading.Thread(target=lambda: (sys.stdin.read(), done.set()), daemon=True).start()
    with zenoh.open(config) as session:
        print(json.dumps({"ready": str(session.zid())}), flush=True)
        done.wait()
    return 0


if __name__ == "__main__":
    sys.exit(main())
