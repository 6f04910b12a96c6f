"""PPO training of the tracking policy on rsl-rl: the run's configuration (:mod:`.config`,
:class:`TrainCfg`), the runner with its PPO subclass and logger (:mod:`.runner`), checkpoints
(:mod:`.checkpoint`), multi-process runs (:mod:`.distributed`) and ONNX export (:mod:`.export`).

Imports: ``motionlib``, ``trainer.torch_math``, ``trainer.physics``, ``trainer.env`` and, for the
recovery probe's configuration section, ``trainer.eval.recovery``; never the entry points
(``trainer.train``, ``trainer.evaluate``).
"""
