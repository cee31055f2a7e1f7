"""``dpges bench report OUT.html``: one self-contained HTML page of the benchmark results.

Reads what ``dpges bench quality`` wrote (``<dataset>/table.json`` and the run folders beside it)
and, optionally, the JSON of ``dpges bench popping``, and writes a single HTML file: no external
CSS, scripts or fonts; every picture is a PNG embedded as a ``data:`` URI, so the page can be
mailed or attached as it is.  Per dataset:

1. the header facts (preset, test views, seeds, machine, revision, date) and the quality table
   (the columns of ``table.md``, built from :func:`dpges.bench.quality.table_rows` and the
   aggregates), each 'vs reference' verdict in a CSS class of its own;
2. training curves from every seed's ``log.jsonl`` (seed 0 thick, the others thin): loss, PSNR and
   the primitive counts against the iteration, one panel column per stage (iterations restart per
   stage in the log; a resumed stage keeps the last record of an iteration);
3. bars: training minutes per stage (stacked; a reused stage hatched), storage, FPS at 1080p;
4. per-view PSNR differences to the reference against the camera's elevation (scatter, and the
   mean difference in three equal-count elevation bins), from the seeds' per-view metrics and the
   test cameras of the dataset the runs name (a moved dataset is a note);
5. image comparisons on the first ``--views`` test views of seed 0: ground truth, each variant's
   render and error map, each with a nearest-neighbour zoom of the same crop, centred on the pixel
   where the reference variant's error is largest;

then the popping curves per model (a skipped frame pair is a gap) with a table of the means and
the protocol note.  Whatever is missing (a log, images, the popping file, a failed variant, an
unreadable file) becomes a visible note in the page, never an exception.

Runs are looked up at the path ``table.json`` recorded, else under the table's folder
(``<dataset>/<variant>/seed<k>``), so a copied results folder still finds its runs.
"""

from __future__ import annotations

import base64
import html
import io
import json
import math
import re
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

__all__ = ["ReportConfig", "run_report", "find_tables"]

#: stage names in training order (others found in a log follow, sorted)
STAGES = ("A", "B", "C")
#: longest side of a full image in the comparison grid (larger images are downscaled)
FULL_MAX = 320
#: shortest side the full images and the zoomed crops are shown at (smaller ones are upscaled, nearest)
SHOW_MIN = 160
#: plot resolution
DPI = 90
DEFAULT_POPPING = Path("dpges-bench/popping.json")


@dataclass
class ReportConfig:
    """Write one self-contained HTML page (no external files: plots and images embedded as PNG)
    of the benchmark results: per dataset of `dpges bench quality` the table with the verdicts
    against the reference, training curves per stage (loss, PSNR, primitive counts), bars of the
    training minutes, storage and FPS, and ground truth / render / error comparisons with zoomed
    crops on test views; and the per-frame curves and means of `dpges bench popping`.  Missing
    pieces (no log, no images, a failed variant, no popping file) are notes in the page."""

    out: Path
    """The HTML file to write (must end in .html)."""
    quality: Path = Path("dpges-bench/quality")
    """Output folder of dpges bench quality (holding <dataset>/table.json), or one table.json."""
    popping: Optional[Path] = field(default=None, metadata={"exists": True})
    """JSON written by dpges bench popping (default: dpges-bench/popping.json when it exists)."""
    views: int = field(default=3, metadata={"min": 0, "max": 1000})
    """Test views shown in the image comparison (0: none)."""
    crop: int = field(default=64, metadata={"min": 4, "max": 4096})
    """Side of the zoomed crop in pixels of the full image (at most half the image's shorter side),
    centred where the reference variant's error map is largest."""

    def check(self) -> None:
        from dpges.configs import OptionError

        if Path(self.out).suffix.lower() != ".html":
            raise OptionError(f"OUT {self.out}: the report is one HTML file; give a path ending in .html")
        if Path(self.out).is_dir():
            raise OptionError(f"OUT {self.out} is a folder; give a file name ending in .html")
        q = Path(self.quality).expanduser()
        if not q.exists():
            raise OptionError(f"--quality {self.quality}: no such file or folder; give the output folder of "
                              "dpges bench quality or a table.json")
        if not find_tables(q):
            raise OptionError(f"--quality {self.quality}: no table.json there (expected <dataset>/table.json "
                              "written by dpges bench quality, or the path of a table.json)")


def find_tables(quality: Path) -> list[Path]:
    """The table.json files of a quality input: the file itself, or FOLDER/table.json and
    FOLDER/<dataset>/table.json (sorted)."""
    quality = Path(quality).expanduser()
    if quality.is_file():
        return [quality] if quality.name.endswith(".json") else []
    if not quality.is_dir():
        return []
    found = [quality / "table.json"] if (quality / "table.json").is_file() else []
    found += sorted(p for p in quality.glob("*/table.json") if p.is_file())
    return found


# --------------------------------------------------------------------------------------------- HTML bits

def _e(x) -> str:
    return html.escape(str(x), quote=True)


def _slug(text: str) -> str:
    return re.sub(r"[^a-z0-9]+", "-", str(text).lower()).strip("-") or "x"


class _Notes:
    """Notes of one section (shown in a box at its end) and a page-wide count."""

    def __init__(self, page: list[str]):
        self.items: list[str] = []
        self._page = page

    def add(self, text: str, detail: str | None = None) -> None:
        item = _e(text)
        if detail:
            item += f"<details><summary>details</summary><pre>{_e(detail)}</pre></details>"
        self.items.append(item)
        self._page.append(text)

    def html(self) -> str:
        if not self.items:
            return ""
        return '<div class="notes"><b>Notes</b><ul>' + "".join(f"<li>{i}</li>" for i in self.items) + "</ul></div>"


def _img(png: bytes, alt: str, cls: str = "") -> str:
    data = base64.b64encode(png).decode("ascii")
    c = f' class="{cls}"' if cls else ""
    return f'<img{c} alt="{_e(alt)}" src="data:image/png;base64,{data}">'


