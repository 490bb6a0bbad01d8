"""``compare --launcher slurm``: every (dataset, method, seed) run as its own Slurm job, through submitit.

submitit (https://github.com/facebookincubator/submitit) pickles a callable and its arguments,
writes the sbatch script and polls the queue; its ``local`` executor runs the same jobs as
subprocesses of this machine (what the tests use, ``--launcher local``).

- **One job per run.** ``RunJob(config)`` calls ``runner.run_method`` with ``resume=True``, so a
  job that starts again continues from its run's last checkpoint and keeps its finished stages.
- **Requeue on preemption and time-out.** ``RunJob`` is a ``submitit.helpers.Checkpointable``:
  when Slurm signals a time-out or preemption (``USR2`` before the limit, ``#SBATCH --signal`` set
  by submitit), submitit calls ``checkpoint``, which resubmits the same call; the run resumes from
  the checkpoint its trainer writes every epoch (``--max-requeue`` times at most, submitit's
  ``slurm_max_num_timeout``). Work since the last epoch checkpoint is redone.
- **Several GPUs.** ``--gpus-per-job N`` (N > 1) asks Slurm for N GPUs on one node and runs the
  job's run on N processes with torch's elastic launcher (the library behind ``torchrun``): each
  process gets ``RANK`` / ``LOCAL_RANK`` / ``WORLD_SIZE`` and ``cuda:LOCAL_RANK``, exactly as under
  ``torchrun`` today.
- **Records are collected by config hash.** Runs whose complete record exists are not submitted;
  ``--no-wait`` submits and returns (the job ids are printed); running the same ``compare`` again
  later submits only what is still missing and builds the table from the records.
- Feature caches are prepared by the submitting process first (as with ``--jobs``), so that no
  two jobs build the same cache; on a cluster, run ``lengthbench data prepare`` in a job of its own
  first when preparing on the login node is not allowed.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Optional, Sequence

from lengthbench.core.config import RunConfig
from lengthbench.core.errors import UserError

__all__ = ["SlurmSettings", "RunJob", "submit_runs", "complete_record", "LAUNCHERS"]

Log = Callable[[str], None]
LAUNCHERS = ("process", "slurm", "local")  # process: this machine (--jobs); local: submitit's local executor


@dataclass(frozen=True)
class SlurmSettings:
    """What each job asks the cluster for (``compare --launcher slurm`` options).

    Attributes:
        folder: submitit's folder (job scripts, pickled calls, stdout/stderr per job).
        cluster: "slurm", or "local" (submitit's local executor: subprocesses, for tests).
        partition: Slurm partition (None: the cluster's default).
        time_min: the job's time limit in minutes; a run longer than that is requeued and resumes.
        gpus_per_job: GPUs on the job's node; > 1 runs the run on that many processes (torchrun).
        cpus_per_job: CPU cores per job (torch threads = cores / processes).
        mem_gb: memory per job (None: the partition's default).
        max_requeue: how often a timed-out or preempted job is requeued.
        extra: further ``#SBATCH`` settings, e.g. ``{"account": "proj", "qos": "normal"}``.
    """

    folder: Path = Path("runs/slurm")
    cluster: str = "slurm"
    partition: Optional[str] = None
    time_min: int = 240
    gpus_per_job: int = 0
    cpus_per_job: int = 8
    mem_gb: Optional[int] = None
    max_requeue: int = 3
    extra: dict = field(default_factory=dict)

    def executor(self):
        """A configured ``submitit.AutoExecutor``."""
        try:
            import submitit
        except ImportError:
            raise UserError("--launcher slurm needs submitit: pip install submitit") from None
        try:
            executor = submitit.AutoExecutor(folder=str(self.folder), cluster=self.cluster,
                                             slurm_max_num_timeout=self.max_requeue)
        except RuntimeError as error:  # submitit: 'Could not detect "srun"'
            raise UserError(f"--launcher {self.cluster}: {error} Run compare on the cluster's login node, "
                            f"or try it here with --launcher local") from None
        params = {"timeout_min": self.time_min, "cpus_per_task": self.cpus_per_job, "tasks_per_node": 1,
                  "nodes": 1, "name": "lengthbench"}
        if self.gpus_per_job:
            params["gpus_per_node"] = self.gpus_per_job
        if self.mem_gb:
            params["mem_gb"] = self.mem_gb
        if self.cluster == "slurm":
            if self.partition:
                params["slurm_partition"] = self.partition
            if self.extra:
                params["slurm_additional_parameters"] = dict(self.extra)
        executor.update_parameters(**params)
        return executor


class RunJob:
    """The callable a job runs: one run, resumable; requeued (same call) on time-out or preemption."""

    def __call__(self, config: RunConfig, processes: int = 1) -> str:
        config = config.replace(resume=True)
        if processes > 1:
            return _run_on_processes(config, processes)
        _set_threads(1)
        from lengthbench.engine.runner import run_method

        return str(run_method(config, log=_job_log).location)

    def checkpoint(self, *args, **kwargs):
        """submitit calls this when the job is about to be stopped: resubmit the same call (it resumes)."""
        from submitit.helpers import DelayedSubmission

        return DelayedSubmission(self, *args, **kwargs)


def _job_log(message: str) -> None:
    print(message, flush=True)  # a job's stdout is its submitit log file


def _set_threads(processes: int) -> None:
    import torch

    cores = int(os.environ.get("SLURM_CPUS_PER_TASK") or os.cpu_count() or 1)
    torch.set_num_threads(max(1, cores // processes))


def _run_on_processes(config: RunConfig, processes: int) -> str:
    """The run on ``processes`` local processes through torch's elastic launcher (torchrun's engine)."""
    from torch.distributed.launcher.api import LaunchConfig, elastic_launch

    launch = LaunchConfig(min_nodes=1, max_nodes=1, nproc_per_node=processes, run_id=f"lengthbench-{os.getpid()}",
                          rdzv_backend="c10d", rdzv_endpoint="localhost:0", max_restarts=0, monitor_interval=1)
    paths = elastic_launch(launch, _distributed_entry)(config, processes)
    return paths[0]


def _distributed_entry(config: RunConfig, processes: int) -> str:
    """One rank of a multi-process run (module level: the launcher pickles it)."""
    from lengthbench.engine.distributed import shutdown
    from lengthbench.engine.runner import run_method

    _set_threads(processes)
    record = run_method(config, log=_job_log if os.environ.get("RANK", "0") == "0" else (lambda _: None))
    shutdown()
    return str(record.location)


def complete_record(config: RunConfig):
    """The run's complete record when one with its config hash and seed exists, else None."""
    from lengthbench.engine.records import ResultStore, config_hash
    from lengthbench.engine.runner import build_method

    _, _, _, hashed = build_method(config)
    record = ResultStore(config.runs_dir).get(config.method, config.dataset, config_hash(hashed), config.seed)
    return record if record is not None and record.status == "complete" else None


def submit_runs(configs: Sequence[RunConfig], settings: SlurmSettings, log: Log = print,
                wait: bool = True) -> Optional[list]:
    """Submit every config without a complete record as a job; the records in config order (``wait``).

    Without ``wait``: returns None after submitting (rerun to collect). A failed job raises a
    ``UserError`` naming its run and its log file; the other jobs' records are kept.
    """
    from lengthbench.engine.records import ResultStore
    from lengthbench.engine.sweep import prepare_data

    records: list = [complete_record(config) for config in configs]
    todo = [i for i, record in enumerate(records) if record is None]
    log(f"{len(configs) - len(todo)} of {len(configs)} runs have records; submitting {len(todo)}")
    if todo:
        executor = settings.executor()  # no cluster here fails before any work
        prepare_data([configs[i] for i in todo], log)
        processes = max(1, settings.gpus_per_job)
        with executor.batch():
            jobs = [executor.submit(RunJob(), configs[i], processes) for i in todo]
        for i, job in zip(todo, jobs):
            log(f"job {job.job_id}: {configs[i].method} on {configs[i].dataset}, seed {configs[i].seed} "
                f"(log {settings.folder / f'{job.job_id}_0_log.out'})")
        if not wait:
            log("submitted; rerun the same command when the jobs are done to collect the records and the table")
            return None
        store = ResultStore()
        for i, job in zip(todo, jobs):
            try:
                records[i] = store.load(job.result())
            except Exception as error:  # submitit re-raises the job's exception with its traceback text
                config = configs[i]
                raise UserError(f"job {job.job_id} ({config.method}, seed {config.seed}) failed: "
                                f"{str(error).strip().splitlines()[-1] if str(error).strip() else error!r}; "
                                f"see {job.paths.stderr}") from None
    return records
