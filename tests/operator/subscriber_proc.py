"""Run as a separate process: subscribe to status and trial keys, print samples as JSON lines.

Uses zenoh directly (not the project's client), so the acceptance test checks the wire.
Usage: python subscriber_proc.py ENDPOINT PREFIX MAX_TRIALS TIMEOUT_S
Prints {"ready": ...} once subscribed and the daemon is seen, then one
{"key": ..., "payload": ...} line per sample, and exits after MAX_TRIALS trial samples
or TIMEOUT_S seconds.
"""

from __future__ import annotations

import json
import sys
import threading
import time

import zenoh


def main() -> int:
    endpoint, prefix, max_trials, timeout_s = (
        sys.argv[1],
        sys.argv[2],
        int(sys.argv[3]),
        float(sys.argv[4]),
    )
    config = zenoh.Config()
    config.insert_json5("mode", '"peer"')
    config.insert_json5("scouting/multicast/enabled", "false")
    config.insert_json5("scouting/gossip/enabled", "false")
    config.insert_json5("listen/endpoints", "[]")
    config.insert_json5("connect/endpoints", json.dumps([endpoint]))
    config.insert_json5("connect/timeout_ms", "10000")
    config.insert_json5("connect/exit_on_failure", "true")
    lock = threading.Lock()
    trials = 0
    done = threading.Event()

    def emit(record: dict[str, object]) -> None:
        with lock:
            sys.stdout.write(json.dumps(record) + "\n")
            sys.stdout.flush()

    def on_sample(sample: zenoh.Sample) -> None:
        nonlocal trials
        key = str(sample.key_expr)
        emit({"key": key, "payload": json.loads(sample.payload.to_bytes())})
        if key.endswith("/trial"):
            with lock:
                trials += 1
                if trials >= max_trials:
                    done.set()

    with zenoh.open(config) as session:
        subscribers = [
            session.declare_subscriber(f"{prefix}/*/status", on_sample),
            session.declare_subscriber(f"{prefix}/*/trial", on_sample),
        ]
        alive = [
            str(r.ok.key_expr)
            for r in session.liveliness().get(f"{prefix}/*/alive", timeout=5.0)
            if r.ok
        ]
        emit({"ready": alive})
        done.wait(timeout_s)
        for subscriber in subscribers:
            subscriber.undeclare()
    emit({"exit": trials})
    time.sleep(0.05)
    return 0


if __name__ == "__main__":
    sys.exit(main())