CSS = """
body{font-family:system-ui,-apple-system,"Segoe UI",Helvetica,Arial,sans-serif;margin:1.5em auto;max-width:1400px;
 padding:0 1em;color:#222;line-height:1.4}
h1{font-size:1.6em}h2{border-bottom:2px solid #ccc;padding-bottom:.2em;margin-top:2em}h3{margin-top:1.5em}
table{border-collapse:collapse;font-size:.9em;margin:.5em 0}
th,td{border:1px solid #ccc;padding:.25em .5em;text-align:right;vertical-align:top}
th{background:#f2f2f2}td.name,th.name{text-align:left}
table.facts td,table.facts th{text-align:left}
.verdict{display:inline-block;padding:0 .35em;border-radius:3px;white-space:nowrap}
.v-better{background:#c9efc9;color:#0b5d0b;font-weight:600}
.v-worse{background:#f6c9c9;color:#8a0e0e;font-weight:600}
.v-within-spread{background:#eee;color:#555}
.v-reference{background:#dde6f7;color:#1d3f7a}
.v-one-seed-no-claim,.v-n-a{background:#fff;color:#888;font-style:italic}
tr.failed td{background:#fff3f3}
.notes{background:#fff8e1;border-left:4px solid #f0b400;padding:.4em .8em;margin:1em 0;font-size:.9em}
.notes ul{margin:.3em 0}.notes pre{white-space:pre-wrap;font-size:.85em}
.small{font-size:.85em;color:#555}
.scroll{overflow-x:auto}
table.grid td,table.grid th{text-align:center;border:none;padding:.2em}
table.grid img{image-rendering:pixelated;display:block;margin:auto}
table.grid .missing{width:160px;height:160px;display:flex;align-items:center;justify-content:center;
 background:#f6f6f6;color:#999;font-size:.85em;margin:auto}
img.plot{max-width:100%}
nav a{margin-right:1em}
"""


# --------------------------------------------------------------------------------------------- plots

def _new_figure(w: float, h: float):
    """A matplotlib Figure on the Agg canvas, outside pyplot's registry (nothing to leak)."""
    import matplotlib

    if "matplotlib.pyplot" not in sys.modules:  # never a GUI; leave a caller's pyplot alone
        matplotlib.use("Agg")
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(w, h), dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _png(fig) -> bytes:
    buf = io.BytesIO()
    try:
        fig.savefig(buf, format="png", dpi=DPI, metadata={"Software": None})
    finally:
        fig.clear()
    return buf.getvalue()


def _colours(names: list[str]) -> dict[str, tuple]:
    import matplotlib

    cmap = matplotlib.colormaps["tab10" if len(names) <= 10 else "tab20"]
    return {n: cmap(i % cmap.N) for i, n in enumerate(names)}


# --------------------------------------------------------------------------------------------- inputs

def _run_dir(row: dict, table_dir: Path) -> Path | None:
    """The run folder of a table row: the recorded path, else <table folder>/<variant>/seed<k>."""
    rec = row.get("run")
    if rec and Path(rec).is_dir():
        return Path(rec)
    local = table_dir / str(row.get("variant")) / f"seed{row.get('seed')}"
    return local if local.is_dir() else None


def _shown_run(table: dict, table_dir: Path, variant: str, notes: _Notes, what: str) -> tuple[Path | None, int | None]:
    """(folder, seed) of the run whose images / log stand for a variant: seed 0, else the first
    successful seed (with a note)."""
    rows = sorted(table.get("runs", {}).get(variant, []), key=lambda r: r.get("seed", 0))
    ok = [r for r in rows if "error" not in r]
    if not ok:
        return None, None
    row = ok[0]
    run = _run_dir(row, table_dir)
    if run is None:
        notes.add(f"{variant}: run folder of seed {row.get('seed')} not found ({row.get('run')} or "
                  f"{table_dir / variant / ('seed' + str(row.get('seed')))}): no {what}")
        return None, row.get("seed")
    if row.get("seed") != 0:
        notes.add(f"{variant}: seed 0 failed; {what} of seed {row.get('seed')}")
    return run, row.get("seed")


def read_log(path: Path) -> tuple[dict[str, list[dict]], dict[str, str], int]:
    """(stage -> records sorted by iteration, stage -> reuse source, bad line count) of a log.jsonl.
    A resumed run may log an iteration twice: the last record wins."""
    per: dict[str, dict[int, dict]] = {}
    reused: dict[str, str] = {}
    bad = 0
    with open(path, encoding="utf-8", errors="replace") as f:
        for line in f:
            line = line.strip()
            if not line:
                continue
            try:
                rec = json.loads(line)
            except json.JSONDecodeError:
                bad += 1
                continue
            if not isinstance(rec, dict):
                bad += 1
                continue
            stage = str(rec.get("stage", "?"))
            if rec.get("event") == "reused":
                reused[stage] = str(rec.get("source", "another run"))
                continue
            it = rec.get("iter")
            if isinstance(it, (int, float)) and not isinstance(it, bool):
                per.setdefault(stage, {})[int(it)] = rec
    return {s: [d[i] for i in sorted(d)] for s, d in per.items()}, reused, bad


def _stage_order(stages) -> list[str]:
    stages = set(stages)
    return [s for s in STAGES if s in stages] + sorted(stages - set(STAGES))


def _num(x) -> float:
    if isinstance(x, bool) or not isinstance(x, (int, float)):
        return math.nan
    return float(x)


# --------------------------------------------------------------------------------------------- 1. table

def _verdict(text: str) -> str:
    return f'<span class="verdict v-{_slug(text)}">{_e(text)}</span>'


def _machine_text(m: dict) -> str:
    if not isinstance(m, dict):
        return "n/a"
    isa = ", ".join(m.get("isa") or []) or "no ISA flags"
    return (f"{m.get('cpu', '?')} ({isa}), {m.get('cores', '?')} cores, {m.get('threads', '?')} threads, "
            f"GPU: {m.get('gpu') or 'none'}; {m.get('os', '')}, Python {m.get('python', '?')}, "
            f"torch {m.get('torch', '?')}")


