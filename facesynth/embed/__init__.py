"""Face embedding: where the face is, aligned chips, and the networks that embed them.

Modules: `faces` (face boxes), `align` (dlib's 5-point chips, or chips from given 5/68
points), `embedders` (the ``embed`` config section and the `Embedder` backends), `engine`
(dlib's ResNet converted once to ONNX and run fast: `ResNetEngine`), `dlib_format` (reader of
dlib's serialization), `dlib_resnet` (the network's layout and its ONNX graph), `onnx_proto`
(a minimal ONNX writer).

For code that has its own aligned chips or landmarks (e.g. recognition on top of renders):

    from facesynth.embed import ResNetEngine, face_chip
    engine = ResNetEngine()                       # converts and caches on first use
    X = engine.embed_chips([face_chip(rgb, points_5_or_68)])   # (N, 128), dlib's descriptors
"""

from .align import CHIP_PADDING, CHIP_SIZE, FivePointAligner, face_chip
from .dlib_format import DlibFormatError, read_dlib_net
from .embedders import (
    ARCFACE_TEMPLATE_112,
    EMBED_SCHEMA,
    ENGINES,
    EmbedSettings,
    DlibResNetEmbedder,
    Embedder,
    OnnxEmbedder,
    check_embed_config,
    engine_versions,
    file_sha256,
    load_engine,
    make_embedder,
    resolved_embed_config,
)
from .engine import EngineUnavailable, ResNetEngine, converted_model
from .faces import FACE_MODES, Box, FaceFinder, center_box

__all__ = [
    "ARCFACE_TEMPLATE_112", "CHIP_PADDING", "CHIP_SIZE", "EMBED_SCHEMA", "ENGINES", "FACE_MODES", "Box",
    "DlibFormatError", "DlibResNetEmbedder", "EmbedSettings", "Embedder", "EngineUnavailable", "FaceFinder", "FivePointAligner",
    "OnnxEmbedder", "ResNetEngine", "center_box", "check_embed_config", "converted_model", "engine_versions",
    "face_chip", "file_sha256", "load_engine", "make_embedder", "read_dlib_net", "resolved_embed_config",
]
