"""Pedal / clicker keys as evdev records, without a device: the records' layout, the parser and the
key decoder (held keys, split records, shift, unknown codes, dropped reports), the key names, and
finding the device by name in /proc/bus/input/devices. The reader on a device node is tests/test_evdev.py."""
from __future__ import annotations

import struct
from pathlib import Path

import pytest

from app.config import DEFAULT_TRIGGER_KEYS, PYNPUT_KEY_NAMES
from devices.evdev_keys import KEY_NAMES, names_for
from devices.evdev_trigger import (
    EVENT,
    EventParser,
    InputDeviceError,
    InputEvent,
    KeyDecoder,
    open_input,
    parse_proc_devices,
    resolve_device,
)
from tests.evdev_helpers import (
    EV_KEY,
    EV_SYN,
    KEY_1,
    KEY_B,
    KEY_D,
    KEY_LEFTCTRL,
    KEY_LEFTSHIFT,
    KEY_PAGEDOWN,
    KEY_PAGEUP,
    PROC,
    ev,
    held,
    key,
    syn,
    tap,
)


def decode_all(data: bytes, keys=()) -> tuple[list[str], KeyDecoder]:
    parser, decoder = EventParser(), KeyDecoder(keys)
    names = [n for n in map(decoder.decode, parser.feed(data)) if n]
    assert parser.pending == 0
    return names, decoder


# ---- the records -------------------------------------------------------------------------------
@pytest.mark.skipif(struct.calcsize("l") != 8, reason="the 24-byte layout is that of 64-bit Linux")
def test_the_event_record_is_24_bytes_on_64_bit() -> None:
    assert EVENT.size == 24
    record = ev(EV_KEY, KEY_PAGEDOWN, 1, sec=5, usec=7)
    assert record[16:] == struct.pack("<HHi", 1, 109, 1)  # type, code, value after the 16-byte timeval


def test_a_held_key_is_one_press_and_a_split_record_waits_for_its_rest() -> None:
    data = held(KEY_PAGEDOWN, 5) + tap(KEY_PAGEUP)
    parser = EventParser()
    cut = EVENT.size * 4 + 7  # inside the fifth record
    first = parser.feed(data[:cut])
    assert len(first) == 4 and parser.pending == 7
    rest = parser.feed(data[cut:])
    events = first + rest
    assert parser.pending == 0 and len(events) == len(data) // EVENT.size
    assert events[1] == InputEvent(1700000000, 0, EV_KEY, KEY_PAGEDOWN, 1)
    decoder = KeyDecoder()
    assert [n for n in map(decoder.decode, events) if n] == ["page_down", "page_up"]
    assert decoder.repeats == 5 and decoder.unknown == 0 and decoder.bad == 0


def test_shift_aliases_unknown_codes_bad_values_and_dropped_reports() -> None:
    names, _ = decode_all(tap(KEY_D) + key(KEY_LEFTSHIFT, 1) + tap(KEY_D) + tap(KEY_1) + key(KEY_LEFTSHIFT, 0) + tap(KEY_D))
    assert names == ["d", "shift", "D", "!", "d"]
    assert decode_all(tap(KEY_LEFTCTRL))[0] == ["ctrl"]  # what pynput reports for the left Ctrl
    assert decode_all(tap(KEY_LEFTCTRL), keys=["ctrl_l", "page_down"])[0] == ["ctrl_l"]  # as configured
    names, decoder = decode_all(tap(0x2C0) + ev(EV_KEY, KEY_B, 7) + syn() + tap(KEY_B))  # BTN_TRIGGER_HAPPY1
    assert names == ["b"] and decoder.unknown == 1 and decoder.bad == 1
    # SYN_DROPPED: the events up to the next SYN_REPORT are incomplete and are dropped.
    lost = ev(EV_SYN, 3, 0) + ev(EV_KEY, KEY_PAGEDOWN, 1) + syn()
    names, decoder = decode_all(lost + tap(KEY_PAGEUP))
    assert names == ["page_up"] and decoder.dropped == 1


def test_every_key_name_is_one_the_config_accepts_and_the_defaults_are_reachable() -> None:
    names = {n for aliases in KEY_NAMES.values() for n in aliases}
    assert all(len(n) == 1 or n in PYNPUT_KEY_NAMES for n in names), sorted(n for n in names if len(n) > 1 and n not in PYNPUT_KEY_NAMES)
    assert set(DEFAULT_TRIGGER_KEYS) <= names
    default = names_for()
    expected = {104: "page_up", 109: "page_down", 28: "enter", 96: "enter", 57: "space", 48: "b", 30: "a",
                2: "1", 11: "0", 52: ".", 1: "esc", 59: "f1", 63: "f5", 88: "f12", 183: "f13", 190: "f20",
                103: "up", 108: "down", 105: "left", 106: "right", 164: "media_play_pause"}
    assert {c: default[c] for c in expected} == expected
    letters = sorted(default[c] for c in default if len(default[c]) == 1 and default[c].isalpha())
    assert "".join(letters) == "abcdefghijklmnopqrstuvwxyz"


