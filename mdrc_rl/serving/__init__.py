"""Deployment: the recovery between the field's sensors and its signal controller, as a service.

- :mod:`~mdrc_rl.serving.plan`: signal plans and the check every recommended phase passes (``PlanGuard``);
- :mod:`~mdrc_rl.serving.pipeline`: one cycle in process (readings -> defense -> controller -> plan check);
- :mod:`~mdrc_rl.serving.app`: ``mdrc serve``, the pipeline behind HTTP/JSON with deadlines, fallbacks and metrics;
- :mod:`~mdrc_rl.serving.field`: ``mdrc field``, SUMO as the field device over the network;
- :mod:`~mdrc_rl.serving.log_field`: a real controller log as the field, open loop (the soak's ``--log-field``);
- :mod:`~mdrc_rl.serving.onnx_export`: ``mdrc export --format onnx``, the recovery model for edge runtimes.
"""
