"""What the evdev tests share (tests/test_evdev_records.py, tests/test_evdev.py): the kernel's input
records built with struct as the kernel writes them (a key as a USB keyboard sends it: the scan
code, the key, a SYN_REPORT), the codes used, and a /proc/bus/input/devices with a foot pedal."""
from __future__ import annotations

import struct

EV_SYN, EV_KEY, EV_MSC = 0, 1, 4
KEY_LEFTSHIFT, KEY_LEFTCTRL, KEY_D, KEY_1, KEY_PAGEUP, KEY_PAGEDOWN, KEY_B = 42, 29, 32, 2, 104, 109, 48


def ev(type_: int, code: int, value: int, sec: int = 1700000000, usec: int = 0) -> bytes:
    return struct.pack("@llHHi", sec, usec, type_, code, value)


def syn() -> bytes:
    return ev(EV_SYN, 0, 0)


def key(code: int, value: int) -> bytes:
    """One key event as a USB keyboard sends it: the scan code (EV_MSC), the key, a SYN_REPORT."""
    return ev(EV_MSC, 4, 0x7004E) + ev(EV_KEY, code, value) + syn()


def tap(code: int) -> bytes:
    return key(code, 1) + key(code, 0)


def held(code: int, repeats: int) -> bytes:
    return key(code, 1) + b"".join(key(code, 2) for _ in range(repeats)) + key(code, 0)


PROC = """\
I: Bus=0011 Vendor=0001 Product=0001 Version=ab41
N: Name="AT Translated Set 2 keyboard"
P: Phys=isa0060/serio0/input0
H: Handlers=sysrq kbd leds event2
B: EV=120013

I: Bus=0003 Vendor=1a86 Product=e026 Version=0110
N: Name="PCsensor FootSwitch"
P: Phys=usb-0000:00:14.0-2/input0
H: Handlers=sysrq kbd leds event5
B: EV=120013

I: Bus=0003 Vendor=1a86 Product=e026 Version=0110
N: Name="PCsensor FootSwitch"
P: Phys=usb-0000:00:14.0-2/input1
H: Handlers=mouse1 event6
B: EV=17
B: KEY=1f0000 0 0 0 0

I: Bus=0003 Vendor=046d Product=c540 Version=0111
N: Name="Logitech USB Receiver"
P: Phys=usb-0000:00:14.0-3/input0
H: Handlers=sysrq kbd leds event7
B: EV=120013

I: Bus=0003 Vendor=046d Product=c540 Version=0111
N: Name="Logitech USB Receiver"
P: Phys=usb-0000:00:14.0-3/input1
H: Handlers=sysrq kbd event8
B: EV=1f

I: Bus=0003 Vendor=046d Product=c077 Version=0111
N: Name="Logitech USB Optical Mouse"
H: Handlers=mouse0 event9
B: KEY=1f0000 0 0 0 0

I: Bus=0003 Vendor=3553 Product=b001 Version=0111
N: Name="USB Foot Pedal"
H: Handlers=event10
B: EV=100013
B: KEY=200000000000 0
"""
