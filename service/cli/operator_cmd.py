"""`piezo-ilc start|stop|pause|resume|abort|estop|set|move|jog|hold|zero|status|history|schemas`.

Each command talks to a running daemon over Zenoh (``--connect``, default
tcp/127.0.0.1:7447) and exits 0 when the daemon accepted it, or non-zero with the
daemon's reason on stderr. `schemas` exports the payload JSON Schemas.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from piezo_ilc.service.zenoh_api.client import OperatorClient
    from piezo_ilc.service.zenoh_api.settings import ZenohSettings

EXIT_OK = 0
EXIT_REFUSED = 1  # the daemon answered: not allowed now, or invalid arguments
EXIT_USAGE = 2  # argparse's own code for bad command lines
EXIT_UNREACHABLE = 3  # no daemon, unknown actuator, no reply in time
EXIT_MALFORMED = 4  # a reply that does not match the payload schema
EXIT_STALE_SCHEMAS = 5  # `schemas --check`: committed files differ from the models

MOTION = ("start", "stop", "pause", "resume", "abort", "estop")
DEFAULT_SCHEMA_DIR = Path("docs/schemas")


def add_connection_options(parser: argparse.ArgumentParser) -> None:
    """Options shared by every command that talks to a daemon (also used by `watch`)."""
    group = parser.add_argument_group("connection")
    group.add_argument(
        "--connect",
        action="append",
        metavar="ENDPOINT",
        help="Zenoh endpoint of the daemon or router (repeatable; default tcp/127.0.0.1:7447)",
    )
    group.add_argument("--prefix", help="key-expression prefix (default piezo)")
    group.add_argument("--config", type=Path, help="daemon TOML: take the [zenoh] table from it")
    group.add_argument(
        "--zenoh-config", type=Path, help="Zenoh JSON5 base configuration (TLS, user/password)"
    )
    group.add_argument(
        "--timeout", type=float, default=None, help="seconds to wait for a command reply"
    )


def register(subparsers: Any) -> None:
    for name in MOTION:
        parser = subparsers.add_parser(name, help=f"{name} an actuator's campaign")
        parser.add_argument("actuator")
        add_connection_options(parser)
        parser.set_defaults(handler=run_motion, command_name=name)

    parser = subparsers.add_parser("move", help="walk an actuator to an absolute position")
    parser.add_argument("actuator")
    parser.add_argument("--to", dest="position_m", type=float, required=True,
                        metavar="METRES", help="target position [m], e.g. 25e-6")
    parser.add_argument("--max-frequency", dest="max_step_frequency_hz", type=float,
                        metavar="HZ", help="|f_alpha| bound of this move (default: configured)")
    add_connection_options(parser)
    parser.set_defaults(handler=run_move, command_name="move")

    parser = subparsers.add_parser("jog", help="walk an actuator at a velocity")
    parser.add_argument("actuator")
    parser.add_argument("--velocity", dest="velocity_m_per_s", type=float, required=True,
                        metavar="M_PER_S", help="signed velocity [m/s], e.g. -20e-6")
    add_connection_options(parser)
    parser.set_defaults(handler=run_jog, command_name="jog")

    for name, text in (("hold", "hold an actuator's position (a move or jog brakes first)"),
                       ("zero", "make an actuator's current position the zero")):
        parser = subparsers.add_parser(name, help=text)
        parser.add_argument("actuator")
        add_connection_options(parser)
        parser.set_defaults(handler=run_motion, command_name=name)

    parser = subparsers.add_parser("set", help="change bounded learning/campaign parameters")
    parser.add_argument("actuator")
    parser.add_argument("--gain", type=float, help="learning gain gamma [V/m] (0 < gamma < 2/c)")
    parser.add_argument("--cycles", type=int, help="commutation cycles per trial")
    parser.add_argument(
        "--frequencies", help="comma-separated f_alpha of successive trials [Hz], e.g. 1,10,21"
    )
    parser.add_argument(
        "--operation-learning", choices=("on", "off"),
        help="learn from the windows of normal operation",
    )
    parser.add_argument("--json", dest="raw_json", help="the SetParams JSON object, verbatim")
    add_connection_options(parser)
    parser.set_defaults(handler=run_set, command_name="set")

    parser = subparsers.add_parser("status", help="state of every (or one) actuator")
    parser.add_argument("actuator", nargs="?")
    parser.add_argument("--json", action="store_true", help="print the payloads as JSON")
    add_connection_options(parser)
    parser.set_defaults(handler=run_status)

    parser = subparsers.add_parser("history", help="latest trials of an actuator (ledger)")
    parser.add_argument("actuator")
    parser.add_argument("--limit", type=int, default=20)
    parser.add_argument("--json", action="store_true", help="print the reply as JSON")
    add_connection_options(parser)
    parser.set_defaults(handler=run_history)

    parser = subparsers.add_parser("schemas", help="export the payload JSON Schemas")
    parser.add_argument("--out", type=Path, default=DEFAULT_SCHEMA_DIR)
    parser.add_argument(
        "--check", action="store_true", help="exit non-zero if the files differ from the models"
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


def _fail(message: str, code: int) -> int:
    print(f"piezo-ilc: {message}", file=sys.stderr)
    return code


def with_client(args: argparse.Namespace, action: Any) -> int:
    """Open a client, run ``action(client)``, map every failure to an exit code."""
    from pydantic import ValidationError

    from piezo_ilc.service.config import ConfigError
    from piezo_ilc.service.zenoh_api.client import COMMAND_TIMEOUT_S, OperatorClient
    from piezo_ilc.service.zenoh_api.errors import MalformedReply, QueryRefused, ZenohApiError

    try:
        settings = settings_from_args(args)
    except (ValidationError, ConfigError) as exc:
        return _fail(f"bad connection settings: {exc}", EXIT_USAGE)
    timeout = args.timeout if args.timeout is not None else COMMAND_TIMEOUT_S
    try:
        with OperatorClient(settings, command_timeout_s=timeout) as client:
            code: int = action(client)
            return code
    except QueryRefused as exc:
        return _fail(exc.reason, EXIT_REFUSED)
    except MalformedReply as exc:
        return _fail(str(exc), EXIT_MALFORMED)
    except ZenohApiError as exc:
        return _fail(str(exc), EXIT_UNREACHABLE)


def _report_reply(reply: Any) -> int:
    state = f" (state {reply.state.value})" if reply.state is not None else ""
    if reply.ok:
        print(f"{reply.actuator}: {reply.command} accepted{state}")
        return EXIT_OK
    return _fail(f"{reply.actuator}: {reply.command} refused: {reply.reason}{state}", EXIT_REFUSED)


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
                return _fail(f"--frequencies: not numbers: {args.frequencies!r}", EXIT_USAGE)
        # Sent as given: the daemon validates and its reason is what the operator sees.
        payload = json.dumps(fields, allow_nan=True).encode()

    def action(client: OperatorClient) -> int:
        return _report_reply(client.command_raw(args.actuator, "set", payload))

    return with_client(args, action)


def run_status(args: argparse.Namespace) -> int:
    def action(client: OperatorClient) -> int:
        names = [args.actuator] if args.actuator else client.actuators()
        if not names:
            return _fail("no actuator is alive on this Zenoh network", EXIT_UNREACHABLE)
        for name in names:
            status = client.status(name)
            if args.json:
                print(status.model_dump_json())
                continue
            trial = (
                "-"
                if status.trial_index is None
                else f"{status.trial_index + 1}/{status.trial_count} ({status.trial_progress:.0%})"
            )
            line = (
                f"{status.actuator}: {status.state.value}  trial {trial}  "
                f"iteration {status.iteration}  f_alpha {status.step_frequency_hz:g} Hz"
            )
            if status.target_position_m is not None:
                line += (
                    f"  position {status.position_m:.9g} m  target "
                    f"{status.target_position_m:.9g} m"
                    f"{'  in position' if status.in_position else ''}"
                )
            if status.reason:
                line += f"  reason: {status.reason}"
            if status.faults:
                line += f"  faults: {', '.join(status.faults)}"
            print(line)
        return EXIT_OK

    return with_client(args, action)


def run_history(args: argparse.Namespace) -> int:
    def action(client: OperatorClient) -> int:
        reply = client.history(args.actuator, args.limit)
        if args.json:
            print(reply.model_dump_json())
            return EXIT_OK
        print(
            f"{'campaign':>8} {'trial':>5} {'iter':>4} {'f_alpha':>8} "
            f"{'rms(e) nm':>10} {'rms(e_td) nm':>12} applied  reason"
        )
        for t in reply.trials:
            rms = f"{t.metrics.rms_error_m * 1e9:10.2f}" if t.metrics else f"{'-':>10}"
            td = f"{t.metrics.rms_trend_deviation_m * 1e9:12.2f}" if t.metrics else f"{'-':>12}"
            campaign = "op" if t.campaign_id is None else t.campaign_id
            print(
                f"{campaign:>8} {t.trial_index:>5} {t.iteration:>4} "
                f"{t.mean_step_frequency_hz:>8.2f} {rms} {td} "
                f"{'yes' if t.update_applied else 'no ':>7}  {t.reason or ''}"
            )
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
            return _fail(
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
