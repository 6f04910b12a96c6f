"""Multi-process training (trainer/distributed.py) on the CPU: two gloo ranks, as torchrun
starts them, and the deferred AdpS reduction."""

from __future__ import annotations

import socket

import torch
import torch.multiprocessing as mp

from stubborn.trainer.rl.distributed import Rank, rank_device
from tests.fixtures.libraries import write_library
from tests.fixtures.training import tiny_cfg


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _rank_main(rank: int, world: int, port: int, lib: str, run_dir: str, out: str) -> None:
    import os

    os.environ.update(
        MASTER_ADDR="127.0.0.1",
        MASTER_PORT=str(port),
        WORLD_SIZE=str(world),
        RANK=str(rank),
        LOCAL_RANK=str(rank),
    )
    torch.set_num_threads(1)
    from stubborn.trainer.rl import distributed
    from stubborn.trainer.train import train

    cfg = tiny_cfg(lib, run_dir, max_iterations=1, num_steps_per_env=24)
    cfg.env.nthread = 1
    runner = train(cfg)
    env = runner.env
    torch.save(
        {
            "actor": runner.alg.actor.state_dict(),
            "critic": runner.alg.critic.state_dict(),
            "weights": env.sampler.weights.clone(),
            "start_frames": env.start_frame.clone(),
            "qpos": env.backend.qpos.clone(),
        },
        f"{out}/rank{rank}.pt",
    )
    distributed.shutdown()


def test_two_ranks_end_an_update_with_the_same_weights(tmp_path):
    """Each rank its own envs and seed; after one PPO update the networks and the AdpS weights
    are the same on both ranks, and only rank 0 wrote outputs."""
    lib = write_library(tmp_path / "tiny.h5", [("walk", 30, 0.4), ("sway", 20, 0.0)])
    run = tmp_path / "run"
    mp.spawn(_rank_main, args=(2, _free_port(), lib, str(run), str(tmp_path)), nprocs=2, join=True)
    r0, r1 = (torch.load(tmp_path / f"rank{i}.pt") for i in range(2))
    for net in ("actor", "critic"):
        for key, value in r0[net].items():
            assert torch.equal(value, r1[net][key]), (net, key)
    assert torch.equal(r0["weights"], r1["weights"])
    assert float(r0["weights"].min()) < 1.0  # episodes ended and moved the weights
    assert not torch.equal(r0["qpos"], r1["qpos"])  # different envs
    assert (run / "model_1.pt").is_file() and (run / "config.yaml").is_file()
    assert len(list(run.glob("events.out.tfevents.*"))) == 1


def test_rank_device_maps_cuda_to_the_local_rank():
    assert rank_device("cuda", Rank(4, 1, 1)) == "cuda:1"
    assert rank_device("cuda", Rank()) == "cuda"
    assert rank_device("cpu", Rank(2, 1, 1)) == "cpu"


def test_deferred_adps_increments_equal_the_direct_update_once_reduced():
    """With ``reduce`` set, update() only accumulates; synchronize() then gives the weights a direct
    update would (one rank), and the increments of two ranks add up before the clip."""
    from stubborn.trainer.env.sampling import AdaptiveSampler

    t0 = torch.tensor([0, 5, 20])
    length = torch.tensor([30, 12, 9])
    err = torch.tensor([0.10, 0.02, 0.03])
    tmax = torch.tensor([False, False, True])
    direct, deferred, two = (AdaptiveSampler(64) for _ in range(3))
    direct.update(t0, length, err, tmax)
    deferred.reduce = lambda x: x  # one rank
    deferred.update(t0, length, err, tmax)
    assert torch.equal(deferred.weights, torch.ones(64))  # nothing applied before synchronize
    deferred.synchronize()
    assert torch.equal(deferred.weights, direct.weights)
    two.reduce = lambda x: x.mul_(2)  # two ranks that saw the same episodes
    two.update(t0, length, err, tmax)
    two.synchronize()
    both = AdaptiveSampler(64)
    both.update(
        torch.cat([t0, t0]),
        torch.cat([length, length]),
        torch.cat([err, err]),
        torch.cat([tmax, tmax]),
    )
    assert torch.allclose(two.weights, both.weights)
    two.synchronize()  # no new episodes: nothing changes
    assert torch.allclose(two.weights, both.weights)
