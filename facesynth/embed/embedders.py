"""Face embedders: images (and optionally face boxes) in, one feature vector per image out.

Two embedders behind one `Embedder` interface (config section ``embed``):

- ``dlib-resnet`` (default): dlib's ResNet face model from the ``face-recognition-models``
  package (128-D, trained with a metric loss so cosine/correlation works directly), on a 150x150
  chip aligned with dlib's own 5-point predictor (``get_face_chip``), exactly as dlib prepares
  its training faces. Fully offline. ``embed.engine`` chooses what runs the network: ``auto``
  (default) the same weights converted once to ONNX and run by onnxruntime (else OpenCV DNN),
  see `engine`; ``dlib`` dlib itself (the reference, and the fallback when the fast engine
  cannot load: the reason is logged and recorded in the versions).
- ``onnx``: any ONNX face model through ``cv2.dnn`` (ArcFace-style and friends). Path, input
  size, channel order, layout, per-channel mean/std (in 0-255 pixel units) and the output layer
  are configurable; the face is aligned to the ArcFace 5-point template (eye centres, nose tip,
  mouth corners from dlib's 68-point predictor), to a dlib chip, to the face box, or not at all.

Where the face is: `faces.FaceFinder`. One `Embedder.embed` call puts every image it is given
(and their mirror images, with ``flip``) through the network as one batch.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from ..config import Field, settings_class
from ..digest import file_sha256
from ..errors import ConfigError
from .. import ibug
from .align import CHIP_LAYOUTS, CHIP_SIZE, FivePointAligner, box_of, chip_points, dlib_rect, face_chip, usable_points
from .faces import FACE_MODES, Box, FaceFinder

log = logging.getLogger(__name__)
ENGINES = ("auto", "onnxruntime", "opencv", "dlib")

# ArcFace / InsightFace reference points at 112x112: eye centres, nose tip, mouth corners.
ARCFACE_TEMPLATE_112 = np.array([[38.2946, 51.6963], [73.5318, 51.5014], [56.0252, 71.7366],
                                 [41.5493, 92.3655], [70.7299, 92.2041]], dtype=np.float64)


def arcface_points(points: np.ndarray) -> np.ndarray:
    """ArcFace's 5 points from 68 iBUG points: eye centres, nose tip, mouth corners (float64 (5, 2))."""
    p = np.asarray(points, np.float64)
    return np.stack([p[36:42].mean(0), p[42:48].mean(0), p[30], p[48], p[54]])


def _list_of(n: int, kind=(int, float)):
    def check(v):
        if not isinstance(v, list) or len(v) != n or not all(isinstance(x, kind) and not isinstance(x, bool)
                                                             for x in v):
            return f"must be a list of {n} numbers"
        return None
    return check


