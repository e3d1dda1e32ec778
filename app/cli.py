"""The `dexwild` command."""
from __future__ import annotations

import argparse
import importlib
import json
import os
import logging
import sys
from pathlib import Path

from app.config import RigConfig, load_rig_config
from app.headless import UNATTACHED_GRACE_S, UsageError
from yamlconfig import ConfigError

REPO_CONFIGS = Path(__file__).resolve().parent.parent / "configs"


def _fail(message: str, code: int = 2) -> int:
    print(f"dexwild: error: {message}", file=sys.stderr)
    return code


def _rig(args: argparse.Namespace) -> RigConfig:
    return load_rig_config(Path(args.config), Path(args.data_root) if getattr(args, "data_root", None) else None)


def _store(args: argparse.Namespace, must_exist: bool = True):
    from recorder.store import EpisodeStore

    if args.data_root:
        root = Path(args.data_root)
    elif args.config:
        root = _rig(args).data_root
    else:
        raise UsageError("give --config <rig.yaml> or --data-root <folder>")
    if not root.is_dir() and must_exist:
        raise UsageError(f"{root}: no such data folder")
    return EpisodeStore(root)


def _speed(text: str) -> float | str:
    """--speed: a factor on the recorded pace, or "max" (a virtual clock, as fast as the file reads)."""
    if text == "max":
        return text
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number nor 'max': {text!r}") from None
    if not 0 < value <= 1000:
        raise argparse.ArgumentTypeError(f"must be above 0 and at most 1000, got {text}")
    return value


