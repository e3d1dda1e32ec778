"""The window's banners: plain-language problems with what to do, most serious first."""
from __future__ import annotations

from recorder.disk import free_text
from recorder.messages import RecorderStatus
from ui import style


def banner_items(st: RecorderStatus, min_free_gb: float, gone: str = "", notice: str = "",
                 command_error: str = "") -> list[tuple[str, str]]:
    """(colour, text) per banner. `gone`: the recorder does not answer (then alone: everything else
    is its state when last seen); `notice`: a passing one; `command_error`: the last refusal."""
    if gone:
        return [(style.LOST, f"{gone[0].upper()}{gone[1:]}.")]
    items: list[tuple[str, str]] = []
    if st.message.startswith("disk low") or st.free_gb < min_free_gb:
        items.append((style.LOST, f"The disk is almost full ({free_text(st.free_gb)}). Recording cannot go on: "
                                  "upload or copy the episodes off this computer, then start again."))
    for state, colour, what in (("disconnected", style.LOST, "disconnected"), ("stale", style.LOST, "not sending data")):
        names = [style.human_name(d.name) for d in st.devices if d.state == state]
        if names:  # one banner for all of them: several unplugged devices must not fill the screen
            verb = "is" if len(names) == 1 else "are"
            items.append((colour, f"{', '.join(names)} {verb} {what}. Check that it is switched on and its "
                                  "cable is plugged in; it reconnects by itself."))
    if notice:
        items.append((style.WARN, notice))
    problem = command_error or (st.message if not st.message.startswith("disk low") else "")
    if problem:
        items.append((style.WARN, f"{problem[0].upper()}{problem[1:]}."))
    if st.recovered:
        items.append((style.IDLE, f"{len(st.recovered)} episode(s) were recovered after the recorder stopped unexpectedly."))
    return items