EMBED_SCHEMA = {
    "embed": {
        "embedder": Field("dlib-resnet", str, "feature extractor: dlib's 128-D ResNet or an ONNX model",
                          choices=("dlib-resnet", "onnx")),
        "engine": Field("auto", str, "dlib-resnet: what runs the network: auto = dlib's weights converted "
                        "once to ONNX and run by onnxruntime (else OpenCV DNN), falling back to dlib with a "
                        "logged reason; onnxruntime / opencv = that runtime or an error; dlib = dlib itself "
                        "(the reference)", choices=ENGINES),
        "face": Field("auto", str, "where the face is in real images: auto = aligned from the image's 68 "
                      "landmarks (io.landmarks or the manifest's landmarks column), else from those the "
                      "landmarks stage's detector chain finds (manifest box first), else a centred box; "
                      "detect = the detector chain, then the centred box; box = manifest box (centred box if "
                      "absent); center = always the centred box", choices=FACE_MODES),
        "render_face": Field("auto", str, "where the face is in rendered views: auto = aligned from the "
                             "landmarks the render index records (renders from before views recorded them: "
                             "HOG, else the centred box); detect = HOG, then the centred box; center = the "
                             "centred box", choices=FACE_MODES),
        "render_points": Field(68, int, "rendered views aligned from the landmarks their index records "
                               "(render_face auto; dlib-resnet, and onnx with onnx_align chip): 68 = dlib's "
                               "68-point chip of them (the 51 from the brows down), 5 = dlib's 5 of them, as "
                               "real photos are (a 55-75 degree view's far eye corners lie beside the nose: the "
                               "chip zooms onto the near cheek)", choices=CHIP_LAYOUTS),
        "upsample": Field(1, int, "HOG of rendered views without landmarks: upsampling tried when the plain "
                          "detector finds nothing (1 finds faces down to ~40 px; 0 = never)",
                          check=lambda v: None if 0 <= v <= 3 else "must be 0..3"),
        "select": Field("largest", str, "which detection to use when several faces are found",
                        choices=("largest", "center")),
        "center_box": Field(0.45, float, "side of the centred fallback box as a fraction of the "
                            "image's shorter side (LFW 250x250 faces: ~0.45)",
                            check=lambda v: None if 0.05 <= v <= 1.0 else "must be in [0.05, 1]"),
        "render_center_box": Field(0.49, float, "the same for rendered views (the default bake frames "
                                   "the face in ~0.49 of a 224x224 view)",
                                   check=lambda v: None if 0.05 <= v <= 1.0 else "must be in [0.05, 1]"),
        "max_pixels": Field(100_000_000, int, "refuse larger images (decompression bombs)"),
        "flip": Field(True, bool, "average each image's features with those of its mirror image (test-time "
                      "flip augmentation: +0.6% LFW accuracy with dlib-resnet; false saves a chip and a network "
                      "pass per image)"),
        "jitters": Field(0, int, "dlib-resnet: average over this many random jitters (0 = none; > 0 runs on "
                         "dlib: slow)",
                         check=lambda v: None if v >= 0 else "must be >= 0"),
        "chip_padding": Field(0.25, float, "padding of the aligned chip around the 5 landmarks "
                              "(dlib-resnet was trained with 0.25)"),
        "onnx_model": Field(None, str, "onnx: path of the .onnx model", nullable=True),
        "onnx_input_size": Field([112, 112], list, "onnx: network input width, height in pixels",
                                 check=_list_of(2, int)),
        "onnx_channels": Field("rgb", str, "onnx: channel order the model expects", choices=("rgb", "bgr")),
        "onnx_layout": Field("nchw", str, "onnx: input tensor layout", choices=("nchw", "nhwc")),
        "onnx_mean": Field([127.5, 127.5, 127.5], list, "onnx: per-channel mean subtracted (0-255 units, "
                           "in the model's channel order)", check=_list_of(3)),
        "onnx_std": Field([127.5, 127.5, 127.5], list, "onnx: per-channel divisor after the mean",
                          check=_list_of(3)),
        "onnx_output": Field(None, str, "onnx: name of the output tensor to read (default: the "
                             "graph's output)", nullable=True),
        "onnx_align": Field("arcface", str, "onnx: face alignment: arcface = 5-point similarity to the "
                            "ArcFace template; chip = dlib 5-point chip; box = crop of the face box; "
                            "none = the whole image resized", choices=("arcface", "chip", "box", "none")),
    }
}
EmbedSettings = settings_class("embed", EMBED_SCHEMA["embed"])


# --------------------------------------------------------------------------------------------
# embedders


