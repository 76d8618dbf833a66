"""``facesynth render``: render every image of a manifest to the baked views (paper Sec. III-B,
IV-B, V-A) on the job runner: pose by PnP, project the tables, one warp per view.

Per item: read the image and its 68 landmarks; fit the input camera (fixed K^I, PnP) for each
generic shape used; mirror the input to the baked side when it shows the other one; choose the
target poses (``near_view`` or a fixed list) and the shapes (``all`` or ``random: k``,
deterministic per key and seed); render each view, the in-plane aligned view, and encode them.

Outputs (``writer``):
- ``files``: ``out/<subject>/<key>__<view>.jpg`` (an ImageFolder-style tree; the subject
  prefix of the key is not repeated), written atomically;
- ``tar``: one WebDataset-style shard ``out/render-XXXXX.tar`` per runner shard with members
  ``<key>.<view>.jpg`` and ``<key>.json``; written as ``.tar.partial``, the byte offset after
  each item journaled, truncated back to the last journaled item on resume, renamed when the
  shard closes.
Every shard also gets ``out/index-XXXXX.csv`` (one row per output image) and the job a
``preview.png`` contact sheet of its first ``--preview`` items.
"""

from __future__ import annotations

import csv
import hashlib
import io as _io
import json
import os
import tarfile
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from . import camera as cam_mod
from . import functional as F
from . import ibug, imageio
from .config import Field, config_hash, settings_class
from .errors import ConfigError, ItemError, JobError
from .manifest import MANIFEST_FIELDS, Item
from .runner import Result, RunSettings, ShardWriter, Stage
from .tables import LookupTable, load_index

VIEW_ALIGNED = "aligned"
INDEX_COLUMNS = ("key", "subject", "view", "shape", "target_yaw", "target_pitch", "target_roll",
                 "input_yaw", "input_pitch", "input_roll", "flipped", "reprojection_error", "path")


# --------------------------------------------------------------------------- config

def _check_targets(v) -> str | None:
    if v == "near_view":
        return None
    if not isinstance(v, list) or not v:
        return "expected 'near_view' or a non-empty list of yaws / [yaw, pitch, roll] poses"
    for p in v:
        if isinstance(p, bool):
            return f"bad pose {p!r}"
        if isinstance(p, (int, float)):
            continue
        if not (isinstance(p, list) and 1 <= len(p) <= 3 and all(isinstance(a, (int, float)) and not isinstance(a, bool)
                                                               for a in p)):
            return f"bad pose {p!r}: expected a yaw or [yaw, pitch, roll] in degrees"
    return None


def _check_near_view(v) -> str | None:
    if not isinstance(v, list) or not v:
        return "expected a list of {max_yaw: deg, yaws: all | [deg, ...]} rules"
    for r in v:
        if not isinstance(r, dict) or set(r) != {"max_yaw", "yaws"}:
            return f"bad rule {r!r}: expected exactly the keys max_yaw and yaws"
        if not isinstance(r["max_yaw"], (int, float)) or isinstance(r["max_yaw"], bool):
            return f"bad rule {r!r}: max_yaw must be a number of degrees"
        ys = r["yaws"]
        if ys != "all" and not (isinstance(ys, list) and all(isinstance(y, (int, float)) and not isinstance(y, bool)
                                                               for y in ys)):
            return f"bad rule {r!r}: yaws must be 'all' or a list of degrees"
    return None


def _check_shapes(v) -> str | None:
    if v == "all":
        return None
    if isinstance(v, dict) and set(v) == {"random"} and isinstance(v["random"], int) \
            and not isinstance(v["random"], bool) and v["random"] >= 1:
        return None
    return "expected 'all' or {random: k} with k >= 1"


def _check_color(v) -> str | None:
    if isinstance(v, list) and len(v) == 3 and all(isinstance(c, (int, float)) and 0 <= c <= 255 for c in v):
        return None
    return "expected [B, G, R] with values in 0..255"


def _pos(v) -> str | None:
    return None if v > 0 else "must be > 0"


def _opt_size(v) -> str | None:
    return None if v is None or 16 <= v <= 4096 else "expected null or 16..4096 pixels"


