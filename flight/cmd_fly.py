"""`aircap fly`: fly one drone (or every drone of a swarm config) with an ONNX policy.

    aircap fly --config drone1.toml
    aircap fly --vehicle px4 --url udpin://0.0.0.0:14540 --policy policies/2.3.onnx \\
               --fence field.plan --altitude 6 --duration 120
    aircap fly --config drone1.toml --target detector --camera http://127.0.0.1:8554/cam/0

Flags override the config file. Exit codes (see docs/fly-px4.md): 0 ok, 1 internal error,
2 config error, 3 pre-flight refused, 4 link lost, 5 failsafe landing, 130 interrupted.
"""

from __future__ import annotations

import sys


def add_arguments(p) -> None:
    p.add_argument("--config", help="flight config (TOML): [drone] or [[drones]], [flight]...")
    p.add_argument("--vehicle", choices=("px4", "ardupilot", "tello", "kinematic"))
    p.add_argument("--id", type=int, help="drone id (MAVLink system id of our messages)")
    p.add_argument("--url", help="MAVSDK connection URL, e.g. udpin://0.0.0.0:14540")
    p.add_argument("--tello-address", help="Tello IP (default 192.168.10.1)")
    p.add_argument("--tello-state-port", type=int, help="local port for Tello state (8890)")
    p.add_argument("--policy", help="ONNX policy file")
    p.add_argument("--fence", help="fence file (.plan, .geojson, .toml)")
    p.add_argument("--allow-no-fence", action="store_true", help="bench tests only")
    p.add_argument("--altitude", type=float, help="take-off altitude (m above the origin)")
    p.add_argument("--rate", type=float, help="policy rate (Hz, 1..50; default 10)")
    p.add_argument("--duration", type=float, help="tracking time (s); 0 = until Ctrl-C")
    p.add_argument("--end", choices=("land", "return", "hold"), help="end action (land)")
    p.add_argument("--clock", choices=("monotonic", "sim"), help="sim: follow the SITL clock")
    p.add_argument("--origin", help="declared origin LAT,LON,ALT (deg, deg, m AMSL)")
    p.add_argument("--pose", choices=("telemetry", "mocap"), help="pose source")
    p.add_argument("--person", "--target", dest="person",
                   choices=("follow_target", "mocap", "detector", "none"),
                   help="person source (detector: the drone's own camera, see --camera)")
    p.add_argument("--camera", help="camera stream URL for --target detector ({index}/{id} "
                                    "name the drone), e.g. http://127.0.0.1:8554/cam/0")
    p.add_argument("--detector", choices=("aruco", "onnx"), help="detector kind (aruco)")
    p.add_argument("--detector-model", help="ONNX person detector (--detector onnx)")
    p.add_argument("--camera-model", choices=("firefly", "tello"),
                   help="camera intrinsics and mount the detector assumes (firefly)")
    p.add_argument("--log-dir", help="flight-log folder (flightlogs)")
    p.add_argument("--swarm-bind", help="swarm channel HOST:PORT to listen on")
    p.add_argument("--peer", action="append", default=[], help="swarm peer HOST:PORT (repeat)")
    p.add_argument("--control-socket", help="policy control socket path")
    p.add_argument("--watch-dir", help="swap in new .onnx files dropped into this folder")
    p.add_argument("--check", action="store_true",
                   help="validate the config and exit (0 ok, 2 config error)")


