"""Typed sections read by the Luigi layer itself (not by any stage)."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal


@dataclass
class CycleConfig:
    cycles: int = 1  # number of SDF -> 3DGS -> SDF cycles (the --cycles parameter overrides it)
    neusg_constraints: bool = False  # add NeuSG's L_pt / L_scale / L_align between fine SDF and the cycle's Gaussians


@dataclass
class ClusterConfig:
    backend: Literal["local", "slurm"] = "local"  # where stages run; never part of a signature (same folders either way)
    partition: str = ""  # Slurm partition (--partition) of every job; empty = the cluster's default partition
    gpu_partition: str = ""  # partition of GPU stages (when gpus > 0); empty = `partition`
    cpus: int = 4  # CPUs of each job (--cpus-per-task)
    mem: str = "16G"  # memory of each job (--mem, e.g. 16G); empty = the partition's default
    time: str = "04:00:00"  # wall-time limit of each job (--time, quote it in YAML); empty = the partition's default
    gpus: int = 1  # GPUs (--gpus) of GPU stages (SDF, 3DGS, novel views, TSDF, NeuSG); 0 = run them without a GPU
    extra_flags: str = ""  # more sbatch flags for every job, shell-split (e.g. "--account=proj --qos=normal")
    overrides: dict = field(default_factory=dict)  # {StageName: {cpus, mem, time, partition, gpus, extra_flags}}
    poll_seconds: float = 10.0  # how often a waiting worker asks `scontrol show job` for the job's state
    python: str = ""  # Python interpreter on the compute nodes; empty = the one running Luigi (sys.executable)
