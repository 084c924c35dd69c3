"""Evaluation: metrics (MPJPE, PA-MPJPE, PCK), protocols, `egopose evaluate`, results reports and figures."""
