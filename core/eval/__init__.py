"""Text-motion evaluation: a contrastive evaluator (`core.eval.evaluator`, trained by
`core.eval.train_evaluator`) and the paper's metrics (`core.eval.metrics`: R-precision, FID,
multimodal distance, diversity, repeated with 95% intervals).

Nothing is imported here, so the NumPy-only metrics load without JAX.
"""
