"""`parkagent run`: the live agent on the probe car (SocketCAN + serial GPS or gpsd)."""

from __future__ import annotations

import argparse
import queue
import signal
import sys
import threading
from pathlib import Path
from typing import TYPE_CHECKING

from agent.model.errors import InputError, SkipCounter
from agent.model.signing import message_signer

if TYPE_CHECKING:
    from agent.car.sinks.ownmap import OwnMapSink


def add_parser(sub) -> None:
    p = sub.add_parser(
        "run",
        help="run the live agent: SocketCAN radar and GPS in, occupancy messages out",
        description=(
            "Reads the radar over SocketCAN (python-can, kernel filters for the radar "
            "profile's ids) and NMEA from a serial receiver or a gpsd server, runs the same "
            "pipeline as `parkagent replay`, and writes every message to the durable spool "
            "and the configured UDP / Unix datagram / stdout sinks. Speaks systemd's notify "
            "protocol (READY, STATUS, WATCHDOG). Prints 'parkagent: ready' on stderr once "
            "it receives. SIGTERM or SIGINT closes the open segment, writes its message and "
            "exits 0; SIGUSR1 logs the status line. Flags override the config file."
        ),
    )
    p.add_argument("--config", metavar="FILE", help="agent.toml (e.g. /etc/parkagent/agent.toml)")
    p.add_argument("--vehicle", metavar="FILE", help="the vehicle file")
    p.add_argument("--map", metavar="FILE", help="the stall map (GeoJSON)")
    p.add_argument("--interface", metavar="NAME", help="python-can interface (socketcan)")
    p.add_argument(
        "--channel",
        action="append",
        metavar="IFACE|NAME=IFACE",
        help="CAN interface, e.g. can0 or vcan0; where the vehicle file's sensors name their "
        "channels, NAME=IFACE opens IFACE for the channel NAME (repeat per bus; by default "
        "each channel is the interface of its name)",
    )
    p.add_argument("--gps-device", metavar="DEV", help="serial NMEA receiver, e.g. /dev/ttyUSB0")
    p.add_argument("--baud", type=int, metavar="N", help="serial baud rate (e.g. 4800..115200)")
    p.add_argument("--gpsd", metavar="HOST:PORT", help="read TPV reports from gpsd instead")
    p.add_argument("--no-gps", action="store_true", help="no GPS source (tests)")
    p.add_argument(
        "--wait",
        action="store_true",
        help="keep retrying a CAN interface or GPS device that cannot be opened at start "
        "(the systemd unit does: at boot a USB receiver may come later); without it, "
        "exit status 2 at once",
    )
    p.add_argument(
        "--gps-loss", type=float, metavar="S", help="seconds without a fix that close a segment"
    )
    p.add_argument(
        "--state-dir",
        metavar="DIR",
        help="seq counter and spool (default: $STATE_DIRECTORY or /var/lib/parkagent)",
    )
    p.add_argument(
        "--key-file",
        metavar="FILE",
        help="sign every message with this vehicle's HMAC-SHA256 key (a `parkagent fuse "
        "--keys` file holding the vehicle's id); without it messages go unsigned",
    )
    p.add_argument(
        "--calibration",
        metavar="FILE",
        help="measured error rates (`parkagent calibrate`): the car then keeps its own map of "
        "its passes, fused as the fusion service does, in <state dir>/own_map.geojson",
    )
    p.add_argument("--udp", action="append", metavar="URL", help="udp://ADDR:PORT[?ttl=1] target")
    p.add_argument("--unix", action="append", metavar="URL", help="unix:///path datagram target")
    p.add_argument("--stdout", action="store_true", help="also JSON Lines on stdout")
    p.add_argument("--no-spool", action="store_true", help="no spool (messages only on the wire)")
    p.add_argument(
        "--status-interval",
        type=float,
        metavar="S",
        help="seconds between STATUS= updates and stats-file writes (default 5)",
    )
    p.add_argument(
        "--stats-json",
        metavar="FILE",
        help="write the counters as JSON here at every status interval and at exit",
    )
    p.set_defaults(func=run)


