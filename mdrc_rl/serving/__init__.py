"""Deployment: the recovery model for edge runtimes (ONNX export, :mod:`mdrc_rl.serving.onnx_export`) and the
signal-plan check every recommended phase passes (:mod:`mdrc_rl.serving.plan`)."""
