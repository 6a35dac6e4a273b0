"""Acceptance: the daemon on a simulated board, watched and driven from other processes.

A subscriber process (raw zenoh) receives status and trial samples that must validate
against the committed JSON Schemas; `piezo-ilc` subprocesses drive start, pause, resume
and stop; a bad command and a command in the wrong state get a reason and exit non-zero.
"""

from __future__ import annotations

import asyncio
import json
import sys
from pathlib import Path

import pytest

from piezo_ilc.service.api.models import AxisState
from tests.conftest import free_tcp_port
from tests.operator.rig import (
    REPO,
    actuator_entry,
    daemon_config,
    run_cli,
    running_daemon,
    simulated_boards,
    wait_for,
)
from tests.operator.schema_check import errors, load_schema

SUBSCRIBER = Path(__file__).with_name("subscriber_proc.py")


async def _read_line(proc: asyncio.subprocess.Process, timeout_s: float) -> dict[str, object]:
    assert proc.stdout is not None
    line = await asyncio.wait_for(proc.stdout.readline(), timeout_s)
    assert line, "the subscriber process ended early"
    record: dict[str, object] = json.loads(line)
    return record


@pytest.mark.timeout(150)
async def test_operator_drives_daemon_over_zenoh_from_other_processes(tmp_path: Path) -> None:
    port = free_tcp_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    connect = ("--connect", endpoint)
    with simulated_boards() as channel:
        # Trials of ~1 s: long enough to pause and resume while a campaign runs.
        config = daemon_config(
            tmp_path, port, [actuator_entry("x", channel, trials=40, cycles_per_trial=10)]
        )
        async with running_daemon(config) as (daemon, _surface):
            axis = daemon.axes["x"]
            subscriber = await asyncio.create_subprocess_exec(
                sys.executable,
                str(SUBSCRIBER),
                endpoint,
                "piezo",
                "1000",
                "120",
                cwd=REPO,
                stdout=asyncio.subprocess.PIPE,
                limit=1 << 20,
            )
            try:
                ready = await _read_line(subscriber, 30)
                assert ready == {"ready": ["piezo/x/alive"]}

                started = await run_cli("start", "x", *connect)
                assert started.returncode == 0, started.stderr
                assert "start accepted" in started.stdout

                bad = await run_cli("set", "x", "--gain", "-1", *connect)
                assert bad.returncode == 1
                assert "set refused: learning_gain -1 is not > 0" in bad.stderr, bad.stderr

                paused = await run_cli("pause", "x", *connect)
                assert paused.returncode == 0, paused.stderr
                await wait_for(lambda: axis.state is AxisState.PAUSED, "axis paused")
                status = await run_cli("status", "x", "--json", *connect)
                assert status.returncode == 0, status.stderr
                assert json.loads(status.stdout)["state"] == "paused"

                resumed = await run_cli("resume", "x", *connect)
                assert resumed.returncode == 0, resumed.stderr
                await wait_for(lambda: axis.state is not AxisState.PAUSED, "axis resumed")

                records: list[dict[str, object]] = []

                def seen_enough() -> bool:
                    trials = [r for r in records if str(r.get("key", "")).endswith("/trial")]
                    paused = [
                        r
                        for r in records
                        if str(r.get("key", "")).endswith("/status")
                        and r["payload"]["state"] == "paused"
                    ]  # type: ignore[index]
                    return len(trials) >= 2 and bool(paused)

                while not seen_enough():
                    records.append(await _read_line(subscriber, 60))

                stopped = await run_cli("stop", "x", *connect)
                assert stopped.returncode == 0, stopped.stderr
                assert axis.state is AxisState.STOPPED
                wrong_state = await run_cli("resume", "x", *connect)
                assert wrong_state.returncode == 1
                assert "resume is not allowed while x is stopped" in wrong_state.stderr

                history = await run_cli("history", "x", "--json", *connect)
                assert history.returncode == 0, history.stderr
                trials = json.loads(history.stdout)["trials"]
                assert len(trials) >= 2
                assert not errors(json.loads(history.stdout), load_schema("HistoryReply"))
                assert [t["trial_number"] for t in trials[:2]] == [1, 2]
                plain = await run_cli("history", "x", *connect)  # as people read it
                rows = [line.split() for line in plain.stdout.splitlines()[1:]]
                assert [row[1] for row in rows[:2]] == ["1", "2"], plain.stdout
            finally:
                if subscriber.returncode is None:
                    subscriber.kill()
                await subscriber.wait()

    schemas = {"status": load_schema("StatusPayload"), "trial": load_schema("TrialPayload")}
    by_topic: dict[str, list[dict[str, object]]] = {"status": [], "trial": []}
    for record in records:
        key = str(record["key"])
        topic = key.rsplit("/", 1)[-1]
        assert key == f"piezo/x/{topic}"
        payload = record["payload"]
        assert isinstance(payload, dict)
        assert errors(payload, schemas[topic]) == [], (topic, payload)
        by_topic[topic].append(payload)
    assert by_topic["status"], "no status samples reached the other process"
    assert len(by_topic["trial"]) >= 2
    assert [t["trial_index"] for t in by_topic["trial"][:2]] == [0, 1]
    assert [t["trial_number"] for t in by_topic["trial"][:2]] == [1, 2]  # over Zenoh too
    states = {s["state"] for s in by_topic["status"]}
    assert "paused" in states
