"""`piezo-ilc start|stop|pause|resume|abort|estop|set|move|jog|hold|zero|status|history|schemas`.

Each command talks to a running daemon over Zenoh (``--connect``, default
tcp/127.0.0.1:7447) and exits 0 when the daemon accepted it, or non-zero with the
daemon's reason on stderr. `schemas` exports the payload JSON Schemas. Every text that
came over the network is printed through ``untrusted.printable`` (no terminal escapes).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import textwrap
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from piezo_ilc.service.api.models import CommandReply, StatusPayload
    from piezo_ilc.service.zenoh_api.client import OperatorClient
    from piezo_ilc.service.zenoh_api.settings import ZenohSettings

EXIT_OK = 0
EXIT_REFUSED = 1  # the daemon answered: not allowed now, or invalid arguments
EXIT_USAGE = 2  # argparse's own code for bad command lines; also bad settings files
EXIT_UNREACHABLE = 3  # no daemon, unknown actuator, no reply in time
EXIT_MALFORMED = 4  # a reply that does not match the payload schema
EXIT_STALE_SCHEMAS = 5  # `schemas --check`: committed files differ from the models
EXIT_CONFLICT = 6  # replies from more than one Zenoh node: an impostor or a duplicate name

MOTION = {
    "start": "start a campaign on an actuator, or continue its unfinished one",
    "stop": "stop now: the running trial is discarded, the board halted (start continues)",
    "pause": "pause after the current trial has been learned from and recorded",
    "resume": "continue a paused campaign",
    "abort": "abandon the campaign",
    "estop": "emergency stop: the board first; always accepted, ahead of queued commands",
    "clear-fault": "clear the faults latched on the board, an e-stop among them (the daemon "
    "never clears an e-stop on its own)",
}
DEFAULT_SCHEMA_DIR = Path("docs/schemas")
LINE_WIDTH = 80  # status and history fit an 80-column terminal
MAX_HISTORY_LIMIT = 10_000  # the daemon's bound (zenoh_api.server.MAX_HISTORY_LIMIT)


def positive_seconds(text: str) -> float:
    """argparse type: a finite number of seconds > 0."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number of seconds: {text!r}") from None
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"must be a finite number of seconds > 0, got {text}")
    return value


