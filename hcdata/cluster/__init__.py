"""Past one machine: the data stages as Slurm job arrays chained with afterok, the training job
under srun torchrun, and the check that a folder's locks hold on a shared filesystem
(docs/cluster.md). config.py (the options), sbatch.py (one script), chain.py (the stages in
order), submit.py (sbatch --parsable, dependencies), fscheck.py (flock and HDF5 locking)."""
from .chain import build, default_stages
from .config import (DEFAULT_RESOURCES, STAGES, ChainSpec, ClusterError, Resources, SlurmOptions, TrainSpec,
                     parse_stage_values)
from .fscheck import check_folder
from .submit import submit, write_scripts

__all__ = ["build", "default_stages", "DEFAULT_RESOURCES", "STAGES", "ChainSpec", "ClusterError", "Resources",
           "SlurmOptions", "TrainSpec", "parse_stage_values", "check_folder", "submit", "write_scripts"]
