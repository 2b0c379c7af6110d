"""Deployment: the recovery model for edge runtimes (ONNX export, :mod:`mdrc_rl.serving.onnx_export`)."""
