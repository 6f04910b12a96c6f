"""Closed-loop evaluation of a policy (any callable observations -> actions): batched rollouts
and their metrics (:mod:`.rollout`, :mod:`.report`), the push and fallen-start recovery tests
(:mod:`.recovery`), the recovery probe run during training (:mod:`.probe`) and sim-to-sim of an
exported ONNX policy in plain MuJoCo (:mod:`.sim2sim`).

Imports: ``motionlib``, ``trainer.torch_math``, ``trainer.physics`` and ``trainer.env`` only
(never ``rl``: evaluating a checkpoint, which reads it through ``rl``, is
:mod:`stubborn.trainer.evaluate`).
"""
