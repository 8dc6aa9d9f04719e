"""One rank of the sharded-memory test, started by torchrun (gloo on the CPU; ``cuda`` as a 4th argument:
NCCL, one GPU a rank).

Every rank streams the same frames twice through the tiny model in float64: once with each layer's memory
sharded over the ranks, once unsharded. It writes what it saw to ``OUT/rank<r>.pt``: the largest difference
of every output and, per global layer and camera trunk block, its rows' origins (frame, token) in both runs.
"""

import os
import sys

import torch
import torch.distributed as dist

from regvggt.memory import FullCache, RegVGGT
from regvggt.model import StreamVGGTConfig

from helpers import random_model  # the script's folder, tests/, is on sys.path

OUTPUTS = ("pose_enc", "depth", "depth_conf", "world_points", "world_points_conf")


def policy(name: str):
    if name == "full":
        return FullCache()
    return RegVGGT(retention=0.2, regulated_layers=[1, 2])  # the tiny model's N = 25: 5 tokens a frame


def origins(session):
    rep = session.memory()
    return [o.clone() for o in rep.origins], [o.clone() for o in rep.camera_origins]


def main(out_dir: str, policy_name: str, frames: int, device: str = "cpu") -> None:
    if device == "cuda":  # one GPU a rank, NCCL between them
        torch.cuda.set_device(int(os.environ.get("LOCAL_RANK", "0")))
    dist.init_process_group("nccl" if device == "cuda" else "gloo")
    torch.set_num_threads(1)
    model = random_model(StreamVGGTConfig.tiny()).to(device)
    images = torch.rand((frames, 3, 56, 70), generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    images = images.to(device)

    sharded = model.stream(policy=policy(policy_name), shard_memory=True)
    single = model.stream(policy=policy(policy_name))
    worst = {k: 0.0 for k in OUTPUTS}
    for image in images:
        a, b = sharded.step(image), single.step(image)
        for k in OUTPUTS:
            worst[k] = max(worst[k], ((a[k] - b[k]).abs().max() / b[k].abs().max().clamp_min(1e-300)).item())
    if dist.get_rank() == 0:
        print("largest relative difference, sharded vs one process:", worst)
    result = dict(worst=worst, sharded=origins(sharded), single=origins(single),
                  tokens=sharded.memory().tokens_per_layer, single_tokens=single.memory().tokens_per_layer)
    torch.save(result, os.path.join(out_dir, f"rank{dist.get_rank()}.pt"))
    dist.destroy_process_group()


if __name__ == "__main__":
    main(*sys.argv[1:3], int(sys.argv[3]), *sys.argv[4:])
