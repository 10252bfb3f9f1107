"""The review pages as HTML text: queue, object, summary.

The server and the static export serve the same files under the same relative names
(index.html, summary.html, objects/<id>.html, media/<id>/...), so every link is relative
and an exported folder opens from disk. Plots are inline SVG drawn here: no plotting
dependency, nothing to load, and they export as they are.
"""
from __future__ import annotations

import html
import json
from typing import Any

from physlabel.review import assets, data, media
from physlabel.workspace import Workspace

QUEUE_ROWS = 500  # rows on the queue page; the rest are counted
KEYS = "1234567890-="  # keyboard keys for the first twelve materials, in table order


def _e(value: Any) -> str:
    return html.escape("" if value is None else str(value), quote=True)


def _page(title: str, body: str, *, depth: int, live: bool, script: str = "") -> str:
    up = "../" * depth
    mode = "live: corrections are written to the workspace" if live else "static export: read-only"
    return (f"<!doctype html><html lang=en><head><meta charset=utf-8><title>{_e(title)} · physlabel review</title>"
            f"<meta name=viewport content='width=device-width,initial-scale=1'><style>{assets.CSS}</style></head><body>"
            f"<header><a href='{up}index.html'>Queue</a><a href='{up}summary.html'>Summary</a>"
            f"<span class=mode id=mode>{_e(mode)}</span></header><main><div id=banner></div>{body}</main>"
            f"<script>{assets.COMMON_JS}{script}</script></body></html>")


def _script_json(value: Any) -> str:
    """JSON safe inside <script>: no '</' can close the element early."""
    return json.dumps(value).replace("</", "<\\/")


def _swatch(colour: str) -> str:
    return f"<span class=sw style='background:{colour}'></span>"


def _colours(ws: Workspace) -> dict[str, str]:
    return {m["name"]: m["colour"] for m in data.materials_info(ws)}


def queue_page(ws: Workspace, *, live: bool) -> str:
    rows = data.queue(ws)
    colours = _colours(ws)
    no_label = sum("no label" in " ".join(r["reasons"]) for r in rows)
    corrected = sum("corrected" in r["reasons"] for r in rows)
    stale = sum("human label stale" in r["reasons"] for r in rows)
    body = [f"<h1>Review queue: {len(rows)} parts in {len(ws.object_ids())} objects, most doubtful first</h1>",
            f"<p>{no_label} without a label · {corrected} corrected · {stale} corrections stale. "
            "<span class=keys><kbd>j</kbd>/<kbd>k</kbd> move, <kbd>Enter</kbd> opens the part.</span></p>",
            "<table id=queue><tr><th>#</th><th>object</th><th>view</th><th>part</th><th>label</th><th>source</th>"
            "<th>confidence</th><th>why</th></tr>"]
    for i, r in enumerate(rows[:QUEUE_ROWS]):
        href = f"objects/{r['object_id']}.html#{r['key']}"
        label = (_swatch(colours.get(r["material"], "#999")) + _e(r["material"])) if r["material"] else "<i>none</i>"
        conf = "-" if r["confidence"] is None else f"{float(r['confidence']):.2f}"
        chips = "".join(f"<span class='chip {'ok' if why == 'corrected' else 'bad'}'>{_e(why)}</span>" for why in r["reasons"])
        body.append(f"<tr class=qrow data-href='{_e(href)}' data-key='{_e(r['object_id'])}/{_e(r['key'])}'><td>{i + 1}</td>"
                    f"<td><a href='{_e(href)}'>{_e(r['object_id'])}</a></td><td>{_e(r['view'])}</td><td>{r['part']}</td>"
                    f"<td>{label}</td><td>{_e(r['source'] or '')}</td><td>{conf}</td><td>{chips}</td></tr>")
    body.append("</table>")
    if len(rows) > QUEUE_ROWS:
        body.append(f"<p class=muted>… {len(rows) - QUEUE_ROWS} more parts, less doubtful (open an object to see all of its parts).</p>")
    return _page("queue", "".join(body), depth=0, live=live, script=assets.QUEUE_JS)