def int_within(low: int, high: int) -> Callable[[str], int]:
    """argparse type: a whole number in [low, high] (outside it: exit 2, a bad command line,
    before any daemon is asked)."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not a whole number: {text!r}") from None
        if not low <= value <= high:
            raise argparse.ArgumentTypeError(f"{value} is outside [{low}, {high}]")
        return value

    return parse


def add_connection_options(parser: argparse.ArgumentParser) -> None:
    """Options shared by every command that talks to a daemon (also used by `watch`)."""
    group = parser.add_argument_group("connection")
    group.add_argument(
        "--connect",
        action="append",
        metavar="ENDPOINT",
        help="Zenoh endpoint of the daemon or router, e.g. tcp/127.0.0.1:7447 "
        "(repeatable; default: the [zenoh] listen endpoints, tcp/127.0.0.1:7447)",
    )
    group.add_argument(
        "--prefix", metavar="PREFIX", help="first key chunk(s) of every key (default piezo)"
    )
    group.add_argument(
        "--config",
        type=Path,
        metavar="DAEMON_TOML",
        help="the daemon's configuration file: connect as its [zenoh] table says",
    )
    group.add_argument(
        "--zenoh-config",
        type=Path,
        metavar="FILE_JSON5",
        help="Zenoh JSON5 base configuration: TLS, user and password "
        "(deploy/zenoh/operator-client.json5)",
    )
    group.add_argument(
        "--timeout",
        type=positive_seconds,
        default=None,
        metavar="SECONDS",
        help="how long to wait for a command's reply (default 30: start may upload tables)",
    )


def register(subparsers: Any) -> None:
    for name, text in MOTION.items():
        parser = subparsers.add_parser(name, help=text, description=text)
        parser.add_argument("actuator", metavar="ACTUATOR", help="actuator name, e.g. x")
        add_connection_options(parser)
        parser.set_defaults(handler=run_motion, command_name=name.replace("-", "_"))

    text = "walk an actuator to an absolute position (operation, beside campaigns)"
    parser = subparsers.add_parser("move", help=text, description=text)
    parser.add_argument("actuator", metavar="ACTUATOR", help="actuator name, e.g. x")
    parser.add_argument("--to", dest="position_m", type=float, required=True,
                        metavar="METRES", help="target position [m], e.g. -20e-6")
    parser.add_argument("--max-frequency", dest="max_step_frequency_hz", type=float,
                        metavar="HZ", help="|f_alpha| bound of this move [Hz] (default: the "
                        "configured one)")
    add_connection_options(parser)
    parser.set_defaults(handler=run_move, command_name="move")

    text = "walk an actuator at a velocity until hold, stop or a soft limit"
    parser = subparsers.add_parser("jog", help=text, description=text)
    parser.add_argument("actuator", metavar="ACTUATOR", help="actuator name, e.g. x")
    parser.add_argument("--velocity", dest="velocity_m_per_s", type=float, required=True,
                        metavar="M_PER_S", help="signed velocity [m/s], e.g. -20e-6")
    add_connection_options(parser)
    parser.set_defaults(handler=run_jog, command_name="jog")

    for name, text in (("hold", "hold an actuator's position (a move or jog brakes first)"),
                       ("zero", "make an actuator's current position the zero")):
        parser = subparsers.add_parser(name, help=text, description=text)
        parser.add_argument("actuator", metavar="ACTUATOR", help="actuator name, e.g. x")
        add_connection_options(parser)
        parser.set_defaults(handler=run_motion, command_name=name)

    text = "change bounded learning and campaign parameters from the next trial"
    parser = subparsers.add_parser("set", help=text, description=text)
    parser.add_argument("actuator", metavar="ACTUATOR", help="actuator name, e.g. x")
    parser.add_argument(
        "--gain",
        type=float,
        metavar="GAMMA",
        help="learning gain gamma [V/m]; the axis checks 0 < gamma < 2/c",
    )
    parser.add_argument(
        "--cycles", type=int, metavar="N", help="commutation cycles per trial (1…10000)"
    )
    parser.add_argument(
        "--frequencies",
        metavar="HZ,HZ,...",
        help="f_alpha of successive trials [Hz], comma-separated, e.g. 1,10,21 (each ≤ 100)",
    )
    parser.add_argument(
        "--json",
        dest="raw_json",
        metavar="OBJECT",
        help="a SetParams JSON object sent verbatim, e.g. '{\"cycles_per_trial\": 20}'",
    )
    parser.add_argument(
        "--operation-learning", choices=("on", "off"), metavar="on|off",
        help="learn from the windows of normal operation (on) or not (off)",
    )
    add_connection_options(parser)
    parser.set_defaults(handler=run_set, command_name="set")

    text = "state of every live actuator, or of one"
    parser = subparsers.add_parser("status", help=text, description=text)
    parser.add_argument(
        "actuator", nargs="?", metavar="ACTUATOR", help="only this actuator (default: all)"
    )
    parser.add_argument("--json", action="store_true", help="print the payloads as JSON lines")
    add_connection_options(parser)
    parser.set_defaults(handler=run_status)

    text = "the latest trials of an actuator, from the daemon's ledger"
    parser = subparsers.add_parser("history", help=text, description=text)
    parser.add_argument("actuator", metavar="ACTUATOR", help="actuator name, e.g. x")
    parser.add_argument(
        "--limit", type=int_within(1, MAX_HISTORY_LIMIT), default=20, metavar="N",
        help=f"trials to show (1…{MAX_HISTORY_LIMIT}, default 20)",
    )
    parser.add_argument("--json", action="store_true", help="print the reply as JSON")
    add_connection_options(parser)
    parser.set_defaults(handler=run_history)

    text = "export the payload JSON Schemas (or check the committed ones)"
    parser = subparsers.add_parser("schemas", help=text, description=text)
    parser.add_argument(
        "--out",
        type=Path,
        default=DEFAULT_SCHEMA_DIR,
        metavar="DIR",
        help=f"folder of the schema files (default {DEFAULT_SCHEMA_DIR})",
    )
    parser.add_argument(
        "--check", action="store_true", help="exit 5 if the files differ from the models"
    )
    parser.set_defaults(handler=run_schemas)


def settings_from_args(args: argparse.Namespace) -> ZenohSettings:
    """ZenohSettings from --config (its [zenoh] table) and the explicit options."""
    from piezo_ilc.service.zenoh_api.settings import ZenohSettings

    settings = ZenohSettings()
    if args.config is not None:
        from piezo_ilc.service.config import load_config

        settings = load_config(args.config).zenoh
    updates: dict[str, Any] = {}
    if args.prefix:
        updates["prefix"] = args.prefix
    if args.zenoh_config:
        updates["config_file"] = args.zenoh_config
    if args.connect:
        updates["connect"] = args.connect
    if not updates:
        return settings
    return ZenohSettings.model_validate({**settings.model_dump(), **updates})


def fail(message: str, code: int) -> int:
    print(f"piezo-ilc: {message}", file=sys.stderr)
    return code


def with_client(args: argparse.Namespace, action: Any) -> int:
    """Open a client, run ``action(client)``, map every failure to an exit code."""
    try:
        from piezo_ilc.service.zenoh_api.client import COMMAND_TIMEOUT_S, OperatorClient

        settings = connection_settings(args)
        timeout = args.timeout if args.timeout is not None else COMMAND_TIMEOUT_S
        with OperatorClient(settings, command_timeout_s=timeout) as client:
            code: int = action(client)
            return code
    except Exception as exc:
        return exit_for(exc)


def connection_settings(args: argparse.Namespace) -> ZenohSettings:
    """Settings from the command line; SettingsFileError in plain words when they are bad."""
    from pydantic import ValidationError

    from piezo_ilc.service.config_files import SettingsFileError, describe_validation_error

    try:
        return settings_from_args(args)
    except ValidationError as exc:
        problems = "; ".join(describe_validation_error(exc, "connection"))
        raise SettingsFileError(f"bad connection settings: {problems}") from exc


def _is_config_error(exc: Exception) -> bool:
    """Whether ``exc`` is the daemon configuration's ConfigError, without importing it.

    service.config pulls in the learning core (numpy, scipy: over a second); only
    ``--config`` loads it, and without that module loaded no ConfigError can exist. An
    e-stop's error path must not wait for scipy.
    """
    config_module = sys.modules.get("piezo_ilc.service.config")
    return config_module is not None and isinstance(exc, config_module.ConfigError)


def exit_for(exc: Exception) -> int:
    """Print ``exc`` in plain words and return its exit code; re-raise what is not ours."""
    from piezo_ilc.service.config_files import SettingsFileError
    from piezo_ilc.service.zenoh_api.errors import (
        ConflictingReplies,
        MalformedReply,
        QueryRefused,
        ZenohApiError,
        ZenohConfigError,
    )
    from piezo_ilc.service.zenoh_api.untrusted import printable

    if isinstance(exc, SettingsFileError | ZenohConfigError) or _is_config_error(exc):
        return fail(str(exc), EXIT_USAGE)
    if isinstance(exc, QueryRefused):
        return fail(printable(exc.reason), EXIT_REFUSED)
    if isinstance(exc, MalformedReply):
        return fail(printable(str(exc)), EXIT_MALFORMED)
    if isinstance(exc, ConflictingReplies):
        return fail(f"warning: {printable(str(exc))}", EXIT_CONFLICT)
    if isinstance(exc, ZenohApiError):
        return fail(printable(str(exc)), EXIT_UNREACHABLE)
    raise exc


def _report_reply(reply: CommandReply) -> int:
    from piezo_ilc.service.zenoh_api.untrusted import printable

    state = f" (state {reply.state.value})" if reply.state is not None else ""
    if reply.ok:
        print(f"{reply.actuator}: {reply.command} accepted{state}")
        return EXIT_OK
    sentence = refusal_sentence(printable(reply.command), printable(reply.reason or ""))
    return fail(f"{reply.actuator}: {sentence}{state}", EXIT_REFUSED)


def refusal_sentence(command: str, reason: str) -> str:
    """``move refused: REASON``, once: the daemon's reasons mostly begin with the command's
    name already ("move refused: ...", "clear_fault failed: ..."), some do not."""
    if not reason:
        return f"{command} refused (no reason given)"
    if reason.startswith(f"{command} "):
        return reason
    return f"{command} refused: {reason}"


def run_motion(args: argparse.Namespace) -> int:
    def action(client: OperatorClient) -> int:
        return _report_reply(client.command(args.actuator, args.command_name))

    return with_client(args, action)


def _run_with_arguments(args: argparse.Namespace, fields: dict[str, Any]) -> int:
    # Sent as given: the daemon validates and its reason is what the operator sees.
    payload = json.dumps({k: v for k, v in fields.items() if v is not None},
                         allow_nan=True).encode()

    def action(client: OperatorClient) -> int:
        return _report_reply(client.command_raw(args.actuator, args.command_name, payload))

    return with_client(args, action)


def run_move(args: argparse.Namespace) -> int:
    return _run_with_arguments(args, {"position_m": args.position_m,
                                      "max_step_frequency_hz": args.max_step_frequency_hz})


def run_jog(args: argparse.Namespace) -> int:
    return _run_with_arguments(args, {"velocity_m_per_s": args.velocity_m_per_s})


def run_set(args: argparse.Namespace) -> int:
    if args.raw_json is not None:
        payload = args.raw_json.encode()
    else:
        fields: dict[str, Any] = {}
        if args.gain is not None:
            fields["learning_gain"] = args.gain
        if args.cycles is not None:
            fields["cycles_per_trial"] = args.cycles
        if args.operation_learning is not None:
            fields["operation_learning"] = args.operation_learning == "on"
        if args.frequencies is not None:
            try:
                fields["step_frequencies_hz"] = [
                    float(f) for f in args.frequencies.split(",") if f.strip()
                ]
            except ValueError:
                return fail(f"--frequencies: not numbers: {args.frequencies!r}", EXIT_USAGE)
        if not fields:
            return fail("set needs --gain, --cycles, --frequencies or --json", EXIT_USAGE)
        # Sent as given: the daemon validates and its reason is what the operator sees.
        payload = json.dumps(fields, allow_nan=True).encode()

    def action(client: OperatorClient) -> int:
        return _report_reply(client.command_raw(args.actuator, "set", payload))

    return with_client(args, action)


def status_lines(status: StatusPayload, width: int = LINE_WIDTH) -> list[str]:
    """One actuator's status for a terminal: a first line of figures, then reason and
    faults wrapped and indented, every line within ``width`` columns."""
    from piezo_ilc.service.zenoh_api.untrusted import printable

    trial = (
        "-"
        if status.trial_index is None
        else f"{status.trial_number}/{status.trial_count} ({status.trial_progress:.0%})"
    )
    head = (
        f"{status.actuator}: {status.state.value}  trial {trial}  "
        f"iter {status.iteration}  f_α {status.step_frequency_hz:g} Hz"
    )
    lines = textwrap.wrap(head, width, subsequent_indent="    ")
    position = "unknown" if status.position_m is None else f"{status.position_m:.9g} m"
    if status.target_position_m is not None:
        lines.append(
            f"  position {position}  target {status.target_position_m:.9g} m"
            + ("  in position" if status.in_position else "")
        )
    elif status.position_m is None:
        lines.append("  position unknown (the board's encoder not read yet)")
    notes = []
    if status.reason:
        notes.append(f"reason: {printable(status.reason)}")
    if status.faults:
        notes.append(f"faults: {printable(', '.join(status.faults))}")
    for note in notes:
        lines += textwrap.wrap(
            note, width, initial_indent="  ", subsequent_indent="    ", break_on_hyphens=False
        )
    return lines


def run_status(args: argparse.Namespace) -> int:
    def action(client: OperatorClient) -> int:
        names = [args.actuator] if args.actuator else client.actuators()
        if not names:
            return fail("no actuator is alive on this Zenoh network", EXIT_UNREACHABLE)
        for name in names:
            status = client.status(name)
            if args.json:
                # ASCII-only JSON: no control character of a text field reaches the terminal.
                print(json.dumps(status.model_dump(mode="json"), ensure_ascii=True))
                continue
            print("\n".join(status_lines(status)))
        return EXIT_OK

    return with_client(args, action)


def run_history(args: argparse.Namespace) -> int:
    from piezo_ilc.service.zenoh_api.untrusted import printable

    def action(client: OperatorClient) -> int:
        reply = client.history(args.actuator, args.limit)
        if args.json:
            print(json.dumps(reply.model_dump(mode="json"), ensure_ascii=True))
            return EXIT_OK
        print(
            f"{'campaign':>8} {'trial':>5} {'iter':>4} {'f_α [Hz]':>8} "
            f"{'RMS(e) nm':>10} {'RMS(e_td) nm':>12} upd  reason"
        )
        for t in reply.trials:
            rms = f"{t.metrics.rms_error_m * 1e9:10.2f}" if t.metrics else f"{'-':>10}"
            td = f"{t.metrics.rms_trend_deviation_m * 1e9:12.2f}" if t.metrics else f"{'-':>12}"
            campaign = "op" if t.campaign_id is None else t.campaign_id
            line = (
                f"{campaign:>8} {t.trial_number:>5} {t.iteration:>4} "
                f"{t.mean_step_frequency_hz:>8.2f} {rms} {td} "
                f"{'yes' if t.update_applied else 'no':<4} {printable(t.reason or '')}"
            )
            print(line if len(line) <= LINE_WIDTH else line[: LINE_WIDTH - 1] + "…")
        return EXIT_OK

    return with_client(args, action)


def run_schemas(args: argparse.Namespace) -> int:
    from piezo_ilc.service.api.models import schema_documents

    documents = schema_documents()
    out: Path = args.out
    if args.check:
        stale = [
            name
            for name, text in documents.items()
            if not (out / name).is_file() or (out / name).read_text() != text
        ]
        extra = (
            sorted(p.name for p in out.glob("*.json") if p.name not in documents)
            if out.is_dir()
            else []
        )
        if stale or extra:
            return fail(
                f"schemas in {out} are out of date: {', '.join(stale + extra)} "
                "(run: piezo-ilc schemas)",
                EXIT_STALE_SCHEMAS,
            )
        print(f"{len(documents)} schemas in {out} match the models")
        return EXIT_OK
    out.mkdir(parents=True, exist_ok=True)
    for name, text in documents.items():
        (out / name).write_text(text)
    print(f"wrote {len(documents)} schemas to {out}")
    return EXIT_OK
