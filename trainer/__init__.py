"""stubborn.trainer: PPO motion tracking of the G1 on MuJoCo, in subpackages by pipeline stage.

    torch_math   quaternion and yaw-frame maths (torch), used by every stage
    physics/     the PhysicsBackend interface, MuJoCo CPU and MuJoCo Warp backends, picking one
    env/         the tracking env (rsl-rl VecEnv) and its terms, reference, randomization, config
    eval/        closed-loop rollouts, metrics, recovery tests and probe, sim2sim
    rl/          TrainCfg, rsl-rl runner and PPO, checkpoints, distributed runs, ONNX export
    train, evaluate, config   entry points (what the CLI calls) and the run's configuration

Import rule: each stage imports only the stages listed above it
(torch_math < physics < env < eval < rl < train / evaluate / config), plus ``motionlib``; nothing
imports a stage below it back, and nothing here imports ``retarget`` or ``cli``. ``rl`` sits above
``eval`` because training runs the evaluation's recovery probe; evaluating a checkpoint reads
it through ``rl`` and so lives at the top (:mod:`.evaluate`).
"""
