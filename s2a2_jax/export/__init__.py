"""Export to PyTorch for the robot.

* :mod:`s2a2_jax.export.twins`: torch twins of the policies, one module per policy plus the
  shared layers and the runtime (imports only torch and numpy);
* :mod:`s2a2_jax.export.convert`: checkpoint -> ``model.safetensors``, ``config.json``,
  ``norm_stats.json``, ``policy.pt`` (TorchScript), ``policy.onnx`` (needs jax);
* :mod:`s2a2_jax.export.runner`: ``S2A2Policy.from_exported(dir)`` with ``reset()`` and
  ``select_action(obs)`` for the robot.

Nothing is imported here, so ``import s2a2_jax.export`` stays free of torch and jax.
"""