def object_page(ws: Workspace, object_id: str, *, live: bool, reviewer: str | None = None) -> str:
    record = ws.object_record(object_id)
    infos, note = data.object_parts(ws, object_id)
    infos.sort(key=lambda p: (-p.model_doubt, p.view, p.part))  # not moved by a correction: n/p stay put
    materials = data.materials_info(ws)
    colours = {m["name"]: m["colour"] for m in materials}
    order = ws.object_ids()  # previous/next object in id order: cheap on any workspace (the queue orders by doubt)
    at = order.index(object_id) if object_id in order else -1
    prev_id = order[at - 1] if at > 0 else None
    next_id = order[at + 1] if 0 <= at < len(order) - 1 else None
    tracks: dict[str, list[str]] = {}
    for p in infos:
        if p.track:
            tracks.setdefault(p.track, []).append(p.key)
    payload = {
        "object_id": object_id, "live": live, "api": "../api/", "reviewer": reviewer,
        "materials": materials, "tracks": tracks,
        "prev": f"{prev_id}.html" if prev_id else None, "next": f"{next_id}.html" if next_id else None,
        "parts": [{"key": p.key, "view": p.view, "part": p.part, "track": p.track, "answer": p.answer,
                   "composite": p.composite, "vote": p.vote, "human": p.human, "final": p.final,
                   "doubt": p.doubt, "reasons": p.reasons,
                   "panel": f"../media/{object_id}/panels/{p.view}_p{p.part}"
                            f"{media.panel_suffix(ws, object_id, p.view, p.part)}"} for p in infos]}
    views_html = []
    for view in record["views"]:
        parts = media.part_map(ws, object_id, view["name"])
        paths = media.outlines(parts) if parts is not None else {}
        img = f"../media/{object_id}/views/{view['name']}{media.image_suffix(view)}"
        svg = "".join(f"<path class=outline data-key='{_e(view['name'])}:{pid}' d='{d}'><title>view {_e(view['name'])} part {pid}</title></path>"
                      for pid, d in paths.items())
        caption = _e(view["name"]) + ("" if parts is not None else " (not segmented)")
        views_html.append(f"<figure data-view='{_e(view['name'])}'><div class=stage><img alt='view {_e(view['name'])}' src='{_e(img)}'>"
                          f"<svg viewBox='0 0 {view['width']} {view['height']}' preserveAspectRatio='none'>{svg}</svg></div>"
                          f"<figcaption>{caption}</figcaption></figure>")
    legend = "".join(f"<button type=button data-material='{_e(m['name'])}' title='set this material'>"
                     f"{f'<kbd>{KEYS[i]}</kbd> ' if i < len(KEYS) else ''}{_swatch(m['colour'])}{_e(m['name'])}</button>"
                     for i, m in enumerate(materials))
    options = "".join(f"<option value='{_e(m['name'])}'>{_e(m['name'])}</option>" for m in materials)
    rows = []
    for p in infos:
        f = p.final or {}
        label = (_swatch(colours.get(f.get("material"), "#999")) + _e(f.get("material"))) if f else "<i>none</i>"
        conf = (p.answer or {}).get("confidence")
        rows.append(f"<tr class=prow data-key='{_e(p.key)}'><td>{_e(p.view)}</td><td>{p.part}</td><td>{_e(p.track or '')}</td>"
                    f"<td>{label}</td><td>{_e(f.get('source') or '')}</td><td>{'-' if conf is None else f'{float(conf):.2f}'}</td>"
                    f"<td>{''.join(f'<span class=chip>{_e(r)}</span>' for r in p.reasons)}</td></tr>")
    nav = (f"<p>{'<a id=prev href=' + _e(prev_id) + '.html>← previous object</a>' if prev_id else ''} "
           f"{'<a id=next href=' + _e(next_id) + '.html>next object →</a>' if next_id else ''}</p>")
    form = ("<form id=correct class=correct autocomplete=off>"
            f"<label for=material>material</label><select id=material name=material>{options}</select>"
            "<label for=scale>Shore</label><span><select id=scale name=scale><option>A</option><option>D</option></select> "
            "<input id=lo name=lo type=number min=0 max=100 step=1> – <input id=hi name=hi type=number min=0 max=100 step=1></span>"
            "<span class=row><label><input id=track name=track type=checkbox> whole track</label> <span id=trackinfo class=muted></span></span>"
            "<label for=reviewer>reviewer</label><input id=reviewer name=reviewer placeholder='your name (optional)' maxlength=80>"
            "<span class=row><button id=save type=submit>Save <kbd>Enter</kbd></button>"
            "<button id=remove type=button>Back to model label <kbd>x</kbd></button></span></form>"
            "<p class='muted keys'><kbd>1</kbd>…<kbd>=</kbd> set a material and save · <kbd>n</kbd>/<kbd>p</kbd> "
            "next/previous part · <kbd>t</kbd> whole track · <kbd>[</kbd>/<kbd>]</kbd> previous/next object</p>")
    body = (f"<h1>Object {_e(object_id)} <span class=muted>split {_e(record.get('split'))} · {len(record['views'])} views · "
            f"{len(infos)} parts</span></h1>{nav}"
            + (f"<p class=chip>{_e(note)}</p>" if note else "")
            + f"<div class=legend id=legend>{legend}</div>"
            f"<div class=layout><div><div class=views>{''.join(views_html)}</div>"
            "<h2>Parts (most doubtful first)</h2><table id=parts><tr><th>view</th><th>part</th><th>track</th><th>label</th>"
            f"<th>source</th><th>confidence</th><th>why</th></tr>{''.join(rows)}</table></div>"
            f"<div class=side><div id=detail></div>{form}</div></div>"
            f"<script id=data type=application/json>{_script_json(payload)}</script>")
    return _page(f"object {object_id}", body, depth=1, live=live, script=assets.OBJECT_JS)


