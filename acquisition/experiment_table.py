"""The paper's experiment table and figures (III.B, Table I, Figs. 4 and 6) from per-scan summaries.

A *summary* is what one scan contributes, over its SCAN-phase frames (arrays of equal length F):
``s_m`` arc length of the reference, ``c_mean`` mean confidence of the top section (eq. 3),
``adj_z_m`` / ``adj_theta_rad`` the accumulated servo adjustment, ``force_n`` contact normal force,
``indentation_m`` mean indentation of the lines in contact (0 when none), ``contact`` fraction of the
aperture coupled, ``lag_m`` / ``lag_rad`` how far the true probe trails the commanded pose (translation,
rotation angle); plus its ``path`` (1-4), ``mode`` (one of :data:`MODES`) and ``repetition``.

Table entries average over every frame of every repetition (the paper's "average mean confidence over
all frames"); maxima are over all of them; ``difference_pct`` is (with - without) / without · 100 of the
mean confidence (``difference_pct_<mode>`` for further servo settings).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from acquisition.planning import VARIANTS

# "without": no servo; "with": the paper's PD servo; "with_pd_ff": PD + planned-surface feed-forward.
MODES = ("without", "with", "with_pd_ff")
SUMMARY_FIELDS = ("s_m", "c_mean", "adj_z_m", "adj_theta_rad", "force_n", "indentation_m", "contact", "lag_m",
                  "lag_rad")
# A frame "has contact" when at least this share of the aperture is coupled.
CONTACT_FRACTION = 0.5


def _stats(runs: list[dict]) -> dict:
    cat = {k: np.concatenate([r[k] for r in runs]) for k in SUMMARY_FIELDS}
    return {
        "mean_confidence": float(np.mean(cat["c_mean"])),
        "force_mean_n": float(np.mean(cat["force_n"])),
        "force_max_n": float(np.max(cat["force_n"])),
        "indentation_mean_mm": float(np.mean(cat["indentation_m"]) * 1e3),
        "indentation_max_mm": float(np.max(cat["indentation_m"]) * 1e3),
        "contact_frames_pct": float(np.mean(cat["contact"] >= CONTACT_FRACTION) * 100),
        "lag_max_mm": float(np.max(cat["lag_m"]) * 1e3),
        "lag_max_deg": float(np.degrees(np.max(cat["lag_rad"]))),
        "frames": int(len(cat["c_mean"])),
        "repetitions": len(runs),
    }


def experiment_table(summaries: list[dict]) -> dict:
    """``{"paths": [{"path": k, "without": {...}, "with": {...}, "difference_pct": d}, ...]}``."""
    paths = []
    for k in sorted({s["path"] for s in summaries}):
        entry: dict = {"path": int(k), "variant": VARIANTS[int(k)]}
        for mode in MODES:
            runs = [s for s in summaries if s["path"] == k and s["mode"] == mode]
            if runs:
                entry[mode] = _stats(runs)
        for mode in MODES[1:]:
            if mode in entry and "without" in entry:
                base = entry["without"]["mean_confidence"]
                key = "difference_pct" if mode == "with" else f"difference_pct_{mode}"
                entry[key] = float((entry[mode]["mean_confidence"] - base) / base * 100) if base > 0 else None
        paths.append(entry)
    return {"paths": paths}


def table_markdown(table: dict) -> str:
    """The table as Markdown, one row per path and controller setting."""
    lines = ["| path | variant | servo | mean confidence | difference % | force mean (N) | force max (N) | "
             "indentation mean (mm) | indentation max (mm) | frames with contact % | tracking lag max (mm / deg) |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for p in table["paths"]:
        for key in MODES:
            if key not in p:
                continue
            r = p[key]
            diff = p.get("difference_pct" if key == "with" else f"difference_pct_{key}")
            diff_text = f"{diff:+.1f}" if diff is not None else ""
            lines.append(f"| {p['path']} | {p['variant']} | {key} | {r['mean_confidence']:.3f} | {diff_text} | "
                         f"{r['force_mean_n']:.2f} | {r['force_max_n']:.2f} | {r['indentation_mean_mm']:.2f} | "
                         f"{r['indentation_max_mm']:.2f} | {r['contact_frames_pct']:.0f} | "
                         f"{r['lag_max_mm']:.1f} / {r['lag_max_deg']:.1f} |")
    return "\n".join(lines) + "\n"


def banded(summaries: list[dict], field: str, s_grid: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean, min and max over repetitions of ``field`` resampled onto ``s_grid`` (each (G,)); a scan
    that stopped early counts only up to where it got (NaN where no scan got)."""
    curves = np.stack([np.interp(s_grid, r["s_m"], r[field], left=np.nan, right=np.nan) if len(r["s_m"])
                       else np.full(len(s_grid), np.nan) for r in summaries])
    reached = np.isfinite(curves).any(axis=0)
    out = np.full((3, len(s_grid)), np.nan)
    with np.errstate(invalid="ignore"):
        out[:, reached] = (np.nanmean(curves[:, reached], axis=0), np.nanmin(curves[:, reached], axis=0),
                           np.nanmax(curves[:, reached], axis=0))
    return out[0], out[1], out[2]