class Embedder:
    """Images in, (N, D) float32 features out. Build with `make_embedder`; load lazily.

    Subclasses implement `_encode(rgbs, boxes, points, layouts) -> (N, D)` for RGB uint8 images,
    their face boxes and their landmarks (or None) with how those align a chip; `embed` adds face
    finding.
    """

    name = "embedder"

    def __init__(self, cfg: dict):
        self.cfg = dict(cfg)
        self.settings = s = EmbedSettings.from_config(cfg)  # the schema's defaults for unset keys
        self.finder = FaceFinder(s.upsample, s.select, s.center_box)
        self.flip = s.flip

    @property
    def dim(self) -> int:
        raise NotImplementedError

    def versions(self) -> dict:
        """Identifiers of the model files (sha256), for done.json and the report."""
        return {}

    def embed(self, images: Sequence[np.ndarray], boxes: Sequence[Box | None] | None = None,
              face: str | Sequence[str] = "auto", center: float | None | Sequence[float | None] = None,
              points: Sequence[np.ndarray | None] | None = None,
              layout: int | Sequence[int] = 5) -> tuple[np.ndarray, list[str]]:
        """Features of several images, all through the network as one batch.

        Args:
            images: uint8 BGR images (H, W, 3), any sizes.
            boxes: per-image face box (x, y, w, h) px or None (e.g. from an IJB-A manifest).
            face: face mode (FACE_MODES) of every image, or one per image (images without
                `points`).
            center: fraction of the centred fallback box (None: the ``center_box`` setting),
                for every image or one per image.
            points: per image its 68 iBUG landmarks, float (68, 2) px, or None: the face is
                aligned from them and not searched for.
            layout: how `points` align a chip (`align.chip_points`: 5 or 68), for every image or
                one per image.
        Returns:
            ((N, D) float32 features, per image how the face was found: "landmarks" | "box" |
            "hog" | "center").
        """
        n = len(images)
        boxes = [None] * n if boxes is None else list(boxes)
        faces = [face] * n if isinstance(face, str) else list(face)
        centers = list(center) if isinstance(center, (list, tuple)) else [center] * n
        points = [None] * n if points is None else [usable_points(p) for p in points]
        layouts = [layout] * n if isinstance(layout, int) else list(layout)
        if not len(boxes) == len(faces) == len(centers) == len(points) == len(layouts) == n:
            raise ValueError(f"{n} images but {len(boxes)} boxes, {len(faces)} face modes, {len(centers)} "
                             f"centres, {len(points)} point sets, {len(layouts)} layouts")
        if any(lay not in CHIP_LAYOUTS for lay in layouts):
            raise ValueError(f"chip layouts {sorted(set(layouts))}: expected values of {CHIP_LAYOUTS}")
        rgbs, found, hows = [], [], []
        for img, box, mode, c, pts in zip(images, boxes, faces, centers, points):
            rgb = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
            if pts is not None:
                b, how = box_of(pts), "landmarks"
            else:
                b, how = self.finder.find(rgb, box, mode, c)
            rgbs.append(rgb)
            found.append(b)
            hows.append(how)
        if not rgbs:
            return np.zeros((0, self.dim), np.float32), []
        if not self.flip:
            return np.asarray(self._encode(rgbs, found, points, layouts), dtype=np.float32), hows
        # the mirror image with the mirrored box and points (no second detection), in the same batch
        mirrored = [np.ascontiguousarray(r[:, ::-1]) for r in rgbs]
        mboxes = [(r.shape[1] - x - w, y, w, h) for r, (x, y, w, h) in zip(rgbs, found)]
        mpoints = [None if p is None else ibug.flip_landmarks(p, r.shape[1]) for r, p in zip(rgbs, points)]
        X = np.asarray(self._encode(rgbs + mirrored, found + mboxes, points + mpoints, layouts + layouts),
                       dtype=np.float64)
        return ((X[:n] + X[n:]) / 2.0).astype(np.float32), hows

    def _encode(self, rgbs: list[np.ndarray], boxes: list[Box], points: list[np.ndarray | None],
                layouts: list[int]) -> np.ndarray:
        """(N, D) features of RGB images, each aligned from its 68 points (by its layout, 5 or 68:
        `align.chip_points`) or found in its box."""
        raise NotImplementedError


