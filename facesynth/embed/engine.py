"""The fast CPU engine for dlib's face ResNet: the same weights, converted once, run by a runtime.

`converted_model` turns dlib's ``dlib_face_recognition_resnet_model_v1.dat`` into an ONNX
model (`dlib_resnet.face_resnet_onnx`) at first use and caches it under
``$FACESYNTH_CACHE/dlib-resnet/`` beside a JSON record of the source's sha256, the converter's
(a digest of its source files) and the ONNX file's own sha256. A cache whose record does not
match (another source file, another converter, a truncated or edited model) is rebuilt; writes are atomic, so workers
converting at once never see a partial file.

`ResNetEngine` runs that model with onnxruntime (one intra-op thread) or OpenCV's DNN module
(``cv2.setNumThreads(1)`` as the runner sets it): aligned 150x150 RGB chips in, dlib's 128-D
descriptors out, in batches of at most `MAX_BATCH` chips. onnxruntime comes first: on this
network it is about twice as fast as OpenCV DNN (``scripts/bench_evaluate.py`` measures both
against dlib in one run); both agree with dlib to float rounding.
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
from pathlib import Path

import numpy as np

from ..digest import file_sha256 as _sha256
from ..errors import FacesynthError
from .align import CHIP_SIZE
from . import dlib_format, dlib_resnet, onnx_proto
from .dlib_format import read_dlib_net
from .dlib_resnet import FACE_RESNET, INPUT, OUTPUT, face_resnet_onnx

BACKENDS = ("onnxruntime", "opencv")
MAX_BATCH = 32  # chips per forward pass (bounds the activations' memory, ~25 MB at 32)
DIM = FACE_RESNET[-1][1]  # descriptor length: the outputs of the fc layer (128)


class EngineUnavailable(FacesynthError):
    """The fast engine cannot run here (runtime missing, model unconvertible); says why."""


@functools.lru_cache(maxsize=1)
def converter_version() -> str:
    """sha256 (16 hex digits) of the converter's own source files: any change to the reader or
    the graph makes older cached conversions stale, with no version number to forget."""
    h = hashlib.sha256()
    for mod in (dlib_format, dlib_resnet, onnx_proto):
        h.update(Path(mod.__file__).read_bytes())
    return h.hexdigest()[:16]


def dlib_model_path() -> Path:
    """dlib's ResNet file from the ``face-recognition-models`` package."""
    import face_recognition_models as frm

    return Path(frm.face_recognition_model_location())


def converted_model(source: str | os.PathLike | None = None, cache: str | os.PathLike | None = None
                    ) -> tuple[Path, dict]:
    """The cached ONNX conversion of `source` (default: dlib's ResNet), built if missing or stale.

    Args:
        source: dlib ``.dat`` network file.
        cache: folder of the converted models (default ``$FACESYNTH_CACHE/dlib-resnet``).
    Returns:
        (path of the .onnx file, its record: source, source_sha256, onnx_sha256, converter).
    Raises:
        DlibFormatError when the file is not the dlib face ResNet; OSError on I/O failure.
    """
    from ..io import atomic_write_bytes, atomic_write_text
    from ..model import cache_dir

    src = Path(source) if source is not None else dlib_model_path()
    folder = Path(cache) if cache is not None else cache_dir() / "dlib-resnet"
    src_sha = _sha256(src)
    onnx_path = folder / f"{src.stem}-{src_sha[:16]}.onnx"
    record_path = onnx_path.with_suffix(".json")
    want = {"source": src.name, "source_sha256": src_sha, "converter": converter_version()}
    try:
        record = json.loads(record_path.read_text())
        if ({k: record.get(k) for k in want} == want and onnx_path.is_file()
                and _sha256(onnx_path) == record.get("onnx_sha256")):
            return onnx_path, record
    except (OSError, ValueError):
        pass  # missing or unreadable record: convert
    data, record = convert(src, src_sha)
    atomic_write_bytes(onnx_path, data)
    atomic_write_text(record_path, json.dumps(record, indent=1, sort_keys=True) + "\n")
    return onnx_path, record


