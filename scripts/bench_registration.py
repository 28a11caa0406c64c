"""Registration accuracy against synthetic truth (prints numbers; not a test).

For held-out random identities (seeds 0..N-1; the landmark table was built from seeds 1000+), a synthetic
phone sweep with the true cameras is registered and the fitted mesh compared with the true one:
mean / p95 vertex error in mm over the ICT face region (9409 vertices) and over its front part (vertices
within 2 cm of a landmark, where the reconstruction's pixels mostly are).

    python scripts/bench_registration.py --mode detector   # MediaPipe on the renders (needs the capture extra)
    python scripts/bench_registration.py --mode projected  # table points of the true mesh + noise + outliers
    python scripts/bench_registration.py --mode detector --refine   # then the refinement (refine.py), before/after
    python scripts/bench_registration.py --mode detector --refine --backdrop   # in front of a textured, lit wall
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import numpy as np


def errors(template, table, fitted, truth):
    e = 10 * np.linalg.norm(fitted - truth, axis=1)
    P0 = table.points(template.mesh.vertices)[table.valid]
    d = np.min(np.linalg.norm(template.mesh.vertices[:, None] - P0[None], axis=2), axis=1)
    front = d < 2.0
    return e.mean(), np.percentile(e, 95), e[front].mean(), np.percentile(e[front], 95)


def main() -> None:
    from dora_face.core.mesh import load_template
    from dora_face.core.registration.correspondence import load_table
    from dora_face.core.registration.fit import FitSettings, fit_identity
    from dora_face.core.synth import (SynthConfig, add_backdrop, face_centre, ground_truth_maps, phone_sweep,
                                      random_lighting, render_capture_images)

    ap = argparse.ArgumentParser()
    ap.add_argument("--mode", choices=["detector", "projected"], default="projected")
    ap.add_argument("--identities", type=int, default=4)
    ap.add_argument("--views", type=int, default=20)
    ap.add_argument("--width", type=int, default=960)
    ap.add_argument("--height", type=int, default=720)
    ap.add_argument("--noise-px", type=float, default=1.0)
    ap.add_argument("--outliers", type=float, default=0.05)
    ap.add_argument("--identity-weight", type=float, nargs="+", default=None,
                    help="default: 1 for projected (the Bayesian weight there), the shipped default for detector")
    ap.add_argument("--free-scale", action="store_true", help="also fit the scale (as for SfM cameras)")
    ap.add_argument("--refine", action="store_true", help="also refine each fit against the frames (refine.py)")
    ap.add_argument("--seeds", type=int, nargs="+", default=None, help="identity seeds (default: 0..identities-1)")
    ap.add_argument("--backdrop", action="store_true", help="paint dora synth's textured wall behind the face")
    ap.add_argument("--edge", choices=["auto", "threshold", "gradient"], default="auto",
                    help="how the refinement finds the frame's outline (RefineSettings.edge)")
    ap.add_argument("--set", nargs="*", default=[], metavar="FIELD=VALUE",
                    help="other RefineSettings fields (floats), e.g. edge_ratio=0.4")
    a = ap.parse_args()
    a.identity_weight = a.identity_weight or [1.0 if a.mode == "projected" else FitSettings.identity_weight]
    template, table = load_template(), load_table()
    det = None
    if a.mode == "detector":
        from dora_face.core.registration.landmarks import Detector

        det = Detector()
    from dora_face.core.registration.offset_field import flipped_faces
    from dora_face.core.registration.refine import RefineSettings, refine_mesh

    rows = {lam: [] for lam in a.identity_weight}
    refined = {lam: [] for lam in a.identity_weight}
    tris = template.mesh.corner_v[template.mesh.triangle_corners]
    for seed in (a.seeds if a.seeds is not None else range(a.identities)):
        rng = np.random.default_rng(seed)
        mesh = template.random_identity(rng)
        cams = phone_sweep(a.views, face_centre(template, mesh), rng, a.width, a.height)
        t0 = time.perf_counter()
        if det is not None or a.refine:
            lighting = random_lighting(rng)
            images, gbs = render_capture_images(mesh, cams, ground_truth_maps(template, 256, seed), lighting)
            if a.backdrop:
                add_backdrop(images, gbs, cams, mesh, template, lighting,
                             SynthConfig(seed=seed, views=a.views, width=a.width, height=a.height, noise=0.0,
                                         backdrop=True))
        if det is not None:
            lms = [det(img) for img in images]
            mask = np.array([[lm is not None] * 478 for lm in lms])
            obs = np.stack([lm if lm is not None else np.zeros((478, 2)) for lm in lms])
        else:
            P = table.points(mesh.vertices)
            obs = np.zeros((a.views, 478, 2))
            obs[:, :468] = np.stack([c.project(P)[0] for c in cams]) + rng.normal(0, a.noise_px, (a.views, 468, 2))
            out = rng.random((a.views, 468)) < a.outliers
            obs[:, :468][out] += rng.uniform(-40, 40, (out.sum(), 2))
            mask = np.zeros((a.views, 478), bool)
            mask[:, :468] = True
        t_lm = time.perf_counter() - t0
        for lam in a.identity_weight:
            t0 = time.perf_counter()
            if a.mode == "projected":  # the noise model of the projected landmarks: exact points, 1 px in every view
                tab = dataclasses.replace(table, sigma=np.where(table.valid, 0.0, np.inf))
                st = FitSettings(fix_scale=not a.free_scale, identity_weight=lam, sigma_px=max(a.noise_px, 0.3),
                                 angle_scale_deg=1e9, max_view_angle=90.0)
            else:
                tab, st = table, FitSettings(fix_scale=not a.free_scale, identity_weight=lam)
            res = fit_identity(template, tab, cams, obs, mask, st)
            verts = res.vertices
            if a.free_scale:  # what `dora register` does without --ipd: the fitted identity at ICT's scale
                verts = verts / res.scale
            m, p95, fm, fp95 = errors(template, table, verts, mesh.vertices)
            e0 = 10 * np.linalg.norm(template.mesh.vertices - mesh.vertices, axis=1)
            rows[lam].append((m, p95, fm, fp95, e0.mean()))
            print(f"seed {seed} lambda {lam}: face region mean {m:.2f} mm p95 {p95:.2f} mm | front mean {fm:.2f} "
                  f"p95 {fp95:.2f} | scale {res.scale:.4f} | residual median {res.residual_px['median']:.2f} px | "
                  f"frames with a face {int(mask.any(1).sum())}/{a.views} | landmarks {t_lm:.1f} s, fit "
                  f"{time.perf_counter() - t0:.1f} s", flush=True)
            if a.refine:
                t0 = time.perf_counter()
                # the fit's identity prior; with projected (unbiased) landmarks, their full weight
                rst = RefineSettings(identity_weight=lam, landmark_weight=1.0 if a.mode == "projected" else
                                     RefineSettings.landmark_weight, edge=a.edge,
                                     **{k: float(v) for k, v in (kv.split("=", 1) for kv in a.set)})
                ref = refine_mesh(template, cams, images, res, obs, rst, table=tab)
                verts = ref.vertices / ref.scale if a.free_scale else ref.vertices
                m, p95, fm, fp95 = errors(template, table, verts, mesh.vertices)
                refined[lam].append((m, p95, fm, fp95, e0.mean()))
                print(f"seed {seed} lambda {lam} refined: face region mean {m:.2f} mm p95 {p95:.2f} mm | front mean "
                      f"{fm:.2f} p95 {fp95:.2f} | outline median {ref.silhouette_px['before_median']:.2f} -> "
                      f"{ref.silhouette_px['after_median']:.2f} px | flipped triangles "
                      f"{flipped_faces(tris, res.vertices, ref.vertices)} | refine {time.perf_counter() - t0:.1f} s",
                      flush=True)
    for lam, r in list(rows.items()) + [(f"{k} refined", v) for k, v in refined.items() if v]:
        r = np.asarray(r)
        print(f"== {a.mode}, lambda {lam}, {len(r)} identities, {a.views} views {a.width}x{a.height}: face region "
              f"mean {r[:, 0].mean():.2f} mm, p95 {r[:, 1].mean():.2f} mm; front mean {r[:, 2].mean():.2f}, "
              f"p95 {r[:, 3].mean():.2f} (the mean template in the true pose: {r[:, 4].mean():.2f} mm mean)")


if __name__ == "__main__":
    main()