def _revision_text(r: dict) -> str:
    if not isinstance(r, dict):
        return "n/a"
    git = str(r.get("git"))[:10] if r.get("git") else "no git checkout"
    return f"dpges {r.get('dpges', '?')}, git {git}{' (dirty)' if r.get('dirty') else ''}"


def _facts_html(table: dict, table_path: Path) -> str:
    facts = [("preset", table.get("preset")), ("test views", table.get("test_views")),
             ("seeds", table.get("seeds")), ("reference", table.get("reference")),
             ("machine", _machine_text(table.get("machine"))), ("revision", _revision_text(table.get("revision"))),
             ("date", table.get("date")), ("dataset", table.get("data")), ("table", table_path)]
    rows = "".join(f"<tr><th>{_e(k)}</th><td>{_e(v)}</td></tr>" for k, v in facts)
    return f'<table class="facts">{rows}</table>'


def _quality_table_html(table: dict, notes: _Notes) -> str:
    from dpges.bench.quality import _f, _m, table_rows

    ref = table["reference"]
    head = ["variant", "seeds", "PSNR", "SSIM", "LPIPS-VGG", "LPIPS-Alex", f"vs {ref}: PSNR / LPIPS-VGG",
            "min A/B/C", "surfels", "Gaussians", "MB", "FPS 1080p", "paper PSNR / LPIPS"]
    out = ['<div class="scroll"><table class="quality"><tr>'
           + "".join(f'<th{" class=name" if i == 0 else ""}>{_e(h)}</th>' for i, h in enumerate(head)) + "</tr>"]
    descriptions = table.get("descriptions", {})
    for row, (v, agg) in zip(table_rows(table), table["variants"].items()):
        mins = "/".join(_f(row[f"minutes_{k}"], ".1f") if row[f"minutes_{k}"] else "–" for k in STAGES)
        if agg.get("reused_stages"):
            mins += f" (reused {''.join(agg['reused_stages'])})"
        paper = "–" if row["paper_psnr"] is None else (
            f"{row['paper_psnr']:.2f} / {_f(row['paper_lpips'], '.3f')} ({row['paper_source']})")
        failed = bool(row["failed"])
        name = f'<span title="{_e(descriptions.get(v, ""))}">{_e(v)}</span>'
        if failed:
            badge = "failed" if not agg.get("seeds") else f"{len(agg.get('failed') or [])} seed(s) failed"
            name += f' <span class="verdict v-worse">{_e(badge)}</span>'
        cells = [name, _e(agg.get("seeds")), _e(_m(agg, "psnr", ".2f")), _e(_m(agg, "ssim", ".4f")),
                 _e(_m(agg, "lpips_vgg", ".4f")), _e(_m(agg, "lpips_alex", ".4f")),
                 f"{_verdict(row['vs_ref_psnr'])} / {_verdict(row['vs_ref_lpips_vgg'])}", _e(mins),
                 _e(_f(row["surfels"], ".0f")), _e(_f(row["gaussians"], ".0f")), _e(_f(row["storage_mb"], ".1f")),
                 _e(_f(row["fps_1080p_gl"], ".1f")), _e(paper)]
        out.append(f'<tr{" class=failed" if failed else ""}>'
                   + "".join(f'<td{" class=name" if i == 0 else ""}>{c}</td>' for i, c in enumerate(cells)) + "</tr>")
        if failed:
            tb = "\n\n".join(r.get("traceback", "") for r in table.get("runs", {}).get(v, []) if "error" in r)
            every = "every seed" if not agg.get("seeds") else "some seeds"
            notes.add(f"{v} failed on {every}: {row['failed']}", tb or None)
    out.append("</table></div>")
    legend = "".join(f"<li><b>{_e(v)}</b>: {_e(descriptions[v])}</li>" for v in table["variants"] if v in descriptions)
    out.append(f'<p class="small">Values are mean ± half the spread (max − min) over the seeds. LPIPS-VGG: '
               f'3DGS/GES convention (inputs in [0, 1]); LPIPS-Alex: lpips package convention (inputs in [−1, 1]). '
               f'"vs {_e(ref)}": better / worse only where the difference of the means exceeds both spreads '
               f'(one seed: no claim). Minutes: training time per stage (a reused stage counts the run it came '
               f'from). FPS: OpenGL renderer at 1920x1080 on the machine above. Paper: METHOD.md §11 (other data '
               f'and resolution: compare orderings, not values).</p>')
    if legend:
        out.append(f'<ul class="small">{legend}</ul>')
    return "".join(out)


# --------------------------------------------------------------------------------------------- 2. curves

