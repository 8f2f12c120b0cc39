"""The ``trackside`` command: the whole system (``up``), each service alone, and the
offline tools (``analyze``, ``replay``)."""

from __future__ import annotations

import argparse
import signal
import subprocess
import sys
import time
from pathlib import Path

from services.runtime import SOFTWARE_VERSION, die_with_parent, freeze_startup_objects, setup_logging, stop_on_signals
from services.settings import Settings, SettingsError, load_settings
from services.transport import DEFAULT_HUB


def _settings(args, **flags) -> Settings:
    """Settings from the file, the environment and the flags in ``args`` (``flags``: more
    flags, or other fields for the same flags; a ``None`` flag was not given)."""
    common = dict(connect=args.connect, layout=args.layout, data_dir=getattr(args, "data_dir", None),
                  train=getattr(args, "train", None), api_host=getattr(args, "host", None),
                  api_port=getattr(args, "port", None))
    return load_settings(args.config, **{**common, **flags})


def _layout(settings: Settings):
    from schemas.layout import default_layout, load_layout
    return load_layout(settings.layout) if settings.layout else default_layout()


def _train(settings: Settings) -> dict | None:
    if settings.train is None:
        return None
    from services.interchange import InputError, read_train
    try:
        return read_train(settings.train)
    except InputError as err:
        raise SettingsError(str(err)) from None


def _positive(text: str) -> float:
    value = float(text)
    if not value > 0:
        raise argparse.ArgumentTypeError(f"must be a positive number, got {text}")
    return value


def _add_common(p: argparse.ArgumentParser, data_dir: bool = False, train: bool = False,
                many_sites: bool = False) -> None:
    p.add_argument("--config", type=Path, metavar="FILE",
                   help="TOML configuration file (env TRACKSIDE_CONFIG); TRACKSIDE_* variables and flags override it")
    p.add_argument("--connect", action="append", metavar="ENDPOINT",
                   help=f"Zenoh endpoint of the hub to connect to (default {DEFAULT_HUB}; env TRACKSIDE_CONNECT)")
    if many_sites:
        p.add_argument("--layout", type=Path, action="append",
                       help="layout.json of a site this worker serves; repeat for several sites (env "
                            "TRACKSIDE_LAYOUTS, comma-separated; default: TRACKSIDE_LAYOUT, else the packaged "
                            "66-FBG hybrid layout)")
    else:
        p.add_argument("--layout", type=Path,
                       help="layout.json of the site (default: the packaged 66-FBG hybrid layout)")
    if data_dir:
        p.add_argument("--data-dir", type=Path, help="recordings, store and learned state (default ./data)")
    if train:
        p.add_argument("--train", type=Path, help="trackside.train/1 JSON with facts about the trains")


# --------------------------------------------------------------------------- services
def cmd_hub(args) -> int:
    import zenoh

    from services.transport import zenoh_config
    log = setup_logging("hub")
    stop = stop_on_signals()
    session = zenoh.open(zenoh_config("router", listen=[args.listen]))
    log.info("Zenoh hub (router) listening on %s", args.listen)
    stop.wait()
    session.close()
    return 0


def cmd_sim(args) -> int:
    from interrogator_sim import load_scenario, write_recording
    log = setup_logging("sim")
    settings = _settings(args)
    layout = _layout(settings)
    scenario = load_scenario(Path(args.scenario) if args.scenario else _default_scenario())
    if args.out:
        write_recording(scenario, layout, Path(args.out))
        log.info("wrote recording folder %s", args.out)
        return 0
    from services.sim_service import SimService
    stop = stop_on_signals()
    SimService(scenario, layout, settings.connect, realtime=not args.as_fast_as_possible,
               wait_for=args.wait_for, speed=args.speed).run(stop)
    return 0


def _default_scenario() -> Path:
    import interrogator_sim
    return Path(interrogator_sim.__file__).with_name("scenarios") / "demo.json"


def cmd_segment(args) -> int:
    from services.segment import SegmentService
    setup_logging("segment")
    settings = _settings(args)
    stop = stop_on_signals()
    service = SegmentService(_layout(settings), settings.connect, train=_train(settings))
    freeze_startup_objects()
    service.run(stop)
    return 0


def cmd_detect(args) -> int:
    from schemas.layout import load_layout
    from services.detect import DetectService
    setup_logging("detect")
    # --layout, once per site, sets `layouts`; without any, the worker serves `layout`.
    settings = _settings(args, layout=None, layouts=args.layout, instance=args.instance,
                         max_passage_s=args.max_passage_s)
    layouts = [load_layout(f) for f in settings.layouts] or [_layout(settings)]
    stop = stop_on_signals()
    try:
        service = DetectService(layouts, settings.connect, settings.data_dir, train=_train(settings),
                                instance=settings.instance, max_passage_s=settings.max_passage_s)
    except ValueError as err:
        raise SettingsError(str(err)) from None
    freeze_startup_objects()
    service.run(stop)
    return 0