SCHEMA = {
    "io": {
        **MANIFEST_FIELDS,
        "landmarks": Field(None, str, "landmarks: a `facesynth landmarks` output folder, one of its .npz files, "
                           "or a folder of .pts files (default: only the manifest's landmarks column)",
                           nullable=True),
        "tables": Field(None, str, "folder of baked tables (with index.json) from `facesynth bake`", required=True),
        "out": Field(None, str, "output folder (images or tar shards, index-XXXXX.csv, preview.png, shards/)",
                     required=True),
        "preview": Field(0, int, "write preview.png: a contact sheet (input | aligned | each view) of the first "
                         "N rendered items", check=lambda v: None if 0 <= v <= 200 else "expected 0..200"),
    },
    **imageio.IMAGE_SCHEMA,
    "render": {
        "targets": Field("near_view", (str, list), "target poses: 'near_view' (chosen from the input's |yaw| by "
                         "render.near_view) or a list of baked yaws / [yaw, pitch, roll]", check=_check_targets),
        "near_view": Field([dict(r) for r in F.DEFAULT_NEAR_VIEW], list,
                           "near_view rules, first match wins: |input yaw| < max_yaw -> yaws ('all' = every "
                           "baked yaw); default as the paper's code: <15 all, 15-40 -> 40,55,75, >40 -> 55,75",
                           check=_check_near_view),
        "shapes": Field({"random": 1}, (str, dict), "generic shapes per target pose: 'all', or {random: k} "
                        "(k shapes drawn per item and view, deterministic in key and seed; the paper uses 1)",
                        check=_check_shapes),
        "seed": Field(0, int, "seed of the random shape choice"),
        "context": Field("head+background", str, "'head+background': head, neck and background planes; "
                         "'face': the face region on a constant background", choices=F.CONTEXTS),
        "background": Field([0, 0, 0], list, "BGR colour of pixels with nothing to show (face context, "
                            "pixels no table ray hit)", check=_check_color),
        "interpolation": Field("cubic", str, "sampling of the input: cubic or linear", choices=tuple(F.INTERPOLATIONS)),
        "kernel": Field("auto", str, "auto = facesynth's C kernels when built: the fused cubic sampler (AVX2/FMA or AVX-512, "
                        "2-3x faster than cv2.remap), the pose refinement (~15x faster than "
                        "cv2.solvePnPRefineLM), the soft-symmetry passes (~1.5x) and the input preparation "
                        "(black-border mask and smooth pad, ~1.3x); opencv = numpy and OpenCV for all four (same "
                        "views to within one grey level)",
                        choices=F.KERNELS),
        "fill": Field("smooth", str, "colour of points that project outside the input image: smooth (mirror "
                      "fading into a blurred copy; no holes, no streaks), reflect, replicate (streaks, as the "
                      "paper's code), constant (fill_value)", choices=F.FILLS),
        "fill_pad": Field(0.25, float, "smooth/reflect: pad width around the input, fraction of its longer side",
                          check=lambda v: None if 0 <= v <= 2 else "expected 0..2"),
        "fill_fade": Field(0.1, float, "smooth: distance (fraction of the longer side) over which the mirror "
                           "fades into the blurred colour", check=lambda v: None if 0 < v <= 2 else "expected (0, 2]"),
        "fill_value": Field([127, 127, 127], list, "constant fill colour (BGR)", check=_check_color),
        "black_borders": Field(True, bool, "treat near-black regions touching the image border (the empty "
                               "wedges of aligned datasets such as LFW deep-funneled) as outside the photo and "
                               "fill them smoothly from their surroundings"),
        "black_threshold": Field(10, int, "near-black level (all channels <= this) for black_borders",
                                 check=lambda v: None if 0 <= v <= 64 else "expected 0..64"),
        "symmetry": Field(True, bool, "soft symmetry on frontal targets: self-occluded / foreshortened pixels "
                          "take their mirror's colour (eye regions never)"),
        "symmetry_max_yaw": Field(0.0, float, "soft symmetry for targets with |yaw| <= this (0: frontal only; "
                                  "e.g. 22 to include near-frontal)", check=lambda v: None if v >= 0 else "must be >= 0"),
        "symmetry_lo": Field(0.0, float, "a pixel whose normal makes cos < lo with the direction to the input "
                             "camera is fully replaced by its mirror"),
        "symmetry_hi": Field(0.3, float, "... and cos > hi keeps its own colour (smooth in between)"),
        "symmetry_occlusion": Field(True, bool, "also mirror pixels hidden behind the face in the input view "
                                    "(depth-buffer test), e.g. the far side of the head"),
        "symmetry_occlusion_tol": Field(15.0, float, "mm behind the visible surface before a pixel counts as "
                                        "hidden (fully at twice this)", check=_pos),
        "eye_feather": Field(3.0, float, "pixels over which mirroring fades out towards the eye regions",
                             check=lambda v: None if v >= 0 else "must be >= 0"),
        "destreak": Field(False, bool, "wash out streaks: head and background pixels the photo sees at a grazing "
                          "angle (stretched from a thin strip of it) fade into a blurred copy of the view; "
                          "face pixels are never changed (~1 ms a view)"),
        "destreak_sigma": Field(6.0, float, "destreak: blur width in pixels", check=_pos),
        "flip": Field("auto", str, "auto: mirror inputs that show the other side than the baked tables; never",
                      choices=("auto", "never")),
        "focal": Field(cam_mod.DEFAULT_FOCAL, float, "input focal length K^I as a multiple of the image's longer "
                       "side (measured default, see README)", check=_pos),
        "focal_px": Field(None, float, "input focal length in pixels (overrides focal)", nullable=True,
                          check=lambda v: None if v is None or v > 0 else "must be > 0"),
        "max_pose_error": Field(cam_mod.DEFAULT_MAX_ERROR, float, "fail an item as bad_pose_fit when the mean "
                                "landmark reprojection error exceeds this fraction of the inter-ocular distance",
                                check=_pos),
        "refit_visible": Field(True, bool, "refit the pose with the landmarks visible in the baked view nearest "
                               "the first estimate (drops far-side points of turned faces)"),
        "aligned": Field(True, bool, "also write the in-plane aligned view (similarity transform to a reference "
                         "layout)"),
        "aligned_size": Field(None, int, "side of the aligned view in pixels (null: the output size)",
                              nullable=True, check=_opt_size),
        "aligned_scale": Field(1.0, float, "zoom of the aligned view's reference layout (>1: tighter crop)",
                               check=_pos),
        "size": Field(None, int, "output side in pixels after crop (null: the tables' size, e.g. 224)",
                      nullable=True, check=_opt_size),
        "crop": Field(1.0, float, "keep this central fraction of each rendered view before resizing",
                      check=lambda v: None if 0.1 <= v <= 1.0 else "expected 0.1..1"),
        "format": Field("jpg", str, "output image format", choices=("jpg", "png")),
        "quality": Field(95, int, "JPEG quality", check=lambda v: None if 1 <= v <= 100 else "expected 1..100"),
        "writer": Field("files", str, "files: out/<subject>/<key>__<view>.jpg; tar: WebDataset-style tar "
                        "shards out/render-XXXXX.tar", choices=("files", "tar")),
        "fsync": Field(False, bool, "fsync every output file (files writer) / every item (tar); off: atomic "
                       "renames only, which survive a killed job but not a power cut"),
    },
}


