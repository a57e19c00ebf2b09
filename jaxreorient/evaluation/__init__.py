"""Batch evaluation of Algorithm 1 over many object poses (:mod:`.evaluate`), sharded over devices
and processes, with an optional pose-estimation error model (:mod:`.error_model`)."""

from jaxreorient.evaluation.error_model import ErrorModel
from jaxreorient.evaluation.evaluate import (
    Outcome,
    PoseEvaluation,
    StabilityCheck,
    default_chunk_size,
    evaluate_chunks,
    evaluate_poses,
    initialize_distributed,
    levels_covering,
    num_chunks,
    pose_key,
    process_chunks,
    sweep_config,
)

__all__ = [
    "ErrorModel",
    "Outcome",
    "PoseEvaluation",
    "StabilityCheck",
    "default_chunk_size",
    "evaluate_chunks",
    "evaluate_poses",
    "initialize_distributed",
    "levels_covering",
    "num_chunks",
    "pose_key",
    "process_chunks",
    "sweep_config",
]
