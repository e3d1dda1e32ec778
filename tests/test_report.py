"""The processing report on simulated episodes processed for real: one HTML page whose links all
resolve to images that decode, naming every episode and every rejection reason, with per-episode
timelines that agree with the cache's tracked mask."""
from __future__ import annotations

import copy
import dataclasses
import html
import re
from collections import Counter
from html.parser import HTMLParser
from pathlib import Path

import cv2
import pytest

from trainer.process import report
from trainer.process.dataset import Dataset
from trainer.process.report_data import FILLED, LOST, concern, load_episode, reason_category, step_classes


@pytest.fixture(scope="module")
def processed(processed_store):
    """The shared store (tests/conftest.py; read-only: reports are written elsewhere): 2 human episodes
    with short occlusions (kept, with gap-filled steps), 1 mostly occluded (rejected), 2 robot episodes,
    a truncated, an empty and a garbage file (rejected as corrupt); processed in this process."""
    return processed_store.store, processed_store.summary, processed_store.config


class _Links(HTMLParser):
    def __init__(self) -> None:
        super().__init__()
        self.images, self.anchors, self.ids = [], [], set()

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag == "img":
            self.images.append(a["src"])
        if tag == "a" and "href" in a:
            self.anchors.append(a["href"])
        if "id" in a:
            self.ids.add(a["id"])


def _links(page: Path) -> _Links:
    parser = _Links()
    parser.feed(page.read_text())
    return parser


def test_the_page_links_only_images_that_exist_and_decode(processed):
    _, summary, _ = processed
    page = summary.report
    assert page.name == "report.html" and "Processing report" in page.read_text()
    links = _links(page)
    assert links.images, "the page shows no image"
    for src in links.images:
        f = page.parent / src
        assert f.is_file(), src
        img = cv2.imread(str(f), cv2.IMREAD_UNCHANGED)
        assert img is not None and img.size, f"{src} does not decode"
        if src.endswith(".png"):
            assert f.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", src
    for href in links.anchors:
        assert href.startswith("#") and href[1:] in links.ids, href
    # Per kept episode a figure and a strip of thumbnails; per human dataset its error figure.
    kept = summary.kept
    assert sum(s.startswith("ep_") for s in links.images) == len(kept) == 4
    assert sum(s.startswith("thumbs_") for s in links.images) == len(kept)
    assert any(s.startswith("errors_human-right_") for s in links.images)


def test_thumbnails_are_palm_frames_from_the_dataset(processed):
    _, summary, _ = processed
    out = summary.report.parent
    assert all(len(Dataset(ds.path).attrs["cameras"]) == 2 for ds in summary.datasets)
    for f in sorted(out.glob("thumbs_*.jpg")):
        img = cv2.imread(str(f))
        gap, size, count = 2, report.THUMB_PX, report.THUMBS_PER_EPISODE
        assert img.shape == (2 * (size + gap) - gap, count * (size + gap) - gap, 3), f.name
        # Palm frames, not blank tiles: every tile has texture.
        for r in range(2):
            for c in range(count):
                tile = img[r * (size + gap): r * (size + gap) + size, c * (size + gap): c * (size + gap) + size]
                assert tile.std() > 10, (f.name, r, c)


def test_every_episode_and_every_rejection_reason_appears(processed):
    _, summary, _ = processed
    text = summary.report.read_text()
    assert len(summary.outcomes) == 8
    for eid, r in summary.outcomes.items():
        assert html.escape(eid) in text, eid
        for reason in r["reasons"]:
            assert html.escape(reason) in text, reason
    rejected = summary.rejected
    assert len(rejected) == 4 and {"trunc-001", "empty-001", "junk-001"} <= set(rejected)
    counts = Counter(reason_category(x) for reasons in rejected.values() for x in reasons)
    assert set(counts) == {"wrist tracked in only N% of the episode", "corrupt or truncated file"}
    for category, n in counts.items():
        assert f"<tr><td>{html.escape(category)}</td><td>{n}</td></tr>" in text, category