class RenderSettings(settings_class("render", SCHEMA["render"])):
    """The ``render`` section, typed: generated from SCHEMA (the meaning of each key is there)."""

    @property
    def symmetry_params(self) -> F.SymmetryParams:
        return F.SymmetryParams(lo=self.symmetry_lo, hi=self.symmetry_hi, occlusion=self.symmetry_occlusion,
                                occlusion_tol=self.symmetry_occlusion_tol)


def _pose_key(yaw: float, pitch: float = 0.0, roll: float = 0.0) -> tuple[float, float, float]:
    return (round(float(yaw), 1), round(float(pitch), 1), round(float(roll), 1))


def pose_name(yaw: float, pitch: float = 0.0, roll: float = 0.0) -> str:
    """``yaw40``, ``yaw40_pitchm10``, ... (the table name without the shape)."""
    from .tables import table_name

    name = table_name(0, yaw, pitch, roll).split("_", 1)[1]
    return name.replace("_pitch00", "") if not pitch else name


def parse_targets(targets, available: list[tuple[float, float, float]]) -> list[tuple[float, float, float]] | None:
    """Fixed target poses -> baked pose keys (None for near_view). Raises ConfigError when a
    pose was not baked."""
    if targets == "near_view":
        return None
    out = []
    for t in targets:
        p = [float(t)] if isinstance(t, (int, float)) else [float(a) for a in t]
        key = _pose_key(*(p + [0.0] * (3 - len(p))))
        match = [a for a in available if all(abs(x - y) < 0.51 for x, y in zip(a, key))]
        if not match:
            have = ", ".join(f"[{a[0]:g}, {a[1]:g}, {a[2]:g}]" for a in sorted(available))
            raise ConfigError(f"render.targets: pose {list(key)} is not among the baked tables ({have})")
        out.append(match[0])
    return out


def choose_shapes(key: str, view: str, shapes: list[int], spec, seed: int) -> list[int]:
    """Shape indices to render `view` of item `key` with: all, or the k shapes with the
    smallest hash of (seed, key, view, shape) — a uniform draw without replacement that is the
    same on every machine and run (and costs microseconds)."""
    if spec == "all":
        return list(shapes)
    k = min(int(spec["random"]), len(shapes))
    base = f"{seed}\0{key}\0{view}\0".encode("utf-8", "surrogateescape")
    ranked = sorted(shapes, key=lambda sh: hashlib.blake2b(base + str(sh).encode(), digest_size=8).digest())
    return sorted(int(x) for x in ranked[:k])


# --------------------------------------------------------------------------- the renderer

@dataclass
class RenderedView:
    """One output image of an item."""

    view: str                  # output view name, e.g. yaw40_s03 or aligned
    image: np.ndarray          # uint8 (S, S, 3) BGR
    shape: int | None = None
    pose: tuple | None = None  # target (yaw, pitch, roll)
    camera: cam_mod.Camera | None = None


@dataclass
class ItemRender:
    """All outputs of one item plus what was measured on the way."""

    views: list
    flipped: bool
    camera: cam_mod.Camera      # input camera fitted on the first shape used
    image_size: tuple


NEAR_VIEW_MARGIN = 6.0  # degrees: see Renderer.render