def _curves_html(table: dict, table_dir: Path, notes: _Notes) -> str:
    variants = list(table["variants"])
    logs: dict[str, list[tuple[int, dict[str, list[dict]]]]] = {}
    reuse_lines = []
    for v in variants:
        for row in sorted(table.get("runs", {}).get(v, []), key=lambda r: r.get("seed", 0)):
            if "error" in row:
                continue
            run = _run_dir(row, table_dir)
            seed = row.get("seed", 0)
            if run is None or not (run / "log.jsonl").is_file():
                where = run / "log.jsonl" if run else f"run folder {row.get('run')}"
                notes.add(f"{v} seed {seed}: no training log ({where} not found)")
                continue
            try:
                per, reused, bad = read_log(run / "log.jsonl")
            except OSError as exc:
                notes.add(f"{v} seed {seed}: cannot read {run / 'log.jsonl'}: {exc}")
                continue
            if bad:
                notes.add(f"{v} seed {seed}: {bad} unreadable line(s) in {run / 'log.jsonl'} skipped")
            if not per:
                notes.add(f"{v} seed {seed}: {run / 'log.jsonl'} holds no iteration records")
            logs.setdefault(v, []).append((seed, per))
            if seed == min(r.get("seed", 0) for r in table["runs"][v] if "error" not in r):
                for s, src in sorted(reused.items()):
                    reuse_lines.append(f"{v}: stage {s} reused from {Path(src).parent.name}/{Path(src).name} "
                                       f"(its curve is that run's)")
    stages = _stage_order({s for runs in logs.values() for _, per in runs for s in per})
    if not stages:
        notes.add("no training curves: no log.jsonl with iteration records was found")
        return ""
    colours = _colours(variants)
    rows = [("loss", "loss", True), ("psnr", "PSNR (dB, training view)", False), ("n_surfels", "surfels", False),
            ("n_gaussians", "Gaussians", False)]
    fig = _new_figure(4.2 * len(stages) + 1.6, 2.3 * len(rows))
    axes = fig.subplots(len(rows), len(stages), squeeze=False, sharex="col")
    handles = {}
    for j, s in enumerate(stages):
        axes[0][j].set_title(f"stage {s}")
        axes[-1][j].set_xlabel("iteration (in the stage)")
        for v, runs in logs.items():
            for k, (seed, per) in enumerate(runs):
                recs = per.get(s)
                if not recs:
                    continue
                it = [r["iter"] for r in recs]
                lw, alpha = (1.6, 1.0) if k == 0 else (0.7, 0.45)
                for i, (key, _, _) in enumerate(rows):
                    y = [_num(r.get(key)) for r in recs]
                    if any(not math.isnan(t) for t in y):
                        (ln,) = axes[i][j].plot(it, y, color=colours[v], lw=lw, alpha=alpha)
                        if k == 0:
                            handles.setdefault(v, ln)
    for j in range(len(stages)):
        for i, (key, label, logy) in enumerate(rows):
            ax = axes[i][j]
            ax.grid(alpha=0.3)
            if j == 0:
                ax.set_ylabel(label)
            ys = [float(t) for ln in ax.get_lines() for t in ln.get_ydata() if not math.isnan(float(t))]
            if logy and ys and min(ys) > 0:
                ax.set_yscale("log")
            if not ys:
                ax.text(0.5, 0.5, "not logged", ha="center", va="center", transform=ax.transAxes, color="#999")
    labels = [v for v in variants if v in handles]
    fig.legend([handles[v] for v in labels], labels, loc="outside right upper", fontsize="small")
    png = _png(fig)
    seeds_note = ("seed 0 thick, other seeds thin" if any(len(r) > 1 for r in logs.values()) else "seed 0")
    text = (f'<p class="small">From each run\'s log.jsonl ({seeds_note}); iterations restart per stage. '
            f'PSNR and loss are those of the training batch the log records.</p>')
    if reuse_lines:
        text += '<p class="small">' + "<br>".join(_e(t) for t in reuse_lines) + "</p>"
    return _img(png, "training curves per stage", "plot") + text


# --------------------------------------------------------------------------------------------- 3. bars

def _fps_reason(table: dict, v: str) -> str:
    reasons = []
    for r in table.get("runs", {}).get(v, []):
        if "error" in r:
            continue
        f = r.get("fps_1080p")
        reasons.append((f.get("note") or "not measured") if isinstance(f, dict) else "not measured (--no-fps)")
    return "; ".join(sorted(set(reasons))) or "no successful run"


def _bars_html(table: dict, notes: _Notes) -> str:
    variants = list(table["variants"])
    aggs = table["variants"]
    ok = [v for v in variants if aggs[v].get("seeds")]
    for v in variants:
        if v not in ok:
            notes.add(f"{v}: no successful run: left out of the bars")
    if not ok:
        return ""
    no_fps = [v for v in ok if aggs[v].get("fps_1080p") is None]
    for v in no_fps:
        notes.add(f"{v}: no FPS bar ({_fps_reason(table, v)})")
    stages = _stage_order({s for v in ok for s in (aggs[v].get("train_minutes") or {})})
    colours = _colours(variants)
    panel = min(6.0, max(3.0, 1.2 + 0.4 * len(ok)))
    fig = _new_figure(3 * panel, 3.6)
    ax_t, ax_s, ax_f = fig.subplots(1, 3)
    x = list(range(len(ok)))
    bottom = [0.0] * len(ok)
    stage_colours = {"A": "#4c72b0", "B": "#dd8452", "C": "#55a868"}
    for s in stages:
        h = [float((aggs[v].get("train_minutes") or {}).get(s) or 0.0) for v in ok]
        hatch = ["//" if s in (aggs[v].get("reused_stages") or []) else "" for v in ok]
        bars = ax_t.bar(x, h, bottom=bottom, color=stage_colours.get(s, "#999999"), label=f"stage {s}",
                        edgecolor="white", linewidth=0.5)
        for b, ht in zip(bars, hatch):
            b.set_hatch(ht)
        bottom = [b + t for b, t in zip(bottom, h)]
    ax_t.set_title("training minutes per stage")
    ax_t.set_ylabel("minutes")
    if stages:
        ax_t.set_ylim(0, max(bottom) * 1.45 or 1.0)  # room for the legend above the bars
        ax_t.legend(fontsize="x-small", title="hatched: reused", title_fontsize="x-small", loc="upper right",
                    ncol=len(stages))
    mb = [_num(aggs[v].get("storage_mb")) for v in ok]
    ax_s.bar(x, [0.0 if math.isnan(m) else m for m in mb], color=[colours[v] for v in ok])
    ax_s.set_title("storage (MB)")
    fps_v = [v for v in ok if v not in no_fps]
    ax_f.bar(range(len(fps_v)), [float(aggs[v]["fps_1080p"]) for v in fps_v], color=[colours[v] for v in fps_v])
    ax_f.set_title("FPS at 1920x1080 (OpenGL)")
    if not fps_v:
        ax_f.text(0.5, 0.5, "no variant has an FPS", ha="center", va="center", transform=ax_f.transAxes,
                  color="#888")
    for ax, names in ((ax_t, ok), (ax_s, ok), (ax_f, fps_v)):
        ax.set_xticks(range(len(names)), names, rotation=30 if len(names) > 4 else 0, ha="right" if
                      len(names) > 4 else "center")
        ax.grid(axis="y", alpha=0.3)
    return _img(_png(fig), "training minutes, storage and FPS", "plot")


