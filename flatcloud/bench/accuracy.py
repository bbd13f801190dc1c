"""``flatcloud bench accuracy [--quick] --out DIR``: what accuracy costs in time, measured.

One volume (the default scene scaled down, simulated until it has clouds), one
camera, one light.  Each setting changes one knob from the defaults and is
timed on the GL device (median of ``--repeats`` runs, ``ctx.finish`` around
each) and compared with the float64 ground truth (client/reference/truth.py: a fine
Beer–Lambert march, T on a grid ``--supersample`` times finer than the
voxels): RMSE and PSNR of the linear image, and for slicing the per-voxel RMSE
of the lit volume against c·a·T at the voxel centres.  The ray-marched
baseline runs on the same device in the same run.  On the server side the
zstd level trades delta bytes against encode time.

The ``ms`` light model (multiple-scattering octaves, sky light, HG phase:
client/lighting.py) has no Beer–Lambert reference (its GL passes are held to
their float64 twin by the tests); its rows are measured against the path
tracer (Mitsuba 3, when installed), as is every other row.

Writes results.csv (one row per setting), pareto.png (error against time,
slicing and ray marching, Pareto fronts highlighted; a second panel against
the path tracer with the ms frontier) and REPORT.md (with the best setting at
each time budget).
"""

from __future__ import annotations

import csv
import json
import math
import statistics
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from flatcloud.bench.frame_time import timed_gl
from flatcloud.bench.sim import scaled
from flatcloud.core.errors import require_extra
from flatcloud.core.files import atomic_write

BACKGROUND = (0.35, 0.55, 0.85)


def add_arguments(p) -> None:
    from flatcloud.commands import args as a

    p.add_argument("--quick", action="store_true", help="small volume and image, fewer repeats (under 2 minutes here)")
    p.add_argument("--out", default="out/bench/accuracy", help="folder for results.csv, pareto.png, REPORT.md")
    p.add_argument("--repeats", type=a.integer(1, 1000), help="timed runs per setting (default 5, --quick 3)")
    p.set_defaults(run=run)