class Renderer:
    """Worker-side state: the prepared tables, grouped by pose and shape, and the settings.

    `render(image, landmarks, key)` is the per-item work of the stage (and of the benches).
    """

    def __init__(self, tables: list[LookupTable] | list[F.PreparedTable], settings: RenderSettings = RenderSettings()):
        self.settings = settings
        self.tables: dict[tuple, dict[int, F.PreparedTable]] = {}
        sym_contexts = settings.symmetry
        for t in tables:
            if isinstance(t, LookupTable):
                sym = sym_contexts and abs(t.yaw) <= settings.symmetry_max_yaw + 1e-6
                t = F.prepare_table(t, contexts=(settings.context,), symmetry=sym, eye_feather=settings.eye_feather,
                                    grazing=settings.destreak and settings.context == "head+background")
            self.tables.setdefault(_pose_key(t.yaw, t.pitch, t.roll), {})[t.shape_index] = t
        if not self.tables:
            raise ConfigError("no tables to render with")
        self.poses = sorted(self.tables, key=lambda p: (abs(p[0]), p[1], p[2]))
        self.shapes = sorted({s for d in self.tables.values() for s in d})
        yaws = [p[0] for p in self.poses if p[0] != 0]
        self.baked_side = 0 if not yaws else (1 if min(yaws) > 0 else (-1 if max(yaws) < 0 else 0))
        self.fixed_targets = parse_targets(settings.targets, self.poses)
        # per shape: its tables sorted by |yaw| (frontal first) for the PnP visibility masks
        self.by_shape: dict[int, list[F.PreparedTable]] = {}
        for p in self.poses:
            for s, t in self.tables[p].items():
                self.by_shape.setdefault(s, []).append(t)
        # per shape: float (M, 3) its landmarks with a fixed 3D point (all but the jaw)
        self.fixed_landmarks = {s: t[0].landmarks3d[np.isfinite(t[0].landmarks3d).all(1)]
                                for s, t in self.by_shape.items()}

    @classmethod
    def from_folder(cls, folder: str | os.PathLike, settings: RenderSettings = RenderSettings()) -> Renderer:
        return cls(load_tables(folder), settings)

    @property
    def nbytes(self) -> int:
        return sum(t.nbytes for d in self.tables.values() for t in d.values())

    # ----------------------------------------------------------------- pieces

    def intrinsics(self, width: int, height: int) -> np.ndarray:
        s = self.settings
        return cam_mod.intrinsics(width, height, s.focal, s.focal_px)

    def fit(self, landmarks: np.ndarray, shape: int, K: np.ndarray, guess: cam_mod.Camera | None = None,
            first: cam_mod.Camera | None = None, scale: float | None = None) -> cam_mod.Camera:
        """Input camera for `shape`.

        From scratch: PnP on the landmarks its frontal-most table sees (or take `first`, that
        fit done already), then (refit_visible) LM again on those seen by its table nearest
        the estimated pose. From a `guess` (the fit of another shape to the same landmarks):
        one LM refinement on the landmarks seen by the table nearest the guessed pose.
        `scale`: `camera.landmark_scale(landmarks)` when at hand.
        Raises ItemError ``bad_pose_fit`` (render.max_pose_error).
        """
        tabs = self.by_shape[shape]
        s = self.settings
        native = s.kernel == "auto"

        def nearest(c):
            return min(tabs, key=lambda t: abs(t.yaw - c.yaw) + abs(t.pitch - c.pitch)) if s.refit_visible else tabs[0]

        if guess is not None:
            near = nearest(guess)
            cam = cam_mod.estimate_camera(landmarks, near.landmarks3d, K, visible=near.landmarks_visible, guess=guess,
                                          native=native, scale=scale)
        else:
            cam = first or self.fit_frontal(landmarks, shape, K, scale=scale)
            near = nearest(cam)
            if not np.array_equal(near.landmarks_visible, tabs[0].landmarks_visible):
                cam = cam_mod.estimate_camera(landmarks, near.landmarks3d, K, visible=near.landmarks_visible, native=native,
                                              guess=cam, scale=scale)
        cam_mod.check_camera(cam, self.fixed_landmarks[shape], s.max_pose_error)
        return cam

    def fit_frontal(self, landmarks: np.ndarray, shape: int, K: np.ndarray, refine: bool = True,
                    scale: float | None = None) -> cam_mod.Camera:
        """PnP from scratch on the landmarks the shape's frontal-most table sees (no checks);
        `refine=False`: the SQPnP solution without LM refinement."""
        t = self.by_shape[shape][0]
        return cam_mod.estimate_camera(landmarks, t.landmarks3d, K, visible=t.landmarks_visible, refine=refine,
                                       native=self.settings.kernel == "auto", scale=scale)

    def targets(self, abs_yaw: float) -> list[tuple]:
        """Target poses for an input of |yaw| `abs_yaw` (baked side)."""
        if self.fixed_targets is not None:
            return list(self.fixed_targets)
        yaws = F.near_view_targets(abs_yaw, [p[0] for p in self.poses], self.settings.near_view)
        return [p for p in self.poses if any(abs(p[0] - y) < 0.51 for y in yaws)]

    def source(self, image: np.ndarray) -> F.Source:
        """The input prepared for sampling with the configured fill."""
        s = self.settings
        fill_value = [int(c) for c in s.fill_value]  # whole grey levels (the schema takes any number 0..255)
        return F.prepare_source(image, s.interpolation, s.fill, s.fill_pad, s.fill_fade, fill_value,
                                s.black_borders, s.black_threshold, native=None if s.kernel == "auto" else False)

    # ----------------------------------------------------------------- one item

    def render(self, image: np.ndarray, landmarks: np.ndarray, key: str = "") -> ItemRender:
        """Render one image.

        Args:
            image: uint8 (H, W, 3) BGR. landmarks: float (68, 2) pixels. key: item key (seeds
                the random shape choice).
        Returns:
            ItemRender with the target views (and the aligned view when enabled), finished to
            the output size.
        Raises:
            ItemError ``bad_landmarks`` / ``bad_pose_fit``.
        """
        s = self.settings
        lm = np.asarray(landmarks, np.float32)
        if lm.shape != (ibug.N_LANDMARKS, 2) or not np.isfinite(lm[ibug.INNER_FACE]).all():
            raise ItemError("bad_landmarks", f"expected 68 finite (x, y) landmarks, got shape {lm.shape}")
        h, w = image.shape[:2]
        K = self.intrinsics(w, h)
        first_shape = self.shapes[0]
        # the global SQPnP pose (no LM) tells the side and starts each used shape's LM fit; LM
        # refines it only when its |yaw| is near a near_view rule's bound, so the targets are
        # chosen on the refined yaw (SQPnP and LM differ by < 2 deg on 99 % of LFW, 5 at most)
        scale = cam_mod.landmark_scale(lm)  # each fit below normalizes its error by it
        cam0 = self.fit_frontal(lm, first_shape, K, refine=False, scale=scale)
        if self.fixed_targets is None and any(abs(abs(cam0.yaw) - float(r["max_yaw"])) < NEAR_VIEW_MARGIN
                                              for r in s.near_view):
            cam0 = self.fit_frontal(lm, first_shape, K, scale=scale)
        flipped = s.flip == "auto" and F.should_flip(cam0.yaw, self.baked_side)
        if flipped:
            image, lm = F.flip_input(image, lm)
            scale = cam_mod.landmark_scale(lm)
            # the mirrored photo of a (nearly) symmetric head is seen by the mirrored camera
            # R' = Fx R Fx, t' = Fx t (Fx = diag(-1, 1, 1)): a close start for each shape's LM
            fx = np.diag([-1.0, 1.0, 1.0])
            guess = cam_mod.Camera(K=K, R=fx @ cam0.R @ fx, t=fx @ cam0.t)
            guess.yaw, guess.pitch, guess.roll = cam_mod.pose_angles(guess.R)
        else:
            guess = cam0
        cams = {}

        def camera_for(shape: int) -> cam_mod.Camera:
            if shape not in cams:
                cams[shape] = self.fit(lm, shape, K, guess=guess, scale=scale)
            return cams[shape]

        src = self.source(image)
        out_size = s.size
        views = []
        sym_params = s.symmetry_params if s.symmetry else None
        streak = F.DestreakParams(sigma=s.destreak_sigma) if s.destreak else None
        for pose in self.targets(abs(guess.yaw)):
            pname = pose_name(*pose)
            by_shape = self.tables[pose]
            for shape in choose_shapes(key, pname, sorted(by_shape), s.shapes, s.seed):
                cam = camera_for(shape)
                table = by_shape[shape]
                use_sym = sym_params if (table.symmetry is not None and abs(pose[0]) <= s.symmetry_max_yaw + 1e-6) else None
                img = F.render_view(src, cam.P, table, s.context, s.interpolation, s.background,
                                    symmetry=use_sym, cam_center=cam.center, destreak_params=streak,
                                    kernel=s.kernel)
                img = F.finish_view(img, out_size, s.crop)
                views.append(RenderedView(f"{pname}_s{shape:02d}", img, shape, pose, cam))
        if s.aligned:
            size = s.aligned_size or out_size or self._table_side()
            al, _ = F.align_inplane(src, lm, size, s.aligned_scale, s.interpolation, kernel=s.kernel)
            if flipped:  # the layout is symmetric: un-mirror to align the real, unflipped image
                al = cv2.flip(al, 1)
            views.append(RenderedView(VIEW_ALIGNED, al))
        shaped = [v.shape for v in views if v.shape is not None]
        main = camera_for(shaped[0] if shaped else first_shape)  # the fit the index reports
        return ItemRender(views=views, flipped=flipped, camera=main, image_size=(w, h))

    def _table_side(self) -> int:
        t = next(iter(next(iter(self.tables.values())).values()))
        return int(t.size[0])


