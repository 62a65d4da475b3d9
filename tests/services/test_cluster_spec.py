"""Cluster specs (services.cluster): the SLURM and PBS job scripts a spec generates (no batch
system needed: dask-jobqueue writes them), refusals naming the field, adaptive scaling on a
local cluster, and the command line's refusal of a bad spec."""

from __future__ import annotations

import time

import pytest

from services.cluster import job_script, load_cluster_spec, start_cluster

pytestmark = pytest.mark.distributed  # a jobqueue cluster object starts a scheduler (on 127.0.0.1 here)


def _spec(**kw):
    return load_cluster_spec({"cluster": {"scheduler_host": "127.0.0.1", **kw}})


def test_slurm_job_script_runs_single_threaded_workers_with_the_specs_resources():
    pytest.importorskip("dask_jobqueue")
    spec = _spec(
        kind="slurm",
        cores=4,
        memory="8GiB",
        walltime="02:00:00",
        account="geo123",
        queue="compute",
        job_extra_directives=["--constraint=skylake"],
        job_script_prologue=["module load python/3.11"],
    )
    script = job_script(spec)
    for line in (
        "#SBATCH -A geo123",
        "#SBATCH -p compute",
        "#SBATCH --cpus-per-task=4",
        "#SBATCH -t 02:00:00",
        "#SBATCH --constraint=skylake",
        "#SBATCH -J rvefarm-worker",
        "export NUMBA_NUM_THREADS=1",
        "export OMP_NUM_THREADS=1",
        "module load python/3.11",
    ):
        assert line in script, (line, script)
    assert "--nthreads 1" in script and "--nworkers 4" in script  # 4 workers of one thread
    assert script.index("module load python/3.11") < script.index("dask_worker")


def test_pbs_job_script():
    pytest.importorskip("dask_jobqueue")
    script = job_script(_spec(kind="pbs", cores=2, memory="4GiB", walltime="01:00:00", account="geo123", queue="q"))
    for line in ("#PBS -A geo123", "#PBS -q q", "ncpus=2", "#PBS -l walltime=01:00:00", "export NUMBA_NUM_THREADS=1"):
        assert line in script, (line, script)
    assert "--nthreads 1" in script and "--nworkers 2" in script


@pytest.mark.parametrize(
    "table, message",
    [
        ({"kind": "slurm", "walltime": "01:00:00"}, "cluster.memory: required with kind = 'slurm'"),
        ({"kind": "pbs", "memory": "4GiB"}, "cluster.walltime: required with kind = 'pbs'"),
        ({"kind": "slurm", "memory": "4GiB", "walltime": "1 hour"}, "cluster.walltime: String should match"),
        ({"cores": 0}, "cluster.cores: Input should be greater than or equal to 1"),
        ({"workers": "2"}, "cluster.workers: Input should be a valid integer"),
        ({"kind": "lsf"}, "cluster.kind: Input should be 'local', 'address', 'slurm' or 'pbs'"),
        ({"nodes": 3}, "cluster.nodes: Extra inputs are not permitted"),
        ({"kind": "address"}, "cluster.address: required with kind = 'address'"),
        ({"address": "tcp://10.0.0.5:8786"}, "cluster.address: only with kind = 'address'"),
        ({"adaptive_minimum": 1}, "give both or neither"),
        ({"adaptive_minimum": 3, "adaptive_maximum": 2}, "cluster.adaptive_minimum: 3 exceeds adaptive_maximum 2"),
        ({"adaptive_minimum": 0, "adaptive_maximum": 0}, "cluster.adaptive_maximum: Input should be greater than"),
    ],
)
def test_a_bad_spec_is_refused_naming_the_field(table, message):
    with pytest.raises(ValueError) as e:
        load_cluster_spec({"cluster": table})
    assert message in str(e.value)


def test_a_spec_file_is_read_and_a_bad_file_refused(tmp_path):
    good = tmp_path / "local.toml"
    good.write_text('[cluster]\nkind = "local"\nworkers = 3\n')
    assert load_cluster_spec(good).workers == 3
    bad = tmp_path / "bad.toml"
    bad.write_text("[cluster\n")
    with pytest.raises(ValueError, match="not TOML"):
        load_cluster_spec(bad)
    with pytest.raises(ValueError, match="No such file"):
        load_cluster_spec(tmp_path / "missing.toml")
    other = tmp_path / "other.toml"
    other.write_text('[cluster]\nkind = "local"\n[workers]\nn = 2\n')
    with pytest.raises(ValueError, match=r"unknown table\(s\) \['workers'\]"):
        load_cluster_spec(other)
    with pytest.raises(ValueError, match="submits no batch jobs"):
        job_script(load_cluster_spec(good))


@pytest.mark.slow
def test_adaptive_scaling_on_a_local_cluster():
    """Bounds 0..2: no worker while idle, workers while tasks wait, none again once idle."""
    cluster, client = start_cluster(load_cluster_spec({"cluster": {"adaptive_minimum": 0, "adaptive_maximum": 2}}))
    try:
        assert len(client.scheduler_info()["workers"]) == 0
        futs = client.map(time.sleep, [1.0] * 6, pure=False)
        assert client.gather(futs) == [None] * 6
        del futs  # results held on a worker keep it (there is nowhere to move them)
        t0 = time.monotonic()
        while client.scheduler_info()["workers"] and time.monotonic() - t0 < 60:
            time.sleep(0.5)
        assert len(client.scheduler_info()["workers"]) == 0, "the idle workers were not retired"
    finally:
        client.close()
        cluster.close()


def test_the_command_line_refuses_a_bad_spec(tmp_path, capsys):
    from api.cli import main

    bad = tmp_path / "bad.toml"
    bad.write_text('[cluster]\nkind = "slurm"\nwalltime = "01:00:00"\n')
    assert main(["run", "scenes/oedometer-small.toml", "--cluster", str(bad), "--store", str(tmp_path / "s")]) == 2
    assert "cluster.memory: required with kind = 'slurm'" in capsys.readouterr().err
