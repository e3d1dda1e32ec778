"""`dexwild devices list`: every camera, serial port and input device plugged in, with the stable
names a rig YAML should use for them (devices/discovery.py does the finding)."""
from __future__ import annotations

import argparse
import json
import sys
from dataclasses import asdict
from typing import Any, Iterable, TextIO

from devices.discovery import (
    CameraInfo,
    InputDeviceInfo,
    Roots,
    SerialPortInfo,
    list_cameras,
    list_input_devices,
    list_serial_ports,
)


def camera_lines(cameras: list[CameraInfo]) -> list[str]:
    if not cameras:
        return ["Cameras: none found (no V4L2 video device is attached)"]
    out = ["Cameras (write one of its `port:` lines into the rig YAML; /dev/videoN changes between boots):"]
    for c in cameras:
        usb = c.usb
        ident = f"usb {usb.vendor_id}:{usb.product_id}" + (f", serial {usb.serial}" if usb.serial else ", no serial") \
            if usb else "not USB"
        out.append(f"  {c.name}  ({c.node}, {ident})")
        out += [f"    port: {p}" for p in c.ports] or ["    port: (no stable name: no udev links and no USB serial)"]
        mjpg = [m.text() for m in c.modes if m.pixel_format == "MJPG"]
        if c.problem:
            out.append(f"    modes: unknown ({c.problem})")
        elif mjpg:
            out.append("    MJPG modes: " + "; ".join(mjpg))
        elif yuyv := [m.text() for m in c.modes if m.pixel_format == "YUYV"]:
            out.append("    MJPG modes: none; YUYV modes (recorded by encoding each frame once, which costs CPU): "
                       + "; ".join(yuyv))
        else:
            others = sorted({m.pixel_format for m in c.modes})
            out.append("    MJPG modes: none (this camera cannot be recorded as is" +
                       (f"; it offers {', '.join(others)})" if others else ")"))
    return out


def serial_lines(ports: list[SerialPortInfo]) -> list[str]:
    usb = [p for p in ports if p.usb]
    if not usb:
        builtin = f" ({len(ports)} built-in port(s) without a USB identity)" if ports else ""
        return [f"Serial ports: no USB serial adapter found{builtin}"]
    out = ["Serial ports (write the by-id path as `port:`):"]
    for p in usb:
        serial = f", serial {p.serial_number}" if p.serial_number else ", no serial"
        out.append(f"  {p.device}  {p.description}{serial}")
        out += [f"    port: {link}" for link in p.by_id] or ["    port: (no /dev/serial/by-id link)"]
    return out


def input_lines(devices: list[InputDeviceInfo]) -> list[str]:
    if not devices:
        return ["Input devices: none found"]
    out = ["Input devices:"]
    for d in devices:
        out.append(f"  {d.name or '(no name)'}  (handlers: {' '.join(d.handlers) or '-'})")
        out += [f"    {link}" for link in d.event_links]
    return out


def report(roots: Roots = Roots(), serial_ports: Iterable[Any] | None = None) -> dict:
    return {
        "cameras": [{**asdict(c), "ports": c.ports} for c in list_cameras(roots)],
        "serial_ports": [asdict(p) for p in list_serial_ports(roots, serial_ports)],
        "input_devices": [{**asdict(d), "events": list(d.events)} for d in list_input_devices(roots)],
    }


def main(args: argparse.Namespace | None = None, roots: Roots = Roots(), out: TextIO | None = None,
         serial_ports: Iterable[Any] | None = None) -> int:
    """Print what is attached; `args.json`: as one JSON object instead. `roots` and `serial_ports`
    (pyserial ListPortInfo-like; default: what pyserial finds) let tests give a fake system."""
    out = out or sys.stdout
    if serial_ports is not None:
        serial_ports = list(serial_ports)
    if getattr(args, "json", False):
        print(json.dumps(report(roots, serial_ports), indent=1), file=out)
        return 0
    lines = camera_lines(list_cameras(roots)) + [""] + serial_lines(list_serial_ports(roots, serial_ports)) + [""] \
        + input_lines(list_input_devices(roots))
    print("\n".join(lines), file=out)
    return 0