def check_tables(folder: str | os.PathLike, settings: RenderSettings) -> None:
    """Raise ConfigError unless `folder` holds tables with every fixed target pose (from its
    index.json when there is one, else by loading the tables)."""
    p = Path(folder)
    if (p / "index.json").exists():
        try:
            entries = load_index(p)
            poses = sorted({_pose_key(e["yaw"], e.get("pitch", 0.0), e.get("roll", 0.0)) for e in entries})
        except (KeyError, ValueError, TypeError) as e:
            raise ConfigError(f"io.tables {p}: unreadable index.json ({e})") from None
        missing = [e["file"] for e in entries if not (p / e["file"]).is_file()]
        if missing:
            raise ConfigError(f"io.tables {p}: index.json lists missing tables: {', '.join(missing[:5])}")
        if not poses:
            raise ConfigError(f"io.tables {p}: index.json lists no tables")
        parse_targets(settings.targets, poses)
    else:
        Renderer(load_tables(p), settings)


def load_tables(folder: str | os.PathLike) -> list[LookupTable]:
    """Every table listed in ``folder/index.json`` (or every ``*.npz`` when there is none)."""
    p = Path(folder)
    if not p.is_dir():
        raise ConfigError(f"io.tables {p}: no such folder (bake tables with `facesynth bake --out {p}`)")
    try:
        files = [p / e["file"] for e in load_index(p)]
    except FileNotFoundError:
        files = sorted(p.glob("*.npz"))
    except (KeyError, ValueError, TypeError) as e:
        raise ConfigError(f"io.tables {p}: unreadable index.json ({e})") from None
    if not files:
        raise ConfigError(f"io.tables {p}: no tables (index.json or *.npz) found")
    out = []
    for f in files:
        try:
            out.append(LookupTable.load(f))
        except (OSError, KeyError, ValueError) as e:
            raise ConfigError(f"io.tables: cannot load table {f} ({e})") from None
    return out


# --------------------------------------------------------------------------- landmarks lookup