def cmd_api(args) -> int:
    import uvicorn

    from services.api.app import create_app
    setup_logging("api")
    settings = _settings(args)
    from services.retention import RetentionPolicy
    retention = RetentionPolicy(max_age_days=settings.retention_max_age_days,
                                max_total_gb=settings.retention_max_total_gb)
    app = create_app(settings.data_dir / "trackside.sqlite", connect=settings.connect,
                     data_dir=settings.data_dir, api_key=settings.api_key,
                     protect_reads=settings.api_protect_reads, retention=retention)
    freeze_startup_objects()
    # Live-event streams would otherwise hold a shutdown open.
    uvicorn.run(app, host=settings.api_host, port=settings.api_port, log_level="warning",
                timeout_graceful_shutdown=2)
    return 0


def cmd_up(args) -> int:
    """Hub in this process, every service as a child process; Ctrl-C stops them all."""
    import zenoh

    from services.transport import zenoh_config
    log = setup_logging("up")
    stop = stop_on_signals()
    hub = zenoh.open(zenoh_config("router", listen=[args.listen]))
    base = [sys.executable, "-m", "services.cli"]
    bus = ["--connect", args.listen] + (["--layout", args.layout] if args.layout else [])
    data = ["--data-dir", str(args.data_dir)]
    sim = ["--scenario", args.scenario] if args.scenario else []
    commands = {"api": base + ["api", *bus, *data, "--host", "127.0.0.1", "--port", str(args.port)]}
    for i in range(1, args.workers + 1):
        commands["detect" if args.workers == 1 else f"detect-{i}"] = base + ["detect", *bus, *data]
    commands["segment"] = base + ["segment", *bus]
    commands["sim"] = base + ["sim", *bus, *sim, "--wait-for", "segment", "--wait-for", "detect"]
    children: dict[str, subprocess.Popen] = {}
    for name, cmd in commands.items():
        children[name] = subprocess.Popen(cmd, preexec_fn=die_with_parent)
    log.info("Trackside is up: API on http://127.0.0.1:%d (docs at /docs), hub %s, data in %s",
             args.port, args.listen, args.data_dir)
    exit_code = 0
    while not stop.wait(0.5):
        if "sim" in children and children["sim"].poll() == 0:
            log.info("the simulator's scenario has ended; the other services keep running")
            children.pop("sim")
        dead = {n: c.returncode for n, c in children.items() if c.poll() is not None}
        if dead:
            log.error("service(s) exited unexpectedly: %s; stopping the others", dead)
            exit_code = 1
            break
    _stop_children(children, log)
    hub.close()
    return exit_code


