"""Configuration: YAML files in ``conf/``, ``key=value`` overrides, pydantic validation."""

from selfrevision.config.loader import load_config, parse_overrides
from selfrevision.config.schema import (
    EngineSettings,
    JobConfig,
    ModelConfig,
    MultiModelJobConfig,
    StrictModel,
    WandbConfig,
)

__all__ = [
    "EngineSettings",
    "JobConfig",
    "ModelConfig",
    "MultiModelJobConfig",
    "StrictModel",
    "WandbConfig",
    "load_config",
    "parse_overrides",
]
