"""Segmentation engines: an image is encoded once, then point (and box) prompts are answered cheaply.

``base`` holds the interface every family implements; ``sam_onnx`` the ONNX SAM / SAM2 families,
``classical`` the OpenCV fallback, ``cache`` the embedding cache, ``factory`` the command-line
choice between them. Points are continuous image coordinates of the view (pixel ``(ix, iy)`` has
its centre at ``(ix + 0.5, iy + 0.5)``).
"""
from .base import (
                   LONG_SIDE,
                   LOW_RES,
                   MASK_THRESHOLD,
                   PIXEL_MEAN,
                   PIXEL_STD,
                   SAM2_DECODER_INPUTS,
                   SAM2_ENCODER_OUTPUTS,
                   SAM2_MEAN,
                   SAM2_STD,
                   SAM_DECODER_INPUTS,
                   Embedding,
                   Engine,
                   EngineError,
                   Prediction,
                   file_sha256,
                   image_sha256,
                   resized_shape,
)
from .cache import EmbeddingCache
from .classical import ClassicalEngine
from .factory import find_models, make_engine
from .sam_onnx import OnnxSamEngine, detect_family

__all__ = ["LONG_SIDE", "LOW_RES", "MASK_THRESHOLD", "PIXEL_MEAN", "PIXEL_STD", "SAM2_DECODER_INPUTS",
           "SAM2_ENCODER_OUTPUTS", "SAM2_MEAN", "SAM2_STD", "SAM_DECODER_INPUTS", "ClassicalEngine",
           "Embedding", "EmbeddingCache", "Engine", "EngineError", "OnnxSamEngine", "Prediction",
           "detect_family", "file_sha256", "find_models", "image_sha256", "make_engine",
           "resized_shape"]
