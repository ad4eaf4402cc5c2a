"""Oracles behind one interface (:mod:`.base`): simulator, VLM, human."""

from .base import (
                   CONFIDENCES,
                   Crop,
                   Label,
                   Oracle,
                   OracleCannotAnswer,
                   OracleChain,
                   OracleError,
                   OracleUnavailable,
                   Proposal,
                   Usage,
                   gate,
)

__all__ = ["CONFIDENCES", "Crop", "Label", "Oracle", "OracleCannotAnswer", "OracleChain", "OracleError",
           "OracleUnavailable", "Proposal", "Usage", "gate"]
