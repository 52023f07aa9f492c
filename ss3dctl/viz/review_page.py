"""The review page: ``index.html`` (a table sortable by any column, a few lines of inline JS) and
one BEV crop PNG per item, ``items/<item_id>.png``, the label drawn solid orange and the detection
dashed magenta over the scene's points. No external resource: the page opens from disk, offline."""

from __future__ import annotations

import html
from pathlib import Path
from typing import Sequence

import numpy as np
import pyarrow as pa

from ss3dctl.tables.common import BOX_COLUMNS

LABEL_COLOUR = "#ff7f0e"
DETECTION_COLOUR = "#e377c2"
CROP_MARGIN_M = 6.0  # metres shown around the item's boxes

_SORT_JS = """
document.querySelectorAll('th').forEach(function (th, col) {
  th.addEventListener('click', function () {
    var body = th.closest('table').tBodies[0], rows = Array.from(body.rows);
    var dir = th.dataset.dir === 'asc' ? -1 : 1; th.dataset.dir = dir === 1 ? 'asc' : 'desc';
    var key = function (r) { return r.cells[col].dataset.v; };
    var numeric = rows.every(function (r) { return key(r) === '' || !isNaN(Number(key(r))); });
    rows.sort(function (a, b) {
      var x = key(a), y = key(b);
      if (x === '' || y === '') return (x === '') - (y === '');  // empty cells last, either direction
      return dir * (numeric ? Number(x) - Number(y) : x.localeCompare(y));
    });
    rows.forEach(function (r) { body.appendChild(r); });
  });
});
"""

_STYLE = "body{font-family:sans-serif;margin:1em}table{border-collapse:collapse}td,th{border:1px solid #ccc;padding:3px 6px}" \
         "th{cursor:pointer;background:#eee}img{width:160px;height:160px}"


def _box(row: dict, prefix: str) -> np.ndarray | None:
    values = [row[f"{prefix}_{c}"] for c in BOX_COLUMNS]
    return None if any(v is None for v in values) else np.asarray(values, np.float64)


def crop_png(path: Path, points: np.ndarray, row: dict) -> Path:
    """A BEV crop around the item's label and detection (x forward = up, as in ss3dctl.viz.bev)."""
    from ss3dctl.viz.bev import BoxLayer, _pyplot, draw_bev, save_png

    label, det = _box(row, "label"), _box(row, "det")
    boxes = [b for b in (label, det) if b is not None]
    centre = np.mean([b[:2] for b in boxes], axis=0)
    half = CROP_MARGIN_M + max(max(b[3], b[4]) for b in boxes) / 2 + float(np.ptp([b[:2] for b in boxes], axis=0).max()) / 2
    layers = [BoxLayer("label", label.reshape(1, 7), [row["label"]], "-", 1.8, LABEL_COLOUR)] if label is not None else []
    if det is not None:
        layers.append(BoxLayer("detection", det.reshape(1, 7), [row["det_label"]], "--", 1.8, DETECTION_COLOUR))
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(3.2, 3.2), dpi=80)
    draw_bev(ax, points, layers, x_range=(centre[0] - half, centre[0] + half), y_range=(centre[1] - half, centre[1] + half))
    ax.set_title(f"#{row['rank']} {row['reason']} {row['score']:.2f}, {row['points']} points", fontsize=8)
    ax.tick_params(labelsize=6)
    ax.set_xlabel("")
    ax.set_ylabel("")
    return save_png(fig, path)


def _cell(value, text: str | None = None) -> str:
    shown = "" if value is None else (f"{value:.3f}" if isinstance(value, float) else str(value))
    return f'<td data-v="{html.escape(shown)}">{text if text is not None else html.escape(shown)}</td>'


def page_html(rows: Sequence[dict], total: int) -> str:
    head = ["rank", "image", "reason", "score", "points", "det. points", "shared", "twin IoU", "rule score", "class", "scene", "label",
            "detection", "det. score", "IoU 3D", "shift (m)"]
    lines = ["<!DOCTYPE html>", '<html lang="en"><head><meta charset="utf-8"><title>ss3dctl review</title>',
             f"<style>{_STYLE}</style></head><body>",
             f"<h1>Suspected label errors</h1><p>Top {len(rows)} of {total} items (all in review/part-00000.parquet). "
             f'Label <b style="color:{LABEL_COLOUR}">solid orange</b>, detection <b style="color:{DETECTION_COLOUR}">dashed magenta</b>. '
             "Click a column to sort.</p><p><i>points</i>: inside the item's box (the detection's for a missing label); "
             "<i>det. points</i>: inside the detection's box; <i>shared</i>: inside both; <i>twin IoU</i>: how well the detector's "
             "second look, at the scene flipped, scaled and rotated, finds the same box again (for an unsupported label: finds the "
             "label); <i>score</i> ranks: the <i>rule score</i> (how strongly the detector disagrees) weighed by those points and "
             "that agreement.</p>",
             "<table><thead><tr>" + "".join(f"<th>{h}</th>" for h in head) + "</tr></thead><tbody>"]
    for r in rows:
        src = f"items/{html.escape(r['item_id'])}.png"
        image = f'<a href="{src}"><img src="{src}" alt="{html.escape(r["item_id"])}"></a>'
        label = None if r["label_ref"] is None else f"{r['label_ref']} ({r['source']})"
        cells = [_cell(r["rank"]), _cell(r["item_id"], image), _cell(r["reason"])]
        cells += [_cell(r[k]) for k in ("score", "points", "det_points", "shared_points", "twin_iou", "rule_score", "label", "scene_id")]
        cells += [_cell(label)] + [_cell(r[k]) for k in ("det_label", "det_score", "iou_3d", "shift_m")]
        lines.append(f'<tr id="{html.escape(r["item_id"])}">' + "".join(cells) + "</tr>")
    lines += ["</tbody></table>", f"<script>{_SORT_JS}</script>", "</body></html>"]
    return "\n".join(lines) + "\n"


def write_page(out: Path, top: pa.Table, scene_files: Sequence[Path], total: int) -> None:
    """``OUT/items/<item_id>.png`` for every row of ``top`` (its scenes read from ``scene_files``), then ``OUT/index.html``."""
    from ss3dctl.tables.dataset import read_scenes
    from ss3dctl.engine.progress import progress
    from ss3dctl.engine.shards import atomic_write_bytes

    rows = top.to_pylist()
    wanted: dict[str, list[dict]] = {}
    for r in rows:
        wanted.setdefault(r["scene_id"], []).append(r)
    bar = iter(progress(range(len(rows)), desc="review: pictures", unit="item"))
    for shard in scene_files:
        for scene in read_scenes(Path(shard)):
            for r in wanted.get(scene.scene_id, []):
                crop_png(Path(out) / "items" / f"{r['item_id']}.png", scene.points, r)
                next(bar, None)
    atomic_write_bytes(Path(out) / "index.html", page_html(rows, total).encode())
