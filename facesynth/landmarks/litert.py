"""The LiteRT runtime (``ai-edge-litert``) for the MediaPipe models, one thread per process."""

from __future__ import annotations

from pathlib import Path

from ..errors import ConfigError


def open_model(model_path: str | Path, what: str):
    """(interpreter, input tensor index, {last dimension of an output: its tensor index}) of a
    .tflite model; `what` names the setting that needs it in the error if LiteRT is missing."""
    try:
        from ai_edge_litert.interpreter import Interpreter
    except ImportError as e:  # pragma: no cover - a hard dependency
        raise ConfigError(f"{what} needs ai-edge-litert (pip install ai-edge-litert): {e}")
    interpreter = Interpreter(str(model_path), num_threads=1)
    interpreter.allocate_tensors()
    outputs = {int(o["shape"][-1]): o["index"] for o in interpreter.get_output_details()}
    return interpreter, interpreter.get_input_details()[0]["index"], outputs