# --------------------------------------------------------------------------------------------- 4. images

def _natural(name: str):
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", name)]


def _load_rgb(path: Path):
    import numpy as np
    from PIL import Image

    with Image.open(path) as im:
        return np.asarray(im.convert("RGB"))


def _box_mean(a, r: int):
    """Mean of ``a`` (H, W) over a (2r+1)^2 window (clipped at the borders), by an integral image."""
    import numpy as np

    h, w = a.shape
    s = np.zeros((h + 1, w + 1))
    s[1:, 1:] = a.cumsum(0).cumsum(1)
    y0 = np.clip(np.arange(h) - r, 0, h)[:, None]
    y1 = np.clip(np.arange(h) + r + 1, 0, h)[:, None]
    x0 = np.clip(np.arange(w) - r, 0, w)[None, :]
    x1 = np.clip(np.arange(w) + r + 1, 0, w)[None, :]
    return (s[y1, x1] - s[y0, x1] - s[y1, x0] + s[y0, x0]) / ((y1 - y0) * (x1 - x0))


def crop_centre(err, crop: int) -> tuple[int, int]:
    """(row, col) of the largest error; among equal maxima (a saturated error map), the one with
    the largest error around it."""
    import numpy as np

    e = err.astype(np.float64).mean(-1) if err.ndim == 3 else err.astype(np.float64)
    top = e == e.max()
    if top.sum() > 1:
        score = np.where(top, _box_mean(e, max(1, crop // 4)), -1.0)
    else:
        score = e
    r, c = np.unravel_index(int(np.argmax(score)), e.shape)
    return int(r), int(c)


def _crop_box(shape, centre, crop: int) -> tuple[int, int, int, int]:
    """(x0, y0, x1, y1) of a crop x crop box around centre, inside the image."""
    h, w = shape[:2]
    cw, ch = min(crop, w), min(crop, h)
    r, c = centre
    x0 = min(max(0, c - cw // 2), w - cw)
    y0 = min(max(0, r - ch // 2), h - ch)
    return x0, y0, x0 + cw, y0 + ch


def _shown(arr, box) -> tuple[bytes, bytes]:
    """PNG bytes of (the full image with the crop box outlined, the nearest-neighbour zoomed crop)."""
    from PIL import Image, ImageDraw

    im = Image.fromarray(arr)
    h, w = arr.shape[:2]
    x0, y0, x1, y1 = max(0, box[0]), max(0, box[1]), min(w, box[2]), min(h, box[3])
    crop = im.crop((x0, y0, x1, y1))
    zoom = max(1, math.ceil(SHOW_MIN / max(1, min(crop.size))))
    crop = crop.resize((crop.width * zoom, crop.height * zoom), Image.Resampling.NEAREST)
    if max(w, h) > FULL_MAX:
        s = FULL_MAX / max(w, h)
        full = im.resize((max(1, round(w * s)), max(1, round(h * s))), Image.Resampling.LANCZOS)
    else:
        s = float(max(1, math.ceil(SHOW_MIN / max(1, min(w, h)))))
        full = im.resize((w * int(s), h * int(s)), Image.Resampling.NEAREST)
    draw = ImageDraw.Draw(full)
    lw = max(1, round(max(full.size) / 200))
    draw.rectangle([x0 * s, y0 * s, x1 * s - 1, y1 * s - 1], outline=(255, 40, 0), width=lw)

    def png(img) -> bytes:
        buf = io.BytesIO()
        img.save(buf, format="PNG", optimize=True)
        return buf.getvalue()

    return png(full), png(crop)


def _per_view_psnr(run: Path | None) -> dict[str, float]:
    if run is None:
        return {}
    try:
        m = json.loads((run / "eval" / "metrics.json").read_text())
        return {Path(str(p.get("view"))).stem: p.get("psnr") for p in m.get("per_view", [])
                if isinstance(p.get("psnr"), (int, float))}
    except (OSError, ValueError, AttributeError):
        return {}


def _view_names(run: Path | None) -> list[str]:
    """Test view stems in the evaluation's order (metrics.json), else natural file order."""
    if run is None:
        return []
    try:
        m = json.loads((run / "eval" / "metrics.json").read_text())
        names = [Path(str(p["view"])).stem for p in m.get("per_view", []) if "view" in p]
        names = [n for n in dict.fromkeys(names) if (run / "eval" / "gt" / f"{n}.png").is_file()
                 or (run / "eval" / "renders" / f"{n}.png").is_file()]
        if names:
            return names
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        pass
    folder = run / "eval" / "renders" if (run / "eval" / "renders").is_dir() else run / "eval" / "gt"
    return sorted((p.stem for p in folder.glob("*.png")), key=_natural) if folder.is_dir() else []


def _images_html(table: dict, table_dir: Path, cfg: ReportConfig, notes: _Notes) -> str:
    if cfg.views == 0:
        return '<p class="small">--views 0: no image comparison.</p>'
    variants = list(table["variants"])
    ref = table["reference"]
    shown: dict[str, Path | None] = {}
    for v in variants:
        run, _ = _shown_run(table, table_dir, v, notes, "images")
        if run is not None and not (run / "eval").is_dir():
            notes.add(f"{v}: no evaluation images ({run / 'eval'} not found)")
        shown[v] = run
    order = [ref] + [v for v in variants if v != ref]
    names: list[str] = []
    for v in order:
        names = _view_names(shown.get(v))
        if names:
            break
    if not names:
        notes.add("no test view images in any run's eval/ folder: no image comparison")
        return ""
    names = names[: cfg.views]
    psnr = {v: _per_view_psnr(shown.get(v)) for v in variants}
    out = []
    for name in names:
        def path(v: str, kind: str) -> Path | None:
            run = shown.get(v)
            p = run / "eval" / kind / f"{name}.png" if run is not None else None
            return p if p is not None and p.is_file() else None

        gt_path = next((p for p in (path(v, "gt") for v in order) if p is not None), None)
        ref_err = path(ref, "error")
        cells: list[tuple[str, Path | None]] = [("ground truth", gt_path)]
        for v in variants:
            if table["variants"][v].get("seeds"):
                cells += [(f"{v} render", path(v, "renders")), (f"{v} error", path(v, "error"))]
            else:  # one placeholder column for a variant with no successful run
                cells.append((f"{v} (failed)", None))
        arrays = {}
        for label, p in cells:
            if p is None:
                continue
            try:
                arrays[label] = _load_rgb(p)
            except (OSError, ValueError) as exc:
                notes.add(f"view {name}: cannot read {p}: {exc}")
        size = next((a.shape for a in arrays.values()), None)
        if size is None:
            notes.add(f"view {name}: no image could be read")
            continue
        crop = max(4, min(cfg.crop, max(4, min(size[:2]) // 2)))
        if f"{ref} error" in arrays:
            centre = crop_centre(arrays[f"{ref} error"], crop)
            where = f"centred on the largest error of {ref} at (x {centre[1]}, y {centre[0]})"
        else:
            centre = (size[0] // 2, size[1] // 2)
            where = f"centred on the image ({ref} has no error map for this view)"
            if ref_err is None:
                notes.add(f"view {name}: {ref} has no error map; crop at the image centre")
        box = _crop_box(size, centre, crop)
        head, fulls, crops = [], [], []
        for label, _ in cells:
            v = label.rsplit(" ", 1)[0]
            caption = _e(label)
            if label.endswith(" render") and name in psnr.get(v, {}):
                caption += f'<br><span class="small">{psnr[v][name]:.2f} dB</span>'
            head.append(f"<th>{caption}</th>")
            if label in arrays:
                a = arrays[label]
                b = box if a.shape[:2] == size[:2] else _crop_box(a.shape, (a.shape[0] // 2, a.shape[1] // 2), crop)
                f_png, c_png = _shown(a, b)
                fulls.append(f"<td>{_img(f_png, f'{name}: {label}')}</td>")
                crops.append(f"<td>{_img(c_png, f'{name}: {label}, crop')}</td>")
            else:
                text = f"{label.split(' ')[0]}: failed, no images" if label.endswith("(failed)") else f"no {label}"
                missing = f'<td><div class="missing">{_e(text)}</div></td>'
                fulls.append(missing)
                crops.append(missing)
        out.append(f"<h4>{_e(name)}</h4><p class=\"small\">Crop {box[2] - box[0]}x{box[3] - box[1]} px at "
                   f"(x {box[0]}, y {box[1]}), {_e(where)}; nearest-neighbour zoom. Error maps: mean absolute "
                   f"RGB difference x4 (dpges eval).</p>"
                   f"<div class=\"scroll\"><table class=\"grid\"><tr>{''.join(head)}</tr><tr>{''.join(fulls)}</tr>"
                   f"<tr>{''.join(crops)}</tr></table></div>")
    for v in variants:
        if not table["variants"][v].get("seeds"):
            notes.add(f"{v}: no successful run: no images")
    return "".join(out)


def _view_psnr_by_seed(table: dict, table_dir: Path, variant: str) -> dict[str, float]:
    """View stem -> PSNR averaged over the variant's evaluated seeds (views every seed has)."""
    per_seed = []
    for row in table.get("runs", {}).get(variant, []):
        if "error" not in row:
            got = _per_view_psnr(_run_dir(row, table_dir))
            if got:
                per_seed.append(got)
    if not per_seed:
        return {}
    common = set(per_seed[0]).intersection(*per_seed[1:])
    return {n: sum(d[n] for d in per_seed) / len(per_seed) for n in common}


def _test_elevations(table: dict, table_dir: Path) -> tuple[dict[str, float], str | None]:
    """(view stem -> camera elevation in degrees, why not) from the dataset the runs trained on:
    the reference run's config.json names it and how it was read."""
    from dpges.data.dataset import load_dataset
    from dpges.data.reader_options import reader_options
    from dpges.render.offline import camera_elevations

    run = None
    for v in [table["reference"]] + list(table["variants"]):
        run = next((r for r in (_run_dir(row, table_dir) for row in table.get("runs", {}).get(v, [])
                                if "error" not in row) if r is not None and (r / "config.json").is_file()), None)
        if run is not None:
            break
    if run is None:
        return {}, "no run folder with a config.json"
    try:
        cfg = json.loads((run / "config.json").read_text())
        data = load_dataset(cfg["data"], num_random_points=0, **reader_options(cfg))
    except Exception as exc:  # a moved dataset must not stop the report
        return {}, f"cannot read the dataset of {run} ({type(exc).__name__}: {exc})"
    if len(data.test) < 3:
        return {}, f"{len(data.test)} test view(s)"
    elev = camera_elevations([v.camera for v in data.test])
    return {Path(v.name).stem: float(e) for v, e in zip(data.test, elev)}, None


def _common_views(ref: dict[str, float], other: dict[str, float], elev: dict[str, float]) -> list[str]:
    """The views with a PSNR in both and a camera, from the lowest camera to the highest."""
    return sorted((n for n in ref if n in other and n in elev), key=lambda n: elev[n])


def elevation_gaps(ref: dict[str, float], other: dict[str, float], elev: dict[str, float],
                   n_bins: int = 3) -> list[tuple[float, float, int, float]]:
    """Mean per-view PSNR difference ``other - ref`` in ``n_bins`` (at most one per view) equal-count
    bins of camera elevation: [(lowest, highest elevation, views, mean difference)], low to high."""
    names = _common_views(ref, other, elev)
    n_bins = min(n_bins, len(names))
    out = []
    for b in range(n_bins):
        part = names[b * len(names) // n_bins:(b + 1) * len(names) // n_bins]
        d = [other[n] - ref[n] for n in part]
        out.append((elev[part[0]], elev[part[-1]], len(part), sum(d) / len(d)))
    return out


def _elevation_html(table: dict, table_dir: Path, notes: _Notes) -> str:
    ref = table["reference"]
    psnr = {v: _view_psnr_by_seed(table, table_dir, v) for v in table["variants"]}
    if not psnr.get(ref):
        notes.add(f"{ref}: no per-view PSNR (eval/metrics.json): no per-view comparison")
        return ""
    others = [v for v in table["variants"] if v != ref and psnr.get(v)]
    if not others:
        return ""
    elev, why = _test_elevations(table, table_dir)
    if not elev:
        notes.add(f"no camera elevations ({why}): no per-view comparison")
        return ""
    colours = _colours(list(table["variants"]))
    fig = _new_figure(7.5, 3.6)
    ax = fig.add_subplot(1, 1, 1)
    rows = []
    for v in others:
        names = _common_views(psnr[ref], psnr[v], elev)
        ax.scatter([elev[n] for n in names], [psnr[v][n] - psnr[ref][n] for n in names], s=9, alpha=0.7,
                   color=colours[v], label=v)
        gaps = elevation_gaps(psnr[ref], psnr[v], elev)
        rows.append((v, gaps))
    ax.axhline(0.0, color="#444", lw=0.8)
    ax.set_xlabel("camera elevation above the scene's horizon (deg)")
    ax.set_ylabel(f"PSNR - {ref} (dB), per view")
    ax.legend(fontsize=7, ncol=2)
    ax.grid(alpha=0.3)
    bins = next((g for _, g in rows if g), None)
    if bins is None:
        notes.add("no test view has a PSNR in both the reference and another variant and a camera: no per-view comparison")
        return ""
    head = "".join(f"<th>{lo:.0f}..{hi:.0f} deg ({n} views)</th>" for lo, hi, n, _ in bins)
    body = "".join(f'<tr><td class="name">{_e(v)}</td>' + "".join(f"<td>{g:+.2f}</td>" for *_, g in gaps) + "</tr>"
                   for v, gaps in rows if len(gaps) == len(bins))
    return (f'<p class="small">Each point is one test view: its PSNR (mean over the variant\'s evaluated seeds) '
            f"minus the {_e(ref)} model's, against the camera's elevation (the angle above the plane normal to the "
            f"cameras' mean up, around the point they look at). A gap that follows the elevation points at "
            f"what grazing views change (e.g. surfels seen edge-on); a flat gap at the representation or the "
            f"budget.</p>{_img(_png(fig), 'per-view PSNR difference by camera elevation', 'plot')}"
            f'<table><tr><th class="name">mean PSNR - {_e(ref)} (dB)</th>{head}</tr>{body}</table>')


# --------------------------------------------------------------------------------------------- 5. popping

def _model_label(path: str) -> str:
    p = Path(str(path))
    if p.name == "model.ply":
        p = p.parent
    return f"{p.parent.name}/{p.name}" if p.parent.name else p.name


def _popping_html(path: Path | None, notes: _Notes) -> str:
    if path is None:
        notes.add(f"no popping results: {DEFAULT_POPPING} not found (run dpges bench popping, or pass --popping)")
        return ""
    try:
        doc = json.loads(Path(path).read_text())
    except (OSError, ValueError) as exc:
        notes.add(f"popping results {path} unreadable: {exc}")
        return ""
    models = doc.get("models") if isinstance(doc, dict) else None
    if not models:
        notes.add(f"popping results {path} hold no models")
        return ""
    offsets = [str(k) for k in doc.get("offsets") or sorted({k for m in models for k in m.get("offsets", {})},
                                                              key=int)]
    fig = _new_figure(9.0, 1.9 * len(models) + 0.9)
    axes = fig.subplots(len(models), 1, squeeze=False, sharex=True, sharey=True)[:, 0]
    for ax, m in zip(axes, models):
        for k in offsets:
            curve = [_num(c) for c in ((m.get("offsets") or {}).get(k) or {}).get("curve", [])]
            if curve:
                ax.plot(range(len(curve)), curve, marker=".", ms=4, lw=1.2, label=f"k = {k}")
        ax.set_title(_model_label(m.get("model", "?")), fontsize="medium", loc="left")
        ax.set_ylabel("FLIP")
        ax.grid(alpha=0.3)
        if ax.get_lines():
            ax.legend(fontsize="small", loc="upper right")
    axes[-1].set_xlabel("frame t (pair t → t + k); gaps: skipped pairs (too few pixels seen in both)")
    png = _png(fig)
    head = "<tr><th class=name>model</th>" + "".join(f"<th>FLIP@{_e(k)} mean</th><th>pairs / skipped</th>"
                                                      for k in offsets) + "<th>surfels</th><th>Gaussians</th></tr>"
    rows = []
    for m in models:
        cells = [f'<td class=name title="{_e(m.get("model", ""))}">{_e(_model_label(m.get("model", "?")))}</td>']
        for k in offsets:
            o = (m.get("offsets") or {}).get(k) or {}
            mean = o.get("mean")
            text = f"{mean:.4f}" if isinstance(mean, (int, float)) else "n/a (all pairs skipped)"
            cells.append(f"<td>{_e(text)}</td>")
            cells.append(f"<td>{_e(o.get('pairs', '?'))} / {_e(o.get('skipped', '?'))}</td>")
        cells += [f"<td>{_e(m.get('surfels', '?'))}</td>", f"<td>{_e(m.get('gaussians', '?'))}</td>"]
        rows.append("<tr>" + "".join(cells) + "</tr>")
    proto = doc.get("protocol") or {}
    p = doc.get("path") or {}
    path_text = (f"{p.get('frames', '?')} frames through {len(p.get('poses') or [])} test poses of "
                 f"{p.get('data', '?')} ({p.get('width', '?')}x{p.get('height', '?')}, --between "
                 f"{p.get('between', '?')})")
    proto_text = "".join(f"<li><b>{_e(k)}</b>: {_e(proto[k])}</li>"
                         for k in ("description", "departure", "flip", "depth") if k in proto)
    return (f'<p class="small">From {_e(path)}: {_e(path_text)}. Lower is better. The numbers are comparable '
            f"only within dpges bench popping (exact-flow warp, not StopThePop's optical-flow protocol).</p>"
            + _img(png, "popping: per-frame FLIP", "plot")
            + f'<table class="popping">{head}{"".join(rows)}</table>'
            + (f'<p class="small">Protocol:</p><ul class="small">{proto_text}</ul>' if proto_text else ""))


# --------------------------------------------------------------------------------------------- page

def _section(title: str, body: str, notes: _Notes, level: int = 3) -> str:
    return f"<h{level}>{_e(title)}</h{level}>{body}{notes.html()}"


def _guard(build, notes: _Notes, what: str) -> str:
    """Run one section builder; an unexpected failure on odd input becomes a note, not a crash."""
    import traceback

    try:
        return build()
    except Exception as exc:  # a damaged or older input file must not lose the rest of the page
        notes.add(f"{what} could not be built: {type(exc).__name__}: {exc}", traceback.format_exc(limit=4))
        return ""


def _ordered(table: dict) -> dict:
    """The table with its variants in display order: the reference first, then the order of
    the command line's (table.json's ``order``; older files: quality.VARIANTS), unknown names last, sorted."""
    from dpges.bench.quality import VARIANTS

    known = [v for v in table.get("order", []) if v in table["variants"]] + list(VARIANTS)  # the command line's
    ref = table.get("reference")
    if ref not in table["variants"]:
        ref = next(iter(table["variants"]))
    rank = {v: (v != ref, known.index(v) if v in known else len(known), v) for v in table["variants"]}
    return {**table, "reference": ref, "variants": {v: table["variants"][v] for v in sorted(rank, key=rank.get)}}


def _dataset_html(table_path: Path, cfg: ReportConfig, page_notes: list[str]) -> tuple[str, str]:
    """(section id, section HTML) of one table.json."""
    table_dir = table_path.parent
    head_notes = _Notes(page_notes)
    try:
        table = json.loads(table_path.read_text())
        if not isinstance(table, dict) or not isinstance(table.get("variants"), dict) or not table["variants"]:
            raise ValueError("no variants (not a table.json of dpges bench quality)")
    except (OSError, ValueError) as exc:
        name = table_dir.name
        head_notes.add(f"{table_path}: unreadable: {exc}")
        return f"ds-{_slug(name)}", f"<h2>{_e(name)}</h2>{head_notes.html()}"
    table = _ordered(table)
    name = str(table.get("dataset") or table_dir.name)
    parts = [f"<h2>{_e(name)}</h2>", _facts_html(table, table_path)]
    n1 = _Notes(page_notes)
    parts.append(_section("Quality", _guard(lambda: _quality_table_html(table, n1), n1, "the quality table"), n1))
    n2 = _Notes(page_notes)
    parts.append(_section("Training curves", _guard(lambda: _curves_html(table, table_dir, n2), n2,
                                                    "the training curves"), n2))
    n3 = _Notes(page_notes)
    parts.append(_section("Training time, storage, speed", _guard(lambda: _bars_html(table, n3), n3, "the bars"), n3))
    n4 = _Notes(page_notes)
    parts.append(_section("Per-view differences by camera elevation",
                          _guard(lambda: _elevation_html(table, table_dir, n4), n4, "the per-view comparison"), n4))
    n5 = _Notes(page_notes)
    parts.append(_section("Test views", _guard(lambda: _images_html(table, table_dir, cfg, n5), n5,
                                               "the image comparison"), n5))
    return f"ds-{_slug(name)}", "".join(parts)


def build_html(cfg: ReportConfig) -> tuple[str, list[str]]:
    """(the page, the notes it holds)."""
    page_notes: list[str] = []
    tables = find_tables(Path(cfg.quality))
    sections, ids = [], []
    for t in tables:
        sid, body = _dataset_html(t, cfg, page_notes)
        while sid in ids:
            sid += "-2"
        ids.append(sid)
        sections.append((sid, body))
    popping = cfg.popping if cfg.popping is not None else (DEFAULT_POPPING if DEFAULT_POPPING.is_file() else None)
    pn = _Notes(page_notes)
    pop_body = _guard(lambda: _popping_html(popping, pn), pn, "the popping section")
    nav = "".join(f'<a href="#{sid}">{_e(re.sub("<[^>]+>", "", body.split("</h2>")[0]))}</a>'
                  for sid, body in sections) + '<a href="#popping">popping</a>'
    stamp = time.strftime("%Y-%m-%d %H:%M:%S %z")
    body = "".join(f'<section id="{sid}">{b}</section>' for sid, b in sections)
    page = (f'<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">'
            f'<meta name="viewport" content="width=device-width, initial-scale=1">'
            f"<title>dpges bench report</title><style>{CSS}</style></head><body>"
            f"<h1>dpges bench report</h1><p class=\"small\">Generated {_e(stamp)} by dpges bench report from "
            f"{_e(cfg.quality)}{' and ' + _e(popping) if popping else ''}.</p><nav>{nav}</nav>{body}"
            f'<section id="popping"><h2>Popping (temporal consistency)</h2>{pop_body}{pn.html()}</section>'
            f"</body></html>\n")
    return page, page_notes


def run_report(cfg: ReportConfig) -> int:
    """Write the page (see the module docstring) atomically; returns 0.  Raises OptionError for bad
    options, OSError (with the file name) when OUT cannot be written."""
    from dpges.atomic import atomic_write_bytes, check_writable
    from dpges.configs import validate_config

    validate_config(cfg)
    out = Path(cfg.out).expanduser()
    check_writable(out.parent)
    page, notes = build_html(cfg)
    data = page.encode("utf-8")
    atomic_write_bytes(out, data)
    print(f"dpges bench report: wrote {out} ({len(data) / 1e6:.2f} MB, {len(find_tables(Path(cfg.quality)))} "
          f"dataset(s), {len(notes)} note(s))")
    for n in notes:
        print(f"  note: {n}", file=sys.stderr)
    return 0
