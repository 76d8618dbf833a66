"""Previews of baked tables for a person checking the bake: regions, shading, eyes, landmarks."""

from __future__ import annotations

import cv2
import numpy as np

from ..tables import LookupTable
from .mesh import REGION_COLORS


def preview_image(table: LookupTable) -> np.ndarray:
    """uint8 BGR (H, W, 3): regions coloured, shaded by surface angle and depth, eye regions
    tinted, visible landmarks as red dots (for a person checking the bake)."""
    h, w = table.size
    R, t = np.asarray(table.R), np.asarray(table.t)
    U = table.U.reshape(-1, 3).astype(np.float64)
    hit = np.isfinite(U).all(1)
    img = np.zeros((h * w, 3))
    if hit.any():
        C = -R.T @ t
        view = C - U[hit]
        view /= np.linalg.norm(view, axis=1, keepdims=True)
        lam = np.clip((table.normal.reshape(-1, 3)[hit] * view).sum(1), 0, 1)
        depth = (U[hit] @ R.T + t)[:, 2]
        near, far = np.percentile(depth, [1, 99])
        fade = 1.0 - 0.55 * np.clip((depth - near) / max(far - near, 1e-6), 0, 1)
        bgr = np.array([REGION_COLORS[r][::-1] for r in range(len(REGION_COLORS))], np.float64)
        col = bgr[table.region.reshape(-1)[hit]]
        img[hit] = col * (0.3 + 0.7 * lam[:, None]) * fade[:, None]
    eye = table.eye_mask.reshape(-1)
    img[eye] = 0.5 * img[eye] + 0.5 * np.array([255.0, 255.0, 0.0])
    img = np.clip(img, 0, 255).astype(np.uint8).reshape(h, w, 3)
    L = np.asarray(table.landmarks3d, np.float64)
    vis = np.asarray(table.landmarks_visible, bool) & np.isfinite(L).all(1)
    if vis.any():
        q = (L[vis] @ R.T + t) @ np.asarray(table.K).T
        for x, y in q[:, :2] / q[:, 2:3]:
            cv2.circle(img, (int(round(x)), int(round(y))), 1, (0, 0, 255), -1, cv2.LINE_AA)
    return img


def contact_sheet(images: dict[tuple[int, int], np.ndarray], labels: dict[tuple[int, int], str],
                  tile: int = 160) -> np.ndarray:
    """uint8 BGR grid of previews: one row per shape, one column per pose (keys (row, col))."""
    rows = 1 + max(r for r, _ in images)
    cols = 1 + max(c for _, c in images)
    pad = 18
    sheet = np.full((rows * (tile + pad), cols * tile, 3), 255, np.uint8)
    for (r, c), im in images.items():
        s = tile / max(im.shape[:2])
        small = cv2.resize(im, (int(round(im.shape[1] * s)), int(round(im.shape[0] * s))), interpolation=cv2.INTER_AREA)
        y0, x0 = r * (tile + pad) + pad, c * tile
        sheet[y0:y0 + small.shape[0], x0:x0 + small.shape[1]] = small
        cv2.putText(sheet, labels.get((r, c), ""), (x0 + 3, y0 - 5), cv2.FONT_HERSHEY_SIMPLEX, 0.38, (0, 0, 0), 1,
                    cv2.LINE_AA)
    return sheet