def _stop_children(children: dict[str, subprocess.Popen], log, grace_s: float = 4.0) -> None:
    # The simulator stops first so that the detectors can finish the files they have open.
    for role in ("sim", "segment", "detect", "api"):
        for name, c in children.items():
            if name.split("-")[0] == role and c.poll() is None:
                c.send_signal(signal.SIGTERM)
    deadline = time.monotonic() + grace_s
    for name, c in children.items():
        try:
            c.wait(timeout=max(0.05, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            log.warning("%s did not stop within %.0f s: killed", name, grace_s)
            c.kill()
            c.wait()


# --------------------------------------------------------------------------- offline tools
def cmd_analyze(args) -> int:
    from schemas.messages import report_json
    from services.offline import analyze_dir
    setup_logging("analyze")
    text = report_json(analyze_dir(Path(args.recording_dir), SOFTWARE_VERSION))
    if args.out:
        Path(args.out).write_text(text + "\n")
    else:
        sys.stdout.write(text + "\n")
    return 0


def cmd_import(args) -> int:
    from services.convert import import_dir
    setup_logging("import")
    print(import_dir(Path(args.recording_dir), Path(args.out)))
    return 0


def cmd_export(args) -> int:
    from services.convert import export_file
    setup_logging("export")
    print(export_file(Path(args.file), Path(args.out)))
    return 0


def cmd_replay(args) -> int:
    from services.replay import replay_file
    setup_logging("replay")
    diff = replay_file(Path(args.file), config_path=Path(args.config) if args.config else None,
                       start_s=args.start, end_s=args.end)
    sys.stdout.write(diff.render() + "\n")
    return 0 if diff.identical or args.config else 1


# --------------------------------------------------------------------------- parser
def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="trackside", description=__doc__)
    parser.add_argument("--version", action="version", version=f"trackside {SOFTWARE_VERSION}")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("up", help="run the whole system on this machine (hub, simulator, segmentation, "
                                  "detector, API on http://127.0.0.1:8000)")
    p.add_argument("--listen", default=DEFAULT_HUB, help=f"hub endpoint (default {DEFAULT_HUB})")
    p.add_argument("--port", type=int, default=8000, help="API port on 127.0.0.1 (default 8000)")
    p.add_argument("--data-dir", type=Path, default=Path("data"), help="recordings and store (default ./data)")
    p.add_argument("--scenario", help="simulator scenario (default: the endless demo)")
    p.add_argument("--layout", help="layout.json (default: packaged hybrid layout)")
    p.add_argument("--workers", type=int, default=1, choices=range(1, 9), metavar="N",
                   help="detector workers sharing the passages (1-8, default 1)")
    p.set_defaults(func=cmd_up)

    p = sub.add_parser("hub", help="a Zenoh router on loopback for services on this machine")
    p.add_argument("--listen", default=DEFAULT_HUB)
    p.set_defaults(func=cmd_hub)

    p = sub.add_parser("sim", help="the simulated interrogator: stream a scenario over Zenoh, or write "
                                   "it as an interchange folder with --out")
    _add_common(p)
    p.add_argument("--scenario", help="scenario JSON (default: the endless demo)")
    p.add_argument("--out", help="write an interchange recording folder (layout, CSVs, truth.json) instead")
    p.add_argument("--as-fast-as-possible", action="store_true", help="do not pace in real time")
    p.add_argument("--speed", type=_positive, default=1.0,
                   help="pace at this many simulated seconds per second (default 1: real time)")
    p.add_argument("--wait-for", action="append", metavar="ROLE", default=[],
                   help="start streaming only when this service (segment, detect) of the site is alive")
    p.set_defaults(func=cmd_sim)

    p = sub.add_parser("segment", help="trigger and segmentation service: passages, axles, wheel windows")
    _add_common(p, train=True)
    p.set_defaults(func=cmd_segment)

    p = sub.add_parser("detect", help="detector worker: flat and polygon verdicts, alarms, MCAP per passage")
    _add_common(p, data_dir=True, train=True, many_sites=True)
    p.add_argument("--instance", help="this worker's name on the bus, unique (env TRACKSIDE_INSTANCE; "
                                      "default: host-pid)")
    # No argparse type: the settings validate it, naming the field like a bad file or env value.
    p.add_argument("--max-passage-s", metavar="S",
                   help="finish a passage without verdicts when its end has not come this long after its "
                        f"start (env TRACKSIDE_MAX_PASSAGE_S; default {Settings.model_fields['max_passage_s'].default:g} s, above "
                        "the segmentation's own 600 s limit)")
    p.set_defaults(func=cmd_detect)

    p = sub.add_parser("api", help="REST API: alarms, per-train wheel reports, recordings")
    _add_common(p, data_dir=True)
    p.add_argument("--host", help="address to bind (default 127.0.0.1)")
    p.add_argument("--port", type=int, help="port (default 8000)")
    p.set_defaults(func=cmd_api)

    p = sub.add_parser("analyze", help="analyse an interchange recording folder and print the report "
                                       "(trackside.report/1)")
    p.add_argument("recording_dir")
    p.add_argument("--out", help="write the report here instead of standard output")
    p.set_defaults(func=cmd_analyze)

    p = sub.add_parser("import", help="convert an interchange recording folder into one MCAP file")
    p.add_argument("recording_dir")
    p.add_argument("--out", required=True, help="MCAP file to write")
    p.set_defaults(func=cmd_import)

    p = sub.add_parser("export", help="convert an MCAP recording into an interchange folder")
    p.add_argument("file")
    p.add_argument("--out", required=True, help="folder to write layout.json and the CSVs into")
    p.set_defaults(func=cmd_export)

    p = sub.add_parser("replay", help="re-run segmentation and detectors on a passage's MCAP file and "
                                      "compare with the recorded verdicts")
    p.add_argument("file")
    p.add_argument("--start", type=float, help="first second (Unix time) to replay")
    p.add_argument("--end", type=float, help="last second (Unix time) to replay")
    p.add_argument("--config", help="detector configuration JSON to replay under instead of the recorded one")
    p.set_defaults(func=cmd_replay)
    return parser


def main(argv: list[str] | None = None) -> int:
    from interrogator_sim import ScenarioError
    from schemas.layout import LayoutError
    from services.interchange import InputError
    from services.recorder import RecordingError
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (LayoutError, SettingsError, InputError, RecordingError, ScenarioError) as err:
        # Unusable input is the user's to fix: one line, exit 2, no traceback.
        print(f"trackside {args.command}: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