def in_paper_shape(table: dict, mode: str = "with") -> dict:
    """``{"paths": [{"path", "without", "with", "difference_pct"}, ...]}`` with servo setting ``mode`` as
    "with" (the issue's table.json shape)."""
    key = "difference_pct" if mode == "with" else f"difference_pct_{mode}"
    return {"paths": [{"path": p["path"], "without": p["without"], "with": p[mode], "difference_pct": p[key]}
                      for p in table["paths"] if "without" in p and mode in p]}


def write_table(table: dict, out_dir: str | Path) -> list[Path]:
    """DIR/table.json (the paper's PD as "with"), DIR/table_pd_ff.json (the same shape for the pd_ff servo,
    when it ran) and DIR/table.md (every setting)."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    written = [out_dir / "table.json"]
    written[0].write_text(json.dumps(in_paper_shape(table), indent=2) + "\n")
    if any("with_pd_ff" in p for p in table["paths"]):
        written.append(out_dir / "table_pd_ff.json")
        written[-1].write_text(json.dumps(in_paper_shape(table, "with_pd_ff"), indent=2) + "\n")
    written.append(out_dir / "table.md")
    written[-1].write_text(table_markdown(table))
    return written


def plot_figures(summaries: list[dict], out_dir: str | Path, points: int = 300) -> list[Path]:
    """One PNG per path like the paper's Figs. 4 and 6: mean confidence (each servo setting), z- and
    theta-adjustment against distance along the path, min-max band over repetitions."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir = Path(out_dir)
    written = []
    for k in sorted({s["path"] for s in summaries}):
        runs = [s for s in summaries if s["path"] == k]
        s_max = max(float(r["s_m"].max()) for r in runs if len(r["s_m"]))
        grid = np.linspace(0.0, s_max, points)
        fig, axes = plt.subplots(3, 1, figsize=(7, 7.5), sharex=True)
        for mode, colour, label in (("without", "tab:red", "without servo"), ("with", "tab:blue", "with servo (PD)"),
                                    ("with_pd_ff", "tab:green", "with servo (PD + feed-forward)")):
            group = [r for r in runs if r["mode"] == mode]
            if not group:
                continue
            for ax, field, scale in ((axes[0], "c_mean", 1.0), (axes[1], "adj_z_m", 1e3),
                                     (axes[2], "adj_theta_rad", 180 / np.pi)):
                mean, lo, hi = banded(group, field, grid)
                ax.fill_between(grid * 1e3, lo * scale, hi * scale, color=colour, alpha=0.25, linewidth=0)
                ax.plot(grid * 1e3, mean * scale, color=colour, label=label)
        axes[0].set_ylabel("mean confidence")
        axes[1].set_ylabel("z adjustment (mm)")
        axes[2].set_ylabel("theta adjustment (deg)")
        axes[2].set_xlabel("distance along the path (mm)")
        axes[0].legend(loc="lower right")
        axes[0].set_title(f"path {k}: {VARIANTS[int(k)]} (band: min-max over repetitions)")
        fig.tight_layout()
        out_dir.mkdir(parents=True, exist_ok=True)
        path = out_dir / f"path{k}.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        written.append(path)
    return written