def build_config(args):
    """Config file (if any) + flags -> AppConfig; ValueError on a bad value."""
    from dataclasses import replace

    from aircap.flight.config import DroneConfig, config_from_dict, load_config

    cfg = load_config(args.config) if args.config else config_from_dict({"drone": {}}, "<flags>")
    fl = cfg.flight
    fkw = {}
    for flag, key in (("policy", "policy"), ("fence", "fence"), ("altitude", "altitude_m"),
                      ("rate", "rate_hz"), ("duration", "duration_s"), ("end", "end"),
                      ("clock", "clock"), ("pose", "pose_source"), ("person", "person_source"),
                      ("log_dir", "log_dir"), ("control_socket", "control_socket"),
                      ("watch_dir", "watch_dir")):
        v = getattr(args, flag, None)
        if v is not None:
            fkw[key] = v
    if args.allow_no_fence:
        fkw["allow_no_fence"] = True
    if args.origin:
        try:
            fkw["origin_lla"] = tuple(float(x) for x in args.origin.split(","))
        except ValueError:
            raise ValueError(f"--origin {args.origin!r}: expected LAT,LON,ALT") from None
    fl = replace(fl, **fkw)
    drones = list(cfg.drones)
    dkw = {}
    if args.vehicle:
        dkw["vehicle"] = args.vehicle
    if args.id is not None:
        dkw["id"] = args.id
    if args.url:
        dkw["url"] = args.url
    if dkw or args.tello_address or args.tello_state_port:
        if len(drones) != 1:
            raise ValueError("--vehicle/--id/--url/--tello-* need a config with one drone")
        d = drones[0]
        t = d.tello
        if args.tello_address:
            t = replace(t, address=args.tello_address)
        if args.tello_state_port:
            t = replace(t, state_port=args.tello_state_port)
        drones = [replace(d, tello=t, **dkw)]
        if drones[0].vehicle == "tello" and "pose_source" not in fkw:
            fl = replace(fl, pose_source="mocap")
    sw = cfg.swarm
    if args.swarm_bind or args.peer:
        sw = replace(sw, enabled=True, bind=args.swarm_bind or sw.bind,
                     peers=tuple(args.peer) or sw.peers)
    DroneConfig.__post_init__(drones[0])
    det = cfg.detector
    dk = {}
    for flag, key in (("camera", "camera"), ("detector", "kind"),
                      ("detector_model", "model"), ("camera_model", "camera_model")):
        v = getattr(args, flag, None)
        if v is not None:
            dk[key] = v
    if dk:
        det = replace(det, **dk)
    # replace(): every other table ([integrity], [plausibility], ...) kept as loaded
    return replace(cfg, drones=tuple(drones), flight=fl, swarm=sw, detector=det)


def run(args) -> int:
    from aircap.flight import exitcodes as X

    try:
        cfg = build_config(args)
    except ValueError as e:
        print(f"aircap fly: config error: {e}", file=sys.stderr)
        return X.CONFIG_ERROR
    if args.check:
        print(f"config ok: {len(cfg.drones)} drone(s), policy {cfg.flight.policy}, "
              f"fence {cfg.flight.fence or '(none)'}")
        feeds = cfg.feed_signing()
        for name, signed in feeds.items():
            print(f"feed {name}: {'signed' if signed else 'UNSIGNED'}")
        for d in cfg.drones:
            if d.vehicle in ("px4", "ardupilot"):
                print(f"vehicle link drone {d.id}: "
                      f"{'signed' if d.signing_key_hex else 'unsigned'}")
        unsigned = [k for k, v in feeds.items() if not v]
        if unsigned and cfg.flight.require_signed_feeds:
            print(f"aircap fly: refused: flight.require_signed_feeds is set and "
                  f"{', '.join(unsigned)} {'is' if len(unsigned) == 1 else 'are'} unsigned",
                  file=sys.stderr)
            return X.PREFLIGHT_REFUSED
        if unsigned:
            print(f"warning: unsigned feed(s) {', '.join(unsigned)}: any sender on the "
                  f"network can move the person or a teammate (bench use only)")
        return X.OK
    from aircap.flight.app import run_app

    try:
        code = run_app(cfg)
    except KeyboardInterrupt:
        code = X.INTERRUPTED
    print(f"aircap fly: exit {code} ({X.NAMES.get(code, '?')})", file=sys.stderr)
    return code