def _seconds(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number of seconds: {text!r}") from None
    if not 0 < value <= 3600:
        raise argparse.ArgumentTypeError(f"must be above 0 and at most 3600 seconds, got {text}")
    return value


def cmd_record(args: argparse.Namespace) -> int:
    from app.headless import run_headless, run_replay
    from devices.replay import ReplayError
    from recorder.control import ControlError
    from recorder.messages import CannotStart

    if (args.speed is not None or args.loop) and not args.replay:
        raise UsageError("--speed and --loop go with --replay FILE")
    rig = _rig(args)
    unattached = args.quit_when_unattached
    try:
        if args.replay:
            speed = None if args.speed == "max" else (args.speed or 1.0)
            return run_replay(rig, args.replay, speed, args.episodes, args.duration,
                              read_stdin=not args.no_stdin, loop=args.loop, quit_when_unattached_s=unattached)
        return run_headless(rig, args.episodes, args.duration, read_stdin=not args.no_stdin,
                            quit_when_unattached_s=unattached)
    except (CannotStart, ControlError, ReplayError) as e:
        return _fail(str(e))


def _control_socket(args: argparse.Namespace, data_root: Path) -> Path:
    return _rig(args).recorder.control_socket if args.config else data_root / "control.sock"


def _restore(args: argparse.Namespace, store) -> int:
    """Through the running recorder when there is one (so its counter and delete list follow)."""
    from recorder.control import ControlError, send_command
    from recorder.lock import DataRootBusy, DataRootLock
    from recorder.store import StoreError

    if not args.episode_id:
        return _fail("episodes restore needs an episode id (see `dexwild episodes list --all`)")
    lock = DataRootLock(store.root, "episode restore")
    try:
        lock.acquire()
    except DataRootBusy as busy:
        sock = _control_socket(args, store.root)
        try:
            reply = send_command(sock, "restore", episode_id=args.episode_id)
        except ControlError as e:
            return _fail(f"{busy}, and it cannot be reached ({e}); restore from its window", 1)
        if not reply.get("ok"):
            return _fail(str(reply.get("error")), 1)
        print(f"restored {args.episode_id} (through the running recorder)")
        return 0
    try:
        entry = store.restore(args.episode_id)
    except StoreError as e:
        return _fail(str(e), 1)
    finally:
        lock.release()
    print(f"restored {entry.manifest.episode_id} to {entry.manifest_file.parent}")
    return 0


def _recover(store) -> int:
    from recorder.lock import DataRootBusy, DataRootLock
    from recorder.recovery import recover_all

    lock = DataRootLock(store.root, "recovery")
    try:
        lock.acquire()
    except DataRootBusy as e:
        return _fail(f"not recovering: {e}; a running recorder recovers leftovers itself when it starts", 1)
    try:
        results = recover_all(store)
    finally:
        lock.release()
    for r in results:
        print(f"{r.partial.name}: {r.reason}")
    return 0


def cmd_episodes(args: argparse.Namespace) -> int:
    from app.report import episodes_table

    store = _store(args, must_exist=not (args.action == "list" and not args.json))  # none yet: said below
    if args.action == "list" and not args.json and not store.root.is_dir():
        print(f"No episodes yet: nothing has been recorded in {store.root} (the recorder makes that folder at its "
              "first start; if episodes should be there, check --data-root and that the data disk is mounted).")
        return 0
    if args.action == "restore":
        return _restore(args, store)
    if args.action == "recover":
        return _recover(store)
    entries = store.episodes(include_trash=args.all)
    for problem in store.problems:
        print(f"skipped {problem}", file=sys.stderr)
    if not entries and not args.json:
        trashed = not args.all and (store.root / "trash").is_dir()
        print((f"No episodes in {store.root} but those in the trash (--all lists them)." if trashed else
               f"No episodes yet in {store.root}.") + " Record one with the pedal in `dexwild gui` or with `dexwild record`.")
        return 0
    print(json.dumps([e.manifest.__dict__ for e in entries], indent=1) if args.json else episodes_table(entries))
    return 0


def cmd_ctl(args: argparse.Namespace) -> int:
    from recorder.control import ControlError, send_command

    path = Path(args.socket) if args.socket else _rig(args).recorder.control_socket
    extra = json.loads(args.args) if args.args else {}
    try:
        reply = send_command(path, args.command, **extra)
    except ControlError as e:
        return _fail(str(e), 1)
    print(json.dumps(reply, indent=1, default=str))
    return 0 if reply.get("ok") else 1


def cmd_gui(args: argparse.Namespace) -> int:
    from app.gui import run_gui

    if (args.speed is not None or args.loop) and not args.replay:
        raise UsageError("--speed and --loop go with --replay FILE")
    if args.speed == "max":
        raise UsageError("the window plays in real time: --speed max is for `dexwild record --episodes N`")
    return run_gui(Path(args.config), Path(args.data_root) if args.data_root else None,
                   replay=args.replay, speed=args.speed or 1.0, loop=args.loop)


def cmd_store(args: argparse.Namespace) -> int:
    from trainer.store import RawStore

    src = Path(args.data_root)
    if not src.is_dir():
        raise UsageError(f"{src}: no such data folder")
    report = RawStore(Path(args.store)).import_recorder_data(src)
    print(f"imported {len(report.imported)}, already there {len(report.already_there)}, failed {len(report.failed)}, "
          f"skipped {len(report.skipped)}")
    for name, reason in report.failed.items():
        print(f"  {name}: {reason}")
    for problem in report.skipped:
        print(f"  skipped {problem}")
    return 1 if report.failed or report.skipped else 0


def load_process_config(path: Path | None):
    from yamlconfig import load_yaml_dataclass
    from trainer.process.config import ProcessConfig

    return load_yaml_dataclass(ProcessConfig, path) if path else ProcessConfig()


def cmd_process(args: argparse.Namespace) -> int:
    from trainer.ingest.watch import ProcessingBusy, StoreLock, Watcher, WatchConfig

    store = Path(args.store)
    if args.interval is not None and not args.watch:
        raise UsageError("--interval goes with --watch")
    if args.watch and not store.is_dir():
        raise UsageError(f"{store}: no such store folder; give the store of `dexwild serve` (its `store:`)")
    if not args.watch and not (store / "raw").is_dir():
        raise UsageError(f"{store}: not a store (no raw/ folder); fill it with `dexwild store import`")
    config = load_process_config(Path(args.config) if args.config else None)
    if args.watch:
        watch = WatchConfig(interval_s=args.interval or 5.0, workers=args.workers, ray_address=args.ray_address)
        try:
            return Watcher(store, config, watch).run()
        except ProcessingBusy as e:
            return _fail(str(e), 1)
    from app.report import process_summary
    from trainer.process.runner import process_store

    lock = StoreLock(store, "dexwild process")  # a watcher on the same store would write the same files
    try:
        lock.acquire()
    except ProcessingBusy as e:
        return _fail(str(e), 1)
    try:
        summary = process_store(store, config, workers=args.workers, ray_address=args.ray_address, progress=not args.no_progress)
    finally:
        lock.release()
    print(process_summary(summary))
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    from app.demo import run_demo

    return run_demo(Path(args.config), Path(args.data_root), Path(args.store), args.episodes, args.duration)


def cmd_devices(args: argparse.Namespace) -> int:
    from app.devices_list import main as devices_list

    return devices_list(args)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="dexwild", description="DexWild field recorder and tools")
    p.add_argument("-v", "--verbose", action="store_true", help="log more")
    sub = p.add_subparsers(dest="command", required=True)

    r = sub.add_parser("record", help="record episodes headless")
    r.add_argument("--config", required=True, help="rig config (YAML)")
    r.add_argument("--data-root", help="override the config's data_root")
    r.add_argument("--episodes", type=int, help="record this many timed episodes, then exit")
    r.add_argument("--duration", type=float, default=5.0, help="seconds per timed episode (default 5)")
    r.add_argument("--no-stdin", action="store_true", help="do not read trigger keys from stdin")
    r.add_argument("--replay", metavar="EPISODE.mcap", help="play a recorded episode as the live devices")
    r.add_argument("--speed", type=_speed, help="replay at S times the recorded pace (default 1), or 'max': "
                   "timed episodes on a virtual clock, as fast as possible")
    r.add_argument("--loop", action="store_true", help="replay: play the file again at its end")
    r.add_argument("--quit-when-unattached", type=_seconds, nargs="?", const=UNATTACHED_GRACE_S, metavar="S",
                   help=f"end once no window has polled for S seconds (default {UNATTACHED_GRACE_S:g}) while not "
                   "recording (the recorder `dexwild gui` starts)")
    r.set_defaults(func=cmd_record)

    e = sub.add_parser("episodes", help="list, restore or recover episodes")
    e.add_argument("action", choices=["list", "restore", "recover"])
    e.add_argument("episode_id", nargs="?")
    e.add_argument("--config", help="rig config (its data_root)")
    e.add_argument("--data-root", help="the data folder")
    e.add_argument("--all", action="store_true", help="list: include the trash")
    e.add_argument("--json", action="store_true", help="list: print manifests as JSON")
    e.set_defaults(func=cmd_episodes)

    c = sub.add_parser("ctl", help="send a command to a running recorder")
    c.add_argument("command", help="status | start | stop | toggle | delete_last | restore | set_session | quit "
                   "(and the window's: info | gui_poll | key | latest | tracking | upload_retry)")
    c.add_argument("--config", help="rig config (its control socket)")
    c.add_argument("--socket", help="control socket path")
    c.add_argument("--args", help='JSON object of arguments, e.g. \'{"episode_id": "..."}\'')
    c.set_defaults(func=cmd_ctl)

    st = sub.add_parser("store", help="the server-side raw store")
    st.add_argument("action", choices=["import"])
    st.add_argument("data_root", help="a recorder's data folder")
    st.add_argument("--store", required=True, help="the store folder")
    st.set_defaults(func=cmd_store)

    pr = sub.add_parser("process", help="raw episodes -> training datasets (tracking, filters, retargeting)")
    pr.add_argument("--store", required=True)
    pr.add_argument("--config", help="processing config (YAML), e.g. configs/process.yaml")
    pr.add_argument("--workers", type=int, default=os.cpu_count() or 1,
                    help="local Ray workers (default: one per core; 0: no Ray, one episode after another)")
    pr.add_argument("--ray-address", help="an existing Ray cluster, e.g. ray://head:10001")
    pr.add_argument("--no-progress", action="store_true")
    pr.add_argument("--watch", action="store_true", help="keep running: take the ingest server's queued jobs, one "
                    "processing run per batch (docs/UPLOAD.md, 'From upload to dataset')")
    pr.add_argument("--interval", type=_seconds, metavar="S", help="--watch: seconds between looks at the job table "
                    "(default 5; also the least time between two runs)")
    pr.set_defaults(func=cmd_process)

    g = sub.add_parser("gui", help="the collector's window (needs the [gui] extra)")
    g.add_argument("--config", required=True, help="rig config (YAML)")
    g.add_argument("--data-root", help="override the config's data_root")
    g.add_argument("--replay", metavar="EPISODE.mcap", help="show a recorded episode as the live devices")
    g.add_argument("--speed", type=_speed, help="replay at S times the recorded pace (default 1)")
    g.add_argument("--loop", action="store_true", help="replay: play the file again at its end")
    g.set_defaults(func=cmd_gui)

    d = sub.add_parser("demo", help="record simulated episodes and print what was written")
    d.add_argument("--config", default=str(REPO_CONFIGS / "sim-single.yaml"))
    d.add_argument("--data-root", default="demo-data")
    d.add_argument("--store", default="demo-store", help="where the demo's episodes are imported and processed")
    d.add_argument("--episodes", type=int, default=3)
    d.add_argument("--duration", type=float, default=5.0)
    d.set_defaults(func=cmd_demo)

    dv = sub.add_parser("devices", help="list attached cameras, serial ports and input devices with their stable names")
    dv.add_argument("action", choices=["list"])
    dv.add_argument("--json", action="store_true", help="print one JSON object")
    dv.set_defaults(func=cmd_devices)

    # Subcommands whose module brings its own arguments and main (app/<name>.py, "-" read as "_").
    for name, text in (
        ("calibrate", "camera intrinsics from a recorded ChArUco board sequence"),
        ("upload", "send finished episodes to the ingest server (resumable, verified)"),
        ("serve", "the ingest server: receives episodes from the uploaders (tus)"),
        ("train", "co-train a policy on human + robot datasets (docs/TRAINING.md)"),
        ("export", "write a training dataset in another stack's format: lerobot (docs/TRAINING.md)"),
        ("serve-policy", "answer a robot controller with a trained policy's action chunks over a local socket"),
    ):
        mod = importlib.import_module(f"app.{name.replace('-', '_')}")
        sp = sub.add_parser(name, help=text)
        mod.add_arguments(sp)
        sp.set_defaults(func=mod.main)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    try:
        return args.func(args)
    except (ConfigError, UsageError) as e:
        return _fail(str(e))
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