class LandmarkIndex:
    """Landmarks of a job's items, shared by all workers through two memory-mapped ``.npy``
    files (sorted 64-bit key hashes and the matching (68, 2) points), so a worker holds neither
    the whole landmark store nor a Python dict of millions of keys.

    Built once in the main process (`build`) from `facesynth.landmarks.open_landmarks`.
    """

    def __init__(self, hashes_path: Path, points_path: Path, missing: dict[str, str]):
        self.hashes_path = Path(hashes_path)
        self.points_path = Path(points_path)
        self.missing = missing  # key -> why there are no landmarks (landmarks run failures)
        self._hashes = None
        self._points = None

    @staticmethod
    def key_hash(key: str) -> int:
        return int.from_bytes(hashlib.blake2b(key.encode("utf-8", "surrogateescape"), digest_size=8).digest(), "little")

    @classmethod
    def build(cls, items: list[Item], landmarks_path: str | os.PathLike, folder: Path) -> LandmarkIndex:
        from .landmarks import open_landmarks

        try:
            store = open_landmarks(landmarks_path)
        except FileNotFoundError as e:
            raise ConfigError(f"io.landmarks: {e}") from None
        hashes, points, missing = [], [], {}
        for it in items:
            p = store.get(it.key)
            if p is None:
                faces = store.faces(it.key)
                p = store.get(faces[0]) if faces else None
            if p is None:
                fail = store.failure(it.key)
                missing[it.key] = (f"the landmarks run failed on it ({fail.get('code')}: {fail.get('message')})"
                                   if fail else f"no landmarks for this key in {landmarks_path}")
                continue
            hashes.append(cls.key_hash(it.key))
            points.append(np.asarray(p, np.float32).reshape(ibug.N_LANDMARKS, 2))
        h = np.asarray(hashes, np.uint64)
        order = np.argsort(h, kind="stable")
        pts = np.stack(points)[order] if points else np.zeros((0, ibug.N_LANDMARKS, 2), np.float32)
        from .io import atomic_write_bytes

        folder.mkdir(parents=True, exist_ok=True)
        hp, pp = folder / "render-landmarks.keys.npy", folder / "render-landmarks.points.npy"
        for path, arr in ((hp, h[order]), (pp, pts)):
            buf = _io.BytesIO()
            np.save(buf, np.ascontiguousarray(arr))
            atomic_write_bytes(path, buf.getvalue())
        return cls(hp, pp, missing)

    def get(self, key: str) -> np.ndarray | None:
        """float32 (68, 2) or None."""
        if self._hashes is None:
            self._hashes = np.load(self.hashes_path, mmap_mode="r")
            self._points = np.load(self.points_path, mmap_mode="r")
        if not len(self._hashes):
            return None
        h = np.uint64(self.key_hash(key))
        i = int(np.searchsorted(self._hashes, h))
        if i < len(self._hashes) and self._hashes[i] == h:
            return np.array(self._points[i], np.float32)
        return None

    def __getstate__(self):
        d = dict(self.__dict__)
        d["_hashes"] = d["_points"] = None  # workers map the files themselves
        return d


def item_landmarks(item: Item, index: LandmarkIndex | None) -> np.ndarray:
    """The item's (68, 2) landmarks: its manifest ``landmarks`` file, else the landmark index.
    Raises ItemError ``no_landmarks`` (or the point file's ``missing_file`` / ``bad_landmarks``)."""
    if item.landmarks is not None:
        from .pts import read_points

        return read_points(item.landmarks, n_points=ibug.N_LANDMARKS)
    p = index.get(item.key) if index is not None else None
    if p is None:
        why = (index.missing.get(item.key) if index is not None else None) or \
            "no io.landmarks given and no landmarks column in the manifest"
        raise ItemError("no_landmarks", f"{item.key}: {why}")
    return p


# --------------------------------------------------------------------------- outputs

def view_records(item: Item, r: ItemRender, ext: str) -> list[dict]:
    """JSON-able description of each output view (one index row each)."""
    out = []
    for v in r.views:
        c = v.camera or r.camera
        out.append({
            "view": v.view, "file": f"{v.view}.{ext}", "shape": v.shape,
            "target_yaw": v.pose[0] if v.pose else None, "target_pitch": v.pose[1] if v.pose else None,
            "target_roll": v.pose[2] if v.pose else None,
            "input_yaw": round(c.yaw, 3), "input_pitch": round(c.pitch, 3), "input_roll": round(c.roll, 3),
            "reprojection_error": round(float(c.error), 5),
        })
    return out


def output_relpath(item: Item, view: str, ext: str) -> list[str]:
    """Path parts (below out) of a files-writer output: ``<subject>/<key minus subject>__<view>.<ext>``."""
    rel = item.key
    if item.subject and rel.startswith(item.subject + "/"):
        rel = rel[len(item.subject) + 1:]
    return [item.subject or "_", f"{rel}__{view}.{ext}"]


def tar_member_key(key: str) -> str:
    """A WebDataset sample key from an item key: a safe relative path whose last component has
    no dots (WebDataset splits a member name at the first dot of its base name)."""
    from .paths import safe_relpath

    rel = safe_relpath(key)
    head, _, base = rel.rpartition("/")
    base = base.replace(".", "_")
    return f"{head}/{base}" if head else base


def write_index(path: Path, records: list[dict], fsync: bool = True) -> Path:
    """Write the per-shard index CSV (INDEX_COLUMNS, one row per output image) atomically."""
    from .io import atomic_write_text

    buf = _io.StringIO()
    w = csv.writer(buf)
    w.writerow(INDEX_COLUMNS)
    for r in records:
        for v in r.get("views", []):
            w.writerow([r["key"], r.get("subject", ""), v["view"], "" if v.get("shape") is None else v["shape"],
                        _fmt(v.get("target_yaw")), _fmt(v.get("target_pitch")), _fmt(v.get("target_roll")),
                        _fmt(v.get("input_yaw")), _fmt(v.get("input_pitch")), _fmt(v.get("input_roll")),
                        int(bool(r.get("flipped"))), _fmt(v.get("reprojection_error")), v.get("path", "")])
    return atomic_write_text(path, buf.getvalue(), fsync=fsync)


def _fmt(v) -> str:
    return "" if v is None else (f"{v:g}" if isinstance(v, float) else str(v))


def read_index(out_dir: str | os.PathLike) -> list[dict]:
    """All rows of every ``index-XXXXX.csv`` of a render output folder."""
    rows = []
    for p in sorted(Path(out_dir).glob("index-*.csv")):
        with open(p, newline="", encoding="utf-8") as f:
            rows.extend(csv.DictReader(f))
    return rows


