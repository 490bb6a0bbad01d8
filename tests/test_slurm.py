"""``compare --launcher slurm|local``: one submitit job per run, resumable, records collected by config hash.

The local executor (subprocesses) runs real jobs here; the Slurm executor's batch script is
checked without a cluster (submitit's ``srun`` detection patched)."""

from __future__ import annotations

import pytest

from lengthbench.cli import main
from lengthbench.core.config import RunConfig
from lengthbench.engine.records import ResultStore

submitit = pytest.importorskip("submitit")


def _compare(tmp_path, runs: str, *extra: str) -> list[str]:
    return ["compare", "--methods", "cv", "--dataset", "sim-av2", "--seeds", "0,1", "--lengths", "10,50",
            "--set", "preset.val_size=6", "--cache-dir", str(tmp_path / "cache"), "--device", "cpu",
            "--runs-dir", str(tmp_path / runs), *extra]


def test_local_jobs_give_the_records_of_a_serial_run_and_a_rerun_submits_nothing(tmp_path, capsys) -> None:
    assert main(_compare(tmp_path, "serial")) == 0
    folder = tmp_path / "jobs"
    assert main(_compare(tmp_path, "cluster", "--launcher", "local", "--slurm-folder", str(folder))) == 0
    err = capsys.readouterr().err
    assert "0 of 2 runs have records; submitting 2" in err and err.count("job ") >= 2
    serial = {r.seed: r.metrics for r in ResultStore(tmp_path / "serial").find(method="cv")}
    cluster = {r.seed: r.metrics for r in ResultStore(tmp_path / "cluster").find(method="cv")}
    assert sorted(cluster) == [0, 1] and cluster == serial
    from lengthbench.engine.allocator import _glibc_mallopt

    glibc = _glibc_mallopt() is not None  # each job's own process keeps freed memory (engine/allocator.py)
    assert [r.notes["malloc_retained"] for r in ResultStore(tmp_path / "cluster").find(method="cv")] == [glibc] * 2
    assert any(folder.glob("*_log.out")), "submitit keeps each job's log"
    assert main(_compare(tmp_path, "cluster", "--launcher", "local", "--slurm-folder", str(folder))) == 0
    assert "2 of 2 runs have records; submitting 0" in capsys.readouterr().err


def test_a_job_resumes_its_run_and_is_requeued_with_the_same_call(monkeypatch, tmp_path) -> None:
    import lengthbench.engine.runner as runner
    from lengthbench.engine.slurm import RunJob

    seen = []

    class Done:
        location = tmp_path / "record.json"

    monkeypatch.setattr(runner, "run_method", lambda config, log=print: seen.append(config) or Done())
    config = RunConfig.parse("ori", "sim-av2", preset="smoke")
    job = RunJob()
    assert job(config) == str(tmp_path / "record.json")
    assert seen[0].resume and seen[0] == config  # resuming is the default
    job(config.replace(resume=False))
    assert seen[1].resume and seen[1] == config, "a (requeued) job always resumes, --restart or not"
    delayed = job.checkpoint(config, 1)  # what submitit resubmits on time-out / preemption
    assert delayed.function is job and delayed.args == (config, 1)


def test_slurm_batch_script_asks_for_what_the_options_say(monkeypatch, tmp_path) -> None:
    from submitit.slurm.slurm import SlurmExecutor

    from lengthbench.engine.slurm import SlurmSettings

    monkeypatch.setattr(SlurmExecutor, "affinity", classmethod(lambda cls: 1))
    settings = SlurmSettings(folder=tmp_path, partition="gpu", time_min=90, gpus_per_job=4, cpus_per_job=16,
                             mem_gb=64, max_requeue=5, extra={"account": "proj"})
    executor = settings.executor()
    script = executor._executor._make_submission_file_text("python -m job", "uid")
    for line in ("--partition=gpu", "--time=90", "--gpus-per-node=4", "--cpus-per-task=16", "--mem=64GB",
                 "--account=proj", "--signal=USR2@"):
        assert line in script, line
    assert executor._executor.max_num_timeout == 5


def test_no_slurm_here_is_a_one_line_error(capsys, tmp_path) -> None:
    assert main(_compare(tmp_path, "runs", "--launcher", "slurm", "--slurm-folder", str(tmp_path / "j"))) == 2
    last = capsys.readouterr().err.splitlines()[-1]
    assert last.startswith("error: --launcher slurm:") and "srun" in last and "--launcher local" in last


def test_bad_slurm_arg_is_a_one_line_error(capsys, tmp_path) -> None:
    assert main(_compare(tmp_path, "runs", "--launcher", "local", "--slurm-arg", "account")) == 2
    assert "--slurm-arg 'account': write KEY=VALUE" in capsys.readouterr().err


def test_a_multi_gpu_job_runs_its_run_on_several_processes_like_torchrun(tmp_path) -> None:
    """``--gpus-per-job 2``: the job starts 2 ranks with torch's elastic launcher (gloo on CPU here)."""
    from lengthbench.engine.slurm import RunJob

    config = RunConfig.parse("ori", "sim-av2", preset="smoke", lengths="10,50", device="cpu",
                             set_options=["preset.val_size=6", "preset.train_size=16"],
                             runs_dir=str(tmp_path / "runs"), cache_dir=str(tmp_path / "cache"))
    record = ResultStore().load(RunJob()(config, 2))
    assert record.status == "complete" and record.notes["world_size"] == 2