HEADER = Path("/usr/include/linux/input-event-codes.h")


@pytest.mark.skipif(not HEADER.is_file(), reason=f"{HEADER} is not installed (linux-libc-dev)")
def test_the_codes_are_those_of_the_kernel_header() -> None:
    import re

    codes = {m.group(1): int(m.group(2), 0) for m in re.finditer(r"#define (KEY_\w+)\s+(0x[0-9a-f]+|\d+)\b", HEADER.read_text())}
    expected = {"KEY_PAGEUP": "page_up", "KEY_PAGEDOWN": "page_down", "KEY_ENTER": "enter", "KEY_KPENTER": "enter",
                "KEY_SPACE": "space", "KEY_ESC": "esc", "KEY_TAB": "tab", "KEY_BACKSPACE": "backspace",
                "KEY_UP": "up", "KEY_DOWN": "down", "KEY_LEFT": "left", "KEY_RIGHT": "right", "KEY_HOME": "home",
                "KEY_END": "end", "KEY_DELETE": "delete", "KEY_INSERT": "insert", "KEY_DOT": ".", "KEY_COMMA": ",",
                "KEY_MINUS": "-", "KEY_SLASH": "/", "KEY_LEFTSHIFT": "shift", "KEY_RIGHTCTRL": "ctrl_r",
                "KEY_LEFTMETA": "cmd", "KEY_PLAYPAUSE": "media_play_pause", "KEY_NEXTSONG": "media_next",
                "KEY_VOLUMEUP": "media_volume_up", "KEY_SYSRQ": "print_screen"}
    expected |= {f"KEY_{c.upper()}": c for c in "abcdefghijklmnopqrstuvwxyz0123456789"}
    expected |= {f"KEY_F{i}": f"f{i}" for i in range(1, 21)}
    default = names_for()
    assert {k: default.get(codes[k]) for k in expected} == expected


# ---- finding the device ------------------------------------------------------------------------

def test_the_device_is_found_by_name_in_proc_bus_input_devices(tmp_path: Path) -> None:
    devices = parse_proc_devices(PROC)
    assert len(devices) == 7 and devices[1].name == "PCsensor FootSwitch" and devices[1].event_node == "event5"
    proc = tmp_path / "devices"
    proc.write_text(PROC)
    dev = tmp_path / "input"

    def find(spec: str) -> list[Path]:
        return resolve_device(spec, proc, dev)

    assert find("PCsensor FootSwitch") == [dev / "event5"]  # its mouse node (event6) sends no keys
    assert find("Logitech USB Receiver") == [dev / "event7", dev / "event8"]  # keys and consumer keys
    # A kernel without virtual terminals has no `kbd` handler: the key bitmask (KEY_PAGEDOWN) tells.
    assert devices[6].key_bits == 1 << 109 and devices[5].key_bits == 0x1F << 0x110
    assert find("USB Foot Pedal") == [dev / "event10"]
    assert find("/dev/input/by-id/usb-PCsensor_FootSwitch-event-kbd") == [Path("/dev/input/by-id/usb-PCsensor_FootSwitch-event-kbd")]
    with pytest.raises(InputDeviceError, match="sends no keys") as info:
        find("Logitech USB Optical Mouse")
    assert not info.value.missing
    with pytest.raises(InputDeviceError, match="no input device named 'Pedal'.*'PCsensor FootSwitch'") as info:
        find("Pedal")
    assert info.value.missing and "\n" not in str(info.value)
    for bad in ("", "pedal\nevil", "pedal\x00"):
        with pytest.raises(InputDeviceError, match="give a /dev/input path or a device name"):
            find(bad)
    with pytest.raises(InputDeviceError, match="cannot list input devices"):
        resolve_device("Pedal", tmp_path / "absent", dev)


def test_what_is_not_an_input_device_is_refused_in_one_line(tmp_path: Path) -> None:
    plain = tmp_path / "event0"
    plain.write_bytes(tap(KEY_PAGEDOWN))
    for path in (plain, Path("/dev/null"), tmp_path):
        with pytest.raises(InputDeviceError, match="is not an input event device") as info:
            open_input(path, grab=True)
        assert not info.value.missing
    with pytest.raises(InputDeviceError, match="not found") as info:
        open_input(tmp_path / "event99", grab=True)
    assert info.value.missing