def test_the_timeline_counts_the_steps_the_cache_marks_filled(processed):
    store, summary, config = processed
    work = store / "work" / config.episode_fingerprint()
    text = summary.report.read_text()
    filled_total = 0
    for eid in summary.kept:
        record = summary.outcomes[eid]
        view = load_episode(work, record, None)
        assert view.tracked is not None and view.tracked.shape == (len(view.t_ns), len(record["stats"]["sides"]))
        classes = step_classes(view.tracked, 1 / config.policy_hz, report.LOST_GAP_S)
        filled, lost = int((classes == FILLED).sum()), int((classes == LOST).sum())
        filled_total += filled + lost
        row = re.search(rf"<tr class=\"kept\">(?:(?!</tr>).)*{re.escape(eid)}(?:(?!</tr>).)*</tr>", text).group(0)
        assert f"<td>{filled} / {lost}</td>" in row, row
        share = record["stats"].get("tracked_share")
        if share:  # steps between tracked frames, against the share of frames tracked
            assert abs(view.tracked.mean() - share["right"]) < 0.1, (eid, view.tracked.mean(), share)
        else:  # a robot's own end-effector stream: every step is measured
            assert view.tracked.all()
    assert filled_total > 0, "the simulated occlusions left no gap: the timeline was not exercised"


def test_missing_truth_and_the_older_truth_form_are_shown_or_left_out(processed, tmp_path):
    store, summary, config = processed
    outcomes = copy.deepcopy(summary.outcomes)
    human = [e for e in summary.kept if outcomes[e]["stats"]["embodiment"] == "human"]
    old, none = human
    t = summary.outcomes[old]["truth"]["tracking"]["right"]
    outcomes[old]["truth"] = {"tracking": {"right": {
        "frames": t["frames"], "rot_deg_median": t["rot_deg"]["median"], "rot_deg_p95": t["rot_deg"]["p95"],
        "trans_mm_median": t["trans_mm"]["median"], "trans_mm_p95": t["trans_mm"]["p95"]}}}
    outcomes[none]["truth"] = {}
    datasets = [dataclasses.replace(d, truth={}) if hasattr(d, "truth") else d for d in summary.datasets]
    page = report.write_report(tmp_path / "report", outcomes, datasets, config, work=store / "work" / config.episode_fingerprint())
    text = page.read_text()
    expected = f"{t['trans_mm']['median']:.2f} / {t['trans_mm']['p95']:.2f} [{t['frames']}] mm"
    assert expected in text
    assert "fingertip" not in text and "pooled over" not in text  # no retarget or pooled figures to show
    assert list((tmp_path / "report").glob("errors_human-right_*.png"))  # the tracker's, from the older form
    for src in _links(page).images:
        assert cv2.imread(str(page.parent / src)) is not None, src


def test_at_most_the_worst_episodes_get_figures(processed, tmp_path):
    store, summary, config = processed
    work = store / "work" / config.episode_fingerprint()
    out = tmp_path / "report"
    page = report.write_report(out, summary.outcomes, summary.datasets, config, work=work, max_episode_figures=1)
    worst = max(summary.kept, key=lambda e: concern(load_episode(work, summary.outcomes[e], None)))
    figures = list(out.glob("ep_*.png"))
    assert len(figures) == 1 and figures[0].name in _links(page).images
    text = page.read_text()
    assert f"<a href=\"#ep0\">{html.escape(worst)}</a>" in text
    assert len(re.findall(r'href="#ep\d', text)) == 1 and all(html.escape(e) in text for e in summary.outcomes)
    # A rerun with the same inputs reuses the episode figure instead of drawing it again.
    stamp = figures[0].stat().st_mtime_ns
    report.write_report(out, summary.outcomes, summary.datasets, config, work=work, max_episode_figures=1)
    assert list(out.glob("ep_*.png")) == figures and figures[0].stat().st_mtime_ns == stamp
    # One that shows fewer episodes leaves no figure of the earlier run behind.
    report.write_report(out, summary.outcomes, summary.datasets, config, work=work, max_episode_figures=0)
    assert not list(out.glob("ep_*.png")) and not list(out.glob("thumbs_*")) and not list(out.glob("*.tmp*"))