class FilesWriter(ShardWriter):
    """``out/<subject>/<key>__<view>.<ext>`` per view (atomic renames) + ``index-XXXXX.csv``."""

    def __init__(self, out_dir: Path, shard: int, fsync: bool = False):
        from .paths import SafeRoot

        self.out = Path(out_dir)
        self.shard = shard
        self.fsync = fsync
        self.root = SafeRoot(self.out)

    def write(self, item: Item, result: Result) -> dict:
        from .io import atomic_write_bytes

        views = []
        start = len(self.root.root) + 1
        for v in result.record["views"]:
            path = self.root.join(*output_relpath(item, v["view"], v["file"].rsplit(".", 1)[1]))
            atomic_write_bytes(path, result.blobs[v["file"]], fsync=self.fsync)
            views.append({**v, "path": path[start:].replace(os.sep, "/")})
        return {"views": views}

    def close(self, records: list[dict]) -> None:
        write_index(self.out / f"index-{self.shard:05d}.csv", records)


class TarWriter(ShardWriter):
    """One WebDataset-style tar per shard, resumable: members are appended to
    ``render-XXXXX.tar.partial``, each item's end offset is journaled (the returned
    ``tar_offset``), `resume` truncates to the last journaled offset (dropping a half-written
    item), `close` ends the archive and renames it to ``render-XXXXX.tar``."""

    def __init__(self, out_dir: Path, shard: int, fsync: bool = False):
        self.out = Path(out_dir)
        self.shard = shard
        self.fsync = fsync
        self.final = self.out / f"render-{shard:05d}.tar"
        self.partial = self.out / f"render-{shard:05d}.tar.partial"
        self.f = None
        self.n = 0

    def _open(self, offset: int) -> None:
        self.out.mkdir(parents=True, exist_ok=True)
        if not self.partial.exists() and self.final.exists():
            os.replace(self.final, self.partial)  # killed after the rename but before done.json
        mode = "r+b" if self.partial.exists() else "w+b"
        self.f = open(self.partial, mode)
        size = self.f.seek(0, os.SEEK_END)
        if size < offset:
            self.f.close()
            raise JobError(f"{self.partial} is shorter ({size} bytes) than its journal says ({offset}): its "
                           "last writes were lost (power cut?); rerun with --overwrite to redo this shard")
        self.f.truncate(offset)
        self.f.seek(offset)

    def resume(self, records: list[dict]) -> None:
        offsets = [int(r["tar_offset"]) for r in records if "tar_offset" in r]
        self._open(max(offsets) if offsets else 0)

    def _member(self, name: str, data: bytes, mtime: float) -> None:
        info = tarfile.TarInfo(name)
        info.size = len(data)
        info.mtime = int(mtime)
        info.mode = 0o644
        self.f.write(info.tobuf(format=tarfile.GNU_FORMAT))
        self.f.write(data)
        pad = (-len(data)) % tarfile.BLOCKSIZE
        if pad:
            self.f.write(b"\0" * pad)

    def write(self, item: Item, result: Result) -> dict:
        if self.f is None:
            self._open(0)
        key = tar_member_key(item.key)
        now = time.time()
        views = []
        for v in result.record["views"]:
            name = f"{key}.{v['file']}"
            self._member(name, result.blobs[v["file"]], now)
            views.append({**v, "path": f"{self.final.name}:{name}"})
        meta = {k: v for k, v in result.record.items() if k != "views"}
        meta.update(key=item.key, views=views)
        self._member(f"{key}.json", json.dumps(meta, sort_keys=True).encode(), now)
        self.f.flush()
        self.n += 1
        if self.fsync:
            os.fsync(self.f.fileno())
        return {"views": views, "tar_offset": self.f.tell()}

    def close(self, records: list[dict]) -> None:
        from .io import fsync_dir

        if self.f is None:
            self._open(max([int(r["tar_offset"]) for r in records if "tar_offset" in r] or [0]))
        self.f.write(b"\0" * (2 * tarfile.BLOCKSIZE))  # end-of-archive marker
        self.f.flush()
        os.fsync(self.f.fileno())
        self.f.close()
        self.f = None
        os.replace(self.partial, self.final)
        fsync_dir(self.out)
        write_index(self.out / f"index-{self.shard:05d}.csv", records)


class OutputReader:
    """Reads outputs named by index rows (a file, or ``render-XXXXX.tar:member``); each tar
    is opened and indexed once."""

    def __init__(self, out_dir: str | os.PathLike):
        self.out = Path(out_dir)
        self._tars: dict[str, tuple] = {}

    def read(self, path: str) -> bytes:
        from .paths import safe_join

        if ".tar:" not in path:
            return safe_join(self.out, path).read_bytes()
        tar_name, member = path.split(":", 1)
        if tar_name not in self._tars:
            tf = tarfile.open(safe_join(self.out, tar_name))
            self._tars[tar_name] = (tf, {m.name: m for m in tf.getmembers()})
        tf, members = self._tars[tar_name]
        if member not in members:
            raise FileNotFoundError(f"{member} in {tar_name}")
        return tf.extractfile(members[member]).read()

    def close(self) -> None:
        for tf, _ in self._tars.values():
            tf.close()
        self._tars.clear()

    def __enter__(self) -> OutputReader:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def read_output(out_dir: str | os.PathLike, path: str) -> bytes:
    """Bytes of one output named by an index row's path (see `OutputReader` for many)."""
    with OutputReader(out_dir) as r:
        return r.read(path)


# --------------------------------------------------------------------------- the stage

