"""Soft region masks (forehead, nose, cheeks, under-eye, ...) from the template's landmarks."""

from __future__ import annotations

import torch

from .canvas import Canvas
from .primitives import blob, smoothstep


def regions(cv: Canvas) -> dict[str, torch.Tensor]:
    """Soft region masks at the geometry resolution (0..1), from the landmarks."""
    L, U, V = cv.L, cv.Ug, cv.Vg
    r = {}
    # noise-warped coordinates so region borders are irregular, not ellipses
    Uw = U + 0.015 * cv.noise("region-warp-u", 5, 3, res=cv.ng)
    Vw = V + 0.015 * cv.noise("region-warp-v", 5, 3, res=cv.ng)
    cu = L.center_u
    brow_top = L.brow_v + 0.03
    r["forehead"] = (smoothstep(brow_top - 0.01, brow_top + 0.05, Vw) * (1 - smoothstep(0.93, 1.0, Vw))
                     * torch.exp(-((Uw - cu) / 0.3) ** 4))
    r["forehead_c"] = blob(Uw, Vw, (cu, brow_top + 0.06), (0.26, 0.10))   # central, oily forehead
    nose = blob(Uw, Vw, (cu, L.nose_tip[1] - 0.01), (0.085, 0.085))
    bridge = blob(Uw, Vw, (cu, (L.lm[27, 1] + L.nose_tip[1]) / 2 + 0.02), (0.045, 0.11))
    r["nose"] = torch.maximum(nose, bridge)
    r["nose_tip"] = torch.maximum(blob(Uw, Vw, (cu, L.nose_tip[1] - 0.03), (0.05, 0.05)),
                                  torch.maximum(blob(Uw, Vw, L.alae[0] + [-0.005, 0.012], (0.032, 0.032)),
                                                blob(Uw, Vw, L.alae[1] + [0.005, 0.012], (0.032, 0.032))))
    cheeks = []
    for side, ec in zip((-1, 1), L.eye_c):
        cheeks.append(blob(Uw, Vw, (ec[0] + side * 0.015, ec[1] - 0.16), (0.12, 0.12)))
    r["cheeks"] = torch.maximum(*cheeks)
    # cheek flush: broken up by noise, not a painted circle
    r["flush"] = r["cheeks"] * (0.35 + 0.65 * smoothstep(-0.6, 0.9, cv.noise("flush", 9, 3, res=cv.ng)))
    ue, lid = [], []
    for ec in L.eye_c:
        ue.append(blob(Uw, Vw, (ec[0] + 0.005, ec[1] - 0.032), (0.075, 0.03)))
        lid.append(blob(U, V, (ec[0], ec[1] + 0.03), (0.07, 0.035)))
    r["under_eye"] = torch.maximum(*ue)
    r["eyelid"] = torch.maximum(*lid)
    r["perioral"] = blob(Uw, Vw, L.mouth_c + [0, 0.01], (0.16, 0.14)) ** 0.7
    r["chin"] = blob(Uw, Vw, (cu, L.lm[8, 1] + 0.055), (0.12, 0.07))
    r["neck"] = 1 - smoothstep(-0.07, 0.0, Vw - cv.jaw_row())
    r["ears"] = ((1 - smoothstep(0.04, 0.085, U)) + smoothstep(0.915, 0.96, U)) * \
        smoothstep(0.30, 0.36, V) * (1 - smoothstep(0.66, 0.72, V))
    r["scalp"] = smoothstep(0.92, 1.0, Vw)
    return r