class DlibResNetEmbedder(Embedder):
    """dlib's ResNet (``dlib_face_recognition_resnet_model_v1.dat``) on 5-point-aligned chips,
    run by the engine ``embed.engine`` chooses (`load_engine`)."""

    name = "dlib-resnet"
    CHIP_SIZE = CHIP_SIZE  # the network's input size

    def __init__(self, cfg: dict):
        super().__init__(cfg)
        import face_recognition_models as frm

        self.model_path = Path(frm.face_recognition_model_location())
        self.jitters = self.settings.jitters
        self.padding = self.settings.chip_padding
        self.aligner = FivePointAligner(size=self.CHIP_SIZE, padding=self.padding)
        self.sp_path = self.aligner.path
        self.engine, self.engine_note = load_engine(self.settings.engine, self.jitters)
        self._dlib_net = None

    @property
    def dim(self) -> int:
        return 128

    @property
    def _net(self):
        """dlib's own network (loaded on first use: the reference and the fallback)."""
        if self._dlib_net is None:
            import dlib

            self._dlib_net = dlib.face_recognition_model_v1(str(self.model_path))
        return self._dlib_net

    @property
    def engine_name(self) -> str:
        return self.engine.backend if self.engine is not None else "dlib"

    def versions(self) -> dict:
        v = {"embedder": self.name, "model_sha256": file_sha256(self.model_path),
             "shape_predictor_sha256": file_sha256(self.sp_path), "engine": self.engine_name}
        if self.engine is not None:
            v.update(self.engine.versions())
        if self.engine_note:
            v["engine_note"] = self.engine_note
        return v

    def chips(self, rgbs: list[np.ndarray], boxes: list[Box], points: list[np.ndarray | None] | None = None,
              layouts: list[int] | None = None) -> list[np.ndarray]:
        """150x150 RGB chips: from each image's 68 points where given (`align.chip_points` by its
        layout, 5 by default), else aligned on dlib's 5 landmarks predicted inside its box."""
        points = [None] * len(rgbs) if points is None else points
        layouts = [5] * len(rgbs) if layouts is None else layouts
        return [self.aligner.chips([r], [b])[0] if p is None else
                face_chip(r, chip_points(p, lay), self.CHIP_SIZE, self.padding)
                for r, b, p, lay in zip(rgbs, boxes, points, layouts)]

    def descriptors(self, chips: Sequence[np.ndarray]) -> np.ndarray:
        """(N, 128) float32 descriptors of aligned chips, all in one batch."""
        if not len(chips):
            return np.zeros((0, 128), np.float32)
        if self.engine is not None:
            return self.engine.embed_chips(np.asarray(chips))
        descs = self._net.compute_face_descriptor(list(chips), self.jitters)
        return np.array([np.asarray(d) for d in descs], dtype=np.float32)

    def _encode(self, rgbs: list[np.ndarray], boxes: list[Box], points: list[np.ndarray | None],
                layouts: list[int]) -> np.ndarray:
        return self.descriptors(self.chips(rgbs, boxes, points, layouts))


_ENGINES: dict[tuple, tuple] = {}  # (engine setting, jitters > 0) -> (engine or None, note), per process


def load_engine(setting: str, jitters: int = 0):
    """The fast engine for ``embed.engine`` = `setting`, or None for dlib (cached per process).

    Returns:
        (ResNetEngine or None, note): the note says why dlib runs although the setting is
        ``auto`` ("" otherwise); the reason is also logged as a warning, once.
    Raises:
        ConfigError for an unknown setting, for jitters with an explicit fast engine, or when an
        explicitly named runtime cannot load.
    """
    if setting not in ENGINES:
        raise ConfigError(f"embed.engine: unknown engine {setting!r} (expected {', '.join(ENGINES)})")
    key = (setting, jitters > 0)
    if key in _ENGINES:
        return _ENGINES[key]
    from .engine import EngineUnavailable, ResNetEngine

    engine, note = None, ""
    if setting == "dlib":
        pass
    elif jitters > 0:
        if setting != "auto":
            raise ConfigError(f"embed.jitters {jitters}: random jitters run on dlib only; set embed.engine to "
                              "auto or dlib")
        note = "embed.jitters > 0 runs on dlib (its own random jitter)"
    else:
        try:
            engine = ResNetEngine(setting)
        except EngineUnavailable as e:
            if setting != "auto":
                raise ConfigError(f"embed.engine {setting}: cannot load the converted network: {e}") from None
            note = f"fast engine unavailable, using dlib: {e}"
    if note:
        log.warning("dlib-resnet: %s", note)
    _ENGINES[key] = (engine, note)
    return engine, note


