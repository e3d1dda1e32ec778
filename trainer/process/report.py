"""The processing report a person reads: Markdown with plots (PNG, matplotlib)."""
from __future__ import annotations

from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np

from trainer.process.config import ProcessConfig
from trainer.process.dataset import DatasetSummary

STEP_LABELS = ["dx", "dy", "dz", "rx", "ry", "rz"]


def _plots(out: Path, outcomes: dict[str, dict[str, Any]], datasets: list[DatasetSummary], config: ProcessConfig) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    made = []
    shares = [(eid, min(r["stats"].get("tracked_share", {}).values(), default=None)) for eid, r in outcomes.items()]
    shares = [(e, s) for e, s in shares if s is not None]
    if shares:
        fig, ax = plt.subplots(figsize=(8, 3))
        ax.bar(range(len(shares)), [s for _, s in shares], color=["#2e7d32" if s >= config.filters.min_tracked_share else "#c62828" for _, s in shares])
        ax.axhline(config.filters.min_tracked_share, color="k", ls="--", lw=1)
        ax.set_ylim(0, 1.05)
        ax.set_xlabel("episode")
        ax.set_ylabel("wrist tracked share")
        fig.tight_layout()
        fig.savefig(out / "tracked_share.png", dpi=100)
        plt.close(fig)
        made.append("tracked_share.png")
    reasons = Counter(reason.split(":")[0] for r in outcomes.values() for reason in r["reasons"])
    if reasons:
        fig, ax = plt.subplots(figsize=(8, 2.5))
        ax.barh(list(reasons), list(reasons.values()), color="#c62828")
        ax.set_xlabel("episodes")
        fig.tight_layout()
        fig.savefig(out / "rejections.png", dpi=100)
        plt.close(fig)
        made.append("rejections.png")
    for ds in datasets:
        if not len(ds.steps_before_clip):
            continue
        fig, axes = plt.subplots(1, 6, figsize=(12, 2.5))
        for k, ax in enumerate(axes):
            lo, hi = np.percentile(ds.steps_before_clip[:, k], [0.5, 99.5])
            bins = np.linspace(lo - 1e-9, hi + 1e-9, 40)
            ax.hist(ds.steps_before_clip[:, k], bins=bins, alpha=0.5, label="before")
            ax.hist(ds.steps_after_clip[:, k], bins=bins, alpha=0.5, label="after")
            ax.set_title(STEP_LABELS[k], fontsize=9)
            ax.tick_params(labelsize=7)
        axes[0].legend(fontsize=7)
        fig.tight_layout()
        name = f"actions_{ds.path.stem}.png"
        fig.savefig(out / name, dpi=100)
        plt.close(fig)
        made.append(name)
    errs = [v["median"] for r in outcomes.values() for v in r["stats"].get("retarget_tip_error_mm", {}).values()]
    if errs:
        fig, ax = plt.subplots(figsize=(5, 2.5))
        ax.hist(errs, bins=20, color="#546e7a")
        ax.set_xlabel("median fingertip error per episode (mm)")
        fig.tight_layout()
        fig.savefig(out / "retarget_error.png", dpi=100)
        plt.close(fig)
        made.append("retarget_error.png")
    return made


def _fmt(d: dict[str, Any], key: str, scale: str = "") -> str:
    return ", ".join(f"{s} {v[key]:.2f}{scale}" for s, v in d.items()) if d else "-"


def write_report(out: Path, outcomes: dict[str, dict[str, Any]], datasets: list[DatasetSummary], config: ProcessConfig) -> Path:
    out.mkdir(parents=True, exist_ok=True)
    plots = _plots(out, outcomes, datasets, config)
    kept = [r for r in outcomes.values() if r["status"] == "kept"]
    lines = ["# Processing report", "",
             f"{len(outcomes)} episodes: {len(kept)} kept, {len(outcomes) - len(kept)} rejected.", ""]
    if datasets:
        lines += ["## Datasets", "", "| dataset | episodes | steps | action dim | state dim | clipped values |", "|---|---|---|---|---|---|"]
        lines += [f"| {d.path.name} | {d.episodes} | {d.steps} | {d.action_dim} | {d.state_dim} | {d.clipped_values} |" for d in datasets]
        lines.append("")
    lines += ["## Episodes", "",
              "| episode | status | reasons | tracked share | retarget tip error median mm | tracking error vs truth (deg / mm, median) |",
              "|---|---|---|---|---|---|"]
    for eid, r in outcomes.items():
        st = r["stats"]
        share = ", ".join(f"{s} {v:.0%}" for s, v in st.get("tracked_share", {}).items()) or "-"
        tr = r.get("truth", {}).get("tracking", {})
        truth_txt = ", ".join(f"{s} {v['rot_deg_median']:.2f} / {v['trans_mm_median']:.2f}" for s, v in tr.items()) or "-"
        lines.append(f"| {eid} | {r['status']} | {'; '.join(r['reasons']) or '-'} | {share} | "
                     f"{_fmt(st.get('retarget_tip_error_mm', {}), 'median')} | {truth_txt} |")
    lines.append("")
    titles = {"tracked_share.png": "Wrist tracked share per episode (dashed: the threshold)",
              "rejections.png": "Rejection reasons", "retarget_error.png": "Retargeting fingertip error"}
    for p in plots:
        lines += [f"## {titles.get(p, 'Per-step wrist motion before and after clipping: ' + p[8:-4])}", "", f"![{p}]({p})", ""]
    path = out / "report.md"
    path.write_text("\n".join(lines))
    return path