def can_readers(cfg, radars, inbox, where) -> list:
    """One reader per CAN bus: the configured channel when the vehicle file's sensors name
    none, else one per channel they name (opened as the interface the [can] channels table
    or --channel NAME=IFACE maps it to, its frames labelled with the vehicle's name)."""
    from agent.car.interfaces.socketcan import CanReader

    buses = radars.buses
    if buses[0].channel is None:
        if cfg.can_channels:
            names = ", ".join(sorted(cfg.can_channels))
            raise InputError(
                where, f"channels {names} are mapped but no [[radar.sensors]] names a channel"
            )
        return [
            CanReader(
                cfg.can_channel, radars.can_ids(), inbox, cfg.can_interface,
                bitrate=cfg.can_bitrate, fd=radars.needs_fd,
            )
        ]  # fmt: skip
    unknown = sorted(set(cfg.can_channels) - {b.channel for b in buses})
    if unknown:
        known = ", ".join(b.channel for b in buses)
        raise InputError(
            where, f"channel(s) {', '.join(unknown)} mapped, but the sensors name only {known}"
        )
    return [
        CanReader(
            cfg.can_channels.get(b.channel, b.channel), b.can_ids(), inbox, cfg.can_interface,
            bitrate=cfg.can_bitrate, fd=b.needs_fd, label=b.channel,
        )
        for b in buses
    ]  # fmt: skip


def apply_flags(cfg, args: argparse.Namespace):
    if args.vehicle:
        cfg.vehicle_file = Path(args.vehicle)
    if args.map:
        cfg.map_file = Path(args.map)
    if args.interface:
        cfg.can_interface = args.interface
    specs = [args.channel] if isinstance(args.channel, str) else (args.channel or [])
    for spec in specs:
        name, eq, iface = spec.partition("=")
        if not eq:
            cfg.can_channel = spec
        elif name and iface and not any(c.isspace() for c in spec):
            cfg.can_channels = {**cfg.can_channels, name: iface}
        else:
            raise InputError(None, f"--channel wants IFACE or NAME=IFACE, not {spec!r}")
    if args.gps_device:
        cfg.gps_source, cfg.gps_device = "serial", args.gps_device
    if args.baud is not None:
        if args.baud <= 0:
            raise InputError(None, f"--baud must be a positive number, not {args.baud}")
        cfg.gps_baud = args.baud
    if args.gpsd:
        host, _, port = args.gpsd.rpartition(":")
        if not host or not port.isdigit() or not 0 < int(port) < 65536:
            raise InputError(None, f"--gpsd wants HOST:PORT, not {args.gpsd!r}")
        cfg.gps_source, cfg.gpsd_host, cfg.gpsd_port = "gpsd", host.strip("[]"), int(port)
    if args.no_gps:
        cfg.gps_source = "none"
    if args.gps_loss is not None:
        if not args.gps_loss > 0:
            raise InputError(None, f"--gps-loss must be a positive number, not {args.gps_loss}")
        cfg.gps_loss_s = args.gps_loss
    if args.state_dir:
        cfg.state_dir = Path(args.state_dir)
    if args.key_file:
        cfg.key_file = Path(args.key_file)
    if args.calibration:
        cfg.calibration_file = Path(args.calibration)
    sinks = dict(cfg.sinks)
    if args.udp:
        sinks["udp"] = list(_listify(sinks.get("udp"))) + args.udp
    if args.unix:
        sinks["unix"] = list(_listify(sinks.get("unix"))) + args.unix
    if args.stdout:
        sinks["stdout"] = True
    if args.no_spool:
        sinks["spool"] = False
    cfg.sinks = sinks
    return cfg


def own_map_sink(
    cfg, state_dir: Path, spool_dir: Path, calibration, stall_map, skips: SkipCounter
) -> OwnMapSink:
    """The car's own map of its passes, rebuilt from the spool (every message it emitted)
    so that a restart continues it rather than starting from the prior. Damaged spool
    records are counted in ``skips`` and left out."""
    from agent.car.sinks.ownmap import OwnMapSink
    from agent.car.sinks.spool import read_spool

    path = Path(cfg.own_map)
    sink = OwnMapSink(path if path.is_absolute() else state_dir / path, calibration, stall_map)
    if spool_dir.is_dir():
        msgs = read_spool(spool_dir, skips)
        sink.restore(sorted(msgs, key=lambda m: m["seq"] if type(m.get("seq")) is int else 0))
        skips.merge(sink.skips)
    return sink


def _listify(value) -> list:
    if value is None:
        return []
    return [value] if isinstance(value, str) else list(value)


