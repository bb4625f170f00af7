"""The engine API under its historical name: ``annotate.engine`` re-exports ``annotate.engines``."""
from .engines import (
                      LONG_SIDE,
                      LOW_RES,
                      PIXEL_MEAN,
                      PIXEL_STD,
                      ClassicalEngine,
                      Embedding,
                      EmbeddingCache,
                      Engine,
                      EngineError,
                      OnnxSamEngine,
                      Prediction,
                      detect_family,
                      file_sha256,
                      find_models,
                      image_sha256,
                      make_engine,
                      resized_shape,
)

__all__ = ["LONG_SIDE", "LOW_RES", "PIXEL_MEAN", "PIXEL_STD", "ClassicalEngine", "Embedding",
           "EmbeddingCache", "Engine", "EngineError", "OnnxSamEngine", "Prediction", "detect_family",
           "file_sha256", "find_models", "image_sha256", "make_engine", "resized_shape"]