class RenderStage(Stage):
    """Runner stage: per worker loads all tables once; per item reads image + landmarks,
    renders and encodes its views."""

    name = "render"

    def __init__(self, config: dict, landmark_index: LandmarkIndex | None = None):
        super().__init__(config)
        self.landmark_index = landmark_index
        self.settings = RenderSettings.from_config(config.get("render"))
        self.max_pixels = imageio.ImageSettings.from_config(config.get("image")).max_pixels
        self.renderer: Renderer | None = None

    def __getstate__(self):
        d = dict(self.__dict__)
        d["renderer"] = None  # built in each worker (setup_worker)
        return d

    def setup_worker(self) -> None:
        cv2.setNumThreads(1)
        self.renderer = Renderer.from_folder(self.config["io"]["tables"], self.settings)

    def process(self, item: Item) -> Result:
        if self.renderer is None:
            self.setup_worker()
        s = self.settings
        image = imageio.read_image(item.path, self.max_pixels)
        lm = item_landmarks(item, self.landmark_index)
        r = self.renderer.render(image, lm, item.key)
        ext = s.format
        blobs = {f"{v.view}.{ext}": imageio.encode_image(v.image, ext, s.quality) for v in r.views}
        c = r.camera
        record = {"subject": item.subject, "path": str(item.path), "flipped": bool(r.flipped),
                  "image_size": list(r.image_size), "input_yaw": round(c.yaw, 3), "input_pitch": round(c.pitch, 3),
                  "input_roll": round(c.roll, 3), "reprojection_error": round(float(c.error), 5),
                  "views": view_records(item, r, ext)}
        return Result(record=record, blobs=blobs)

    def make_writer(self, out_dir: Path, shard: int) -> ShardWriter:
        if self.settings.writer == "tar":
            return TarWriter(out_dir, shard, self.settings.fsync)
        return FilesWriter(out_dir, shard, self.settings.fsync)

    def versions(self) -> dict:
        idx = Path(self.config["io"]["tables"]) / "index.json"
        try:
            tables_sha = hashlib.sha256(idx.read_bytes()).hexdigest()[:16]
        except OSError:
            tables_sha = None
        s = self.settings
        fused = s.kernel == "auto" and s.interpolation == "cubic" and F.kernel_available()
        sampling = f"fused-{F.kernel_isas()[-1]}" if fused else "opencv"
        pose = "native" if s.kernel == "auto" and cam_mod.native_refinement_available() else "opencv"
        symmetry = "native" if s.kernel == "auto" and F.symmetry_native_available() else "opencv"
        prep = "native" if s.kernel == "auto" and F.prep_native_available() else "opencv"
        return {"tables_index_sha256": tables_sha, "render_config_hash": config_hash(self.config.get("render", {})),
                "render_sampling": sampling, "render_pose_refinement": pose, "render_soft_symmetry": symmetry,
                "render_input_prep": prep}


# --------------------------------------------------------------------------- preview

def write_preview(out_dir: Path, records: list[dict], n: int, cell: int = 128) -> Path | None:
    """``out/preview.png``: one row per item (input as rendered — mirrored when flipped — with
    its landmarks | aligned | each view) for the first `n` OK records."""
    from .io import atomic_write_bytes

    rows, labels = [], []
    reader = OutputReader(out_dir)
    for r in records[:n]:
        try:
            img = imageio.read_image(r["path"])
        except ItemError:
            continue
        if r.get("flipped"):
            img = cv2.flip(img, 1)
        row = [img]
        lab = [f"{'flipped ' if r.get('flipped') else ''}yaw {r.get('input_yaw', 0):.0f}"]
        views = sorted(r.get("views", []), key=lambda v: (v["view"] != VIEW_ALIGNED, v.get("target_yaw") or 0))
        for v in views:
            try:
                row.append(imageio.decode_image(reader.read(v["path"])))
                lab.append(v["view"])
            except (OSError, ItemError, KeyError):
                continue
        rows.append(row)
        labels.append(lab)
    reader.close()
    if not rows:
        return None
    sheet = F.contact_sheet(rows, labels, cell=cell)
    return atomic_write_bytes(Path(out_dir) / "preview.png", imageio.encode_image(sheet, "png"))


# --------------------------------------------------------------------------- command

def _job_items(items: list[Item], run_cfg: dict) -> list[Item]:
    """The items of the shards this process will run (so the landmark index holds only those)."""
    from .shards import plan, shard_bounds

    run = RunSettings.from_config(run_cfg)
    num_shards, todo = plan(len(items), run.num_shards, run.shard_index, run.shard_size)
    bounds = shard_bounds(len(items), num_shards)
    return [it for i in todo for it in items[bounds[i][0]:bounds[i][1]]]


def run(cfg: dict, progress: bool = True) -> dict:
    """``facesynth render``: the whole command on an effective config (see SCHEMA)."""
    from .manifest import read_manifest
    from .runner import run_job

    io_cfg = cfg["io"]
    out = Path(io_cfg["out"])
    settings = RenderSettings.from_config(cfg.get("render"))
    items = read_manifest(io_cfg["manifest"], io_cfg.get("root"))
    check_tables(io_cfg["tables"], settings)  # before any work; each worker loads them itself
    run_cfg = cfg.get("run", {})
    index = None
    if io_cfg.get("landmarks"):
        index = LandmarkIndex.build(_job_items(items, run_cfg), io_cfg["landmarks"], out / "shards")
    elif not any(it.landmarks is not None for it in items):
        raise ConfigError("no landmarks: give io.landmarks (--landmarks: a `facesynth landmarks` output or a "
                          "folder of .pts files) or a landmarks column in the manifest")
    stage = RenderStage(cfg, index)
    summary = run_job(stage, items, out, run_cfg, progress=progress)
    result = summary.to_dict()
    n_prev = int(io_cfg.get("preview") or 0)
    if n_prev:
        p = write_preview(out, summary.records, n_prev)
        if p is not None:
            result["preview"] = str(p)
            result["text"] += f"\ncontact sheet of the first {n_prev} items: {p}"
    return result