def settings_grid(n_slices: int, resolution: int):
    """Viewer-side knobs; the smoothing window (a server knob that changes the field) is measured separately."""
    # (knob, value, overrides) rows; overrides apply to the default slicing or ray-march setting
    rows: list[tuple[str, str | int | float, dict[str, object]]] = [("default", "default", {})]
    rows += [("slices", s, {"slices": s}) for s in (8, 16, 32, 64, 128) if s != n_slices]
    rows += [("light_scale", s, {"light_scale": s}) for s in (0.5, 2.0, 4.0)]
    rows += [("radius", r, {"radius": r}) for r in (0, 2, 4)]
    rows += [("normalisation", "paper", {"normalisation": "paper"})]
    rows += [("atlas_bits", 16, {"bits": 16})]
    rows += [("resolution", resolution // 2, {"resolution": resolution // 2})]
    rows += [("raymarch_steps", s, {"method": "raymarch", "steps": s, "shadow_steps": max(4, s // 4)}) for s in (8, 16, 32, 64, 128, 256)]
    # the ms model: its defaults, then one knob at a time from them
    ms: dict[str, object] = {"mode": "ms"}
    rows += [("ms", "default", ms)]
    rows += [("ms_octaves", n, {**ms, "octaves": n}) for n in (1, 2, 4)]
    rows += [("ms_a", v, {**ms, "ms_a": v}) for v in (0.5, 0.6, 1.0)]
    rows += [("ms_b", v, {**ms, "ms_b": v}) for v in (0.3, 0.45, 0.6)]
    rows += [("ms_sky", v, {**ms, "sky_directions": v} if v != "none" else {**ms, "sky": (0.0, 0.0, 0.0)}) for v in ("axes", "none")]
    rows += [("ms_phase", label, {**ms, **kw}) for label, kw in (("hg g=0.3", {"phase_g": 0.3}), ("hg g=0.6", {"phase_g": 0.6}),
                                                                 ("dual 0.6/-0.3 w=0.3", {"phase_g": 0.6, "phase_g2": -0.3, "phase_mix": 0.3}))]
    rows += [("ms_c", v, {**ms, "phase_g": 0.6, "ms_c": v}) for v in (0.25, 1.0)]
    rows += [("ms_radius", v, {**ms, "radius": v}) for v in (0, 2)]
    rows += [("ms_slices", s, {**ms, "slices": s}) for s in (8, 16) if s < n_slices]
    return rows


#: LightSettings fields a row of the grid may override.
LIGHT_KNOBS = ("light_scale", "radius", "normalisation", "mode", "octaves", "ms_a", "ms_b", "ms_c", "phase_g", "phase_g2",
               "phase_mix", "sky", "sky_directions")


def run(args) -> int:
    require_extra("bench", "matplotlib")          # pareto.png: checked before the long run, not after
    from tqdm import tqdm

    from flatcloud.client.reference import truth
    from flatcloud.client.camera import Camera
    from flatcloud.client.lighting import LightSettings, major_axis
    from flatcloud.client.gl_support import create_headless_context
    from flatcloud.client.renderer import Renderer
    from flatcloud.proto.atlas import AtlasLayout
    from flatcloud.proto.delta import Compressor
    from flatcloud.server.sim.pipeline import Pipeline
    from flatcloud.server.sim.scene import default_scene

    quick = args.quick
    size = (32, 32, 16) if quick else (48, 48, 24)
    resolution = 96 if quick else 160
    repeats = args.repeats or (3 if quick else 5)
    supersample = 3
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    scene = scaled(default_scene(), size)
    pipe = Pipeline(scene)
    pipe.step(40)
    density = pipe.density().astype(np.float64)          # the continuous field both methods approximate
    atlases = [pipe.atlas()]
    for _ in range(10):
        pipe.step()
        atlases.append(pipe.atlas())
    ctx = create_headless_context()
    device = f"{ctx.info['GL_RENDERER']} ({ctx.info['GL_VERSION']})"
    nx, ny, nz = size
    base_light = LightSettings(direction=(0.4, 0.3, 0.87), extinction=4.0, radius=1, albedo=0.9, sky=BACKGROUND)
    camera = Camera.orbit((nx / 2, ny / 2, nz / 2), 1.3 * math.dist((0, 0, 0), size), -60, 20)
    n_slices = size[major_axis(camera.forward)]

    truths = {}

    def truth_image(res):
        if res not in truths:
            t_grid = truth.light_truth(density, base_light, supersample=supersample)
            truths[res] = truth.view_truth(density, t_grid, camera, (res, res), base_light, BACKGROUND)
        return truths[res]

    from flatcloud.client.reference import pathtrace

    pt_spp = 64 if quick else 256
    path_traced = {}

    def path_traced_image(res):
        if pathtrace.available() and res not in path_traced:
            path_traced[res] = pathtrace.render(density, camera, (res, res), base_light, BACKGROUND, spp=pt_spp)
        return path_traced.get(res)

    voxel_truth = truth.light_truth(density, base_light)                       # T at the voxel centres
    lit_truth = voxel_truth[..., None] * np.asarray(base_light.color) * base_light.albedo

    renderers = {}

    def renderer(bits):
        if bits not in renderers:
            layout = AtlasLayout(nx, ny, nz, bits)
            r = Renderer(layout, ctx)
            quantised = np.rint(density * layout.max_value).astype(layout.dtype)
            r.upload_atlas(layout.pack(quantised))
            renderers[bits] = r
        return renderers[bits]

    rows = []
    grid = settings_grid(n_slices, resolution)
    # references first: a path tracer's worker threads must not share the CPU with the timings
    for res in {o.get("resolution", resolution) for _, _, o in grid}:
        truth_image(res)
        path_traced_image(res)
    for knob, value, o in tqdm(grid, unit="setting", disable=None, desc="accuracy"):
        method = o.get("method", "slicing")
        res = o.get("resolution", resolution)
        bits = o.get("bits", 8)
        light = replace(base_light, **{k: o[k] for k in LIGHT_KNOBS if k in o})
        ms = light.mode == "ms"
        r = renderer(bits)
        row = {"method": method, "mode": light.mode if method == "slicing" else "", "knob": knob, "value": value,
               "slices": o.get("slices", n_slices) if method == "slicing" else "",
               "light_scale": light.light_scale, "radius": light.radius, "normalisation": light.normalisation, "atlas_bits": bits,
               "resolution": res, "raymarch_steps": o.get("steps", ""), "shadow_steps": o.get("shadow_steps", "")}
        if ms:
            row.update({k: getattr(light, k) for k in ("octaves", "ms_a", "ms_b", "ms_c", "phase_g", "phase_g2", "phase_mix")},
                       sky_directions=light.sky_directions if any(light.sky) else "none")
        if method == "slicing":
            def light_pass():
                r.light_pass(light)
            _, light_ms = timed_gl(ctx, light_pass, repeats)
            image, view_ms = timed_gl(ctx, lambda: r.view_pass(camera, (res, res), row["slices"], light, BACKGROUND), repeats)
            lit = r.lit_volume()[..., :3]
            row.update(light_ms=light_ms, view_ms=view_ms, frame_ms=light_ms + view_ms,
                       lit_rmse="" if ms else truth.rmse(lit, lit_truth))
        else:
            image, frame_ms = timed_gl(ctx, lambda: r.raymarch(camera, (res, res), o["steps"], o["shadow_steps"], light, BACKGROUND), repeats)
            row.update(light_ms="", view_ms="", frame_ms=frame_ms, lit_rmse="")
        ref_image = truth_image(res)
        if not ms:           # the Beer–Lambert reference is the forward model's, not ms's
            row.update(rmse=truth.rmse(image[..., :3], ref_image[..., :3]), psnr=truth.psnr(image[..., :3], ref_image[..., :3]))
        else:
            row.update(rmse="", psnr="")
        pt = path_traced_image(res)
        if pt is not None:
            row.update(pt_rmse=truth.rmse(image[..., :3], pt), pt_psnr=truth.psnr(image[..., :3], pt))
        rows.append(row)
    if path_traced:
        rows.append({"method": "reference", "knob": "beer_lambert", "value": "float64", "resolution": resolution,
                     "pt_rmse": truth.rmse(truth_image(resolution)[..., :3], path_traced[resolution]),
                     "pt_psnr": truth.psnr(truth_image(resolution)[..., :3], path_traced[resolution])})
    # the smoothing window: each window is a field of its own, so each gets its own references;
    # its cost is the server's (smoothing + atlas device ms per tick), the viewer's frame beside it
    from flatcloud.server.sim.scene import Smoothing, SmoothingKernel

    windows = [("box r=0 frames=1", Smoothing(0, 1)), ("box r=2 frames=4", Smoothing(2, 4)),
               ("gaussian r=2 frames=3", Smoothing(2, 3, SmoothingKernel.GAUSSIAN))]
    fields_ = []
    for label, sm in windows:
        p, server_ms = server_smoothing(replace(scene, smoothing=sm))
        field = p.density().astype(np.float64)
        t_grid = truth.light_truth(field, base_light, supersample=supersample)
        ref = truth.view_truth(field, t_grid, camera, (resolution, resolution), base_light, BACKGROUND)
        pt = pathtrace.render(field, camera, (resolution, resolution), base_light, BACKGROUND, spp=pt_spp) if pathtrace.available() else None
        lit_ref = truth.light_truth(field, base_light)[..., None] * np.asarray(base_light.color) * base_light.albedo
        fields_.append((label, field, ref, pt, lit_ref, server_ms))
    for label, field, ref, pt, lit_ref, server_ms in fields_:
        layout8 = AtlasLayout(nx, ny, nz, 8)
        r = Renderer(layout8, ctx)
        r.upload_atlas(layout8.pack(np.rint(field * 255).astype(np.uint8)))
        _, light_ms = timed_gl(ctx, lambda: r.light_pass(base_light), repeats)
        image, view_ms = timed_gl(ctx, lambda: r.view_pass(camera, (resolution, resolution), n_slices, base_light, BACKGROUND), repeats)
        row = {"method": "slicing", "mode": base_light.mode, "knob": "smoothing", "value": label, "slices": n_slices, "light_scale": base_light.light_scale,
               "radius": base_light.radius, "normalisation": base_light.normalisation, "atlas_bits": 8, "resolution": resolution,
               "raymarch_steps": "", "shadow_steps": "", "light_ms": light_ms, "view_ms": view_ms, "frame_ms": light_ms + view_ms,
               "server_smoothing_ms": server_ms, "rmse": truth.rmse(image[..., :3], ref[..., :3]),
               "psnr": truth.psnr(image[..., :3], ref[..., :3]), "lit_rmse": truth.rmse(r.lit_volume()[..., :3], lit_ref)}
        if pt is not None:
            row.update(pt_rmse=truth.rmse(image[..., :3], pt), pt_psnr=truth.psnr(image[..., :3], pt))
        rows.append(row)
    next(r for r in rows if r["knob"] == "default")["server_smoothing_ms"] = server_smoothing(scene)[1]

    # server side: zstd level, bytes against encode time on the scene's own deltas
    layout = scene.layout
    for level in (1, 3, 9, 19):
        c = Compressor(level)
        sizes, times = [], []
        for a, b in zip(atlases, atlases[1:]):
            t0 = time.perf_counter()
            _, payload = c.delta(a, b, layout)
            times.append(time.perf_counter() - t0)
            sizes.append(len(payload))
        rows.append({"method": "stream", "knob": "zstd_level", "value": level, "delta_bytes": statistics.median(sizes),
                     "encode_ms": statistics.median(times) * 1e3})

    fields = ["method", "mode", "knob", "value", "slices", "light_scale", "radius", "normalisation", "atlas_bits", "resolution",
              "octaves", "ms_a", "ms_b", "ms_c", "phase_g", "phase_g2", "phase_mix", "sky_directions",
              "raymarch_steps", "shadow_steps", "light_ms", "view_ms", "frame_ms", "server_smoothing_ms", "rmse", "psnr", "lit_rmse",
              "pt_rmse", "pt_psnr",
              "delta_bytes", "encode_ms"]

    def write_csv(tmp):
        with open(tmp, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=fields)
            w.writeheader()
            w.writerows(rows)

    atomic_write(out / "results.csv", write_csv)
    images = [r for r in rows if r["method"] in ("slicing", "raymarch")]
    plot_pareto(images, out / "pareto.png", device)
    report = make_report(rows, device, size, resolution, repeats, supersample, pt_spp if path_traced else None)
    atomic_write(out / "REPORT.md", lambda tmp: Path(tmp).write_text(report))
    atomic_write(out / "results.json", lambda tmp: Path(tmp).write_text(json.dumps({"device": device, "rows": rows}, indent=2, default=str)))
    print(report)
    print(f"wrote {out / 'results.csv'}, {out / 'pareto.png'}, {out / 'REPORT.md'}")
    return 0


def server_smoothing(scene, warmup: int = 40, ticks: int = 10):
    """(the pipeline after ``warmup + ticks`` ticks, median device ms of smoothing + atlas per tick)."""
    from flatcloud.server.sim.pipeline import Pipeline

    p = Pipeline(scene)
    p.step(warmup)

    def spent() -> float:
        return p.stats["smoothing"].device_s + p.stats["atlas"].device_s

    ms = []
    for _ in range(ticks):
        before = spent()
        p.step()
        p.enqueue_atlas()
        p.sync()
        ms.append((spent() - before) * 1e3)
    return p, statistics.median(ms)


def pareto_front(points):
    """Indices of points (time, error) not beaten on both by another point, by increasing time."""
    order = sorted(range(len(points)), key=lambda i: (points[i][0], points[i][1]))
    front, best = [], math.inf
    for i in order:
        if points[i][1] < best:
            front.append(i)
            best = points[i][1]
    return front


def _series(rows):
    """(label, colour, rows) of the three families: Algorithm 1 slicing, ms slicing, ray marching."""
    return (("slicing (Algorithm 1)", "tab:blue", [r for r in rows if r["method"] == "slicing" and r.get("mode") != "ms"]),
            ("slicing, ms model", "tab:green", [r for r in rows if r["method"] == "slicing" and r.get("mode") == "ms"]),
            ("ray march", "tab:orange", [r for r in rows if r["method"] == "raymarch"]))


def _number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def plot_pareto(rows, path: Path, device: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    with_pt = any(_number(r.get("pt_rmse")) for r in rows)
    fig, axes = plt.subplots(1, 2 if with_pt else 1, figsize=(14 if with_pt else 7.5, 5), squeeze=False)
    panels = [("rmse", "RMSE against the float64 Beer–Lambert reference (linear)")]
    if with_pt:
        panels.append(("pt_rmse", "RMSE against the path tracer (Mitsuba 3 volpath, linear)"))
    for ax, (column, ylabel) in zip(axes[0], panels):
        for label, colour, family in _series(rows):
            pts = [(r["frame_ms"], r[column], f"{r['knob']}={r['value']}") for r in family if _number(r.get(column))]
            if not pts:
                continue
            ax.scatter([p[0] for p in pts], [p[1] for p in pts], color=colour, alpha=0.45, label=label)
            front = [pts[i] for i in pareto_front([(p[0], p[1]) for p in pts])]
            ax.plot([p[0] for p in front], [p[1] for p in front], "-o", color=colour, lw=2, label=f"{label}: Pareto front")
            for t, e, text in front:
                ax.annotate(text, (t, e), fontsize=7, xytext=(3, 3), textcoords="offset points")
        if column == "pt_rmse":
            ax.axhline(0.08, color="grey", ls="--", lw=1, label="goal: 0.08")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("ms per frame (median)")
        ax.set_ylabel(ylabel)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7)
    fig.suptitle(f"accuracy against time on {device.split(' (')[0]}", fontsize=10)
    fig.tight_layout()

    def write(tmp):
        fig.savefig(tmp, dpi=120)

    atomic_write(path, write)
    plt.close(fig)


#: Time budgets of the report's table, as multiples of the default frame time.
BUDGETS = (1.0, 1.25, 1.5, 2.0, 4.0, 16.0)


def best_at_budgets(rows, default_ms: float, column: str = "pt_rmse"):
    """(budget factor, budget ms, the row with the least ``column`` at frame_ms <= budget, or None) per budget."""
    scored = [r for r in rows if r["method"] in ("slicing", "raymarch") and _number(r.get(column)) and r["knob"] != "smoothing"]
    out = []
    for f in BUDGETS:
        fits = [r for r in scored if r["frame_ms"] <= f * default_ms]
        out.append((f, f * default_ms, min(fits, key=lambda r: r[column]) if fits else None))
    return out


def make_report(rows, device, size, resolution, repeats, supersample, pt_spp=None) -> str:
    img = [r for r in rows if r["method"] in ("slicing", "raymarch")]
    stream = [r for r in rows if r["method"] == "stream"]
    lines = ["# Accuracy against time", "",
             f"Device: {device}.  Volume {size[0]}×{size[1]}×{size[2]} (the default scene scaled, 40 ticks), image {resolution}², "
             f"median of {repeats} runs.  Reference: float64 Beer–Lambert march, 8 samples per voxel, light transmittance on a "
             f"{supersample}× finer grid.  Regenerate with `flatcloud bench accuracy --out DIR` (`--quick` for the small run).", "",
             "| method | mode | knob | value | light ms | view ms | frame ms | image RMSE | PSNR dB | lit-volume RMSE | RMSE vs path tracer |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    fmt = lambda v, f: (f.format(v) if _number(v) else "")  # noqa: E731
    for r in img:
        lines.append(f"| {r['method']} | {r.get('mode', '')} | {r['knob']} | {r['value']} | {fmt(r['light_ms'], '{:.1f}')} | "
                     f"{fmt(r['view_ms'], '{:.1f}')} | {r['frame_ms']:.1f} | {fmt(r['rmse'], '{:.4f}')} | {fmt(r['psnr'], '{:.1f}')} | "
                     f"{fmt(r['lit_rmse'], '{:.4f}')} | {fmt(r.get('pt_rmse', ''), '{:.4f}')} |")
    lines += ["", "| zstd level | steady delta bytes | encode ms |", "|---|---|---|"]
    lines += [f"| {r['value']} | {r['delta_bytes']:.0f} | {r['encode_ms']:.2f} |" for r in stream]
    default = next(r for r in img if r["knob"] == "default")
    marches = [r for r in img if r["method"] == "raymarch"]
    as_good = [r for r in marches if r["rmse"] <= default["rmse"]]
    cheapest = min(as_good, key=lambda r: r["frame_ms"]) if as_good else None
    best_slice = min((r for r in img if r["method"] == "slicing" and _number(r["rmse"])), key=lambda r: r["rmse"])
    # knobs in the order their cost rises: does the error fall at every step?
    default_value = {"slices": default["slices"], "light_scale": default["light_scale"], "radius": default["radius"]}
    non_monotone = []
    for knob in ("slices", "light_scale", "radius", "raymarch_steps"):
        pts = [(r["value"], r["rmse"]) for r in img if r["knob"] == knob]
        if knob in default_value:
            pts.append((default_value[knob], default["rmse"]))
        pts.sort()
        if any(b[1] > a[1] * 1.02 for a, b in zip(pts, pts[1:])):
            non_monotone.append(knob)
    lines += ["", "## What it shows", ""]
    if cheapest:
        lines.append(f"At the defaults slicing takes {default['frame_ms']:.1f} ms per frame (light pass {default['light_ms']:.1f} ms) "
                     f"for an image RMSE of {default['rmse']:.4f}; the cheapest ray march at least as accurate "
                     f"({cheapest['value']} steps) takes {cheapest['frame_ms']:.1f} ms, {cheapest['frame_ms'] / default['frame_ms']:.2f}× the time.")
    else:
        lines.append(f"At the defaults slicing takes {default['frame_ms']:.1f} ms for an image RMSE of {default['rmse']:.4f}, "
                     "and no ray-march setting measured was less accurate than that.")
    lines.append(f"The most accurate slicing setting here is {best_slice['knob']}={best_slice['value']} (RMSE {best_slice['rmse']:.4f}); "
                 f"the ray marcher reaches {min(r['rmse'] for r in marches):.4f} at {max(marches, key=lambda r: r['frame_ms'])['frame_ms']:.0f} ms, "
                 "so slicing buys speed with an error floor set by its discrete light model (one buffer texel per voxel and slice).")
    why = {"slices": "more view slices stop helping once the light pass's discrete model dominates the error",
           "radius": "a wider gather window is the paper's soft-light approximation: it blurs the shadow away from the "
                     "point-wise Beer–Lambert transmittance of the reference instead of converging to it",
           "light_scale": "a finer light buffer samples the same slice-wise attenuation, so it helps only until the slice spacing dominates",
           "raymarch_steps": "past a few samples per voxel the remaining error is the reference's own (its light grid), not the march's"}
    if non_monotone:
        lines.append("Error does not fall at every step of cost along " + ", ".join(non_monotone) + ": " +
                     "; ".join(why[k] for k in non_monotone) + ".")
    else:
        lines.append("Error falls at every step of cost along every knob measured.")
    paper = next((r for r in img if r["knob"] == "normalisation"), None)
    if paper and paper["rmse"] < default["rmse"] and paper["lit_rmse"] > default["lit_rmse"]:
        lines.append(f"The paper's normalisation scores a lower image error ({paper['rmse']:.4f}) only because its over-bright light "
                     f"offsets the slicer's darkening: its lit-volume error ({paper['lit_rmse']:.4f}) is the larger.")
    reference = next((r for r in rows if r["method"] == "reference"), None)
    budgets: list[str] = []
    if reference is not None:
        lines.append(f"Model error: against Mitsuba 3 (`volpath`, `heterogeneous` medium, {pt_spp} spp: multiple scattering, "
                     f"isotropic phase and the sky's light on the cloud), the Beer–Lambert reference itself is at RMSE "
                     f"{reference['pt_rmse']:.4f} and default slicing at {default['pt_rmse']:.4f}: the single-scattering light "
                     "model, not its implementation, is the larger error.")
        ms_default = next((r for r in img if r["knob"] == "ms"), None)
        if ms_default is not None and _number(ms_default.get("pt_rmse")):
            ratio = ms_default["frame_ms"] / default["frame_ms"]
            met = ms_default["pt_rmse"] <= 0.08 and ratio <= 1.5
            lines.append(f"The ms model (Wrenninge octaves N={ms_default['octaves']}, a={ms_default['ms_a']:g}, b={ms_default['ms_b']:g}, "
                         f"c={ms_default['ms_c']:g}; sky light: {ms_default['sky_directions']}; phase g={ms_default['phase_g']:g}) at its "
                         f"defaults is at RMSE {ms_default['pt_rmse']:.4f} against the path tracer, at {ms_default['frame_ms']:.1f} ms "
                         f"({ratio:.2f}× the default frame): the goal (≤ 0.08 at ≤ 1.5×) is "
                         + ("met." if met else "not met here (" + ("error" if ms_default["pt_rmse"] > 0.08 else "time") + ")."))
        budgets += ["", "## Best setting at each time budget (RMSE against the path tracer)", "",
                    "| budget | ms | best setting | frame ms | RMSE vs path tracer |", "|---|---|---|---|---|"]
        for f, ms_budget, r in best_at_budgets(img, default["frame_ms"]):
            budgets.append(f"| {f:g}× default | {ms_budget:.1f} | " + (f"{r['method']} {r.get('mode', '')} {r['knob']}={r['value']} | "
                           f"{r['frame_ms']:.1f} | {r['pt_rmse']:.4f} |" if r else "none measured | | |"))
    else:
        lines.append("Model error: Mitsuba 3 is not installed (`pip install 'flatcloud[pathtrace]'`), so there is no path-traced column.")
    smooth = [r for r in img if r["knob"] == "smoothing"]
    if smooth:
        lines.append("Smoothing windows are fields of their own, each measured against references computed on its own density: "
                     + "; ".join(f"{r['value']} costs the server {r['server_smoothing_ms']:.2f} ms a tick and renders at RMSE {r['rmse']:.4f}"
                                 for r in smooth)
                     + f" (the default window: {default.get('server_smoothing_ms', float('nan')):.2f} ms, RMSE {default['rmse']:.4f})."
                     + ("  The unsmoothed field renders worst: a wider window smooths what the viewer has to reproduce, where slicing's "
                        "coarse light model errs least." if max(smooth, key=lambda r: r["rmse"])["value"].startswith("box r=0") else ""))
    lines += budgets
    lines.append("")
    return "\n".join(lines)
