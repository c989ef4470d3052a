"""Engines: one interface for batched multimodal chat generation and choice scoring.

``build_engine(model_config)`` returns the engine a :class:`~selfrevision.config.ModelConfig`
names; the loop, the judge and the data pipeline only ever talk to :class:`Engine`.
"""

from selfrevision.engines.base import (
    ChatRequest,
    ChoiceScores,
    DelegatingEngine,
    Engine,
    EngineError,
    Generation,
    SamplingParams,
    derive_seed,
    gather_or_cancel,
    image_part,
    images_in,
    text_part,
    user_message,
)
from selfrevision.engines.registry import build_engine

__all__ = [
    "ChatRequest",
    "ChoiceScores",
    "DelegatingEngine",
    "Engine",
    "EngineError",
    "Generation",
    "SamplingParams",
    "build_engine",
    "derive_seed",
    "gather_or_cancel",
    "image_part",
    "images_in",
    "text_part",
    "user_message",
]