def engine_versions(cfg: dict) -> dict:
    """``engine`` (what runs the network: onnxruntime | opencv | dlib) and its model checksum /
    fallback note for an ``embed`` section; {} for embedders other than dlib-resnet."""
    s = EmbedSettings.from_config(cfg)
    if s.embedder != "dlib-resnet":
        return {}
    engine, note = load_engine(s.engine, s.jitters)
    v = engine.versions() if engine is not None else {"engine": "dlib"}
    return {**v, "engine_note": note} if note else v


def resolved_embed_config(cfg: dict) -> dict:
    """`cfg` with ``engine: auto`` replaced by the engine that runs here, so that the feature
    cache key names it and every worker runs the same one."""
    if EmbedSettings.from_config(cfg).embedder != "dlib-resnet":
        return dict(cfg)
    return {**cfg, "engine": engine_versions(cfg)["engine"]}


class OnnxEmbedder(Embedder):
    """Any ONNX face model run with OpenCV's dnn module (CPU)."""

    name = "onnx"

    def __init__(self, cfg: dict):
        super().__init__(cfg)
        s = self.settings
        path = s.onnx_model
        if not path:
            raise ConfigError("embed.onnx_model is required with embed.embedder: onnx")
        self.model_path = Path(path)
        if not self.model_path.is_file():
            raise ConfigError(f"embed.onnx_model: no such file {self.model_path}")
        try:
            self._net = cv2.dnn.readNetFromONNX(str(self.model_path))
        except cv2.error as e:
            raise ConfigError(f"embed.onnx_model {self.model_path}: OpenCV cannot load it ({e})") from None
        self.size = tuple(int(v) for v in s.onnx_input_size)
        self.rgb = s.onnx_channels == "rgb"
        self.nhwc = s.onnx_layout == "nhwc"
        self.mean = np.asarray(s.onnx_mean, np.float32)
        self.std = np.asarray(s.onnx_std, np.float32)
        if np.any(self.std == 0):
            raise ConfigError("embed.onnx_std: values must be non-zero")
        self.output = s.onnx_output or None
        self.align = s.onnx_align
        self.padding = s.chip_padding
        self._sp = None
        self._dim: int | None = None
        self._batch_fails = False

    @property
    def dim(self) -> int:
        if self._dim is None:
            self._dim = int(self._forward(np.zeros((1, self.size[1], self.size[0], 3), np.uint8)).shape[1])
        return self._dim

    def versions(self) -> dict:
        return {"embedder": self.name, "model_sha256": file_sha256(self.model_path)}

    def _predictor(self):
        if self._sp is None:
            import dlib
            import face_recognition_models as frm

            loc = (frm.pose_predictor_model_location() if self.align == "arcface"
                   else frm.pose_predictor_five_point_model_location())
            self._sp = dlib.shape_predictor(loc)
        return self._sp

    def crop(self, rgb: np.ndarray, box: Box, points: np.ndarray | None = None, layout: int = 5) -> np.ndarray:
        """The model's input crop (H, W, 3) RGB uint8 for one face, per ``onnx_align``, from
        its 68 `points` when given (``chip``: by `layout`, `align.chip_points`; ``arcface``: its
        5 points), else from dlib's predictor inside `box`."""
        w, h = self.size
        if self.align == "none":
            return cv2.resize(rgb, (w, h), interpolation=cv2.INTER_AREA)
        if self.align == "box":
            x, y, bw, bh = box
            src = np.float32([[x, y], [x + bw, y], [x, y + bh]])
            dst = np.float32([[0, 0], [w, 0], [0, h]])
            return cv2.warpAffine(rgb, cv2.getAffineTransform(src, dst), (w, h), flags=cv2.INTER_LINEAR,
                                  borderMode=cv2.BORDER_REPLICATE)
        if self.align == "chip":
            if points is not None:
                chip = face_chip(rgb, chip_points(points, layout), max(w, h), self.padding)
            else:
                import dlib

                chip = dlib.get_face_chip(rgb, self._predictor()(rgb, dlib_rect(box)), size=max(w, h),
                                          padding=self.padding)
            return cv2.resize(chip, (w, h)) if w != h else chip
        if points is not None:
            p = np.asarray(points, np.float64)
        else:
            shape = self._predictor()(rgb, dlib_rect(box))
            p = np.array([[shape.part(i).x, shape.part(i).y] for i in range(68)], np.float64)
        five = arcface_points(p)
        dst = ARCFACE_TEMPLATE_112 * np.array([w / 112.0, h / 112.0])
        m, _ = cv2.estimateAffinePartial2D(five, dst, method=cv2.LMEDS)
        if m is None:  # degenerate landmarks: fall back to the box crop
            x, y, bw, bh = box
            m = cv2.getAffineTransform(np.float32([[x, y], [x + bw, y], [x, y + bh]]),
                                       np.float32([[0, 0], [w, 0], [0, h]]))
        return cv2.warpAffine(rgb, m, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)

    def _forward(self, crops_rgb: np.ndarray) -> np.ndarray:
        """(N, H, W, 3) uint8 RGB crops -> (N, D) float32 network outputs."""
        x = crops_rgb.astype(np.float32)
        if not self.rgb:
            x = x[..., ::-1]
        x = (x - self.mean) / self.std
        if not self.nhwc:
            x = x.transpose(0, 3, 1, 2)
        self._net.setInput(np.ascontiguousarray(x))
        out = self._net.forward(self.output) if self.output else self._net.forward()
        return np.asarray(out, np.float32).reshape(len(crops_rgb), -1)

    def _encode(self, rgbs: list[np.ndarray], boxes: list[Box], points: list[np.ndarray | None],
                layouts: list[int]) -> np.ndarray:
        crops = np.stack([self.crop(rgb, box, p, lay) for rgb, box, p, lay in zip(rgbs, boxes, points, layouts)])
        if len(crops) > 1 and not self._batch_fails:
            try:
                return self._forward(crops)
            except cv2.error:  # a model exported with a fixed batch of 1
                self._batch_fails = True
        return np.concatenate([self._forward(c[None]) for c in crops])

    def check(self) -> None:
        """Run one blank crop through the network; ConfigError naming the setting that fails."""
        try:
            _ = self.dim
        except cv2.error as e:
            msg = str(e).strip().splitlines()[-1] if str(e).strip() else str(e)
            hint = (f"embed.onnx_output {self.output!r} (use a tensor name of the graph)" if self.output
                    else f"embed.onnx_input_size {list(self.size)} / onnx_layout")
            raise ConfigError(f"embed.onnx_model {self.model_path}: forward pass failed; check {hint}: "
                              f"{msg}") from None


def check_embed_config(cfg: dict) -> None:
    """Fail before any work on an unusable embedder setting (ONNX: loads the model and runs
    one blank input); dlib-resnet needs nothing (its files come with the package)."""
    if EmbedSettings.from_config(cfg).embedder == "onnx":
        OnnxEmbedder(cfg).check()


def make_embedder(cfg: dict) -> Embedder:
    """The embedder of an ``embed`` config section (heavy: loads the model)."""
    kind = EmbedSettings.from_config(cfg).embedder
    if kind == "dlib-resnet":
        return DlibResNetEmbedder(cfg)
    if kind == "onnx":
        return OnnxEmbedder(cfg)
    raise ConfigError(f"embed.embedder: unknown embedder {kind!r} (expected dlib-resnet or onnx)")