# --- summary -------------------------------------------------------------------------------

def bar_chart(items: list[tuple[str, float, str]], *, title: str, fmt: str = "{:g}", width: int = 460) -> str:
    """Horizontal bars, one per (label, value, colour), as inline SVG."""
    if not items:
        return f"<div class=plot><b>{_e(title)}</b><p class=muted>nothing yet</p></div>"
    top = max(v for _, v, _ in items) or 1
    row, left, right = 20, 120, 60
    bars = []
    for i, (label, value, colour) in enumerate(items):
        w = (width - left - right) * value / top
        y = 24 + i * row
        bars.append(f"<text x={left - 6} y={y + 13} text-anchor=end font-size=12>{_e(label)}</text>"
                    f"<rect x={left} y={y + 2} width={w:.1f} height={row - 6} fill='{colour}'><title>{_e(label)}: {fmt.format(value)}</title></rect>"
                    f"<text x={left + w + 4:.1f} y={y + 13} font-size=12>{fmt.format(value)}</text>")
    height = 30 + len(items) * row
    return (f"<div class=plot><svg width={width} height={height} role=img aria-label='{_e(title)}'>"
            f"<text x=0 y=14 font-weight=bold font-size=13>{_e(title)}</text>{''.join(bars)}</svg></div>")


def histogram(bins: list[int], *, title: str, width: int = 460, height: int = 200) -> str:
    """Vertical bars over [0, 1] in len(bins) equal bins, as inline SVG."""
    top = max(bins) or 1
    left, bottom, n = 36, 28, len(bins)
    bw = (width - left - 10) / n
    bars, ticks = [], []
    for i, count in enumerate(bins):
        h = (height - bottom - 28) * count / top
        x = left + i * bw
        bars.append(f"<rect x={x + 1:.1f} y={height - bottom - h:.1f} width={bw - 2:.1f} height={h:.1f} fill='#4a78c2'>"
                    f"<title>{i / n:.1f}–{(i + 1) / n:.1f}: {count}</title></rect>"
                    + (f"<text x={x + bw / 2:.1f} y={height - bottom - h - 3:.1f} text-anchor=middle font-size=11>{count}</text>" if count else ""))
    for i in range(0, n + 1, 2):
        ticks.append(f"<text x={left + i * bw:.1f} y={height - bottom + 14} text-anchor=middle font-size=11>{i / n:.1f}</text>")
    return (f"<div class=plot><svg width={width} height={height} role=img aria-label='{_e(title)}'>"
            f"<text x=0 y=14 font-weight=bold font-size=13>{_e(title)}</text>"
            f"<line x1={left} x2={width - 8} y1={height - bottom} y2={height - bottom} stroke='#888'/>{''.join(bars)}{''.join(ticks)}"
            f"<text x={width / 2:.0f} y={height - 2} text-anchor=middle font-size=11>confidence</text></svg></div>")


def summary_page(ws: Workspace, *, live: bool) -> str:
    s = data.summary(ws)
    colours = _colours(ws)
    dist = [(m, n, colours.get(m, "#999")) for m, n in s["distribution"].items()]
    agree = [(m, a["share"], colours.get(m, "#999")) for m, a in s["agreement"].items() if a["share"] is not None]
    c = s["corrections"]
    fixed = [(m, n, colours.get(m, "#999")) for m, n in c["by_material"].items()]
    changes = "".join(f"<tr><td>{_e(x['from'])}</td><td>{_e(x['to'])}</td><td>{x['count']}</td></tr>" for x in c["changes"])
    recent = "".join(f"<tr><td><a href='objects/{_e(r['object_id'])}.html#{_e(r['key'])}'>{_e(r['object_id'])} {_e(r['key'])}</a></td>"
                     f"<td>{_e(r['material'])}</td><td>{_e(r.get('reviewer') or '')}</td><td>{_e(r.get('time'))}</td></tr>"
                     for r in c["recent"])
    body = (f"<h1>Summary: {s['parts']} parts in {len(ws.object_ids())} objects</h1><div class=plots>"
            + bar_chart(dist, title="Material distribution (parts, labels the shards get)", fmt="{:.0f}")
            + histogram(s["confidence_bins"], title="Model confidence (accepted and low-confidence answers)")
            + bar_chart(agree, title="Agreement per material (answers that match the vote)",
                        fmt="{:.0%}")
            + bar_chart(fixed, title=f"Corrections so far: {c['total']} in force, {c['stale']} stale",
                        fmt="{:.0f}")
            + "</div>"
            + (f"<h2>Corrections, from → to</h2><table id=changes><tr><th>model label</th><th>corrected to</th><th>parts</th></tr>{changes}</table>"
               f"<h2>Latest corrections</h2><table id=recent><tr><th>part</th><th>material</th><th>reviewer</th><th>time</th></tr>{recent}</table>"
               if c["total"] else "<p class=muted>No corrections yet.</p>"))
    return _page("summary", body, depth=0, live=live)