def run(args: argparse.Namespace) -> int:
    # Signals first: a SIGTERM while the heavy modules load must still end in a clean stop
    # (exit 0), not the default death.
    stop = threading.Event()
    status_event = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGUSR1, lambda *_: status_event.set())

    from agent.car.config import AgentConfig, load_config

    cfg = load_config(args.config) if args.config else AgentConfig()
    cfg = apply_flags(cfg, args)
    if cfg.vehicle_file is None:
        raise InputError(args.config, "no vehicle file: give --vehicle or [vehicle] file")
    status_interval = args.status_interval if args.status_interval else 5.0
    if not status_interval > 0:
        raise InputError(None, "--status-interval must be positive")

    from agent.car.daemon import INBOX_BATCHES, Daemon, DaemonParts
    from agent.car.pipeline import FrontEnd, SegmentProcessor
    from agent.car.sinks import sinks_from_config
    from agent.car.sinks.spool import last_spooled_seq
    from agent.model.sdnotify import Notifier
    from agent.model.stallmap import load_stall_map
    from agent.model.state import SeqCounter, default_state_dir
    from agent.model.vehicle import load_vehicle

    vehicle = load_vehicle(cfg.vehicle_file)
    sign = message_signer(cfg.key_file, vehicle.vehicle_id) if cfg.key_file else None
    stall_map = load_stall_map(cfg.map_file, SkipCounter()) if cfg.map_file else None
    front = FrontEnd(vehicle)  # loads the radar profile (the DBC): a bad one stops us here
    # The detector's modules (scikit-learn...) are imported now, not at the first segment:
    # a broken install fails before READY, where systemd sees it, and the first segment
    # does not stall the worker for the import.
    import agent.car.detect.occupancy  # noqa: F401
    import agent.model.messages  # noqa: F401

    state_dir = cfg.state_dir or default_state_dir()
    try:
        state_dir.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise InputError(state_dir, f"cannot create the state directory: {e.strerror}") from None
    calibration = None
    if cfg.calibration_file:
        from agent.model.calibration import load_calibration

        calibration = load_calibration(cfg.calibration_file)
    sinks = sinks_from_config(cfg.sinks, state_dir, where=cfg.where)
    seq = None
    try:
        spool_dir = Path(cfg.sinks.get("spool_dir", "spool"))
        spool_dir = spool_dir if spool_dir.is_absolute() else state_dir / spool_dir
        start_skips = SkipCounter()
        if calibration is not None:
            own = own_map_sink(cfg, state_dir, spool_dir, calibration, stall_map, start_skips)
            sinks.sinks.append(("own_map", own))
        floor = 1
        if spool_dir.is_dir():
            # What the own map's rebuild has counted already is not counted twice.
            seen = None if calibration is not None else start_skips
            floor = (last_spooled_seq(spool_dir, seen) or 0) + 1
        if start_skips.total():
            print(f"parkagent: spool: {start_skips.summary()}", file=sys.stderr, flush=True)
            front.stats.skips.merge(start_skips)
        seq = SeqCounter(state_dir, vehicle.vehicle_id, floor=floor)
        processor = SegmentProcessor(vehicle, stall_map, seq_source=seq.next)
        inbox: queue.Queue = queue.Queue(maxsize=INBOX_BATCHES)
        readers = can_readers(cfg, front.radars, inbox, cfg.vehicle_file)
        if cfg.gps_source == "serial":
            from agent.car.interfaces.serialgps import SerialGpsReader

            readers.append(SerialGpsReader(cfg.gps_device, cfg.gps_baud, inbox))
        elif cfg.gps_source == "gpsd":
            from agent.car.interfaces.gpsd import GpsdReader

            readers.append(GpsdReader(cfg.gpsd_host, cfg.gpsd_port, inbox))
        parts = DaemonParts(front, processor, sinks, Notifier.from_env(), readers, inbox, sign=sign)
        daemon = Daemon(
            parts,
            gps_loss_s=cfg.gps_loss_s,
            status_interval_s=status_interval,
            stats_path=args.stats_json,
            stop_event=stop,
            status_event=status_event,
            require_open=not args.wait,
        )
    except BaseException:
        sinks.close()
        if seq is not None:
            seq.close()
        raise
    try:
        return daemon.run()
    finally:
        seq.close()