def convert(source: Path, source_sha256: str | None = None) -> tuple[bytes, dict]:
    """(ONNX bytes, record) of a dlib face ResNet file, not cached."""
    data = face_resnet_onnx(read_dlib_net(source), str(source))
    return data, {"source": source.name, "source_sha256": source_sha256 or _sha256(source),
                  "converter": converter_version(), "onnx_sha256": hashlib.sha256(data).hexdigest()}


class ResNetEngine:
    """dlib's face ResNet on a fast runtime.

    Args:
        backend: ``onnxruntime``, ``opencv`` or ``auto`` (onnxruntime, else OpenCV).
        source, cache: as for `converted_model`.
    Raises:
        EngineUnavailable naming the reason when no backend can load the converted model.
    """

    def __init__(self, backend: str = "auto", source: str | os.PathLike | None = None,
                 cache: str | os.PathLike | None = None):
        if backend not in ("auto", *BACKENDS):
            raise ValueError(f"unknown engine backend {backend!r} (expected auto, {', '.join(BACKENDS)})")
        self.note = ""
        try:
            try:
                path, self.record = converted_model(source, cache)
                self._model: str | bytes = str(path)
            except OSError as e:  # e.g. a read-only cache folder: convert in memory (every time)
                self._model, self.record = convert(Path(source) if source is not None else dlib_model_path())
                self.note = f"converted in memory, not cached ({e})"
        except (FacesynthError, OSError) as e:
            raise EngineUnavailable(f"cannot convert dlib's ResNet: {e}") from None
        reasons = []
        for name in (BACKENDS if backend == "auto" else (backend,)):
            try:
                self._run = getattr(self, f"_load_{name}")()
                self.backend = name
                break
            except Exception as e:  # noqa: BLE001 - any load failure is a reason to try the next
                text = str(e).strip()
                reasons.append(f"{name}: {type(e).__name__}: {text.splitlines()[-1] if text else 'failed'}")
        else:
            raise EngineUnavailable("; ".join(reasons))

    def _load_onnxruntime(self):
        import onnxruntime as ort

        so = ort.SessionOptions()
        so.intra_op_num_threads = 1  # one thread per worker, like the rest of the pipeline
        so.inter_op_num_threads = 1
        so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        so.log_severity_level = 3
        sess = ort.InferenceSession(self._model, so, providers=["CPUExecutionProvider"])
        return lambda x: sess.run([OUTPUT], {INPUT: x})[0]

    def _load_opencv(self):
        import cv2

        model = self._model
        net = cv2.dnn.readNetFromONNX(model if isinstance(model, str) else np.frombuffer(model, np.uint8))

        def run(x):
            net.setInput(x)
            return net.forward(OUTPUT)
        return run

    def versions(self) -> dict:
        v = {"engine": self.backend, "engine_model_sha256": self.record["onnx_sha256"],
             "engine_converter": self.record["converter"]}
        return {**v, "engine_cache": self.note} if self.note else v

    def embed_chips(self, chips: np.ndarray | list) -> np.ndarray:
        """(N, 150, 150, 3) uint8 RGB aligned chips -> (N, 128) float32 descriptors (dlib's).

        Chips as `align.face_chip` / `align.FivePointAligner` make them (dlib's get_face_chip).
        """
        chips = np.asarray(chips)
        if chips.ndim != 4 or chips.shape[1:] != (CHIP_SIZE, CHIP_SIZE, 3):
            raise ValueError(f"expected (N, {CHIP_SIZE}, {CHIP_SIZE}, 3) RGB chips, got {chips.shape}")
        out = np.zeros((len(chips), DIM), np.float32)
        for s in range(0, len(chips), MAX_BATCH):
            x = np.ascontiguousarray(chips[s:s + MAX_BATCH].transpose(0, 3, 1, 2), dtype=np.float32)
            out[s:s + len(x)] = self._run(x)
        return out
