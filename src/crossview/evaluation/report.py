"""`WS/evaluation/report.html`: one self-contained page (figures embedded as PNG data
URIs, also saved under figures/): the metrics table, DSM error maps (satellite-only
vs combined, seed Figures 16-17), error histograms and the trajectory against truth."""
from __future__ import annotations

import base64
import html
import io
import json

import numpy as np

from crossview.io.atomic import write_bytes, write_text
from crossview.workspace import Workspace


def _fig_png(fig) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    import matplotlib.pyplot as plt

    plt.close(fig)
    return buf.getvalue()


def dsm_layers(ws: Workspace, truth) -> dict[str, np.ndarray]:
    """The DSMs the error maps show, on the truth grid. The satellite DSM by its measured
    cells, as in the metrics' satellite-only vs combined table: the combined DSM is built
    on them, and the filled cells are the satellite stage's guess."""
    from crossview.evaluation.stage import _dsm_on_truth_grid, combined_dsm_on_truth_grid

    layers = {}
    if ws.satellite("dsm.tif").exists():
        layers["satellite-only"] = _dsm_on_truth_grid(ws.satellite("dsm.tif"), truth,
                                                      ws.satellite("dsm_fill_mask.tif"))
    if ws.registration("fused.las").exists():
        layers["combined"] = combined_dsm_on_truth_grid(ws, truth)
    return layers


def _dsm_figures(ws: Workspace, metrics: dict) -> list[tuple[str, bytes]]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from crossview.evaluation.stage import _truth_dsm

    truth = _truth_dsm(ws)
    if truth is None:
        return []
    ref = truth.data.astype(np.float64)
    layers = dsm_layers(ws, truth)
    offset = metrics.get("satellite", {}).get("dsm_offset_m")
    if offset is not None:                  # error maps after the metrics' translation alignment
        from crossview.evaluation.stage import shift_reference
        ref = shift_reference(ref, offset, abs(truth.transform.a))
    figs = []
    cols = len(layers) + 1
    fig, axes = plt.subplots(1, cols, figsize=(4.2 * cols, 4))
    axes = np.atleast_1d(axes)
    lo, hi = np.nanpercentile(ref, [1, 99])
    axes[0].imshow(ref, cmap="terrain", vmin=lo, vmax=hi)
    axes[0].set_title("truth DSM")
    for ax, (name, d) in zip(axes[1:], layers.items()):
        im = ax.imshow(np.abs(d - ref), cmap="inferno", vmin=0, vmax=5)
        ax.set_title(f"|error| {name} (m)")
        fig.colorbar(im, ax=ax, fraction=0.046)
    for ax in axes:
        ax.set_axis_off()
    figs.append(("dsm_errors.png", _fig_png(fig)))
    if layers:
        fig, ax = plt.subplots(figsize=(6, 3.5))
        for name, d in layers.items():
            e = (d - ref)[np.isfinite(d - ref)]
            ax.hist(np.clip(e, -10, 10), bins=100, histtype="step", label=name, density=True)
        ax.set_xlabel("height error (m)")
        ax.legend()
        figs.append(("dsm_error_hist.png", _fig_png(fig)))
    return figs


def _trajectory_figure(ws: Workspace) -> list[tuple[str, bytes]]:
    if not ws.truth("trajectory.tum").exists():
        return []
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from crossview.geometry.geodesy import LocalFrame
    from crossview.io.trajectory import read_tum

    _, P = read_tum(ws.truth("trajectory.tum"))
    ref = np.array([p.t for p in P])
    fig, ax = plt.subplots(figsize=(5, 5))
    ax.plot(ref[:, 0], ref[:, 1], "k-", lw=2, label="truth")
    if ws.registration("trajectory_utm.tum").exists() and ws.truth("frame.json").exists():
        frame = LocalFrame.load(ws.truth("frame.json"))
        _, Q = read_tum(ws.registration("trajectory_utm.tum"))
        est = frame.utm_to_local(np.array([q.t for q in Q]))
        ax.plot(est[:, 0], est[:, 1], "r-", lw=1, label="registered")
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.legend()
    return [("trajectory.png", _fig_png(fig))]


def _metrics_table(metrics: dict) -> str:
    rows = []
    for group, vals in metrics.items():
        if not isinstance(vals, dict):
            continue
        for k, v in vals.items():
            shown = f"{v:.4g}" if isinstance(v, float) else html.escape(str(v))
            rows.append(f"<tr><td>{html.escape(group)}.{html.escape(k)}</td><td>{shown}</td></tr>")
    return "<table><tr><th>metric</th><th>value</th></tr>" + "".join(rows) + "</table>" if rows else \
        "<p>No stage output with truth to compare yet.</p>"


def write_report(ws: Workspace, metrics: dict) -> None:
    figs = _dsm_figures(ws, metrics) + _trajectory_figure(ws)
    parts = []
    for name, png in figs:
        write_bytes(ws.evaluation("figures") / name, png)
        parts.append(f'<figure><img alt="{name}" src="data:image/png;base64,{base64.b64encode(png).decode()}">'
                     f"<figcaption>{name}</figcaption></figure>")
    table3 = ""
    comb = metrics.get("combined")
    if comb:
        table3 = ("<h2>Seed Table 3, measured</h2><table><tr><th></th><th>RMSE (m)</th></tr>"
                  f"<tr><td>Satellite model</td><td>{comb['satellite_dsm_rmse_m']:.3f}</td></tr>"
                  f"<tr><td>Combined model</td><td>{comb['dsm_rmse_m']:.3f}</td></tr>")
        if "band_dsm_rmse_m" in comb:
            table3 += (f"<tr><td>Satellite model, cells the ground cameras saw ({comb['band_cells']})</td>"
                       f"<td>{comb['band_satellite_dsm_rmse_m']:.3f}</td></tr>"
                       f"<tr><td>Combined model, the same cells</td><td>{comb['band_dsm_rmse_m']:.3f}</td></tr>")
        if "model_dsm_rmse_m" in comb:
            table3 += (f"<tr><td>Combined model (mesh resampled to the grid; satellite over the same cells: "
                       f"{comb['model_satellite_dsm_rmse_m']:.3f})</td><td>{comb['model_dsm_rmse_m']:.3f}</td></tr>")
        if "band_model_dsm_rmse_m" in comb:
            table3 += (f"<tr><td>Combined model, cells the ground saw (satellite: "
                       f"{comb['band_model_satellite_dsm_rmse_m']:.3f})</td>"
                       f"<td>{comb['band_model_dsm_rmse_m']:.3f}</td></tr>")
        table3 += "</table>"
    page = f"""<!doctype html><html><head><meta charset="utf-8"><title>crossview report</title>
<style>body{{font-family:sans-serif;max-width:1100px;margin:2em auto}}td,th{{padding:2px 10px;border-bottom:1px solid #ddd}}
figure{{display:inline-block;margin:1em}} img{{max-width:100%}}</style></head><body>
<h1>crossview evaluation</h1><p>Workspace: {html.escape(str(ws.root))}</p>
{table3}<h2>Metrics</h2>{_metrics_table(metrics)}<h2>Figures</h2>{''.join(parts) or '<p>none</p>'}
<script type="application/json" id="metrics">{html.escape(json.dumps(metrics))}</script></body></html>"""
    write_text(ws.evaluation("report.html"), page)
